"""Frames into the smoother: which become keyframes, what each is measured by, every frame's pose.

Smoother keyframes are the front end's keyframes plus the first frame
``smoother.keyframe_interval_s`` after the last keyframe (``vo_keyframe_interval_s``, 1 s,
behind the RGB-D VO, whose covariance keeps its own small floors:
:class:`iloco.config.SmootherConfig` says why). A keyframe gets the front end's own
measurement ``T_ref_from_cam`` (with its covariance, floored) when its reference is a
smoother keyframe still in the window, else the composition of the front end's poses since
the previous keyframe, else (the front end lost) the IMU alone. A VO keyframe's anchor
measurements (against the keyframe before its reference, which the VO fused its pose from)
come as factors of their own (``smoother.vo_anchors``): without them the smoother's
keyframes were a bare chain, which with the IMU made useless drifted to 1.74 cm on the 60 s
room loop where the VO's own poses were 1.23.

A frame between keyframes is the latest keyframe's smoothed pose carried by the front end's
motion since it, or the IMU's prediction while the front end is lost.

Only the keyframes a front-end reference can still name (within the lag) are looked up by
stamp, so the look-ups stay bounded however long the session.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.backend.imu_params import ImuParams
from iloco.backend.live import ImuPropagator
from iloco.backend.smoother import KeyframeState, VisualInertialSmoother
from iloco.config import SmootherConfig
from iloco.geometry import invert_pose
from iloco.odometry.base import TrackingState
from iloco.slam.records import FrameRecord
from iloco.slam.startup import Start
from iloco.slam.stats import Stats
from iloco.types import ImuSample

FloatArray = NDArray[np.float64]


@dataclass
class Keyframe:
    index: int
    t: float
    stamp: float
    T_fe_world_cam: FloatArray  # the front end's pose of this frame
    cov: FloatArray | None
    T_world_dev_online: FloatArray  # the smoother's estimate when it was added


class KeyframeFusion:
    """The smoother fed with frames and IMU, from :meth:`begin` on (the start); also the live
    pose at IMU rate (:class:`~iloco.backend.live.ImuPropagator`)."""

    def __init__(self, config: SmootherConfig, T_dev_from_cam: FloatArray, stats: Stats) -> None:
        self.config = config
        self.T_dev_from_cam = T_dev_from_cam
        self.stats = stats
        self.smoother: VisualInertialSmoother | None = None
        self.vo_front_end = False  # the RGB-D VO's floors and keyframe spacing
        self.live = ImuPropagator()
        #: The IMU not yet in the smoother (up to the next frame's time).
        self.imu_queue: deque[ImuSample] = deque()
        #: Every keyframe, by index (consecutive from 0).
        self.keyframes: list[Keyframe] = []
        self.kf_by_stamp: dict[float, int] = {}  # the recent keyframes only (the lag's)

    @property
    def started(self) -> bool:
        return self.smoother is not None

    def begin(
        self,
        start: Start,
        first: FrameRecord,
        imu: Iterable[ImuSample],
        params: ImuParams,
        vo_front_end: bool,
    ) -> KeyframeState:
        """The smoother made for ``params`` and initialised at ``start``, whose frame is
        ``first`` (keyframe 0); ``imu``: the samples from the start on. Its first state."""
        smoother = VisualInertialSmoother(
            params,
            gravity_removed=start.gravity_removed,
            T_dev_from_cam=self.T_dev_from_cam,
            lag=self.config.lag_s,
            kernel=None if self.config.kernel == "none" else self.config.kernel,
            max_imu_gap_s=self.config.max_imu_gap_s,
        )
        state = smoother.initialise(
            start.t0,
            start.T_world_from_dev,
            v_world=start.velocity,
            bias_gyro=start.bias_gyro,
            sigma_velocity=start.sigma_velocity,
            sigma_bias_gyro=start.sigma_bias_gyro,
        )
        self.attach(smoother, first, start.t0, state.T_world_from_dev, vo_front_end)
        self.imu_queue.extend(imu)
        return state

    def attach(
        self,
        smoother: VisualInertialSmoother,
        first: FrameRecord,
        t0: float,
        T_world_from_dev: FloatArray,
        vo_front_end: bool,
    ) -> None:
        """Fusion into ``smoother``, initialised at the start frame ``first`` (time ``t0``,
        pose ``T_world_from_dev``): keyframe 0."""
        self.smoother, self.vo_front_end = smoother, vo_front_end
        self.live = ImuPropagator(gravity_removed=smoother.gravity_removed)
        self._keep(0, t0, first, T_world_from_dev)

    @property
    def latest(self) -> Keyframe:
        return self.keyframes[-1]

    def add_imu(self, sample: ImuSample) -> FloatArray | None:
        """A sample for the smoother (queued until the next frame) and the live pose: its
        ``T_world_from_dev`` at the sample (None before the first fused frame)."""
        self.imu_queue.append(sample)
        return self.live.add(sample)

    def restart_live(self, t: float, T_world_from_dev: FloatArray) -> None:
        """The live IMU-rate pose starts again from this fused frame's pose."""
        sm = self.smoother
        state = sm.state()
        _, v = sm.predict(t)
        self.live.reset(
            t,
            T_world_from_dev,
            v,
            state.bias_gyro,
            state.bias_accel,
            sm.open_sample,
            self.imu_queue,
        )

    def keyframe_interval(self) -> float:
        """Smoother keyframes' longest spacing (s): the VO front end's own setting for it."""
        s = self.config
        return s.vo_keyframe_interval_s if self.vo_front_end else s.keyframe_interval_s

    def floored(self, cov: FloatArray | None) -> FloatArray | None:
        """The front end's covariance as the smoother takes it: scaled, plus the floors
        (the VO's own, which leave its rotation-translation correlation, or ICP's)."""
        if cov is None:
            return None
        s = self.config
        if self.vo_front_end:
            rot, trans = s.vo_min_sigma_rotation, s.vo_min_sigma_translation
        else:
            rot, trans = s.min_sigma_rotation, s.min_sigma_translation
        floor = np.diag([rot**2] * 3 + [trans**2] * 3)
        return s.covariance_scale * np.asarray(cov, float) + floor

    def add_frame(self, rec: FrameRecord, t: float) -> KeyframeState | None:
        """The IMU up to ``t`` (the frame's time on the IMU clock) into the smoother, and the
        frame as a keyframe when it is one: its smoother state, else None."""
        sm = self.smoother
        est = rec.estimate
        while self.imu_queue and self.imu_queue[0].t <= t:
            sm.add_imu(self.imu_queue.popleft())
        last = self.keyframes[-1]
        # 0.9: stamps jitter (the app's send times), and a keyframe one frame late is a waste.
        due = t - last.t >= 0.9 * self.keyframe_interval()
        want_kf = est.keyframe or due
        if not (want_kf and t > last.t + 1e-3):
            return None
        relative, ref_t, more = self._measurement(rec, t, last)
        try:
            state = sm.add_keyframe(t, relative, ref_t, more)
        except ValueError:  # no IMU up to this frame (the stream stopped): not a keyframe
            return None
        self._keep(state.index, t, rec, state.T_world_from_dev)
        return state

    def pose(self, rec: FrameRecord, t: float, state: KeyframeState | None) -> tuple:
        """The frame's ``T_world_from_cam`` and where it came from ("fused" or "imu
        prediction"); ``state``: its smoother state when :meth:`add_frame` made it a keyframe."""
        if state is not None:
            return state.T_world_from_dev @ self.T_dev_from_cam, "fused"
        sm = self.smoother
        est = rec.estimate
        last = self.keyframes[-1]
        kf_state = sm.state()
        if est.state in (TrackingState.OK, TrackingState.RECOVERED):
            T_kf_cam = invert_pose(last.T_fe_world_cam) @ est.T_world_from_cam
            return kf_state.T_world_from_dev @ self.T_dev_from_cam @ T_kf_cam, "fused"
        T_wd, _ = sm.predict(t)
        return T_wd @ self.T_dev_from_cam, "imu prediction"

    def _measurement(self, rec: FrameRecord, t: float, last: Keyframe) -> tuple:
        """What measures the new keyframe: ``(relative, ref_t, more)`` as
        :meth:`VisualInertialSmoother.add_keyframe` takes them."""
        est = rec.estimate
        tracked = est.state in (TrackingState.OK, TrackingState.RECOVERED)
        relative, ref_t, more = None, None, []
        if tracked and est.T_ref_from_cam is not None and est.covariance is not None:
            ref_t = self._smoother_keyframe_time(est.ref_t, t)
            if ref_t is not None:
                relative = (est.T_ref_from_cam, self.floored(est.covariance))
                self.stats.relative_direct += 1
                if self.config.vo_anchors:
                    for a in est.anchors:
                        a_t = self._smoother_keyframe_time(a.ref_t, t)
                        if a_t is not None and a_t != ref_t:
                            more.append((a_t, a.T_ref_from_cam, self.floored(a.covariance)))
                self.stats.anchors += len(more)
            else:
                T_rel = invert_pose(last.T_fe_world_cam) @ est.T_world_from_cam
                cov = self.floored(est.covariance)
                if last.cov is not None:
                    cov = cov + self.floored(last.cov)
                relative = (T_rel, cov)
                self.stats.relative_composed += 1
        else:
            self.stats.imu_only += 1
        return relative, ref_t, more

    def _smoother_keyframe_time(self, stamp: float | None, t: float) -> float | None:
        """The time of the smoother keyframe made from the front end's frame ``stamp``, if it
        is still in the window and stays there through this update (None otherwise)."""
        index = None if stamp is None else self.kf_by_stamp.get(stamp)
        if index is None or index not in self.smoother.window():
            return None
        kf_t = self.keyframes[index].t
        return kf_t if t - kf_t < self.config.lag_s - 0.2 else None

    def _keep(self, index: int, t: float, rec: FrameRecord, T_world_dev: FloatArray) -> None:
        est = rec.estimate
        self.keyframes.append(
            Keyframe(index, t, rec.stamp, est.T_world_from_cam, est.covariance, T_world_dev)
        )
        self.kf_by_stamp[rec.stamp] = index
        # Only keyframes a front-end reference can still point at (within the lag) are kept.
        horizon = t - self.config.lag_s - 1.0
        while self.kf_by_stamp:
            oldest = next(iter(self.kf_by_stamp))
            if self.keyframes[self.kf_by_stamp[oldest]].t >= horizon:
                break
            del self.kf_by_stamp[oldest]
        self.stats.keyframes += 1
