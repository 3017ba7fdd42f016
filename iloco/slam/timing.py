"""Frame times on the IMU clock: the camera-IMU time offset and the frames' de-jittered stamps.

Everything :class:`~iloco.slam.Slam` does with a frame's time goes through one
:class:`FrameTiming`, so that the offset in use is one number with one history:

- **De-jitter.** A source that stamps frames when it sends them (the iLoco app: capture +
  20-40 ms) has stamps that jitter by ~4 ms; the camera captures on a steady period, so
  :class:`~iloco.time_offset.FrameClock` puts each stamp on that grid (``time_offset.dejitter``)
  before anything else uses it. The IMU, integrated up to a jittered stamp, would otherwise
  pull each keyframe off the pose vision measured for it (room-loop 60 s, app stamps: final
  ATE 1.60 -> 0.95 cm). :meth:`FrameTiming.capture` is called once per frame (the clock learns
  from every stamp it is given); the warm-up's first frames, stamped before the grid was
  known, are put on it when fusion starts.
- **The offset at the start.** With ``time_offset.mode = "auto"`` the estimator
  (:class:`~iloco.time_offset.TimeOffsetTracker`) is fed every frame and IMU sample from the
  start; fusion may start (:meth:`FrameTiming.ready`) once its standard error is below
  ``max_sigma_s`` after ``window_s``, or after ``max_wait_s`` with the best guess. Without the
  estimator, the fixed offset after the start's gravity window.
- **Refined.** Every ``refine_every_s`` the estimator's latest is applied to the frames from
  then on, in steps of at most ``refine_max_step_s`` (so frame times keep their order);
  :meth:`FrameTiming.finish` takes the whole session's estimate for the final outputs.

A frame's capture time on the IMU clock is then ``capture - offset_s``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from iloco.config import TimeOffsetConfig
from iloco.slam.records import FrameRecord
from iloco.time_offset import FrameClock, TimeOffsetEstimate, TimeOffsetTracker


class FrameTiming:
    """The offset in use and the frames' grid; ``R_cam_from_dev`` for the estimator's vector
    comparison; ``fixed_wait_s``: how long the warm-up lasts without the estimator."""

    def __init__(
        self, config: TimeOffsetConfig, R_cam_from_dev: ArrayLike, fixed_wait_s: float
    ) -> None:
        self.config = config
        self.fixed_wait_s = fixed_wait_s
        self.tracker: TimeOffsetTracker | None = None
        if config.mode == "auto":
            self.tracker = TimeOffsetTracker(
                R_cam_from_dev,
                search=(config.search_min_s, config.search_max_s),
                step=config.step_s,
                baseline_s=config.baseline_s,
                max_sigma_s=config.max_sigma_s,
                min_rate_std=config.min_rate_std,
            )
        #: Frame stamps put back on the camera's steady grid (send-time stamps jitter).
        self.clock: FrameClock | None = FrameClock() if config.dejitter == "on" else None
        #: The estimate fusion started with (while warming up: the latest tried).
        self.start_estimate: TimeOffsetEstimate | None = None
        #: The latest estimate (while running), the whole session's (after :meth:`finish`).
        self.refined: TimeOffsetEstimate | None = None
        #: The offset in use (s): the start's, then each refinement; the final after finish.
        self.offset_s: float | None = None
        self.offset_start_s: float | None = None
        self.history: list[tuple[float, float]] = []  # (frame stamp, offset from then)
        self._last_refine = -np.inf
        self._last_try = -np.inf

    # --- every frame and sample ----------------------------------------------------------
    def capture(self, stamp: float) -> float:
        """This frame's capture time on the camera clock (call once per frame)."""
        return stamp if self.clock is None else self.clock.capture(stamp)

    def regrid(self, records: Iterable[FrameRecord]) -> None:
        """Earlier frames (the warm-up's, stamped before the grid was known) put on the grid
        known now."""
        if self.clock is not None:
            for rec in records:
                rec.capture = self.clock.on_grid(rec.stamp)

    def add_frame(self, capture: float, T_world_from_cam: ArrayLike, tracked: bool) -> None:
        if self.tracker is not None:
            self.tracker.add_frame(capture, T_world_from_cam, tracked)

    def add_imu(self, t: float, gyro: ArrayLike) -> None:
        if self.tracker is not None:
            self.tracker.add_imu(t, gyro)

    # --- the start -----------------------------------------------------------------------
    def ready(self, stamp: float, first_stamp: float) -> bool:
        """Whether the warm-up (its first frame stamped ``first_stamp``) may end at this
        frame: the estimate is good enough (tried every 0.25 s), or the wait is over."""
        elapsed = stamp - first_stamp
        if self.tracker is None:
            return elapsed >= self.fixed_wait_s
        cfg = self.config
        if elapsed >= cfg.max_wait_s:
            return True
        if elapsed < cfg.window_s or stamp - self._last_try < 0.25:
            return False
        self._last_try = stamp
        self.start_estimate = self.tracker.estimate()
        return self.start_estimate.ok

    def start(self, frames: Sequence[FrameRecord]) -> float:
        """The offset fusion starts with at the last of the warm-up's ``frames`` (refinements
        count from it); the frames are put on the grid known now (the first ones came
        before it)."""
        if self.tracker is not None:
            est = self.start_estimate
            if est is None or not est.ok:
                # Waited long enough (or the stream ended): the best guess beats none, however
                # uncertain (it is refined from here on).
                est = self.tracker.estimate(max_sigma_s=np.inf)
            self.start_estimate = est
            self.offset_s = est.offset_s if est.ok else self.config.fixed_s
        else:
            self.offset_s = self.config.fixed_s
        self.offset_start_s = self.offset_s
        self._last_refine = frames[-1].stamp
        self.regrid(frames)
        return self.offset_s

    def hint_offset(self) -> float:
        """The offset frames are moved by now: fusion's, else the estimator's latest usable
        estimate, else the fixed one."""
        if self.offset_s is not None:
            return self.offset_s
        est = self.start_estimate
        if est is not None and est.ok:
            return est.offset_s
        return self.config.fixed_s

    # --- while fusing, and at the end ----------------------------------------------------
    def refine(self, stamp: float) -> None:
        """Every ``refine_every_s``: the estimator's latest, applied from this frame on."""
        cfg = self.config
        if self.tracker is None or stamp - self._last_refine < cfg.refine_every_s:
            return
        self._last_refine = stamp
        # More data can only help: a looser bound than the start's (a session's residuals
        # grow with its motion, and so does the estimate's stated error).
        est = self.tracker.estimate(cfg.refine_max_sigma_s)
        self.refined = est
        if not est.ok or self.offset_s is None:
            return
        diff = est.offset_s - self.offset_s
        if abs(diff) > cfg.refine_threshold_s:
            self.offset_s += float(np.clip(diff, -cfg.refine_max_step_s, cfg.refine_max_step_s))
            self.history.append((stamp, self.offset_s))

    def finish(self) -> None:
        """The whole session's estimate, for the final outputs (when it is good enough)."""
        if self.tracker is None:
            return
        self.refined = self.tracker.estimate(self.config.refine_max_sigma_s)
        if self.refined.ok and self.offset_s is not None:
            self.offset_s = self.refined.offset_s

    def summary(self) -> dict:
        def est(e: TimeOffsetEstimate | None) -> dict | None:
            return None if e is None else e.as_dict()

        return {
            "time_offset": est(self.start_estimate),
            "time_offset_refined": est(self.refined),
            "time_offset_start_s": self.offset_start_s,
            "time_offset_applied_s": self.offset_s,
            "time_offset_changes": [[s, o] for s, o in self.history],
        }
