"""The online Slam object: a visual front end and the IMU fused in GTSAM, one event at a time.

**Flow.** Every frame goes to the visual front end (RGB-D VO; depth ICP for depth-only
sources) at once. The IMU is buffered. For at least ``time_offset.window_s`` seconds the
pipeline is *warming up*: it emits the front end's poses while it gathers what fusion needs,
then

1. takes the camera-IMU **time offset** from the online estimator
   (:class:`iloco.time_offset.TimeOffsetTracker`, fed every frame and IMU sample from the
   start) once its standard error is below ``time_offset.max_sigma_s``, and from then on
   moves every frame to its capture time on the IMU clock (``t = stamp - offset``);
2. **initialises** the smoother at the first tracked frame: attitude from the front end's
   rotations and the accelerometer (gravity in the front end's world is
   ``mean(a_vis) - mean(R f)`` over the first second: still or moving, the same formula),
   velocity from a line fitted to the front end's first 0.5 s of positions, the gyro bias
   from the first second when the phone is still, with a prior as tight as that mean is
   (about the vertical nothing else measures the bias but vision, whose heading wanders).
   Gravity-removed input (the iLoco app's ``userAcceleration``) has no gravity to find:
   the smoother runs with gravity 0 and the world is the first camera's frame (outputs say
   so in ``world_frame``);
3. replays the buffered frames and IMU through the smoother and goes on live. The warm-up's
   buffers are dropped then: from here on nothing grows with time but the outputs.

**Frame stamps without their jitter.** A source that stamps frames when it sends them (the
iLoco app: capture + 20-40 ms) has stamps that jitter by ~4 ms; the camera captures on a
steady period, so :class:`~iloco.time_offset.FrameClock` puts every stamp on that grid
(``time_offset.dejitter``) before anything else uses it (the warm-up's first frames, stamped
before the grid was known, are put on it when fusion starts). The IMU, integrated up to a
jittered stamp, would otherwise pull each keyframe off the pose vision measured for it
(room-loop 60 s, app stamps: final ATE 1.60 -> 0.95 cm).

**Time offset, refined.** The estimator keeps running; every ``refine_every_s`` its estimate
is applied to the frames from then on (in steps of at most ``refine_max_step_s``, so frame
times keep their order): the smoother always uses the current estimate. At the end, every
frame of the final trajectory is stamped with the final estimate.

**Fusion.** Smoother keyframes are the front end's keyframes plus the first frame
``smoother.keyframe_interval_s`` after the last keyframe (``vo_keyframe_interval_s``, 1 s,
behind the RGB-D VO, whose covariance keeps its own small floors:
:class:`iloco.config.SmootherConfig` says why).
A keyframe gets the front end's own measurement ``T_ref_from_cam`` (with its covariance,
floored) when its reference is a smoother keyframe still in the window, else the composition
of the front end's poses since the previous keyframe; a VO keyframe's anchor measurements
(against the keyframe before its reference, which the VO fused its pose from) come as
factors of their own (``smoother.vo_anchors``): without them the smoother's keyframes were a
bare chain, which with the IMU made useless drifted to 1.74 cm on the 60 s room loop where
the VO's own poses were 1.23. The smoother's relative estimates
between consecutive keyframes become the global :class:`~iloco.backend.pose_graph.PoseGraph`'s
odometry (``pose_graph.delay_s`` late, when they are well smoothed);
:meth:`Slam.add_loop` is where loop closures come in.

**Gyro hint.** A front end whose ``process`` takes a ``rotation_hint`` (the RGB-D VO) gets
the gyro's rotation since the previous frame (``gyro_hint``): both frames' capture times on
the IMU clock with the offset in use (the estimator's latest during the warm-up), less the
gyro bias (the smoother's when fusing, a still start's mean before), in camera axes.

**Estimates.** Every frame gives one (``info["phase"]``: "warmup", then "fused"); once fusing,
every IMU sample gives one too (``"imu"``): the latest fused frame carried forward by the
samples since (:class:`~iloco.backend.live.ImuPropagator`), so the live pose moves at IMU
rate. IMU-rate estimates are only emitted, never part of the trajectories.

**Outputs** (camera poses, capture times on the IMU clock): :meth:`Slam.online_trajectory`,
the frames' estimates as emitted (the warm-up's front-end poses re-expressed once in the fused
world and re-stamped with the offset at the start: one rigid transform and one time shift,
their motion is what was emitted); :meth:`Slam.final_trajectory`: every fused frame, moved
with its keyframe by the pose graph's correction and stamped with the final offset.
"""

from __future__ import annotations

import inspect
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from iloco.backend.imu_params import imu_params_for
from iloco.backend.live import ImuPropagator
from iloco.backend.pose_graph import PoseGraph
from iloco.backend.smoother import VisualInertialSmoother
from iloco.config import SlamConfig, for_source
from iloco.geometry import R_CAM_FROM_DEV, invert_pose, make_pose, project_to_so3
from iloco.odometry.base import Odometry, PoseEstimate, TrackingState
from iloco.odometry.factory import make_odometry
from iloco.odometry.imu import combine_bias_priors, still_gyro_mean
from iloco.time_offset import FrameClock, TimeOffsetEstimate, TimeOffsetTracker
from iloco.types import Event, ImuSample, RgbdFrame, Trajectory

FloatArray = NDArray[np.float64]
TRACKED = (TrackingState.OK, TrackingState.RECOVERED, TrackingState.INITIALISING)
#: IMU-rate estimates' durations kept for the timing statistics (the latest ones).
IMU_TIMES_KEPT = 20000
#: Gyro samples kept for the front end's rotation hint (s): a longer gap gets no hint.
GYRO_KEPT_S = 2.0


def dev_from_cam(metadata: dict) -> FloatArray:
    """``T_dev_from_cam``: the source's stated extrinsics (EuRoC) or the iPhone rotation."""
    T = metadata.get("T_body_from_camera")
    if T is not None:
        return np.asarray(T, dtype=float).reshape(4, 4)
    return make_pose(R_CAM_FROM_DEV.T)


@dataclass
class _FrameRecord:
    stamp: float  # as it came (the front end's references name it)
    estimate: PoseEstimate
    capture: float = np.nan  # the stamp without its jitter (FrameClock), else the stamp

    def __post_init__(self) -> None:
        if not np.isfinite(self.capture):
            self.capture = self.stamp


@dataclass
class _Keyframe:
    index: int
    t: float
    stamp: float
    T_fe_world_cam: FloatArray  # the front end's pose of this frame
    cov: FloatArray | None
    T_world_dev_online: FloatArray  # the smoother's estimate when it was added


@dataclass
class _Fused:
    stamp: float  # the frame's (de-jittered) stamp: the final offset moves it to capture time
    keyframe: int  # the latest smoother keyframe at or before this frame
    T_world_cam: FloatArray


@dataclass
class _Stats:
    frames: int = 0
    imu: int = 0
    imu_estimates: int = 0
    keyframes: int = 0
    relative_direct: int = 0
    relative_composed: int = 0
    imu_only: int = 0
    anchors: int = 0
    per_frame: list = field(default_factory=list)
    imu_ms: deque = field(default_factory=lambda: deque(maxlen=IMU_TIMES_KEPT))
    imu_ms_max: float = 0.0


def _fit_velocity(t: FloatArray, p: FloatArray) -> FloatArray:
    """Slope of a least-squares line through positions ``p`` (N, 3) at times ``t``."""
    if len(t) < 2 or np.ptp(t) <= 0:
        return np.zeros(3)
    A = np.stack([np.ones_like(t), t - t[0]], axis=1)
    coef, *_ = np.linalg.lstsq(A, p, rcond=None)
    return coef[1]


def _slerp_rotations(t_knots: FloatArray, R: FloatArray, t_query: FloatArray) -> FloatArray:
    from scipy.spatial.transform import Rotation, Slerp

    q = np.clip(t_query, t_knots[0], t_knots[-1])
    return Slerp(t_knots, Rotation.from_matrix(R))(q).as_matrix()


def _stats_ms(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {
        "count": int(v.size),
        "mean": float(np.mean(v)),
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, 90)),
        "max": float(np.max(v)),
    }


class Slam:
    """Visual-inertial SLAM over events (``mode = "fused"``); implements :class:`Odometry`.

    ``metadata``: the source's (extrinsics, which IMU, the world it states); ``front_end``:
    a ready-made front end instead of the configured one.
    """

    mode = "fused"

    def __init__(
        self,
        config: SlamConfig | None = None,
        metadata: dict | None = None,
        front_end: Odometry | None = None,
    ) -> None:
        self.metadata = dict(metadata or {})
        self.config = for_source(config or SlamConfig(), self.metadata)
        self._front = front_end
        self.T_dev_from_cam = dev_from_cam(self.metadata)
        self._T_cam_from_dev = invert_pose(self.T_dev_from_cam)
        self.imu_params = imu_params_for(self.config.smoother.imu, self.metadata)
        self.gravity_removed: bool | None = None
        cfg = self.config.time_offset
        self._offset_tracker: TimeOffsetTracker | None = None
        if cfg.mode == "auto":
            self._offset_tracker = TimeOffsetTracker(
                self._T_cam_from_dev[:3, :3],
                search=(cfg.search_min_s, cfg.search_max_s),
                step=cfg.step_s,
                baseline_s=cfg.baseline_s,
                max_sigma_s=cfg.max_sigma_s,
                min_rate_std=cfg.min_rate_std,
            )
        #: The offset estimate fusion started with.
        self.time_offset: TimeOffsetEstimate | None = None
        #: The latest estimate (while running), the whole session's (after :meth:`finish`).
        self.time_offset_refined: TimeOffsetEstimate | None = None
        #: The offset in use (s): the start's, then each refinement; the final after finish.
        self.offset_s: float | None = None
        self.offset_start_s: float | None = None
        self.offset_history: list[tuple[float, float]] = []  # (frame stamp, offset from then)
        self._last_refine = -np.inf
        self.init_info: dict = {}
        self.smoother: VisualInertialSmoother | None = None
        self.graph = PoseGraph()
        self.live = ImuPropagator()
        # The warm-up's buffers, dropped once fusion starts.
        self._frames: list[_FrameRecord] = []
        self._imu_log: list[ImuSample] = []
        self._last_imu_t = -np.inf
        self._imu_queue: deque[ImuSample] = deque()
        self._keyframes: list[_Keyframe] = []
        self._kf_by_stamp: dict[float, int] = {}  # the recent keyframes only (the lag's)
        self._fused: list[_Fused] = []
        self._odometry_done = 0  # pose-graph odometry added up to this keyframe
        self._smoothed: tuple[int, FloatArray] | None = None  # the last keyframe read so
        self._relative_cov: dict[int, FloatArray] = {}  # j -> cov(j-1, j), until it is used
        self._online: list[tuple[float, FloatArray, str]] = []  # t, T_world_cam, phase
        self._T_world_from_fe = np.eye(4)
        self._finished = False
        self._last_offset_try = -np.inf
        # The gyro since the previous frame, for the front end's rotation hint.
        self._hint_ok: bool | None = None if self.config.gyro_hint else False
        self._gyro: deque[ImuSample] = deque()
        self._hint_prev_t: float | None = None
        self._hint_bias: FloatArray | None = None
        self.stats = _Stats()
        #: Frame stamps put back on the camera's steady grid (send-time stamps jitter).
        on = self.config.time_offset.dejitter == "on"
        self.frame_clock: FrameClock | None = FrameClock() if on else None

    # --- the Odometry protocol ---------------------------------------------------------
    @property
    def fusing(self) -> bool:
        return self.smoother is not None

    def process(self, event: Event) -> PoseEstimate | None:
        """Consume one event; a frame gives an estimate, and so does an IMU sample once
        fusing (the live pose at IMU rate, ``info["phase"] == "imu"``)."""
        if isinstance(event, ImuSample):
            return self._process_imu(event)
        if not isinstance(event, RgbdFrame):
            return None
        self.stats.frames += 1
        clock = {"t": event.t}
        # Once per frame: the frame clock learns its grid from every stamp it is given.
        capture = event.t if self.frame_clock is None else self.frame_clock.capture(event.t)
        start = time.perf_counter()
        front = self._front_end(event)
        hint = self._rotation_hint(capture) if self._takes_hint(front) else None
        est = front.process(event) if hint is None else front.process(event, rotation_hint=hint)
        clock["front_end_ms"] = 1e3 * (time.perf_counter() - start)
        out = None
        if est is not None:
            t_back = time.perf_counter()
            rec = _FrameRecord(event.t, est, capture)
            if self._offset_tracker is not None:
                self._offset_tracker.add_frame(capture, est.T_world_from_cam, est.state in TRACKED)
            if not self.fusing:
                self._frames.append(rec)
                if self._ready_to_fuse(event.t):
                    t0 = time.perf_counter()
                    out = self._start_fusion()  # replays the buffered frames, this one too
                    clock["start_fusion_ms"] = 1e3 * (time.perf_counter() - t0)
                    if out is not None:
                        self._online.append((out.t, out.T_world_from_cam, "fused"))
            else:
                self._refine_offset(event.t)
                out = self._fuse_frame(rec, clock)
                self._reset_live(out.t, out.T_world_from_cam)
            if out is None:
                t = capture - self.config.time_offset.fixed_s
                T = est.T_world_from_cam
                self._online.append((t, T, "warmup"))
                info = {"phase": "warmup", "front_end_state": est.state.value}
                out = PoseEstimate(t, T, est.state, keyframe=est.keyframe, info=info)
            clock["back_end_ms"] = 1e3 * (time.perf_counter() - t_back)
        clock["total_ms"] = 1e3 * (time.perf_counter() - start)
        self.stats.per_frame.append(clock)
        return out

    def prepare(self, frame: RgbdFrame) -> None:
        """HOOK (prefetch, :func:`iloco.pipeline.prefetched`): the front end's ``prepare``
        (the frame made ready ahead, on a worker thread), when it has one."""
        prepare = getattr(self._front_end(frame), "prepare", None)
        if prepare is not None:
            prepare(frame)

    def trajectory(self) -> Trajectory:
        """The final (pose-graph) camera trajectory."""
        return self.final_trajectory()

    # --- loop closure's place ----------------------------------------------------------
    def add_loop(
        self, i: int, j: int, T_i_from_j: FloatArray, covariance: FloatArray, **kwargs
    ) -> None:
        """A loop closure between keyframes ``i`` and ``j`` (device frames, ``(omega, v)``
        covariance); it goes to the global pose graph, never to the smoother."""
        self.graph.add_loop(i, j, T_i_from_j, covariance, **kwargs)
        self.graph.optimise()

    def keyframe_times(self) -> list[float]:
        return [k.t for k in self._keyframes]

    # --- outputs -----------------------------------------------------------------------
    @property
    def world_frame(self) -> str:
        if self.gravity_removed or not self.fusing:
            return "first camera (OpenCV axes): gravity-removed IMU, gravity not observable"
        return "gravity-aligned z-up, origin at the first camera, its optical axis along +x"

    def _meta(self, kind: str, offset: float | None) -> dict:
        return {
            "mode": self.mode,
            "kind": kind,
            "body": "camera (OpenCV axes)",
            "clock": "capture time on the IMU clock",
            "world_frame": self.world_frame,
            "gravity_removed": bool(self.gravity_removed),
            "time_offset_s": offset,
        }

    def online_trajectory(self) -> Trajectory:
        """What was emitted for the frames, causally (see the module docstring)."""
        meta = self._meta("online", self.offset_start_s)
        meta["time_offset_note"] = "each frame stamped with the offset in use when it came"
        if not self._online:
            return Trajectory(np.zeros(0), np.zeros((0, 4, 4)), meta)
        start = self.offset_start_s
        shift = 0.0 if start is None else start - self.config.time_offset.fixed_s
        times, poses = [], []
        for t, T, phase in self._online:
            if phase == "warmup":
                times.append(t - shift)
                poses.append(self._T_world_from_fe @ T)
            else:
                times.append(t)
                poses.append(T)
        order = np.argsort(times, kind="stable")
        return Trajectory(np.array(times)[order], np.array(poses)[order], meta)

    def finish(self) -> None:
        """End of the stream: start fusion if it never did, take the whole session's time
        offset for the final outputs, flush the pose graph."""
        if self._finished:
            return
        if not self.fusing and self._frames and self._imu_log:
            self._start_fusion()
        if self._offset_tracker is not None:
            bound = self.config.time_offset.refine_max_sigma_s
            self.time_offset_refined = self._offset_tracker.estimate(bound)
            if self.time_offset_refined.ok and self.offset_s is not None:
                self.offset_s = self.time_offset_refined.offset_s
        if self.fusing:
            self._flush_graph(final=True)
            self.graph.optimise()
        self._finished = True

    def final_trajectory(self) -> Trajectory:
        """Every fused frame, moved with its keyframe by the pose graph's correction, at
        ``stamp - final offset``."""
        self.finish()
        if not self._fused:
            return self.online_trajectory()
        corrections = {}
        for kf in self._keyframes:
            corrections[kf.index] = self.graph.pose(kf.index) @ invert_pose(kf.T_world_dev_online)
        times = np.array([f.stamp for f in self._fused]) - self.offset_s
        poses = np.array([corrections[f.keyframe] @ f.T_world_cam for f in self._fused])
        order = np.argsort(times, kind="stable")
        meta = self._meta("final (pose graph)", self.offset_s)
        return Trajectory(times[order], poses[order], meta)

    def summary(self) -> dict:
        def est(e: TimeOffsetEstimate | None) -> dict | None:
            return None if e is None else e.as_dict()

        return {
            "time_offset": est(self.time_offset),
            "time_offset_refined": est(self.time_offset_refined),
            "time_offset_start_s": self.offset_start_s,
            "time_offset_applied_s": self.offset_s,
            "time_offset_changes": [[s, o] for s, o in self.offset_history],
            "init": self.init_info,
            "imu_params": self.imu_params.name,
            "world_frame": self.world_frame,
            "frames": self.stats.frames,
            "imu_samples": self.stats.imu,
            "imu_rate_estimates": self.stats.imu_estimates,
            "keyframes": self.stats.keyframes,
            "relative_factors": {
                "direct": self.stats.relative_direct,
                "composed": self.stats.relative_composed,
                "imu_only": self.stats.imu_only,
                "anchors": self.stats.anchors,
            },
            "pose_graph_loops": self.graph.num_loops,
        }

    def timings(self) -> dict:
        """Per-stage statistics (ms), the IMU-rate estimates' (the latest ones), and the
        per-frame record. ``back_end_ms`` is everything but the front end."""
        stages: dict[str, list[float]] = {}
        for rec in self.stats.per_frame:
            for k, v in rec.items():
                if k.endswith("_ms"):
                    stages.setdefault(k, []).append(v)
        table = {k: _stats_ms(v) for k, v in stages.items()}
        if self.stats.imu_ms:
            table["imu_estimate_ms"] = _stats_ms(self.stats.imu_ms)
            table["imu_estimate_ms"]["count"] = self.stats.imu_estimates
            table["imu_estimate_ms"]["max"] = self.stats.imu_ms_max
        return {"stages_ms": table, "per_frame": self.stats.per_frame}

    # --- internals: IMU ----------------------------------------------------------------
    def _process_imu(self, event: ImuSample) -> PoseEstimate | None:
        start = time.perf_counter()
        self.stats.imu += 1
        if self.gravity_removed is None:
            self.gravity_removed = bool(event.gravity_removed)
        if event.t <= self._last_imu_t:
            return None  # repeated or out of order: the smoother would drop it too
        self._last_imu_t = event.t
        if self._offset_tracker is not None:
            self._offset_tracker.add_imu(event.t, event.gyro)
        if self._hint_ok is not False:
            self._gyro.append(event)
            while self._gyro[0].t < event.t - GYRO_KEPT_S:
                self._gyro.popleft()
        if not self.fusing:
            self._imu_log.append(event)
            return None
        self._imu_queue.append(event)
        T_wd = self.live.add(event)
        if T_wd is None:
            return None
        out = PoseEstimate(
            event.t, T_wd @ self.T_dev_from_cam, TrackingState.OK, info={"phase": "imu"}
        )
        ms = 1e3 * (time.perf_counter() - start)
        self.stats.imu_estimates += 1
        self.stats.imu_ms.append(ms)
        self.stats.imu_ms_max = max(self.stats.imu_ms_max, ms)
        return out

    def _reset_live(self, t: float, T_world_cam: FloatArray) -> None:
        """The live IMU-rate pose starts again from this fused frame."""
        sm = self.smoother
        assert sm is not None
        state = sm.state()
        _, v = sm.predict(t)
        self.live.reset(
            t,
            T_world_cam @ self._T_cam_from_dev,
            v,
            state.bias_gyro,
            state.bias_accel,
            sm.open_sample,
            self._imu_queue,
        )

    # --- internals: the front end's gyro hint -------------------------------------------
    def _takes_hint(self, front: Odometry) -> bool:
        """Whether the front end's ``process`` takes a ``rotation_hint`` (and hints are on)."""
        if self._hint_ok is None:
            params = inspect.signature(front.process).parameters
            self._hint_ok = "rotation_hint" in params
            if not self._hint_ok:
                self._gyro.clear()
        return self._hint_ok

    def _hint_offset(self) -> float:
        """The time offset frames are moved by now: fusion's, else the estimator's latest
        usable estimate, else the fixed one."""
        if self.offset_s is not None:
            return self.offset_s
        est = self.time_offset
        if est is not None and est.ok:
            return est.offset_s
        return self.config.time_offset.fixed_s

    def _gyro_bias_for_hint(self) -> FloatArray:
        """The smoother's gyro bias when fusing; before, a still start's mean (zero for a
        rate the device already corrects, and while the start is not known to be still)."""
        if self.fusing:
            return self.smoother.state().bias_gyro
        if self._hint_bias is None and not self.gravity_removed and self._imu_log:
            span = self._imu_log[-1].t - self._imu_log[0].t
            if span >= self.config.init.gravity_window_s:
                still = self._still_window()
                self._hint_bias = np.zeros(3) if still is None else still[0]
        return np.zeros(3) if self._hint_bias is None else self._hint_bias

    def _rotation_hint(self, capture: float) -> FloatArray | None:
        """``R_prev_from_cur`` of the camera from the gyro between the previous frame and
        this one (``capture``: this frame's capture time on the camera clock; both moved to
        the IMU clock), bias-corrected; None for the first frame or without gyro samples."""
        from iloco.odometry.rgbd import gyro_rotation

        t = capture - self._hint_offset()
        t_prev, self._hint_prev_t = self._hint_prev_t, t
        if t_prev is None or t <= t_prev:
            return None
        while len(self._gyro) > 1 and self._gyro[1].t <= t_prev:
            self._gyro.popleft()
        used = [s for s in self._gyro if s.t < t]
        if not used or used[0].t > t_prev:  # no sample holds from the previous frame on
            return None
        times = np.array([s.t for s in used])
        rates = np.array([s.gyro for s in used])
        bias = self._gyro_bias_for_hint()
        return gyro_rotation(times, rates, t_prev, t, bias, self._T_cam_from_dev[:3, :3])

    # --- internals: warm-up ------------------------------------------------------------
    def _front_end(self, frame: RgbdFrame) -> Odometry:
        if self._front is None:
            kind = self.config.front_end
            if kind == "auto":
                kind = "vo" if frame.colour is not None else "icp"
            self._front = make_odometry(kind, self.config)
        return self._front

    def _ready_to_fuse(self, stamp: float) -> bool:
        if not self._imu_log or len(self._frames) < 2:
            return False
        cfg = self.config.time_offset
        elapsed = stamp - self._frames[0].stamp
        if self._offset_tracker is None:
            return elapsed >= self.config.init.gravity_window_s
        if elapsed >= cfg.max_wait_s:
            return True
        if elapsed < cfg.window_s or stamp - self._last_offset_try < 0.25:
            return False
        self._last_offset_try = stamp
        self.time_offset = self._offset_tracker.estimate()
        return self.time_offset.ok

    def _refine_offset(self, stamp: float) -> None:
        """Every ``refine_every_s``: the estimator's latest, applied from this frame on."""
        cfg = self.config.time_offset
        if self._offset_tracker is None or stamp - self._last_refine < cfg.refine_every_s:
            return
        self._last_refine = stamp
        # More data can only help: a looser bound than the start's (a session's residuals
        # grow with its motion, and so does the estimate's stated error).
        est = self._offset_tracker.estimate(cfg.refine_max_sigma_s)
        self.time_offset_refined = est
        if not est.ok or self.offset_s is None:
            return
        diff = est.offset_s - self.offset_s
        if abs(diff) > cfg.refine_threshold_s:
            self.offset_s += float(np.clip(diff, -cfg.refine_max_step_s, cfg.refine_max_step_s))
            self.offset_history.append((stamp, self.offset_s))

    def _still_window(self) -> tuple[FloatArray, FloatArray] | None:
        """The mean gyro over the first ``gravity_window_s`` if the phone was still then, and
        how well that mean knows the bias: ``still_bias_sigma_factor`` x its standard error
        (the samples' SD over sqrt(count); the factor covers tremor that is not white)."""
        t0 = self._imu_log[0].t
        gyro = np.array(
            [s.gyro for s in self._imu_log if s.t <= t0 + self.config.init.gravity_window_s]
        )
        if len(gyro) < 10 or np.any(gyro.std(axis=0) >= self.config.init.still_gyro_std):
            return None
        cfg = self.config.init
        return still_gyro_mean(gyro, cfg.still_bias_sigma_factor, cfg.min_sigma_bias_gyro)

    def _start_fusion(self) -> PoseEstimate | None:
        """Initialise the smoother and replay the warm-up through it; the estimate of the
        last frame (None when no frame can start it yet)."""
        cfg = self.config
        if self._offset_tracker is not None:
            est = self.time_offset
            if est is None or not est.ok:
                # Waited long enough (or the stream ended): the best guess beats none, however
                # uncertain (it is refined from here on).
                est = self._offset_tracker.estimate(max_sigma_s=np.inf)
            self.time_offset = est
            self.offset_s = est.offset_s if est.ok else cfg.time_offset.fixed_s
        else:
            self.offset_s = cfg.time_offset.fixed_s
        self.offset_start_s = self.offset_s
        self._last_refine = self._frames[-1].stamp
        if self.frame_clock is not None:  # the warm-up's first frames came before the grid
            for rec in self._frames:
                rec.capture = self.frame_clock.on_grid(rec.stamp)
        d = self.offset_s
        imu_t = np.array([s.t for s in self._imu_log])
        # The first tracked frame with IMU before it starts fusion.
        start = None
        for k, rec in enumerate(self._frames):
            if rec.estimate.state in TRACKED and rec.capture - d >= imu_t[0]:
                start = k
                break
        if start is None:
            return None
        frames = self._frames[start:]
        t_c = np.array([r.capture - d for r in frames])
        T_fe = np.array([r.estimate.T_world_from_cam for r in frames])
        ok = np.array([r.estimate.state in TRACKED for r in frames])
        t0 = t_c[0]
        R_fe_dev = T_fe[:, :3, :3] @ self._T_cam_from_dev[:3, :3]

        still = self._still_window()
        is_still = still is not None
        gyro_bias = None if still is None else still[0]
        if self.gravity_removed:
            # CoreMotion's rotationRate comes with its bias removed: a prior at zero.
            prior = self.imu_params.corrected_gyro_bias_sigma
            if still is None:
                still = (np.zeros(3), np.full(3, max(prior, 1e-9)))
            else:
                still = combine_bias_priors(still[0], still[1], prior)
            gyro_bias = still[0]
        info: dict = {"start": "still" if is_still else "moving", "t0": float(t0)}
        # Velocity in the front end's world: a line through its first positions.
        win_v = ok & (t_c <= t0 + cfg.init.velocity_window_s)
        v_fe = _fit_velocity(t_c[win_v], T_fe[win_v, :3, 3])
        if self.gravity_removed:
            R_world_from_fe = np.eye(3)
        else:
            # Gravity in the front end's world: mean(a) - mean(R f) over the window.
            win = ok & (t_c <= t0 + cfg.init.gravity_window_s)
            tw, Tw = t_c[win], T_fe[win]
            in_win = (imu_t >= tw[0]) & (imu_t <= tw[-1])
            f = np.array([s.accel for s in self._imu_log])[in_win]
            R_s = _slerp_rotations(tw, R_fe_dev[win], imu_t[in_win])
            mean_Rf = np.einsum("nij,nj->i", R_s, f) / max(len(f), 1)
            h = min(0.2, 0.3 * np.ptp(tw))
            v_a = _fit_velocity(tw[tw <= tw[0] + h], Tw[tw <= tw[0] + h, :3, 3])
            v_b = _fit_velocity(tw[tw >= tw[-1] - h], Tw[tw >= tw[-1] - h, :3, 3])
            span = max(np.ptp(tw) - h, 1e-3)
            mean_a = (v_b - v_a) / span
            g_fe = mean_a - mean_Rf
            up = -g_fe / np.linalg.norm(g_fe)
            fwd = T_fe[0, :3, :3] @ np.array([0.0, 0.0, 1.0])  # first camera's optical axis
            fwd = fwd - (fwd @ up) * up
            if np.linalg.norm(fwd) < 0.1:
                fwd = T_fe[0, :3, :3] @ np.array([1.0, 0.0, 0.0])
                fwd = fwd - (fwd @ up) * up
            fwd /= np.linalg.norm(fwd)
            R_world_from_fe = project_to_so3(np.stack([fwd, np.cross(up, fwd), up]))
            info["gravity_norm"] = float(np.linalg.norm(g_fe))
        T_world_from_fe = make_pose(R_world_from_fe)
        # Origin at the first fused camera.
        T_world_from_fe[:3, 3] = -R_world_from_fe @ T_fe[0, :3, 3]
        self._T_world_from_fe = T_world_from_fe
        T_world_dev0 = T_world_from_fe @ T_fe[0] @ self._T_cam_from_dev
        v0 = R_world_from_fe @ v_fe
        info["v0"] = v0.tolist()
        info["gyro_bias"] = (np.zeros(3) if gyro_bias is None else gyro_bias).tolist()
        self.init_info = info
        kernel = None if cfg.smoother.kernel == "none" else cfg.smoother.kernel
        self.smoother = VisualInertialSmoother(
            self.imu_params,
            gravity_removed=bool(self.gravity_removed),
            T_dev_from_cam=self.T_dev_from_cam,
            lag=cfg.smoother.lag_s,
            kernel=kernel,
        )
        self.live = ImuPropagator(gravity_removed=bool(self.gravity_removed))
        state = self.smoother.initialise(
            t0,
            T_world_dev0,
            v_world=v0,
            bias_gyro=np.zeros(3) if gyro_bias is None else gyro_bias,
            sigma_velocity=0.05 if is_still else 0.2,
            # A still start knows the gyro bias to the mean's error (about the vertical
            # nothing else does: without it, vision's slow heading errors become a bias).
            sigma_bias_gyro=self.config.smoother.sigma_bias_gyro if still is None else still[1],
        )
        first = frames[0]
        self._add_keyframe_record(0, t0, first, state.T_world_from_dev)
        self.graph.add_keyframe(0, t0, state.T_world_from_dev)
        self._fused.append(_Fused(first.capture, 0, state.T_world_from_dev @ self.T_dev_from_cam))
        # The IMU from the last sample at or before t0 on.
        k0 = max(int(np.searchsorted(imu_t, t0, side="right")) - 1, 0)
        self._imu_queue.extend(self._imu_log[k0:])
        T0 = state.T_world_from_dev @ self.T_dev_from_cam
        info = {
            "phase": "fused",
            "pose_from": "fused",
            "front_end_state": first.estimate.state.value,
        }
        last = PoseEstimate(t0, T0, first.estimate.state, keyframe=True, info=info)
        for rec in frames[1:]:
            last = self._fuse_frame(rec, {}, replay=True)
        # The warm-up's buffers are no longer needed: nothing may grow with the session.
        self._frames = []
        self._imu_log = []
        self._reset_live(last.t, last.T_world_from_cam)
        return last

    # --- internals: fusion -------------------------------------------------------------
    def _add_keyframe_record(self, index, t, rec: _FrameRecord, T_world_dev) -> None:
        self._keyframes.append(
            _Keyframe(
                index,
                t,
                rec.stamp,
                rec.estimate.T_world_from_cam,
                rec.estimate.covariance,
                T_world_dev,
            )
        )
        self._kf_by_stamp[rec.stamp] = index
        # Only keyframes a front-end reference can still point at (within the lag) are kept.
        horizon = t - self.config.smoother.lag_s - 1.0
        while self._kf_by_stamp:
            oldest = next(iter(self._kf_by_stamp))
            if self._keyframes[self._kf_by_stamp[oldest]].t >= horizon:
                break
            del self._kf_by_stamp[oldest]
        self.stats.keyframes += 1

    @property
    def _vo_front_end(self) -> bool:
        return getattr(self._front, "mode", None) == "vo"

    def _keyframe_interval(self) -> float:
        """Smoother keyframes' longest spacing (s): the VO front end's own setting for it."""
        s = self.config.smoother
        return s.vo_keyframe_interval_s if self._vo_front_end else s.keyframe_interval_s

    def _floored(self, cov: FloatArray | None) -> FloatArray | None:
        """The front end's covariance as the smoother takes it: scaled, plus the floors
        (the VO's own, which leave its rotation-translation correlation, or ICP's)."""
        if cov is None:
            return None
        s = self.config.smoother
        if self._vo_front_end:
            rot, trans = s.vo_min_sigma_rotation, s.vo_min_sigma_translation
        else:
            rot, trans = s.min_sigma_rotation, s.min_sigma_translation
        floor = np.diag([rot**2] * 3 + [trans**2] * 3)
        return s.covariance_scale * np.asarray(cov, float) + floor

    def _fuse_frame(self, rec: _FrameRecord, clock: dict, replay: bool = False) -> PoseEstimate:
        assert self.smoother is not None and self.offset_s is not None
        sm = self.smoother
        est = rec.estimate
        t = rec.capture - self.offset_s
        t_start = time.perf_counter()
        while self._imu_queue and self._imu_queue[0].t <= t:
            sm.add_imu(self._imu_queue.popleft())
        last = self._keyframes[-1]
        tracked = est.state in (TrackingState.OK, TrackingState.RECOVERED)
        # 0.9: stamps jitter (the app's send times), and a keyframe one frame late is a waste.
        due = t - last.t >= 0.9 * self._keyframe_interval()
        want_kf = est.keyframe or due
        is_kf = want_kf and t > last.t + 1e-3
        state_value = "fused"
        state = None
        if is_kf:
            relative, ref_t, more = None, None, []
            if tracked and est.T_ref_from_cam is not None and est.covariance is not None:
                ref_t = self._smoother_keyframe_time(est.ref_t, t)
                if ref_t is not None:
                    relative = (est.T_ref_from_cam, self._floored(est.covariance))
                    self.stats.relative_direct += 1
                    if self.config.smoother.vo_anchors:
                        for a in est.anchors:
                            a_t = self._smoother_keyframe_time(a.ref_t, t)
                            if a_t is not None and a_t != ref_t:
                                more.append((a_t, a.T_ref_from_cam, self._floored(a.covariance)))
                    self.stats.anchors += len(more)
                else:
                    T_rel = invert_pose(last.T_fe_world_cam) @ est.T_world_from_cam
                    cov = self._floored(est.covariance)
                    if last.cov is not None:
                        cov = cov + self._floored(last.cov)
                    relative = (T_rel, cov)
                    self.stats.relative_composed += 1
            else:
                self.stats.imu_only += 1
            try:
                state = sm.add_keyframe(t, relative, ref_t, more)
            except ValueError:  # no IMU up to this frame (the stream stopped): not a keyframe
                state = None
                is_kf = False
        if is_kf and state is not None:
            index = state.index
            self._add_keyframe_record(index, t, rec, state.T_world_from_dev)
            clock["smoother_ms"] = 1e3 * (time.perf_counter() - t_start)
            t_graph = time.perf_counter()
            self.graph.add_keyframe(index, t, state.T_world_from_dev)
            if index - 1 in sm.window():
                self._relative_cov[index] = sm.relative(index - 1, index)[1]
            self._flush_graph()
            clock["pose_graph_ms"] = 1e3 * (time.perf_counter() - t_graph)
            T_world_cam = state.T_world_from_dev @ self.T_dev_from_cam
        else:
            kf_state = sm.state()
            if tracked:
                T_kf_cam = invert_pose(last.T_fe_world_cam) @ est.T_world_from_cam
                T_world_cam = kf_state.T_world_from_dev @ self.T_dev_from_cam @ T_kf_cam
            else:
                T_wd, _ = sm.predict(t)
                T_world_cam = T_wd @ self.T_dev_from_cam
                state_value = "imu prediction"
            clock["smoother_ms"] = 1e3 * (time.perf_counter() - t_start)
        kf_index = self._keyframes[-1].index
        self._fused.append(_Fused(rec.capture, kf_index, T_world_cam))
        info = {"phase": "fused", "pose_from": state_value, "front_end_state": est.state.value}
        out = PoseEstimate(t, T_world_cam, est.state, keyframe=is_kf, info=info)
        if not replay:
            self._online.append((t, T_world_cam, "fused"))
        return out

    def _smoother_keyframe_time(self, stamp: float | None, t: float) -> float | None:
        """The time of the smoother keyframe made from the front end's frame ``stamp``, if it
        is still in the window and stays there through this update (None otherwise)."""
        index = None if stamp is None else self._kf_by_stamp.get(stamp)
        if index is None or index not in self.smoother.window():
            return None
        kf_t = self._keyframes_by_index(index).t
        return kf_t if t - kf_t < self.config.smoother.lag_s - 0.2 else None

    def _keyframes_by_index(self, index: int) -> _Keyframe:
        # Keyframe indices are consecutive from 0.
        return self._keyframes[index]

    def _flush_graph(self, final: bool = False) -> None:
        """Odometry factors from the smoother for keyframes old enough (or all, at the end).

        Each keyframe's smoothed pose is read once, when it becomes old enough, and the
        factor between two keyframes is the motion between those readings: the chain of
        factors then composes to exactly the smoothed poses. (The relative motion of both
        from the current solution would not: the smoother moves a keyframe between two
        readings, and those moves would add up along the chain as a random walk, 1.3x the
        error over the 60 s room-loop.) The covariance, for loops' sake, is the smoother's
        when keyframe ``j`` was new: near the Bayes tree's root it costs ~1 ms, 25
        keyframes deep ~6 ms, and it is only larger (safer) for being early.
        """
        sm = self.smoother
        assert sm is not None
        cfg = self.config.pose_graph
        newest = self._keyframes[-1].index
        old_enough = self._keyframes[-1].t - cfg.delay_s
        window = set(sm.window())
        added = False
        while self._odometry_done < newest and (
            final or self._keyframes[self._odometry_done + 1].t <= old_enough
        ):
            i, j = self._odometry_done, self._odometry_done + 1
            A_i = self._smoothed_pose(i, window)
            A_j = self._smoothed_pose(j, window)
            T_ij = invert_pose(A_i) @ A_j
            cov = self._relative_cov.pop(j, None)
            if cov is None:  # not measured: loosely
                cov = np.diag([1e-4] * 3 + [1e-3] * 3)
            self.graph.add_odometry(i, j, T_ij, cov)
            self._odometry_done = j
            added = True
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
            T = self._keyframes[index].T_world_dev_online
        self._smoothed = (index, T)
        return T
