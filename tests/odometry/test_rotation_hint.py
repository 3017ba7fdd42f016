"""The gyro's rotation as a prior for RGB-D tracking: prediction maths and a fast pan on a
repetitive wall that constant velocity loses and the hint tracks."""

import cv2
import numpy as np
import pytest

from iloco.geometry import rotation_angle, se3_exp, so3_exp
from iloco.odometry import TrackingState
from iloco.odometry.motion_model import predict
from iloco.odometry.rgbd import RgbdOdometry, gyro_rotation
from iloco.types import Intrinsics, RgbdFrame

K = Intrinsics(500.0, 500.0, 319.5, 179.5, 640, 360)
#: The wall's texture repeats every this many pixels (as seen from the first pose, 2 m away):
#: without a good prediction, twins of every corner are equally good matches.
PERIOD = 96


def test_prediction_takes_the_hint_for_rotation_and_constant_velocity_for_translation():
    T_prev = se3_exp([0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
    xi = np.array([0.5, 0.1, -0.3, 0.4, -0.2, 0.1])
    R_hint = so3_exp([0.0, 0.2, 0.05])
    dt = 1 / 30
    plain = predict(T_prev, xi, dt)
    hinted = predict(T_prev, xi, dt, R_hint)
    step = np.linalg.inv(T_prev) @ hinted
    assert np.allclose(step[:3, :3], R_hint, atol=1e-12)
    assert np.allclose(step[:3, 3], se3_exp(xi * dt)[:3, 3], atol=1e-12)
    assert np.allclose(np.linalg.inv(T_prev) @ plain, se3_exp(xi * dt), atol=1e-12)


def test_gyro_rotation_integrates_held_rates_between_two_frame_times():
    """Rates held from sample to sample, cut at the frame times, bias removed, and turned
    into camera axes: against the closed form of each piece."""
    times = np.array([0.0, 0.01, 0.02, 0.03])
    rates = np.array([[0.0, 0.0, 1.0], [0.0, 2.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    bias = np.array([0.1, 0.0, 0.0])
    R = gyro_rotation(times, rates, 0.005, 0.035, bias)
    pieces = [(rates[0], 0.005), (rates[1], 0.01), (rates[2], 0.01), (rates[3], 0.005)]
    expected = np.eye(3)
    for w, dt in pieces:
        expected = expected @ so3_exp((w - bias) * dt)
    assert np.allclose(R, expected, atol=1e-12)
    C = so3_exp([0.3, -1.0, 2.0])
    assert np.allclose(gyro_rotation(times, rates, 0.005, 0.035, bias, C), C @ expected @ C.T)
    assert np.allclose(gyro_rotation(times, rates, 0.02, 0.02), np.eye(3))


def _render(R_world_from_cam: np.ndarray, z: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """A camera at the origin, turned by ``R_world_from_cam``, looking at a periodic wall
    at ``z`` (world frame = the first camera's): colour 640x360, depth 320x180."""
    rng = np.random.default_rng(0)
    tile = rng.integers(0, 256, (PERIOD // 8, PERIOD // 8), dtype=np.uint8)
    tile = np.tile(cv2.resize(tile, (PERIOD, PERIOD), interpolation=cv2.INTER_CUBIC), (2, 2))
    v, u = np.mgrid[0 : K.height, 0 : K.width].astype(np.float64)
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    world = rays @ np.asarray(R_world_from_cam).T
    s = z / world[..., 2]
    tu = (s * world[..., 0] * K.fx / z + K.cx) % PERIOD
    tv = (s * world[..., 1] * K.fy / z + K.cy) % PERIOD
    grey = cv2.remap(tile, tu.astype(np.float32), tv.astype(np.float32), cv2.INTER_LINEAR)
    depth = cv2.resize(s.astype(np.float32), (320, 180), interpolation=cv2.INTER_NEAREST)
    return np.repeat(grey[:, :, None], 3, axis=2), depth


def _pan(degrees_per_frame: list[float], hints: bool, blank: set[int] = frozenset()):
    """Two still frames, then a pan about the vertical axis by the given steps (frames in
    ``blank`` are covered, as if the lens were); returns the estimates and true rotations."""
    vo = RgbdOdometry(fallback=None)
    angles = np.cumsum([0.0, 0.0, *degrees_per_frame])
    Rs = [so3_exp([0.0, np.radians(a), 0.0]) for a in angles]
    estimates = []
    for i, R in enumerate(Rs):
        rgb, depth = _render(R)
        if i in blank:
            rgb = np.full_like(rgb, 20)
        hint = Rs[i - 1].T @ R if hints and i > 0 else None
        estimates.append(vo.process(RgbdFrame(i / 30, K, rgb, depth), rotation_hint=hint))
    return estimates, Rs


@pytest.mark.parametrize("step_deg", [5.5, 8.0])
def test_the_gyro_hint_turns_a_lost_fast_pan_into_a_track(step_deg):
    """A 165-240 deg/s pan (48-70 px in one frame) over a wall whose texture repeats every
    96 px: from constant velocity (at rest) the guided window holds only wrong twins and
    unguided matching is ambiguous, so the frame is lost; with the gyro's rotation the
    window is centred on the right corners. Truth: pure rotation, no translation."""
    plain, Rs = _pan([step_deg], hints=False)
    assert plain[-1].state is TrackingState.LOST

    hinted, Rs = _pan([step_deg], hints=True)
    est = hinted[-1]
    assert est.state is TrackingState.OK and est.info.get("rotation_hint")
    assert est.inliers >= 100
    R_err = est.T_world_from_cam[:3, :3].T @ Rs[-1]
    assert np.degrees(rotation_angle(R_err)) < 0.3
    assert np.linalg.norm(est.T_world_from_cam[:3, 3]) < 0.01


def test_hints_of_lost_frames_are_chained_until_a_frame_is_placed():
    """A covered frame in the middle of the pan is lost; the next frame's prediction uses
    both frames' gyro rotations (8 deg in all: 70 px, far outside the 20 px window)."""
    estimates, Rs = _pan([4.0, 4.0], hints=True, blank={2})
    assert estimates[2].state is TrackingState.LOST
    est = estimates[3]
    assert est.state is TrackingState.RECOVERED
    R_err = est.T_world_from_cam[:3, :3].T @ Rs[-1]
    assert np.degrees(rotation_angle(R_err)) < 0.3


def test_a_malformed_hint_is_refused():
    vo = RgbdOdometry(fallback=None)
    rgb, depth = _render(np.eye(3))
    vo.process(RgbdFrame(0.0, K, rgb, depth))
    with pytest.raises(ValueError, match="rotation_hint"):
        vo.process(RgbdFrame(1 / 30, K, rgb, depth), rotation_hint=np.eye(4))
