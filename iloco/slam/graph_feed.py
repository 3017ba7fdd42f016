"""The smoother's keyframes, once well smoothed, as the global pose graph's odometry.

The smoother's relative estimates between consecutive keyframes become the
:class:`~iloco.backend.pose_graph.PoseGraph`'s odometry factors ``pose_graph.delay_s`` late
(when they are well smoothed), and all of them at the end.

Each keyframe's smoothed pose is read once, when it becomes old enough, and the factor
between two keyframes is the motion between those readings: the chain of factors then
composes to exactly the smoothed poses. (The relative motion of both from the current
solution would not: the smoother moves a keyframe between two readings, and those moves would
add up along the chain as a random walk, 1.3x the error over the 60 s room loop.) The
covariance, for loops' sake, is the smoother's when keyframe ``j`` was new: near the Bayes
tree's root it costs ~1 ms, 25 keyframes deep ~6 ms, and it is only larger (safer) for being
early. The graph is optimised every ``optimise_every`` keyframes.

Further constraints between keyframes (the VO's local map's refinements) wait until the
odometry reaches both of their keyframes.

The pose graph's keyframes themselves are made by :class:`~iloco.slam.Slam` (one place, as
each smoother keyframe is made); this feed adds the odometry between them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from iloco.backend.pose_graph import PoseGraph
from iloco.backend.smoother import VisualInertialSmoother
from iloco.config import PoseGraphConfig
from iloco.geometry import invert_pose
from iloco.slam.keyframe_fusion import Keyframe

FloatArray = NDArray[np.float64]

#: The odometry covariance where the smoother gave none (loosely: ``(omega, v)`` variances).
UNMEASURED_COV = (1e-4, 1e-3)


class GraphFeed:
    """Odometry into ``graph`` from ``smoother``; ``keyframes``: every smoother keyframe by
    index (the fusion's list, read as it grows)."""

    def __init__(
        self,
        graph: PoseGraph,
        smoother: VisualInertialSmoother,
        keyframes: Sequence[Keyframe],
        config: PoseGraphConfig,
    ) -> None:
        self.graph = graph
        self.smoother = smoother
        self.keyframes = keyframes
        self.config = config
        self._done = 0  # pose-graph odometry added up to this keyframe
        self._smoothed: tuple[int, FloatArray] | None = None  # the last keyframe read so
        self._relative_cov: dict[int, FloatArray] = {}  # j -> cov(j-1, j), until it is used
        self._free: dict[int, FloatArray] = {}  # j -> the loose cov(j-1, j) of a long loss
        #: Further constraints (the local map's), until odometry reaches both keyframes.
        self._constraints: list[tuple[int, int, FloatArray, FloatArray]] = []

    def keyframe_added(self, index: int) -> None:
        """Keyframe ``index`` is new in the smoother (and the graph): its covariance from the
        previous one while both are in the window, and the odometry now old enough."""
        sm = self.smoother
        if index - 1 in sm.window():
            self._relative_cov[index] = sm.relative(index - 1, index)[1]
        self.flush()

    def free(self, index: int, cov: FloatArray) -> None:
        """The odometry into keyframe ``index`` crosses a long loss: ``cov`` (loose), not
        the smoother's, whatever the IMU made of it (:mod:`iloco.slam.relocalisation`)."""
        self._free[int(index)] = np.asarray(cov, dtype=float)

    def add_constraint(self, i: int, j: int, T_i_from_j: FloatArray, cov: FloatArray) -> None:
        """A further constraint between keyframes ``i`` and ``j``, added to the graph once the
        odometry reaches both: before that, two keyframes joined only to each other would
        be an island iSAM2 cannot place (an indeterminate system)."""
        self._constraints.append((int(i), int(j), T_i_from_j, cov))
        self._add_constraints()

    def _add_constraints(self) -> None:
        waiting = []
        for c in self._constraints:
            if max(c[0], c[1]) <= self._done:
                self.graph.add_constraint(*c)
            else:
                waiting.append(c)
        self._constraints = waiting

    def flush(self, final: bool = False) -> None:
        """Odometry factors for keyframes old enough (or all, at the end), and the
        constraints they reach."""
        cfg = self.config
        kfs = self.keyframes
        newest = kfs[-1].index
        old_enough = kfs[-1].t - cfg.delay_s
        window = set(self.smoother.window())
        added = False
        while self._done < newest and (final or kfs[self._done + 1].t <= old_enough):
            i, j = self._done, self._done + 1
            A_i = self._smoothed_pose(i, window)
            A_j = self._smoothed_pose(j, window)
            T_ij = invert_pose(A_i) @ A_j
            cov = self._relative_cov.pop(j, None)
            free = self._free.pop(j, None)
            if free is not None:
                cov = free if cov is None else free + cov
            if cov is None:  # not measured: loosely
                rot, trans = UNMEASURED_COV
                cov = np.diag([rot] * 3 + [trans] * 3)
            self.graph.add_odometry(i, j, T_ij, cov)
            self._done = j
            added = True
        self._add_constraints()
        if added and (final or newest % cfg.optimise_every == 0):
            self.graph.optimise()

    def _smoothed_pose(self, index: int, window: set[int]) -> FloatArray:
        """Keyframe ``index``'s smoothed ``T_world_from_dev`` as first read (kept for the next
        factor only)."""
        if self._smoothed is not None and self._smoothed[0] == index:
            return self._smoothed[1]
        if index in window:
            T = self.smoother.estimate(index).T_world_from_dev
        else:
            T = self.keyframes[index].T_world_dev_online
        self._smoothed = (index, T)
        return T
