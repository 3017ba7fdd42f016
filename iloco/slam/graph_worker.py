"""The global pose graph on a back-end worker (:mod:`iloco.workers`), and the Slam's copy of
its latest solution.

The :class:`~iloco.backend.pose_graph.PoseGraph` (GTSAM's iSAM2, which holds the GIL) lives
on the worker (:class:`~iloco.backend.pose_graph.PoseGraphTenant`);
:class:`PoseGraphOnWorker` stands in for it on the tracking thread with the same calls.
Keyframes, odometry and loops go to the worker in order and return at once; each
optimisation is asked for under the newest keyframe's index, and its solution (every
optimised keyframe pose, read as ``PoseGraph.pose`` reads it) is applied here when the
worker's schedule hands it out. Until then a keyframe's pose is the last solution's, or its
initial guess: what the serial graph said one optimisation earlier.

:meth:`PoseGraphOnWorker.sync` waits for every solution (the end of the stream), after which
the poses are exactly the serial graph's: the same requests in the same order.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.types import Trajectory
from iloco.workers import BackEndWorker, Result

FloatArray = NDArray[np.float64]


class PoseGraphOnWorker:
    """:class:`PoseGraph`'s calls on the tracking thread, the graph itself on ``worker``
    (a :class:`BackEndWorker` of a
    :class:`~iloco.backend.pose_graph.PoseGraphTenant`)."""

    def __init__(self, worker: BackEndWorker) -> None:
        self.worker = worker
        self._times: dict[int, float] = {}
        self._initial: dict[int, FloatArray] = {}
        self._optimised: dict[int, FloatArray] = {}
        self._newest = -1
        self.num_loops = 0
        self.num_constraints = 0
        #: The loop closures' keyframe pairs ``(i, j)``, in the order they came.
        self.loops: list[tuple[int, int]] = []
        #: The keyframe whose optimisation the poses are (-1: none yet).
        self.solution_of = -1
        #: Loops the optimisation took out again ``(i, j, chi2)`` (as of the last solution).
        self.removed_loops: list[tuple[int, int, float]] = []
        #: The covariance of the odometry from keyframe ``j - 1`` to ``j``, as it went in
        #: (the loop gate's chain covariance is read from it).
        self.odometry_cov: dict[int, FloatArray] = {}

    def __len__(self) -> int:
        return len(self._times)

    # --- requests (in order, never waiting) -----------------------------------------------
    def add_keyframe(self, key: int, t: float, T_world_from_dev_initial: ArrayLike) -> None:
        key = int(key)
        if key in self._times:
            raise ValueError(f"keyframe {key} already exists")
        T = np.array(T_world_from_dev_initial, dtype=float)  # a copy: it is sent later
        self._times[key], self._initial[key] = float(t), T
        self._newest = max(self._newest, key)
        self.worker.call("add_keyframe", key, float(t), T)

    def add_odometry(self, i: int, j: int, T_i_from_j: ArrayLike, covariance: ArrayLike) -> None:
        self._check(i, j)
        T, cov = _copy(T_i_from_j), _copy(covariance)
        if int(j) == int(i) + 1:
            self.odometry_cov[int(j)] = cov
        self.worker.call("add_odometry", int(i), int(j), T, cov)

    def add_loop(
        self,
        i: int,
        j: int,
        T_i_from_j: ArrayLike,
        covariance: ArrayLike,
        kernel: str | None = "cauchy",
        k: float | None = None,
    ) -> None:
        self._check(i, j)
        args = (int(i), int(j), _copy(T_i_from_j), _copy(covariance), kernel, k)
        self.worker.call("add_loop", *args)
        self.num_loops += 1
        self.loops.append((int(i), int(j)))

    def add_constraint(
        self, i: int, j: int, T_i_from_j: ArrayLike, covariance: ArrayLike, kernel: str = "cauchy"
    ) -> None:
        self._check(i, j)
        args = (int(i), int(j), _copy(T_i_from_j), _copy(covariance), kernel)
        self.worker.call("add_constraint", *args)
        self.num_constraints += 1

    def optimise(self, iterations: int = 3) -> None:
        """Asked for under the newest keyframe; applied when the worker's schedule says."""
        self.worker.ask(self._newest, "optimise", iterations)

    def _check(self, i: int, j: int) -> None:
        for key in (i, j):
            if int(key) not in self._times:
                raise KeyError(f"keyframe {key} was not added")

    # --- solutions -----------------------------------------------------------------------
    def keyframe_made(self, index: int) -> None:
        """Keyframe ``index`` is new: the solutions due by now applied."""
        self._apply(self.worker.due(index))

    def poll(self) -> None:
        """The solutions that are in, where they are applied as soon as they are (live)."""
        if self.worker.apply == "asap":
            self._apply(self.worker.due())

    def sync(self) -> None:
        """Every solution asked for, waited for and applied (the end of the stream; the
        worker is released then: a later request rebuilds the graph inline)."""
        self._apply(self.worker.release())

    def _apply(self, results: list[Result]) -> None:
        for res in results:
            keys, poses, removed = res.value
            self._optimised.update(zip(keys, poses, strict=True))
            self.solution_of = max(self.solution_of, res.tag)
            self.removed_loops = list(removed)

    # --- what the Slam reads -------------------------------------------------------------
    @property
    def newest(self) -> int:
        """The newest keyframe added (-1: none)."""
        return self._newest

    def is_solved(self, key: int) -> bool:
        """Whether an applied solution holds keyframe ``key`` (else its pose is the guess)."""
        return int(key) in self._optimised

    def newest_solved(self, upto: int | None = None) -> int | None:
        """The newest keyframe an applied solution holds (at most ``upto``)."""
        keys = [k for k in self._optimised if upto is None or k <= upto]
        return max(keys) if keys else None

    def pose(self, key: int) -> FloatArray:
        """Keyframe ``key``'s pose in the latest applied solution (its initial guess before
        one holds it)."""
        key = int(key)
        T = self._optimised.get(key)
        return self._initial[key] if T is None else T

    def trajectory(self) -> Trajectory:
        """Every keyframe's pose ``T_world_from_dev`` (the latest applied), in time order."""
        keys = sorted(self._times, key=self._times.get)
        poses = np.array([self.pose(k) for k in keys]).reshape(-1, 4, 4)
        times = np.array([self._times[k] for k in keys])
        return Trajectory(times, poses, {"kind": "pose graph", "body": "device (IMU)"})

    def close(self) -> None:
        self.worker.close()


def _copy(a: ArrayLike) -> FloatArray:
    return np.array(a, dtype=float)
