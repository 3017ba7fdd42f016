"""Slam hands the front end the gyro's rotation since the previous frame (on the IMU clock,
bias-corrected), and only to front ends that take one."""

from __future__ import annotations

import numpy as np

from iloco.config import SlamConfig
from iloco.geometry import R_CAM_FROM_DEV, rotation_angle, so3_exp
from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.slam import Slam
from iloco.types import ImuSample, Intrinsics, RgbdFrame

OFFSET = 0.03  # frame stamp minus capture time on the IMU clock
RATE = np.array([0.0, 0.0, 1.5])  # rad/s about the device's z, from t = 1 s on the IMU clock


class _Hinted:
    """A front end that takes hints and records them (it never tracks, so no fusion)."""

    mode = "test"

    def __init__(self) -> None:
        self.hints: list[tuple[float, np.ndarray | None]] = []

    def process(self, frame, rotation_hint=None):
        self.hints.append((frame.t, rotation_hint))
        return PoseEstimate(frame.t, np.eye(4), TrackingState.LOST)


class _Plain:
    mode = "test"

    def __init__(self) -> None:
        self.calls = 0

    def process(self, frame):
        self.calls += 1
        return PoseEstimate(frame.t, np.eye(4), TrackingState.LOST)


def _events(duration: float = 2.0):
    """IMU at 100 Hz (rate 0, then RATE from 1 s), frames at 30 Hz (captured 10 ms after
    the 30 Hz grid) stamped capture + OFFSET."""
    K = Intrinsics(1.0, 1.0, 0.5, 0.5, 1, 1)
    imu = [
        ImuSample(k / 100.0, RATE if k >= 100 else np.zeros(3), np.array([0.0, 0.0, 9.81]))
        for k in range(int(duration * 100) + 1)
    ]
    frames = [
        RgbdFrame(k / 30.0 + 0.01 + OFFSET, K, depth=np.zeros((1, 1), np.float32))
        for k in range(1, int(duration * 30))
    ]
    return sorted(imu + frames, key=lambda e: e.t)


def _config(hint: bool = True) -> SlamConfig:
    return SlamConfig.model_validate(
        {"time_offset": {"mode": "fixed", "fixed_s": OFFSET}, "gyro_hint": hint}
    )


def test_hint_is_the_gyro_between_the_frames_capture_times() -> None:
    front = _Hinted()
    slam = Slam(_config(), metadata={}, front_end=front)
    for event in _events():
        slam.process(event)
    assert front.hints[0][1] is None  # nothing before the first frame
    C = R_CAM_FROM_DEV
    checked = 0
    for (t_prev, _), (t, hint) in zip(front.hints, front.hints[1:], strict=False):
        a, b = t_prev - OFFSET, t - OFFSET  # capture times on the IMU clock
        turn = max(0.0, b - max(a, 1.0))  # the device turns from 1 s on
        expected = C @ so3_exp(RATE * turn) @ C.T
        assert hint is not None
        assert rotation_angle(hint.T @ expected) < 1e-9
        checked += turn > 0
    assert checked > 20
    # One hint straddles the start of the turn: it holds only the turn after 1 s on the IMU
    # clock, which the stamps themselves (OFFSET later) would have put elsewhere.
    straddles = [t for t, _ in front.hints if 1.0 < t - OFFSET < 1.0 + 1 / 30.0]
    assert len(straddles) == 1


def test_no_hint_when_switched_off_or_not_taken() -> None:
    front = _Hinted()
    slam = Slam(_config(hint=False), metadata={}, front_end=front)
    for event in _events(0.5):
        slam.process(event)
    assert front.hints and all(h is None for _, h in front.hints)
    plain = _Plain()
    slam = Slam(_config(), metadata={}, front_end=plain)
    for event in _events(0.5):
        slam.process(event)
    assert plain.calls == 14
    assert len(slam.hint.gyro) == 0  # nothing buffered for a front end that takes no hint


def test_the_frame_clock_sees_each_stamp_once_with_hints() -> None:
    """The hint and the fusion share one capture time per frame: the frame clock learns its
    grid from every stamp it is given, so the hint must not change the frames' times."""
    rng = np.random.default_rng(0)
    events = []
    for e in _events(4.0):  # past the clock's 60-frame warm-up
        if isinstance(e, RgbdFrame):  # send-time jitter of up to 8 ms
            e = RgbdFrame(e.t + rng.uniform(0.0, 0.008), e.intrinsics, depth=e.depth)
        events.append(e)
    events.sort(key=lambda e: e.t)
    captures = {}
    for hint in (False, True):
        config = SlamConfig.model_validate(
            {
                "time_offset": {"mode": "fixed", "fixed_s": OFFSET, "dejitter": "on"},
                "gyro_hint": hint,
            }
        )
        slam = Slam(config, metadata={}, front_end=_Hinted())
        for event in events:
            slam.process(event)
        captures[hint] = np.array([rec.capture for rec in slam._frames])
        stamps = np.array([rec.stamp for rec in slam._frames])
    assert len(captures[True]) == len(captures[False]) == 119
    assert np.max(np.abs(captures[False] - stamps)) > 1e-3  # the clock did de-jitter
    np.testing.assert_array_equal(captures[True], captures[False])
