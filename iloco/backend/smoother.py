"""The local visual-inertial smoother: IMU preintegration and relative poses over a fixed lag.

States live at keyframes: pose ``X(i)`` (``T_world_from_dev``), velocity ``V(i)`` (world) and
IMU bias ``B(i)``. Between consecutive keyframes a ``CombinedImuFactor`` carries the
preintegrated IMU (and the bias random walk); a front end's measured relative motion becomes a
``BetweenFactorPose3`` with its covariance under a robust kernel, so that one bad estimate
cannot bend the trajectory. GTSAM's ``IncrementalFixedLagSmoother`` marginalises states older
than ``lag`` seconds, so one update costs the same after an hour as after a minute. Loop
closures do not come here: they need old states, which live in :mod:`iloco.backend.pose_graph`.

**IMU intervals.** A sample at ``t_k`` holds the mean over ``[t_k, t_{k+1}]``: it is integrated
when the next sample arrives, over ``t_{k+1} - t_k``; a keyframe at ``t`` in between takes the
pending sample up to ``t``, and the sample continues after it.

**IMU gaps.** Samples more than ``max_imu_gap_s`` apart mean the IMU was off (a phone in a
pocket, its motion app paused): the sample before the gap says nothing of it, so it is not
held across it. The keyframe interval that holds a gap has no IMU factor; its states are
joined loosely instead (pose by ``GAP_POSE_SIGMA``, velocity by a prior of
``GAP_VELOCITY_SIGMA``, bias by its random walk), and the front end's measurement, if any,
places the new keyframe. The IMU carries on from the sample after the gap.

**Frames.** Relative poses come in the camera frame (``T_prevcam_from_cam``) and are moved to
the device (IMU) frame with the extrinsics: ``T_dev_from_cam @ Z @ T_cam_from_dev``, their
covariance with the adjoint of ``T_dev_from_cam`` (GTSAM's right perturbations, ``(omega, v)``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from numpy.typing import ArrayLike, NDArray

from iloco.backend.imu_params import ImuParams
from iloco.backend.live import strapdown_step
from iloco.geometry import GRAVITY_WORLD, make_pose, so3_left_jacobian
from iloco.types import ImuSample

FloatArray = NDArray[np.float64]

#: Huber threshold on the whitened residual's norm: sqrt of chi^2(6 dof) at 95 %, so that a
#: relative pose consistent with its covariance is treated as Gaussian.
HUBER_K = float(np.sqrt(12.592))
#: Cauchy scale: a typical 6-dof residual (norm sqrt(6) sigma) keeps 73 % of its weight, a
#: 60-sigma outlier 0.4 % (its pull, k^2 / r, is a quarter sigma).
CAUCHY_K = 4.0
#: A new keyframe starts from its measured pose when the measured rotation is within this
#: squared Mahalanobis distance (3 dof) of the gyro's: chi^2(3) at 1 - 1e-5.
ROTATION_GATE = 25.9
#: Keyframe times closer than this (s) are the same keyframe.
TIME_TOLERANCE = 1e-6
#: The accelerometer half of a gyro-bias prior (m/s^2): so loose that it says nothing.
FREE_ACCEL_BIAS_SIGMA = 100.0
#: Across an IMU gap: how loosely the keyframes on either side are joined (rad, m) and the
#: velocity after it is known (m/s, about zero): nothing was measured, a carried phone may be
#: anywhere a few metres off.
GAP_POSE_SIGMA = (1.0, 10.0)
GAP_VELOCITY_SIGMA = 2.0


def robust_noise(
    covariance: ArrayLike, kernel: str | None = "huber", k: float | None = None
) -> gtsam.noiseModel.Base:
    """A Gaussian noise model of ``covariance`` under a robust kernel (None: plain Gaussian).

    GTSAM weighs a factor by the norm of its whole whitened residual, so ``k`` is in sigmas
    of that norm.
    """
    cov = np.asarray(covariance, dtype=float)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1] or not np.all(np.isfinite(cov)):
        raise ValueError(f"covariance must be a finite square matrix, got {cov.shape}")
    gaussian = gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))
    if kernel is None:
        return gaussian
    if kernel == "huber":
        estimator = gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K if k is None else k)
    elif kernel == "cauchy":
        estimator = gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K if k is None else k)
    else:
        raise ValueError(f"kernel must be 'huber', 'cauchy' or None, not {kernel!r}")
    return gtsam.noiseModel.Robust.Create(estimator, gaussian)


def pose_covariance(sigma_rotation: float, sigma_translation: float) -> FloatArray:
    """A diagonal 6x6 covariance in GTSAM's ``(omega, v)`` order from two sigmas."""
    return np.diag([sigma_rotation**2] * 3 + [sigma_translation**2] * 3)


@dataclass(frozen=True, eq=False)
class KeyframeState:
    """The smoother's estimate at keyframe ``index`` (time ``t``), as of its latest update.

    ``covariance``: the pose's 6x6 marginal, ``(omega, v)`` in the device frame, when the
    smoother was asked to compute it.
    """

    index: int
    t: float
    T_world_from_dev: FloatArray
    v_world: FloatArray
    bias_gyro: FloatArray
    bias_accel: FloatArray
    covariance: FloatArray | None = None


class VisualInertialSmoother:
    """Fixed-lag fusion of one IMU and one relative-pose front end; one update per keyframe.

    ``params``: the IMU's noise; ``gravity_removed``: the samples carry kinematic acceleration
    (zero-gravity preintegration); ``T_dev_from_cam``: camera-IMU extrinsics (identity for
    EuRoC, whose body is the IMU; rotation ``R_CAM_FROM_DEV.T`` for iPhones); ``lag``: seconds
    of keyframes kept; ``kernel``: robust kernel of relative poses ("cauchy", "huber", None).
    Cauchy by default: Huber's pull is bounded but never fades, so a gross outlier still
    shifts the trajectory by centimetres (3.4 cm against Cauchy's 0.3 in the tests).
    ``initial_from_relative``: a new keyframe's first guess is its measured pose (not the
    IMU's prediction) when the measured rotation agrees with the gyro's (see
    :meth:`add_keyframe`).
    """

    def __init__(
        self,
        params: ImuParams,
        gravity_removed: bool = False,
        T_dev_from_cam: ArrayLike | None = None,
        lag: float = 3.0,
        kernel: str | None = "cauchy",
        compute_covariance: bool = False,
        initial_from_relative: bool = True,
        max_imu_gap_s: float = 0.5,
    ) -> None:
        if not lag > 0:
            raise ValueError(f"lag must be positive, got {lag}")
        self.params = params
        self.gravity_removed = bool(gravity_removed)
        T = np.eye(4) if T_dev_from_cam is None else np.asarray(T_dev_from_cam, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"T_dev_from_cam must be 4x4, got {T.shape}")
        self._T_dev_from_cam = gtsam.Pose3(T)
        self._adjoint = self._T_dev_from_cam.AdjointMap()
        self.lag = float(lag)
        self.kernel = kernel
        #: Further measurements between window keyframes, for the next update: (i, j, factor).
        self._queued: list[tuple[int, int, gtsam.NonlinearFactor]] = []
        self.compute_covariance = bool(compute_covariance)
        self.initial_from_relative = bool(initial_from_relative)
        self._sigma_bias_gyro = np.zeros(3)
        self._pim_params = params.preintegration(self.gravity_removed)
        self._gravity = np.zeros(3) if self.gravity_removed else GRAVITY_WORLD
        isam = gtsam.ISAM2Params()
        isam.setRelinearizeThreshold(0.01)
        isam.relinearizeSkip = 1
        isam.findUnusedFactorSlots = True  # reuse the slots of marginalised factors
        # QR, not Cholesky: the IMU's tight bias-walk factors beside the weakly observed yaw
        # and position make the normal equations too ill-conditioned for Cholesky, which
        # then reports an "indeterminate system" after a minute or so of noisy data.
        isam.setFactorization("QR")
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.lag, isam)
        self._pim: gtsam.PreintegratedCombinedMeasurements | None = None
        self._pending: ImuSample | None = None  # the sample whose interval is still open
        self._cursor: float | None = None  # time up to which the IMU is integrated
        self._times: dict[int, float] = {}  # times of the keyframes in the window, by index
        self._count = 0  # keyframes ever added
        self._latest: KeyframeState | None = None
        self._estimate = gtsam.Values()  # the window's current estimate
        self.duplicates = 0  # samples dropped for not being newer than the last one
        #: Samples further apart than this (s) are an IMU gap (see the module docstring).
        self.max_imu_gap_s = float(max_imu_gap_s)
        self.imu_gaps = 0  # gaps seen
        self._gap_in_interval = False  # the open keyframe interval holds a gap
        self._sample_dt = 0.01  # the latest spacing of two samples (s)

    # --- state ---------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._latest is not None

    @property
    def num_keyframes(self) -> int:
        """Keyframes added so far (the window holds only the last ``lag`` seconds of them)."""
        return self._count

    def state(self) -> KeyframeState:
        """The latest keyframe's estimate."""
        if self._latest is None:
            raise RuntimeError("the smoother is not initialised")
        return self._latest

    def estimate(self, index: int) -> KeyframeState:
        """Keyframe ``index``'s current (smoothed) estimate; it must still be in the window."""
        if not self._in_window(index):
            raise KeyError(f"keyframe {index} has left the smoother's window")
        return self._read(index)

    def window(self) -> list[int]:
        """Indices of the keyframes the smoother still holds."""
        return sorted(self._times)

    @property
    def open_sample(self) -> ImuSample | None:
        """The latest sample: its interval is still open (it holds until the next one)."""
        return self._pending

    def num_factors(self) -> int:
        """Factors the smoother holds now (flat over time, as the lag keeps it)."""
        return int(self._smoother.getFactors().nrFactors())

    # --- input ---------------------------------------------------------------------------
    def initialise(
        self,
        t: float,
        T_world_from_dev: ArrayLike,
        v_world: ArrayLike = (0.0, 0.0, 0.0),
        bias_gyro: ArrayLike = (0.0, 0.0, 0.0),
        bias_accel: ArrayLike = (0.0, 0.0, 0.0),
        sigma_rotation: float = 1e-3,
        sigma_position: float = 1e-3,
        sigma_velocity: float = 0.1,
        sigma_bias_gyro: ArrayLike = 0.05,
        sigma_bias_accel: ArrayLike = 0.2,
    ) -> KeyframeState:
        """Keyframe 0 at ``t`` with priors: the world is wherever this pose puts it.

        The bias sigmas should cover the part's zero offsets (a phone's gyro: ~0.01 rad/s,
        accelerometer: ~0.4 m/s^2), or what a still start measured (per axis); the
        velocity's, how still the start is.
        """
        if self.initialised:
            raise RuntimeError("the smoother is already initialised")
        pose = gtsam.Pose3(np.asarray(T_world_from_dev, dtype=float))
        v = np.asarray(v_world, dtype=float)
        bias = gtsam.imuBias.ConstantBias(
            np.asarray(bias_accel, dtype=float), np.asarray(bias_gyro, dtype=float)
        )
        graph = gtsam.NonlinearFactorGraph()
        prior_pose = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([sigma_rotation] * 3 + [sigma_position] * 3)
        )
        graph.add(gtsam.PriorFactorPose3(X(0), pose, prior_pose))
        graph.add(
            gtsam.PriorFactorVector(V(0), v, gtsam.noiseModel.Isotropic.Sigma(3, sigma_velocity))
        )
        prior_bias = gtsam.noiseModel.Diagonal.Sigmas(
            np.concatenate(
                [
                    np.broadcast_to(np.asarray(sigma_bias_accel, dtype=float), 3),
                    np.broadcast_to(np.asarray(sigma_bias_gyro, dtype=float), 3),
                ]
            )
        )
        graph.add(gtsam.PriorFactorConstantBias(B(0), bias, prior_bias))
        values = gtsam.Values()
        values.insert(X(0), pose)
        values.insert(V(0), v)
        values.insert(B(0), bias)
        self._times[0] = float(t)
        self._count = 1
        # The start's gyro-bias sigma bounds the bias error in the outlier gate.
        self._sigma_bias_gyro = np.broadcast_to(np.asarray(sigma_bias_gyro, float), 3).copy()
        self._update(graph, values, 0)
        self._cursor = float(t)
        self._pim = gtsam.PreintegratedCombinedMeasurements(self._pim_params, bias)
        return self._latest

    def add_imu(self, sample: ImuSample) -> None:
        """Close the previous sample's interval at ``sample.t`` and open this one's."""
        if sample.gravity_removed != self.gravity_removed:
            raise ValueError(
                f"sample has gravity_removed={sample.gravity_removed}, the smoother was made "
                f"for {self.gravity_removed}"
            )
        if self._pending is not None and sample.t <= self._pending.t:
            self.duplicates += 1  # the app may send one sample twice
            return
        if self._pending is not None and self._cursor is not None:
            if sample.t - self._pending.t > self.max_imu_gap_s:
                self.imu_gaps += 1
            else:
                self._sample_dt = sample.t - self._pending.t
            self._integrate_to(sample.t)
        self._pending = sample

    def add_keyframe(
        self,
        t: float,
        relative: tuple[ArrayLike, ArrayLike] | None = None,
        ref_t: float | None = None,
        more: Sequence[tuple[float, ArrayLike, ArrayLike]] = (),
    ) -> KeyframeState:
        """A new keyframe at ``t``: IMU since the last one, plus a relative pose if measured.

        ``relative`` = ``(T_refcam_from_cam, covariance)`` from the previous keyframe, or
        from the keyframe at ``ref_t`` when given (it must still be in the window); None adds
        the IMU alone. ``more``: further measurements ``(ref_t, T_refcam_from_cam,
        covariance)`` of this keyframe from other keyframes in the window (a front end's
        keyframe anchors), each its own robust factor.
        """
        if not self.initialised or self._pim is None:
            raise RuntimeError("initialise the smoother first")
        t = float(t)
        i = self._count
        t_prev = self._latest.t
        if t <= t_prev + TIME_TOLERANCE:
            raise ValueError(f"keyframe at {t} is not after the previous one ({t_prev})")
        ref = i - 1 if relative is None or ref_t is None else self._index_at(ref_t, t)
        extra = [(self._index_at(rt, t), T, cov) for rt, T, cov in more]
        if self._cursor is not None and self._cursor > t + TIME_TOLERANCE:
            raise ValueError(
                f"keyframe at {t} is older than the IMU already integrated (to {self._cursor}): "
                "add a keyframe before the samples after it"
            )
        if self._pending is not None:
            self._integrate_to(t)
        if self._cursor is None or self._cursor < t - TIME_TOLERANCE:
            raise ValueError(f"no IMU up to the keyframe at {t} (integrated to {self._cursor})")
        gap = self._gap_in_interval
        if self._pim.deltaTij() <= 0.0 and not gap:
            raise ValueError(f"no IMU between the keyframes at {t_prev} and {t}")

        prev = self._latest
        graph = gtsam.NonlinearFactorGraph()
        if gap:
            graph.push_back(self._gap_factors(i, t - t_prev))
        else:
            graph.add(
                gtsam.CombinedImuFactor(X(i - 1), V(i - 1), X(i), V(i), B(i - 1), B(i), self._pim)
            )
        node_sigma = self.params.gyro_bias_node_sigma(t - t_prev, self.gravity_removed)
        if node_sigma is not None:
            # The corrected rate's residual is mean-reverting (Gauss-Markov): the walk alone
            # would let the VO's errors drag the bias away from zero for good.
            sigmas = np.array([FREE_ACCEL_BIAS_SIGMA] * 3 + [node_sigma] * 3)
            graph.add(
                gtsam.PriorFactorConstantBias(
                    B(i), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(sigmas)
                )
            )
        if relative is not None:
            Z_dev, cov_dev = self._to_device(*relative)
            graph.add(
                gtsam.BetweenFactorPose3(X(ref), X(i), Z_dev, robust_noise(cov_dev, self.kernel))
            )
        for k, T_k, cov_k in extra:
            Z_k, cov_k_dev = self._to_device(T_k, cov_k)
            graph.add(
                gtsam.BetweenFactorPose3(X(k), X(i), Z_k, robust_noise(cov_k_dev, self.kernel))
            )

        for a, b, factor in self._queued:  # those that survive this update's marginalisation
            if (
                t - self._times.get(a, -np.inf) < self.lag
                and t - self._times.get(b, -np.inf) < self.lag
            ):
                graph.add(factor)
        self._queued = []
        if gap:  # nothing measured the gap: the guess stands still, the measurement places it
            nav = gtsam.NavState(self._nav(prev).pose(), np.zeros(3))
        else:
            nav = self._pim.predict(self._nav(prev), self._bias(prev))
        pose = nav.pose()
        if relative is not None and (self.initial_from_relative or gap):
            # iSAM2 takes one Gauss-Newton step per update, and the robust kernel weighs the
            # new factor by its residual at this first guess. From the IMU's prediction a
            # second ahead a good relative pose can sit far off: EuRoC's static start with
            # 1 s keyframes, the first at 370 sigma (Cauchy weight 1e-4), so the new pose
            # followed the IMU (17.5 mm online; 2.7 from the measurement); room-loop 60 s:
            # a third of them kept under 30 % of their weight. So the guess is the
            # measurement's, unless its rotation disagrees with the gyro's (a gross outlier,
            # which then starts from the IMU and meets its kernel at once).
            measured = self._estimate.atPose3(X(ref)).compose(Z_dev)
            if gap or self._rotation_agrees(pose, measured, cov_dev):
                pose = measured
        values = gtsam.Values()
        values.insert(X(i), pose)
        values.insert(V(i), nav.velocity())
        values.insert(B(i), self._bias(prev))
        self._times[i] = t
        self._count = i + 1
        self._update(graph, values, i)
        self._pim.resetIntegrationAndSetBias(self._bias(self._latest))
        self._gap_in_interval = False
        return self._latest

    def _gap_factors(self, i: int, dt: float) -> gtsam.NonlinearFactorGraph:
        """What joins keyframe ``i`` to the one before across an IMU gap: loose pose and
        velocity (nothing measured them), the bias by its random walk over ``dt``."""
        graph = gtsam.NonlinearFactorGraph()
        rot, trans = GAP_POSE_SIGMA
        pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3))
        graph.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(), pose_noise))
        graph.add(
            gtsam.PriorFactorVector(
                V(i), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, GAP_VELOCITY_SIGMA)
            )
        )
        walk = np.concatenate(
            [
                np.diag(self._pim_params.getBiasAccCovariance()),
                np.diag(self._pim_params.getBiasOmegaCovariance()),
            ]
        )
        bias_noise = gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(walk * max(dt, 1e-3)))
        graph.add(
            gtsam.BetweenFactorConstantBias(
                B(i - 1), B(i), gtsam.imuBias.ConstantBias(), bias_noise
            )
        )
        return graph

    def _to_device(self, T_rel: ArrayLike, cov: ArrayLike) -> tuple[gtsam.Pose3, FloatArray]:
        """A camera-frame relative pose and its covariance in the device (IMU) frame."""
        Z_cam = gtsam.Pose3(np.asarray(T_rel, dtype=float))
        Z_dev = self._T_dev_from_cam.compose(Z_cam).compose(self._T_dev_from_cam.inverse())
        return Z_dev, self._adjoint @ np.asarray(cov, dtype=float) @ self._adjoint.T

    def _rotation_agrees(self, predicted: gtsam.Pose3, measured: gtsam.Pose3, cov_dev) -> bool:
        """Whether a measured pose's rotation is within ``ROTATION_GATE`` of the IMU's
        prediction (covariance: the gyro's preintegrated, the start's bias sigma over the
        interval, the measurement's): the gyro's rotation holds whatever the velocity, so a
        gross outlier shows there."""
        r = gtsam.Rot3.Logmap(predicted.rotation().between(measured.rotation()))
        dt = self._pim.deltaTij()
        cov = (
            np.asarray(cov_dev, float)[:3, :3]
            + self._pim.preintMeasCov()[:3, :3]
            + np.diag((self._sigma_bias_gyro * dt) ** 2)
        )
        return float(r @ np.linalg.solve(cov, r)) < ROTATION_GATE

    # --- output --------------------------------------------------------------------------
    def predict(self, t: float | None = None) -> tuple[FloatArray, FloatArray]:
        """(``T_world_from_dev``, ``v_world``) at IMU rate: the latest keyframe plus the IMU since.

        ``t`` (default: the last sample's time) may lie inside the open sample's interval;
        the prediction never goes back before what has been integrated.
        """
        if self._latest is None or self._pim is None or self._cursor is None:
            raise RuntimeError("the smoother is not initialised")
        latest = self._latest
        if self._pim.deltaTij() > 0.0:
            nav = self._pim.predict(self._nav(latest), self._bias(latest))
            T, v = nav.pose().matrix(), np.asarray(nav.velocity(), dtype=float)
        else:
            T, v = latest.T_world_from_dev.copy(), latest.v_world.copy()
        if (
            t is not None
            and self._pending is not None
            and t > self._cursor
            and t - self._pending.t <= self.max_imu_gap_s  # not held over an IMU gap
        ):
            # The open sample's part up to t, stepped here: integrating it into a copy of the
            # preintegration cost a pickle round trip (0.18 ms, the back end's largest cost
            # per frame); the step is the same model (the force through J(w dt)).
            s = self._pending
            R, p, v = strapdown_step(
                T[:3, :3],
                T[:3, 3],
                v,
                s.gyro - latest.bias_gyro,
                s.accel - latest.bias_accel,
                t - self._cursor,
                self._gravity,
            )
            T = make_pose(R, p)
        return T, v

    def add_between(
        self, i: int, j: int, T_refcam_from_cam: ArrayLike, covariance: ArrayLike
    ) -> bool:
        """A further measurement of keyframe ``j`` from keyframe ``i`` (camera frames; the
        local map's refinement), robust, added with the next keyframe's update if both are
        still in the window then. False when one has already left it."""
        if not (self._in_window(i) and self._in_window(j)):
            return False
        Z_dev, cov_dev = self._to_device(T_refcam_from_cam, covariance)
        noise = robust_noise(cov_dev, self.kernel)
        self._queued.append((int(i), int(j), gtsam.BetweenFactorPose3(X(i), X(j), Z_dev, noise)))
        return True

    def relative(self, i: int, j: int) -> tuple[FloatArray, FloatArray]:
        """(``T_i_from_j``, 6x6 covariance) between two keyframes in the window, devices' frames.

        The covariance is that of the smoother's estimate (their joint marginal pushed through
        ``between``), for the global pose graph's odometry factor.
        """
        if not (self._in_window(i) and self._in_window(j)):
            raise KeyError(f"keyframes {i} and {j} must both be in the smoother's window")
        Ti = self._smoother.calculateEstimatePose3(X(i))
        Tj = self._smoother.calculateEstimatePose3(X(j))
        T_ij = Ti.between(Tj)
        keys = gtsam.KeyVector([X(i), X(j)])
        joint = self._smoother.getISAM2().jointMarginalCovariance(keys)
        cov = np.block(
            [
                [joint.at(X(i), X(i)), joint.at(X(i), X(j))],
                [joint.at(X(j), X(i)), joint.at(X(j), X(j))],
            ]
        )
        J = np.hstack([-T_ij.inverse().AdjointMap(), np.eye(6)])  # d between / d (Ti, Tj)
        rel = J @ cov @ J.T
        return T_ij.matrix(), 0.5 * (rel + rel.T)

    # --- internals -----------------------------------------------------------------------
    def _integrate_to(self, t: float) -> None:
        assert self._pending is not None and self._cursor is not None
        if t - self._pending.t > self.max_imu_gap_s:
            # The IMU stopped: the last sample holds for its own spacing, not over the gap.
            end = min(t, self._pending.t + self._sample_dt)
            if end > self._cursor and self._pim is not None:
                self._integrate(self._pim, self._pending, end - self._cursor)
            self._cursor = max(self._cursor, t)
            self._gap_in_interval = self._pim is not None
            return
        dt = t - self._cursor
        if dt > 0.0 and self._pim is not None:
            self._integrate(self._pim, self._pending, dt)
            self._cursor = t
        elif dt > 0.0:
            self._cursor = t

    @staticmethod
    def _integrate(
        pim: gtsam.PreintegratedCombinedMeasurements, sample: ImuSample, dt: float
    ) -> None:
        """Integrate ``sample`` over ``dt``, its force moved to the interval's rotation.

        GTSAM holds the rotation at the interval's start while it integrates the force; the
        sample is the mean force in the frame that turns by ``phi = w dt`` meanwhile, whose
        world-frame mean is ``R J(phi) f`` (J: SO(3)'s left Jacobian). Passing ``J(phi) f``
        removes an error of ``|w| dt |f| / 2`` (0.025 m/s^2 at 1 rad/s and 200 Hz).
        """
        w = sample.gyro - pim.biasHat().gyroscope()
        accel = so3_left_jacobian(w * dt) @ sample.accel
        pim.integrateMeasurement(accel, sample.gyro, dt)

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, i: int) -> None:
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in (X(i), V(i), B(i)):
            stamps.insert((key, self._times[i]))
        self._smoother.update(graph, values, stamps)
        self._estimate = self._smoother.calculateEstimate()
        for k in sorted(self._times):  # forget the times of marginalised keyframes
            if self._estimate.exists(X(k)):
                break
            del self._times[k]
        self._latest = self._read(i)

    def _read(self, i: int) -> KeyframeState:
        s = self._estimate
        bias = s.atConstantBias(B(i))
        cov = self._smoother.marginalCovariance(X(i)) if self.compute_covariance else None
        return KeyframeState(
            index=i,
            t=self._times[i],
            T_world_from_dev=s.atPose3(X(i)).matrix(),
            v_world=np.asarray(s.atVector(V(i)), dtype=float),
            bias_gyro=np.asarray(bias.gyroscope(), dtype=float),
            bias_accel=np.asarray(bias.accelerometer(), dtype=float),
            covariance=cov,
        )

    def _in_window(self, i: int) -> bool:
        return i in self._times and self._estimate.exists(X(i))

    def _index_at(self, ref_t: float, t_new: float) -> int:
        """The window's keyframe at ``ref_t``; it must survive this update's marginalisation."""
        for idx, t in self._times.items():
            if abs(t - ref_t) <= 1e-4:
                if t_new - t >= self.lag:
                    break
                return idx
        raise KeyError(f"no keyframe at ref_t={ref_t} in the smoother's window")

    @staticmethod
    def _nav(state: KeyframeState) -> gtsam.NavState:
        return gtsam.NavState(gtsam.Pose3(state.T_world_from_dev), state.v_world)

    @staticmethod
    def _bias(state: KeyframeState) -> gtsam.imuBias.ConstantBias:
        return gtsam.imuBias.ConstantBias(state.bias_accel, state.bias_gyro)
