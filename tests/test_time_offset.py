"""The camera-IMU time offset from rotation-rate magnitudes, on a motion with a known answer."""

import functools

import numpy as np
import pytest

from iloco.geometry import so3_exp
from iloco.time_offset import estimate_time_offset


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
def _motion(seconds):
    """Rotations on a 0.1 ms grid, integrated from the rate, and the rate itself."""
    fine_t = np.arange(0.0, seconds, 1e-4)
    w = _rate(fine_t)
    R = [np.eye(3)]
    for k in range(len(fine_t) - 1):
        R.append(R[-1] @ so3_exp(w[k] * 1e-4))
    return np.array(R), w


def _session(offset, seconds=8.0, noise_deg=0.05, seed=0):
    rng = np.random.default_rng(seed)
    imu_t = np.arange(0.0, seconds, 0.01)
    # Integrated finely, so that a sample is the mean rate over its interval.
    R, w = _motion(seconds)
    gyro = w.reshape(len(imu_t), -1, 3).mean(axis=1)
    gyro = gyro + rng.normal(0.0, 0.003, gyro.shape)
    capture = np.arange(0.2, seconds - 0.5, 1 / 30)
    idx = np.round(capture / 1e-4).astype(int)
    R_cam = R[idx] @ np.array([[0.0, -1, 0], [-1, 0, 0], [0, 0, -1]]).T  # any fixed rotation
    R_cam = np.array([r @ so3_exp(rng.normal(0, np.radians(noise_deg), 3)) for r in R_cam])
    return capture + offset, R_cam, imu_t, gyro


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
