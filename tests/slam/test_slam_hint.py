"""The gyro's rotation between two frames' capture times, less the bias, in camera axes; kept
short, and not kept at all for a front end that takes no hint."""

from __future__ import annotations

import numpy as np

from iloco.config import InitConfig
from iloco.geometry import R_CAM_FROM_DEV, rotation_angle, so3_exp
from iloco.slam.gyro_hint import GYRO_KEPT_S, GyroHint
from iloco.types import ImuSample

RATE = np.array([0.2, -0.4, 1.0])  # rad/s, device axes
BIAS = np.array([0.01, 0.02, -0.03])


def _imu(t0: float, t1: float, rate=RATE + BIAS, hz: float = 100.0) -> list[ImuSample]:
    n = int(round((t1 - t0) * hz)) + 1
    return [ImuSample(t0 + k / hz, rate, np.array([0.0, 0.0, 9.81])) for k in range(n)]


class _Takes:
    def process(self, frame, rotation_hint=None):
        return None


class _Plain:
    def process(self, frame):
        return None


def test_the_hint_is_the_bias_free_rotation_between_the_frames_in_camera_axes():
    hint = GyroHint(True, R_CAM_FROM_DEV)
    for s in _imu(0.0, 1.0):
        hint.add_imu(s)
    asked = []

    def bias():
        asked.append(True)
        return BIAS

    assert hint.taken_by(_Takes())
    assert hint.rotation(0.305, bias) is None  # the first frame: nothing to compare with
    assert hint.rotation(0.305, bias) is None  # not after the previous one
    assert asked == []  # the bias is asked for only when there is a hint to make
    R = hint.rotation(0.372, bias)
    expected = R_CAM_FROM_DEV @ so3_exp(RATE * (0.372 - 0.305)) @ R_CAM_FROM_DEV.T
    assert rotation_angle(R.T @ expected) < 1e-12 and asked == [True]
    assert hint.gyro[0].t <= 0.305 < hint.gyro[1].t  # older samples are dropped


def test_no_hint_without_gyro_from_the_previous_frame_on():
    hint = GyroHint(True, np.eye(3))
    for s in _imu(2.0, 3.0):
        hint.add_imu(s)
    assert len(hint.gyro) == 101
    for s in _imu(3.01, 3.01 + GYRO_KEPT_S + 0.5):
        hint.add_imu(s)
    assert hint.gyro[-1].t - hint.gyro[0].t <= GYRO_KEPT_S  # only the last 2 s kept
    assert hint.rotation(1.0, lambda: BIAS) is None
    assert hint.rotation(2.5, lambda: BIAS) is None  # the samples start later


def test_a_front_end_without_hints_or_hints_off_keep_no_gyro():
    hint = GyroHint(True, np.eye(3))
    for s in _imu(0.0, 0.5):
        hint.add_imu(s)
    assert not hint.taken_by(_Plain()) and len(hint.gyro) == 0
    hint.add_imu(_imu(0.6, 0.6)[0])
    assert len(hint.gyro) == 0
    off = GyroHint(False, np.eye(3))
    off.add_imu(_imu(0.0, 0.0)[0])
    assert not off.taken_by(_Takes()) and len(off.gyro) == 0


def test_the_warmup_bias_is_a_still_starts_mean_once_its_window_is_in():
    init = InitConfig(gravity_window_s=1.0)
    hint = GyroHint(True, np.eye(3))
    imu = _imu(0.0, 0.5, rate=BIAS)
    np.testing.assert_array_equal(hint.warmup_bias(imu, False, init), np.zeros(3))
    imu = _imu(0.0, 1.2, rate=BIAS)
    np.testing.assert_allclose(hint.warmup_bias(imu, False, init), BIAS, atol=1e-15)
    # Found once: later samples do not change it.
    moved = imu + _imu(1.21, 1.5, rate=RATE)
    np.testing.assert_allclose(hint.warmup_bias(moved, False, init), BIAS, atol=1e-15)
    # A rate the device corrects, or a moving start: zero.
    removed = GyroHint(True, np.eye(3))
    np.testing.assert_array_equal(removed.warmup_bias(imu, True, init), np.zeros(3))
    moving = GyroHint(True, np.eye(3))
    turns = [ImuSample(s.t, RATE * (-1) ** k, s.accel) for k, s in enumerate(imu)]
    np.testing.assert_array_equal(moving.warmup_bias(turns, False, init), np.zeros(3))
