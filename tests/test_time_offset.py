"""The camera-IMU time offset from rotations against the gyro, on a motion with a known answer."""

import functools

import numpy as np
import pytest

from iloco.geometry import R_CAM_FROM_DEV, so3_exp
from iloco.time_offset import FrameClock, TimeOffsetTracker, estimate_time_offset, grid_period


def _rate(t):
    """A hand-like angular rate (rad/s) in the device frame: a few incommensurate sines."""
    return np.stack(
        [
            0.6 * np.sin(2.1 * t) + 0.3 * np.sin(5.3 * t),
            0.5 * np.sin(1.3 * t + 1.0) + 0.2 * np.sin(7.7 * t),
            0.4 * np.sin(3.1 * t + 2.0),
        ],
        axis=-1,
    )


@functools.cache
def _motion(seconds, grid=1e-4):
    """Rotations on a fine grid, integrated from the rate (midpoint rule), and the rate."""
    fine_t = np.arange(0.0, seconds, grid)
    w = _rate(fine_t + 0.5 * grid)
    R = [np.eye(3)]
    for k in range(len(fine_t) - 1):
        R.append(R[-1] @ so3_exp(w[k] * grid))
    return np.array(R), w


def _session(
    offset, seconds=8.0, noise_deg=0.05, seed=0, jitter=0.0, bias=(0.0, 0.0, 0.0), grid=1e-4
):
    """Frame stamps (capture + offset, + gaussian ``jitter`` per frame as the app's send
    stamps have), camera rotations, IMU times and gyro (with a constant ``bias``)."""
    rng = np.random.default_rng(seed)
    imu_t = np.arange(0.0, seconds, 0.01)
    # Integrated finely, so that a sample is the mean rate over its interval.
    R, w = _motion(seconds, grid)
    gyro = w.reshape(len(imu_t), -1, 3).mean(axis=1)
    gyro = gyro + rng.normal(0.0, 0.003, gyro.shape) + np.asarray(bias)
    capture = np.arange(0.2, seconds - 0.5, 1 / 30)
    idx = np.round(capture / grid).astype(int)
    R_cam = R[idx] @ R_CAM_FROM_DEV.T  # the iPhone's camera-IMU rotation
    R_cam = np.array([r @ so3_exp(rng.normal(0, np.radians(noise_deg), 3)) for r in R_cam])
    stamps = capture + offset + jitter * rng.standard_normal(len(capture))
    return np.maximum.accumulate(stamps), R_cam, imu_t, gyro


@pytest.mark.parametrize("offset", [0.0, 0.0283, 0.071, -0.02])
@pytest.mark.parametrize("noise_deg, tolerance", [(0.0, 0.5e-3), (0.05, 2e-3)])
def test_recovers_the_offset(offset, noise_deg, tolerance):
    """Exact rotations: within 0.5 ms (measured 0.1); 0.05 deg of noise on every frame's
    rotation: within 2 ms (measured 1.2, the same for every offset)."""
    stamps, R, imu_t, gyro = _session(offset, noise_deg=noise_deg)
    est = estimate_time_offset(stamps, R, imu_t, gyro)
    assert est.ok, est.reason
    assert abs(est.offset_s - offset) < tolerance
    assert est.score > 0.9


def test_untracked_frames_are_left_out():
    stamps, R, imu_t, gyro = _session(0.04)
    valid = np.ones(len(stamps), bool)
    valid[50:60] = False
    R[50:60] = np.eye(3)  # what a lost front end might report
    est = estimate_time_offset(stamps, R, imu_t, gyro, valid)
    assert abs(est.offset_s - 0.04) < 2e-3


def test_a_still_phone_gives_no_estimate():
    imu_t = np.arange(0.0, 5.0, 0.01)
    gyro = np.random.default_rng(1).normal(0.0, 0.002, (len(imu_t), 3))
    stamps = np.arange(0.2, 4.5, 1 / 30)
    R = np.tile(np.eye(3), (len(stamps), 1, 1))
    est = estimate_time_offset(stamps, R, imu_t, gyro)
    assert not est.ok and "rotation" in est.reason


@pytest.mark.parametrize("offset", [0.0283, -0.02])
def test_vectors_with_the_known_rotation(offset):
    """With the camera-IMU rotation the components are compared: within 0.5 ms with
    0.05 deg of noise (measured 0.1), and the score says the gyro explains the rotation."""
    stamps, R, imu_t, gyro = _session(offset)
    est = estimate_time_offset(stamps, R, imu_t, gyro, R_cam_from_dev=R_CAM_FROM_DEV)
    assert est.ok, est.reason
    assert abs(est.offset_s - offset) < 0.5e-3
    assert est.score > 0.99
    assert 0 < est.sigma_s < 1e-3


@pytest.mark.parametrize("rotation, tolerance", [(None, 3e-3), (R_CAM_FROM_DEV, 1.5e-3)])
def test_jittery_stamps_do_not_bias_it(rotation, tolerance):
    """The app's video stamps jitter by ~4 ms per frame: rotations over 0.1 s pairs, not
    rates over one frame's stamp difference, keep the estimate close (8 s, 4 seeds measured:
    vectors 0.1-0.8 ms, magnitudes 1.2-2.6 ms), and the stated sigma covers the error
    (magnitudes: 2.4 ms, too uncertain to be ok with the default bound)."""
    stamps, R, imu_t, gyro = _session(0.0283, jitter=0.004, seed=3)
    est = estimate_time_offset(stamps, R, imu_t, gyro, R_cam_from_dev=rotation)
    assert abs(est.offset_s - 0.0283) < tolerance
    assert abs(est.offset_s - 0.0283) < 3 * est.sigma_s
    assert est.ok == (rotation is not None)


def test_a_gyro_bias_is_solved_for():
    """A 0.02 rad/s bias on every axis: found (camera frame) within 2 mrad/s, and the
    offset stays within 0.5 ms."""
    bias = np.array([0.02, -0.02, 0.02])
    stamps, R, imu_t, gyro = _session(0.04, bias=bias)
    tracker = TimeOffsetTracker(R_CAM_FROM_DEV)
    for t, g in zip(imu_t, gyro, strict=True):
        tracker.add_imu(t, g)
        while len(stamps) and stamps[0] <= t:
            tracker.add_frame(stamps[0], R[0])
            stamps, R = stamps[1:], R[1:]
    est = tracker.estimate()
    assert abs(est.offset_s - 0.04) < 0.5e-3
    np.testing.assert_allclose(tracker.bias_cam(), R_CAM_FROM_DEV @ bias, atol=2e-3)


def test_online_estimates_improve_and_memory_stays_bounded():
    """Fed as events arrive, the tracker can be asked at any time; 24 s of data hold no
    more than a few seconds of IMU, and its error shrinks with the motion it has seen."""
    stamps, R, imu_t, gyro = _session(0.0283, seconds=24.0, noise_deg=0.1, jitter=0.004, grid=1e-3)
    tracker = TimeOffsetTracker(R_CAM_FROM_DEV)
    errors, sizes, k = {}, [], 0
    for t, g in zip(imu_t, gyro, strict=True):
        tracker.add_imu(t, g)
        while k < len(stamps) and stamps[k] <= t:
            tracker.add_frame(stamps[k], R[k])
            k += 1
        if int(t * 100) % 400 == 0 and t > 1:
            errors[round(t)] = abs(tracker.estimate().offset_s - 0.0283)
            sizes.append(len(tracker._imu_t) + len(tracker._frames) + len(tracker._pending))
    assert max(sizes) < 1000  # 24 s of IMU would be 2400
    assert errors[4] < 3e-3 and errors[20] < 1e-3
    assert tracker.pairs > 600


def _jittered_stamps(seed: int, n: int = 1500, drop: float = 0.05, rate: float = 30.0):
    rng = np.random.default_rng(seed)
    capture = 100.0 + np.arange(n) / rate
    capture = capture[rng.random(n) > drop]
    return capture, capture + rng.uniform(0.02, 0.04, capture.size)  # the sim's send delays


def test_grid_period_finds_the_camera_rate_through_jitter_and_drops() -> None:
    capture, stamps = _jittered_stamps(1, n=60)
    period, phase = grid_period(stamps)
    assert abs(period - 1 / 30) < 1e-4  # 60 jittered stamps; the clock refines it
    grid = stamps[0] + phase + np.round((stamps - stamps[0] - phase) / period) * period
    assert np.std(grid - capture) < 2e-3
    assert grid_period([1.0, 1.0]) is None


def test_frame_clock_removes_send_jitter() -> None:
    """Uniform 20-40 ms delays (SD 5.8 ms) and 5 % dropped frames: after the 60-frame
    warm-up the grid's stamps are within 0.7 ms (SD) of capture + the mean delay."""
    for seed in range(3):
        capture, stamps = _jittered_stamps(seed)
        clock = FrameClock()
        out = np.array([clock.capture(s) for s in stamps])
        err = out - capture - 0.03
        assert np.std(err[60:]) < 7e-4 and np.abs(err[60:]).max() < 5e-3
        assert np.all(np.diff(out[60:]) > 0)
        assert abs(clock.period - 1 / 30) < 1e-5 and clock.restarts == 0
        late = np.array([clock.on_grid(s) for s in stamps[:60]]) - capture[:60] - 0.03
        assert np.abs(late).max() < 3e-3  # the warm-up's stamps put on the grid afterwards
    np.testing.assert_allclose(out[:59], stamps[:59])  # causal: raw until the grid is known


def test_frame_clock_never_moves_stamps_when_half_the_frames_are_missing() -> None:
    """A live session that drops half the frames from the start (it is behind): no grid is
    found near the median difference, and the stamps pass through (within the send jitter of
    capture + the mean delay) instead of being moved by up to half a fitted period."""
    for seed in range(3):
        capture, stamps = _jittered_stamps(seed, n=600, drop=0.5)
        clock = FrameClock()
        out = np.array([clock.capture(s) for s in stamps])
        assert np.abs(out - capture - 0.03).max() <= 0.0101


def test_frame_clock_restarts_on_a_new_clock() -> None:
    capture, stamps = _jittered_stamps(4, n=400, drop=0.0)
    stamps[200:] += 15.5 / 30  # a stall: the stream resumes half a second later, off the grid
    capture[200:] += 15.5 / 30
    clock = FrameClock()
    out = np.array([clock.capture(s) for s in stamps])
    assert clock.restarts == 1
    err = out - capture - 0.03
    assert np.std(err[300:]) < 7e-4  # a new grid after the new warm-up
    assert np.all(np.diff(out) > 0)
