"""The gyro's rotation between two frames, as a hint for the front end's tracking.

A front end whose ``process`` takes a ``rotation_hint`` (the RGB-D VO) gets the gyro's
rotation since the previous frame (``gyro_hint`` in the settings): both frames' capture times
on the IMU clock with the offset in use (the estimator's latest during the warm-up), less the
gyro bias (the smoother's when fusing, a still start's mean before), in camera axes. Only the
last :data:`GYRO_KEPT_S` of gyro samples are kept (a longer gap between frames gets no hint),
and none at all for a front end that takes no hint.
"""

from __future__ import annotations

import inspect
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from iloco.config import InitConfig
from iloco.odometry.base import Odometry
from iloco.slam.startup import still_window
from iloco.types import ImuSample

FloatArray = NDArray[np.float64]

#: Gyro samples kept for the front end's rotation hint (s): a longer gap gets no hint.
GYRO_KEPT_S = 2.0


class GyroHint:
    """The gyro since the previous frame; ``enabled``: the setting (a front end that takes no
    hint switches it off at its first frame); ``R_cam_from_dev``: the device's axes in the
    camera's."""

    def __init__(self, enabled: bool, R_cam_from_dev: FloatArray) -> None:
        self._ok: bool | None = None if enabled else False
        self.R_cam_from_dev = R_cam_from_dev
        self.gyro: deque[ImuSample] = deque()
        self._prev_t: float | None = None
        self._still_bias: FloatArray | None = None

    def add_imu(self, sample: ImuSample) -> None:
        """A gyro sample (in time order), kept for :data:`GYRO_KEPT_S` while hints may be used."""
        if self._ok is not False:
            self.gyro.append(sample)
            while self.gyro[0].t < sample.t - GYRO_KEPT_S:
                self.gyro.popleft()

    def taken_by(self, front: Odometry) -> bool:
        """Whether the front end's ``process`` takes a ``rotation_hint`` (and hints are on)."""
        if self._ok is None:
            params = inspect.signature(front.process).parameters
            self._ok = "rotation_hint" in params
            if not self._ok:
                self.gyro.clear()
        return self._ok

    def rotation(self, t: float, bias: Callable[[], FloatArray]) -> FloatArray | None:
        """``R_prev_from_cur`` of the camera from the gyro between the previous frame and this
        one (``t``: its capture time on the IMU clock), less ``bias()`` (asked only when there
        is a hint to make); None for the first frame or without gyro samples."""
        from iloco.odometry.rgbd import gyro_rotation

        t_prev, self._prev_t = self._prev_t, t
        if t_prev is None or t <= t_prev:
            return None
        while len(self.gyro) > 1 and self.gyro[1].t <= t_prev:
            self.gyro.popleft()
        used = [s for s in self.gyro if s.t < t]
        if not used or used[0].t > t_prev:  # no sample holds from the previous frame on
            return None
        times = np.array([s.t for s in used])
        rates = np.array([s.gyro for s in used])
        return gyro_rotation(times, rates, t_prev, t, bias(), self.R_cam_from_dev)

    def warmup_bias(
        self, imu: Sequence[ImuSample], gravity_removed: bool | None, init: InitConfig
    ) -> FloatArray:
        """The bias before fusion: a still start's mean once the start's window is in ``imu``
        (the warm-up's samples); zero for a rate the device already corrects, and while the
        start is not known to be still."""
        if self._still_bias is None and not gravity_removed and imu:
            span = imu[-1].t - imu[0].t
            if span >= init.gravity_window_s:
                still = still_window(imu, init)
                self._still_bias = np.zeros(3) if still is None else still[0]
        return np.zeros(3) if self._still_bias is None else self._still_bias
