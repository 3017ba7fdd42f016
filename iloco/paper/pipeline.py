"""``iloco run --mode paper``: the published iLoco system as its paper describes it, a baseline.

Every colour + depth frame is a node of one GTSAM graph: the pose ``X(i)`` of the camera in the
first camera's frame and, where the source has an IMU, its velocity ``V(i)`` and IMU bias
``B(i)``. Between consecutive frames: the VO's motion (:mod:`.visual_odometry`) as a between
factor with one constant noise model, and GTSAM's ``ImuFactor`` over the IMU samples between
them (the app's ``userAcceleration`` with gravity 0, the paper's reading; on raw-IMU sources
the start's mean force is gravity); loops from :mod:`.loop_closure` as further between
factors. iSAM2 takes the factors in mini-batches of ``batch_frames`` frames.

What it emits per frame (causal) is the last batch's estimate with the VO's motion since; its
final trajectory is iSAM2's estimate of every node after the last batch. What the paper left
open, and how it is read here: ``docs/benchmarks.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from numpy.typing import NDArray

from iloco.backend.imu_params import imu_params_for
from iloco.config import SlamConfig
from iloco.estimates import PoseEstimate, TrackingState
from iloco.estimator import FrontEndView
from iloco.geometry import R_CAM_FROM_DEV, make_pose
from iloco.paper.loop_closure import BowLoopDetector, LoopCandidate
from iloco.paper.visual_odometry import (
    PaperFrame,
    estimate_motion,
    frame_features,
    orb_extractor,
    plausible_step,
)
from iloco.types import Event, ImuSample, RgbdFrame, Trajectory

FloatArray = NDArray[np.float64]
#: Where the device (IMU) sits in the camera frame: rotation only, as the phone's are.
T_CAM_FROM_DEV = make_pose(R_CAM_FROM_DEV)
#: When the VO fails and there is no IMU, a between factor this loose (rad, m) keeps the
#: graph connected without claiming a motion.
LOOSE_SIGMAS = np.array([1.0] * 3 + [1.0] * 3)


@dataclass
class _Pending:
    """A frame waiting for the next mini-batch (its IMU factor is made then, when the IMU
    samples of its interval have come in)."""

    node: int
    t: float
    T_prev_from_cur: FloatArray | None


class PaperSlam:
    """The paper's pipeline as an :class:`iloco.estimator.Estimator`."""

    mode = "paper"
    parallel_prepare = False
    world_frame = "first camera"

    def __init__(self, config: SlamConfig | None = None, metadata: dict | None = None) -> None:
        config = config or SlamConfig()
        self.settings = config.paper
        self.imu_params = imu_params_for(config.smoother.imu, metadata or {})
        self.view = FrontEndView(self)
        streams = (metadata or {}).get("image_streams")
        if streams is not None and not {"colour", "depth"} <= set(streams):
            raise ValueError(
                "the paper's pipeline needs colour and depth; this source has "
                + (", ".join(streams) or "no images")
            )
        self._orb = orb_extractor(self.settings.n_features)
        s = self.settings
        self._loops = (
            BowLoopDetector(
                s.loop_min_age_s,
                s.loop_similarity,
                s.loop_min_matches,
                s.ratio,
                s.ransac_threshold_m,
                s.min_inliers,
            )
            if s.loops
            else None
        )
        self._rng = np.random.default_rng(0)
        params = gtsam.ISAM2Params()
        # QR, not the default Cholesky: a factor graph with a node per frame (30 Hz) has IMU
        # factors so stiff beside the VO's that Cholesky calls the system indeterminate
        # (seen on the simulator's room loop within 3 s); QR solves the same system.
        params.setFactorization("QR")
        # Relinearise at every update, as GTSAM's iSAM2 examples do: every frame adds a stiff
        # IMU factor, and a linearisation kept for ten updates leaves the estimate far off.
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self._estimate = gtsam.Values()
        self._prev: PaperFrame | None = None
        self._times: list[float] = []
        self._online: list[FloatArray] = []
        self._pending: list[_Pending] = []
        self._pending_loops: list[LoopCandidate] = []
        self.loops: list[dict] = []
        #: IMU samples (t, gyro, accel) not yet integrated up to their interval's end.
        self._imu: list[tuple[float, FloatArray, FloatArray]] = []
        self._gravity_removed: bool | None = None
        self._force_sum = np.zeros(3)
        self._rate_sum = np.zeros(3)
        self._force_count = 0
        self._imu_first: float | None = None
        self._imu_last: float | None = None
        self._gravity: FloatArray | None = None
        self._use_imu: bool | None = None
        self._flushed = -1  # the newest node in the graph
        self._anchor = np.eye(4)  # its pose at the last batch
        self._since_anchor = np.eye(4)  # VO motion since it
        self.counts = {
            "frames_skipped": 0,
            "vo_failed": 0,
            "vo_implausible": 0,
            "batches": 0,
            "keyframes": 0,
        }

    # --- the Estimator protocol -----------------------------------------------------------

    def process(self, event: Event) -> PoseEstimate | None:
        if isinstance(event, ImuSample):
            self._add_imu(event)
            return None
        if event.colour is None or event.depth is None:
            # Some sources have colour on some frames only (the 3D Scanner App: every third);
            # the paper's VO has nothing to match on the others, so they are not nodes.
            self.counts["frames_skipped"] += 1
            return None
        return self._add_frame(event)

    def prepare(self, frame: RgbdFrame) -> None:
        pass

    def is_step(self, event: Event) -> bool:
        return isinstance(event, RgbdFrame)

    def finish(self) -> None:
        if self._pending:
            self._flush()
        # iSAM2 takes one Gauss-Newton step per batch; a batch solve at the end would iterate
        # to convergence, so the final estimate gets a few more steps.
        for _ in range(self.settings.final_iterations):
            self._isam.update()
        if self._flushed >= 0:
            self._estimate = self._isam.calculateEstimate()

    def trajectory(self) -> Trajectory:
        n = self._flushed + 1
        poses = np.array([self._estimate.atPose3(X(i)).matrix() for i in range(n)])
        return Trajectory(np.array(self._times[:n]), poses.reshape(n, 4, 4), self._meta())

    def online_trajectory(self) -> Trajectory:
        n = len(self._online)
        return Trajectory(np.array(self._times[:n]), np.array(self._online).reshape(n, 4, 4))

    def report(self) -> dict:
        loops = self._loops.counts if self._loops is not None else None
        return {
            "paper": {
                "frames": len(self._times),
                **self.counts,
                "imu": bool(self._use_imu),
                "gravity_world": None if self._gravity is None else self._gravity.tolist(),
                "loop_queries": loops,
                "loops": self.loops,
            }
        }

    def write_outputs(self, folder: Path) -> None:
        pass

    def close(self) -> None:
        pass

    # --- inputs ---------------------------------------------------------------------------

    def _add_imu(self, sample: ImuSample) -> None:
        if self._imu_last is not None and sample.t <= self._imu_last:
            return  # repeated or out of order: the paper's integration assumes neither
        if self._gravity_removed is None:
            self._gravity_removed = bool(sample.gravity_removed)
            self._imu_first = sample.t
        self._imu_last = sample.t
        self._imu.append((sample.t, sample.gyro, sample.accel))
        if (
            not self._gravity_removed
            and self._gravity is None
            and sample.t - self._imu_first <= self.settings.gravity_seconds
        ):
            self._force_sum += sample.accel
            self._rate_sum += sample.gyro
            self._force_count += 1

    def _add_frame(self, frame: RgbdFrame) -> PoseEstimate:
        s = self.settings
        features = frame_features(frame, self._orb, s.min_depth_m, s.max_depth_m)
        node = len(self._times)
        self._times.append(frame.t)
        motion = None
        if self._prev is not None:
            motion, _ = estimate_motion(
                self._prev, features, s.ratio, s.ransac_threshold_m, s.min_inliers, self._rng
            )
            if motion is not None and not plausible_step(
                motion.T_a_from_b, frame.t - self._prev.t, s.max_speed_m_s, s.max_rate_rad_s
            ):
                motion = None
                self.counts["vo_implausible"] += 1
            if motion is None:
                self.counts["vo_failed"] += 1
        T_rel = None if motion is None else motion.T_a_from_b
        ref_t = None if self._prev is None else self._prev.t
        self._pending.append(_Pending(node, frame.t, T_rel))
        self._prev = features
        if self._loops is not None and node % s.loop_every == 0:
            self.counts["keyframes"] += 1
            loop = self._loops.add(node, features)
            if loop is not None:
                self._pending_loops.append(loop)
        self._since_anchor = self._since_anchor @ (np.eye(4) if T_rel is None else T_rel)
        pose = self._anchor @ self._since_anchor
        if len(self._pending) >= s.batch_frames and self._ready():
            self._flush()
            pose = self._anchor
        self._online.append(pose)
        state = TrackingState.OK if motion is not None or node == 0 else TrackingState.LOST
        return PoseEstimate(
            frame.t,
            pose,
            state,
            ref_t=ref_t if motion is not None else None,
            T_ref_from_cam=T_rel,
            inliers=0 if motion is None else motion.inliers,
        )

    def _take_imu(self, ta: float, tb: float) -> list[tuple[float, FloatArray, FloatArray]]:
        """The samples' pieces (dt, gyro, accel) over ``[ta, tb]``: sample k holds over
        ``[t_k, t_k+1]`` (the last one known: up to ``tb``)."""
        pieces = []
        samples = self._imu
        for k, (t, gyro, accel) in enumerate(samples):
            end = samples[k + 1][0] if k + 1 < len(samples) else tb
            dt = min(end, tb) - max(t, ta)
            if dt > 0:
                pieces.append((dt, gyro, accel))
        # Keep only the sample still open at tb (and any after it).
        keep = next(
            (k for k in range(len(samples)) if k + 1 == len(samples) or samples[k + 1][0] > tb), 0
        )
        self._imu = samples[keep:]
        return pieces

    def _ready(self) -> bool:
        """Whether the first batch may go in: gravity is known (raw IMU) or not needed."""
        if self._use_imu is not None:
            return True
        if self._gravity_removed is None or self._gravity_removed:
            return True
        return (
            self._imu_last is not None
            and self._imu_last - self._imu_first >= self.settings.gravity_seconds
        )

    # --- the graph ------------------------------------------------------------------------

    def _preintegration(self) -> gtsam.PreintegrationParams:
        if self._gravity_removed or self._gravity_removed is None:
            gravity = np.zeros(3)
        else:
            # At rest the accelerometer reads -g in its own frame; the world is the first
            # camera's, so its gravity is that mean force turned by the camera-device rotation.
            mean = self._force_sum / max(self._force_count, 1)
            gravity = -(R_CAM_FROM_DEV @ mean)
        self._gravity = gravity
        p = gtsam.PreintegrationParams(gravity)
        gyro_noise, _ = self.imu_params.gyro_figures(bool(self._gravity_removed))
        p.setGyroscopeCovariance(gyro_noise**2 * np.eye(3))
        p.setAccelerometerCovariance(self.imu_params.accel_noise**2 * np.eye(3))
        p.setIntegrationCovariance(self.imu_params.integration_sigma**2 * np.eye(3))
        p.setBodyPSensor(gtsam.Pose3(T_CAM_FROM_DEV))
        return p

    def _flush(self) -> None:
        s = self.settings
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if self._use_imu is None:
            self._use_imu = self._gravity_removed is not None
            self._pim_params = self._preintegration() if self._use_imu else None
        vo_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([s.vo_sigma_rotation] * 3 + [s.vo_sigma_translation] * 3)
        )
        loose = gtsam.noiseModel.Diagonal.Sigmas(LOOSE_SIGMAS)
        gyro_walk = self.imu_params.gyro_figures(bool(self._gravity_removed))[1]
        for p in self._pending:
            i = p.node
            if i == 0:
                self._start(graph, values)
                continue
            prev = self._value_pose(i - 1, values)
            step = gtsam.Pose3(np.eye(4) if p.T_prev_from_cur is None else p.T_prev_from_cur)
            values.insert(X(i), prev.compose(step))
            if p.T_prev_from_cur is not None:
                graph.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), step, vo_noise))
            elif not self._use_imu:
                graph.add(gtsam.BetweenFactorPose3(X(i - 1), X(i), gtsam.Pose3(), loose))
            if self._use_imu:
                bias = self._value(values, B(i - 1), "bias")
                pim = gtsam.PreintegratedImuMeasurements(self._pim_params, bias)
                pieces = self._take_imu(self._times[i - 1], p.t)
                for dt, gyro, accel in pieces:
                    pim.integrateMeasurement(accel, gyro, dt)
                v_prev = self._value(values, V(i - 1), "vector")
                if pieces:
                    graph.add(gtsam.ImuFactor(X(i - 1), V(i - 1), X(i), V(i), B(i - 1), pim))
                    # The initial guess from the IMU, as GTSAM's ImuFactorsExample makes it:
                    # the IMU factor is stiff, and a Gauss-Newton step from the VO's guess
                    # can fail on it.
                    nav = pim.predict(gtsam.NavState(prev, v_prev), bias)
                    values.update(X(i), nav.pose())
                    v_prev = nav.velocity()
                else:  # no sample came for this interval: the velocity is left free, loosely
                    graph.add(
                        gtsam.PriorFactorVector(
                            V(i), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 10.0)
                        )
                    )
                values.insert(V(i), v_prev)
                values.insert(B(i), bias)
                walk = np.array([self.imu_params.accel_bias_walk] * 3 + [gyro_walk] * 3) * np.sqrt(
                    max(p.t - self._times[i - 1], 1e-3)
                )
                graph.add(
                    gtsam.BetweenFactorConstantBias(
                        B(i - 1),
                        B(i),
                        gtsam.imuBias.ConstantBias(),
                        gtsam.noiseModel.Diagonal.Sigmas(walk),
                    )
                )
        for loop in self._pending_loops:
            graph.add(
                gtsam.BetweenFactorPose3(
                    X(loop.old), X(loop.new), gtsam.Pose3(loop.motion.T_a_from_b), vo_noise
                )
            )
            self.loops.append(
                {
                    "old_t": self._times[loop.old],
                    "new_t": self._times[loop.new],
                    "similarity": round(loop.similarity, 4),
                    "inliers": loop.motion.inliers,
                }
            )
        self._isam.update(graph, values)
        self._estimate = self._isam.calculateEstimate()
        self.counts["batches"] += 1
        self._flushed = self._pending[-1].node
        self._pending, self._pending_loops = [], []
        self._anchor = self._estimate.atPose3(X(self._flushed)).matrix()
        self._since_anchor = np.eye(4)

    def _start(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Node 0: the world is the first camera; a still start is assumed, loosely. Raw
        rates are bias-corrected as the paper's were (CoreMotion's): by their mean over the
        start, the bias prior's mean."""
        graph.add(
            gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4))
        )
        values.insert(X(0), gtsam.Pose3())
        if self._use_imu:
            graph.add(
                gtsam.PriorFactorVector(V(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1))
            )
            gyro_bias = np.zeros(3)
            if not self._gravity_removed:
                gyro_bias = self._rate_sum / max(self._force_count, 1)
            bias = gtsam.imuBias.ConstantBias(np.zeros(3), gyro_bias)
            graph.add(
                gtsam.PriorFactorConstantBias(
                    B(0), bias, gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1] * 3 + [0.01] * 3))
                )
            )
            values.insert(V(0), np.zeros(3))
            values.insert(B(0), bias)

    def _value_pose(self, i: int, values: gtsam.Values) -> gtsam.Pose3:
        return values.atPose3(X(i)) if values.exists(X(i)) else self._estimate.atPose3(X(i))

    def _value(self, values: gtsam.Values, key: int, kind: str):
        source = values if values.exists(key) else self._estimate
        return source.atConstantBias(key) if kind == "bias" else source.atVector(key)

    def _meta(self) -> dict:
        return {"world_frame": "first camera", "mode": "paper"}
