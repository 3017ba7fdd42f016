"""The global keyframe pose graph (iSAM2): every keyframe, odometry between them, and loops.

The local smoother forgets states older than its lag; this graph keeps one pose per keyframe
for the whole session, joined by the smoother's relative estimates between consecutive
keyframes (odometry) and, later, by loop closures between any two keyframes. A loop therefore
never needs a state the smoother has marginalised. Odometry factors are Gaussian (they are
already the fused, outlier-protected estimate); loop factors carry a robust kernel by default,
because one wrong place recognition must not fold the map.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.backend.smoother import robust_noise
from iloco.types import Trajectory

FloatArray = NDArray[np.float64]


def _key(i: int) -> int:
    return gtsam.symbol("k", int(i))


class PoseGraph:
    """Keyframe poses ``T_world_from_dev`` optimised incrementally with iSAM2.

    The first keyframe is anchored with a tight prior (the world is where it is). Factors
    and new keyframes are buffered and go to iSAM2 in one update per :meth:`optimise`; a
    keyframe no factor has reached yet waits (iSAM2 cannot hold an unconstrained pose).
    """

    def __init__(
        self, prior_sigmas: tuple[float, float] = (1e-4, 1e-4), remove_chi2: float | None = 20.1
    ) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 10  # a chain needs no relinearising check at every keyframe
        # QR, as the smoother: a relocalisation's free odometry (metres of sigma beside the
        # first keyframe's 0.1 mm prior) left Cholesky "indeterminate" (a test holds it).
        params.setFactorization("QR")
        self._isam = gtsam.ISAM2(params)
        self._prior_sigmas = prior_sigmas
        self._times: dict[int, float] = {}
        self._initial: dict[int, gtsam.Pose3] = {}
        self._in_isam: set[int] = set()
        self._last_inserted: int | None = None  # the latest keyframe (in time) in iSAM2
        self._factors = gtsam.NonlinearFactorGraph()
        self._pending_keys: set[int] = set()
        self._estimate: gtsam.Values | None = gtsam.Values()  # None: stale, fetch on demand
        self.num_loops = 0
        self.num_constraints = 0
        #: The loop closures' keyframe pairs ``(i, j)``, in the order they came.
        self.loops: list[tuple[int, int]] = []
        #: Loops the optimisation disagreed with (chi-square above ``remove_chi2`` after an
        #: update), taken out of the graph again, with their chi-square.
        self.removed_loops: list[tuple[int, int, float]] = []
        self._remove_chi2 = remove_chi2
        # Loops in iSAM2: (i, j, factor index, the Gaussian factor to judge them by).
        self._active_loops: list[tuple[int, int, int, gtsam.BetweenFactorPose3]] = []
        # Loops in the pending factors: (position there, i, j, the Gaussian factor).
        self._pending_loops: list[tuple[int, int, int, gtsam.BetweenFactorPose3]] = []

    def __len__(self) -> int:
        return len(self._times)

    def add_keyframe(self, key: int, t: float, T_world_from_dev_initial: ArrayLike) -> None:
        """A keyframe and its initial guess (e.g. the smoother's estimate)."""
        key = int(key)
        if key in self._times:
            raise ValueError(f"keyframe {key} already exists")
        self._times[key] = float(t)
        self._initial[key] = gtsam.Pose3(np.asarray(T_world_from_dev_initial, dtype=float))
        if len(self._times) == 1:
            rot, pos = self._prior_sigmas
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [pos] * 3))
            self._factors.add(gtsam.PriorFactorPose3(_key(key), self._initial[key], noise))
            self._pending_keys.add(key)

    def add_odometry(self, i: int, j: int, T_i_from_j: ArrayLike, covariance: ArrayLike) -> None:
        """The relative motion from keyframe ``i`` to ``j`` (device frames), Gaussian."""
        self._between(i, j, T_i_from_j, robust_noise(covariance, None))

    def add_loop(
        self,
        i: int,
        j: int,
        T_i_from_j: ArrayLike,
        covariance: ArrayLike,
        kernel: str | None = "cauchy",
        k: float | None = None,
    ) -> None:
        """A loop closure between any two keyframes, robust (Cauchy) unless told otherwise.

        ``k`` is in sigmas of the whitened residual's norm. A true loop after much drift
        has a large residual against its own (small) covariance too: give its covariance the
        uncertainty of the verification, not a pixel-level one, or pass ``kernel=None`` for
        loops that are verified beyond doubt.
        """
        position = self._factors.size()
        self._between(i, j, T_i_from_j, robust_noise(covariance, kernel, k))
        Z = gtsam.Pose3(np.asarray(T_i_from_j, float))
        judge = gtsam.BetweenFactorPose3(_key(i), _key(j), Z, robust_noise(covariance, None))
        self._pending_loops.append((position, int(i), int(j), judge))
        self.num_loops += 1
        self.loops.append((int(i), int(j)))

    def add_constraint(
        self, i: int, j: int, T_i_from_j: ArrayLike, covariance: ArrayLike, kernel: str = "cauchy"
    ) -> None:
        """A further measured motion between keyframes that is not a loop (the local map's
        adjustment of a keyframe against one it saw again), robust."""
        self._between(i, j, T_i_from_j, robust_noise(covariance, kernel))
        self.num_constraints += 1

    def _between(self, i: int, j: int, T: ArrayLike, noise: gtsam.noiseModel.Base) -> None:
        for key in (i, j):
            if key not in self._times:
                raise KeyError(f"keyframe {key} was not added")
        Z = gtsam.Pose3(np.asarray(T, dtype=float))
        self._factors.add(gtsam.BetweenFactorPose3(_key(i), _key(j), Z, noise))
        self._pending_keys.update((int(i), int(j)))

    def optimise(self, iterations: int = 3) -> None:
        """One iSAM2 update with what was added, then up to ``iterations - 1`` relinearising
        ones (a loop moves poses far from their linearisation point)."""
        values = gtsam.Values()
        correction = self._correction()
        for key in sorted(self._pending_keys - self._in_isam, key=self._times.get):
            values.insert(_key(key), correction.compose(self._initial[key]))
            self._in_isam.add(key)
            if self._last_inserted is None or self._times[key] >= self._times[self._last_inserted]:
                self._last_inserted = key
        if self._factors.size() == 0 and values.size() == 0:
            return
        result = self._isam.update(self._factors, values)
        indices = list(result.getNewFactorsIndices())
        for position, i, j, judge in self._pending_loops:
            self._active_loops.append((i, j, int(indices[position]), judge))
        self._pending_loops = []
        for _ in range(iterations - 1):
            self._isam.update()
        self._factors = gtsam.NonlinearFactorGraph()
        self._pending_keys.clear()
        self._estimate = None  # fetching every pose each update would cost O(keyframes)
        self._remove_disagreeing_loops(iterations)

    def loop_chi2(self, judge: gtsam.BetweenFactorPose3) -> float:
        """A loop's chi-square (6 dof) at the current estimate, without its robust kernel."""
        values = gtsam.Values()
        for key in judge.keys():
            values.insert(key, self._isam.calculateEstimatePose3(key))
        return 2.0 * float(judge.error(values))

    def _remove_disagreeing_loops(self, iterations: int) -> None:
        """Loops whose residual stays above ``remove_chi2`` after the optimisation come out:
        the robust kernel only weakens a wrong loop, and a weakened one still bends the map."""
        if self._remove_chi2 is None or not self._active_loops:
            return
        keep, remove = [], []
        for loop in self._active_loops:
            chi2 = self.loop_chi2(loop[3])
            if chi2 > self._remove_chi2:
                remove.append(loop[2])
                self.removed_loops.append((loop[0], loop[1], chi2))
            else:
                keep.append(loop)
        if not remove:
            return
        self._active_loops = keep
        self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), remove)
        for _ in range(iterations - 1):
            self._isam.update()
        self._estimate = None

    def _correction(self) -> gtsam.Pose3:
        """How far optimising moved the latest keyframe: new guesses are moved alike."""
        prev = self._last_inserted
        if prev is None:
            return gtsam.Pose3()
        optimised = self._isam.calculateEstimatePose3(_key(prev))
        return optimised.compose(self._initial[prev].inverse())

    def _values(self) -> gtsam.Values:
        if self._estimate is None:
            self._estimate = self._isam.calculateEstimate()
        return self._estimate

    def pose(self, key: int) -> FloatArray:
        """Keyframe ``key``'s optimised pose (its initial guess until a factor reaches it)."""
        if int(key) in self._in_isam:
            return self._isam.calculateEstimatePose3(_key(key)).matrix()
        return self._initial[int(key)].matrix()

    def optimised_keys(self) -> set[int]:
        """The keyframes iSAM2 holds (the others are their initial guesses still)."""
        return set(self._in_isam)

    def marginal_covariance(self, key: int) -> FloatArray:
        """The 6x6 marginal of keyframe ``key``'s pose, ``(omega, v)``."""
        return self._isam.marginalCovariance(_key(key))

    def trajectory(self) -> Trajectory:
        """Every keyframe's pose ``T_world_from_dev``, in time order."""
        keys = sorted(self._times, key=self._times.get)
        if not keys:
            return Trajectory(np.zeros(0), np.zeros((0, 4, 4)), {"kind": "pose graph"})
        values = self._values()
        poses = np.stack(
            [
                values.atPose3(_key(k)).matrix()
                if k in self._in_isam
                else self._initial[k].matrix()
                for k in keys
            ]
        )
        times = np.array([self._times[k] for k in keys])
        return Trajectory(times, poses, {"kind": "pose graph", "body": "device (IMU)"})


class PoseGraphTenant:
    """The pose graph as a back-end worker runs it (:mod:`iloco.workers`): requests in,
    solutions out (:class:`iloco.slam.graph_worker.PoseGraphOnWorker` is its caller's side)."""

    def __init__(
        self, prior_sigmas: tuple[float, float] = (1e-4, 1e-4), remove_chi2: float | None = 20.1
    ) -> None:
        self.graph = PoseGraph(prior_sigmas, remove_chi2)

    def handle(self, method: str, args: tuple) -> tuple | None:
        if method == "optimise":
            self.graph.optimise(*args)
            return self.solution()
        if method not in ("add_keyframe", "add_odometry", "add_loop", "add_constraint"):
            raise ValueError(f"the pose graph has no request {method!r}")
        getattr(self.graph, method)(*args)
        return None

    def solution(self) -> tuple[list[int], FloatArray, list[tuple[int, int, float]]]:
        """The keyframes iSAM2 holds and their optimised poses (as :meth:`PoseGraph.pose`
        reads them), and every loop removed so far."""
        keys = sorted(self.graph.optimised_keys())
        poses = np.array([self.graph.pose(k) for k in keys]).reshape(-1, 4, 4)
        return keys, poses, list(self.graph.removed_loops)
