"""The start of fusion as a pure function of the warm-up, against the closed form of made-up
starts: constant velocity under known gravity, still or turning, and gravity-removed input."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.config import InitConfig
from iloco.geometry import invert_pose, make_pose, so3_exp
from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.slam import dev_from_cam
from iloco.slam.records import FrameRecord
from iloco.slam.startup import fit_velocity, start_state, still_window
from iloco.types import ImuSample

G = 9.81
OFFSET = 0.02  # frame capture time on the camera clock minus the IMU's
V = np.array([0.3, -0.2, 0.1])  # m/s in the gravity-aligned world
BIAS = np.array([0.01, -0.02, 0.005])  # rad/s
T_CAM_FROM_DEV = invert_pose(dev_from_cam({}))
#: The front end's world in the gravity-aligned one (tilted and turned, moved).
T_FE_FROM_W = make_pose(so3_exp(np.array([0.3, -0.5, 1.1])), np.array([1.0, 2.0, -0.5]))
R_W_DEV0 = so3_exp(np.array([0.2, 0.1, -0.4]))  # the device at the start, tilted
P_CAM0 = np.array([0.5, -1.0, 1.2])
#: A turning start: about the device's z at +-0.8 rad/s, the sign changing at every frame
#: (so that the frames' rotations interpolate exactly and the gyro is far from still).
KNOTS = 0.08 + np.arange(80) / 30.0  # the frames' capture times on the IMU clock
RATES = 0.8 * (-1.0) ** np.arange(80)
ANGLES = np.concatenate([[0.0], np.cumsum(RATES[:-1] * np.diff(KNOTS))])


def _R_w_dev(t: float, turning: bool) -> np.ndarray:
    if not turning:
        return R_W_DEV0
    return R_W_DEV0 @ so3_exp(np.array([0.0, 0.0, np.interp(t, KNOTS, ANGLES)]))


def _rate(t: float, turning: bool) -> np.ndarray:
    k = int(np.searchsorted(KNOTS, t, side="right")) - 1
    return np.array([0.0, 0.0, RATES[k]]) if turning else np.zeros(3)


def _warmup(turning: bool = False, gravity_removed: bool = False):
    """Frames at 30 Hz on the camera clock (the first before any IMU, the second lost), the
    IMU at 200 Hz from 0.1 s: constant velocity ``V``, the gyro ``BIAS`` (+ the turn's rate)."""
    imu = []
    for k in range(400):
        t = 0.1 + k / 200.0
        R = _R_w_dev(t, turning)
        accel = np.zeros(3) if gravity_removed else R.T @ np.array([0.0, 0.0, G])
        gyro = BIAS + _rate(t, turning)
        imu.append(ImuSample(t, gyro, accel, gravity_removed=gravity_removed))
    frames = []
    for k in range(50):
        t = KNOTS[k]
        R_wc = _R_w_dev(t, turning) @ T_CAM_FROM_DEV[:3, :3].T
        T_w_cam = make_pose(R_wc, P_CAM0 + V * t)
        state = TrackingState.LOST if k == 1 else TrackingState.OK
        est = PoseEstimate(t + OFFSET, T_FE_FROM_W @ T_w_cam, state)
        frames.append(FrameRecord(t + OFFSET, est, t + OFFSET))
    return frames, imu


def _start(frames, imu, gravity_removed=False, init=None):
    return start_state(
        frames,
        imu,
        OFFSET,
        T_CAM_FROM_DEV,
        gravity_removed,
        init or InitConfig(),
        corrected_gyro_bias_sigma=1e-3,
        sigma_bias_gyro=0.05,
    )


def _closed_form_world(t0: float, turning: bool) -> np.ndarray:
    """``T_world_from_W``: z up, the first camera's optical axis (made horizontal) along +x,
    the origin at the first camera."""
    R_wc = _R_w_dev(t0, turning) @ T_CAM_FROM_DEV[:3, :3].T
    axis = R_wc[:, 2] * np.array([1.0, 1.0, 0.0])
    x = axis / np.linalg.norm(axis)
    z = np.array([0.0, 0.0, 1.0])
    R = np.stack([x, np.cross(z, x), z])
    return make_pose(R, -R @ (P_CAM0 + V * t0))


@pytest.mark.parametrize("turning", [False, True])
def test_constant_velocity_under_gravity_is_the_closed_form(turning):
    frames, imu = _warmup(turning)
    start = _start(frames, imu)
    # Frame 0 is before the first IMU sample, frame 1 lost: frame 2 starts.
    assert start.first == 2
    t0 = frames[2].capture - OFFSET
    assert start.t0 == pytest.approx(t0, abs=1e-15)
    T_world_from_W = _closed_form_world(t0, turning)
    np.testing.assert_allclose(
        start.T_world_from_fe, T_world_from_W @ invert_pose(T_FE_FROM_W), atol=1e-9
    )
    T_w_cam0 = invert_pose(T_FE_FROM_W) @ frames[2].estimate.T_world_from_cam
    T_expected = T_world_from_W @ T_w_cam0 @ T_CAM_FROM_DEV
    np.testing.assert_allclose(start.T_world_from_dev, T_expected, atol=1e-9)
    np.testing.assert_allclose(start.T_world_from_dev[:3, 3], np.zeros(3), atol=1e-12)
    np.testing.assert_allclose(start.velocity, T_world_from_W[:3, :3] @ V, atol=1e-9)
    assert start.info["gravity_norm"] == pytest.approx(G, abs=1e-6)
    # The IMU from the last sample at or before t0 on.
    imu_t = np.array([s.t for s in imu])
    assert imu_t[start.imu_from] <= t0 < imu_t[start.imu_from + 1]
    assert start.info["t0"] == float(start.t0) and start.info["v0"] == start.velocity.tolist()
    if turning:  # the gyro moves: no still start, the bias is left to the smoother
        assert not start.still and start.info["start"] == "moving"
        np.testing.assert_array_equal(start.bias_gyro, np.zeros(3))
        assert start.sigma_bias_gyro == 0.05 and start.sigma_velocity == 0.2
    else:  # a constant gyro is a still start: its mean is the bias, known to the floor
        assert start.still and start.info["start"] == "still"
        np.testing.assert_allclose(start.bias_gyro, BIAS, atol=1e-15)
        np.testing.assert_allclose(start.sigma_bias_gyro, InitConfig().min_sigma_bias_gyro)
        assert start.sigma_velocity == 0.05
        assert start.info["gyro_bias"] == start.bias_gyro.tolist()


def test_gravity_removed_input_keeps_the_front_ends_axes_and_a_prior_at_zero():
    frames, imu = _warmup(gravity_removed=True)
    start = _start(frames, imu, gravity_removed=True)
    T_fe0 = frames[2].estimate.T_world_from_cam
    np.testing.assert_allclose(start.T_world_from_fe[:3, :3], np.eye(3))
    np.testing.assert_allclose(start.T_world_from_fe[:3, 3], -T_fe0[:3, 3])
    T_expected = make_pose(np.eye(3), -T_fe0[:3, 3]) @ T_fe0 @ T_CAM_FROM_DEV
    np.testing.assert_allclose(start.T_world_from_dev, T_expected, atol=1e-12)
    np.testing.assert_allclose(start.velocity, T_FE_FROM_W[:3, :3] @ V, atol=1e-9)
    assert "gravity_norm" not in start.info
    # The still mean (known to the floor, 1e-4) against the prior at zero (1e-3).
    s2, p2 = 1e-4**2, 1e-3**2
    np.testing.assert_allclose(start.bias_gyro, BIAS * p2 / (p2 + s2))
    np.testing.assert_allclose(start.sigma_bias_gyro, np.sqrt(s2 * p2 / (s2 + p2)))
    # Turning: no still window, the prior alone.
    frames, imu = _warmup(turning=True, gravity_removed=True)
    start = _start(frames, imu, gravity_removed=True)
    np.testing.assert_array_equal(start.bias_gyro, np.zeros(3))
    np.testing.assert_array_equal(start.sigma_bias_gyro, np.full(3, 1e-3))


def test_no_start_without_a_tracked_frame_after_the_first_imu_sample():
    frames, imu = _warmup()
    assert _start(frames[:1], imu) is None  # before the IMU
    lost = [
        FrameRecord(r.stamp, PoseEstimate(r.stamp, np.eye(4), TrackingState.LOST), r.capture)
        for r in frames
    ]
    assert _start(lost, imu) is None


def test_still_window_and_velocity_fit():
    _, imu = _warmup()
    mean, sigma = still_window(imu, InitConfig())
    np.testing.assert_allclose(mean, BIAS, atol=1e-15)
    assert still_window(imu[:9], InitConfig()) is None  # too few samples
    assert still_window(imu, InitConfig(still_gyro_std=0.0)) is None
    t = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(fit_velocity(t, 2.0 + np.outer(t, V)), V, atol=1e-12)
    np.testing.assert_array_equal(fit_velocity(t[:1], np.zeros((1, 3))), np.zeros(3))
