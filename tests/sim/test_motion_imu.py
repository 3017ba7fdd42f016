"""Simulated walking motion and IMU: exact integration, CoreMotion signs, walk statistics."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.geometry import R_CAM_FROM_DEV, STANDARD_GRAVITY, make_pose, rotation_angle
from iloco.sim.imu import (
    ImuNoise,
    app_stamps,
    frame_times,
    imu_send_schedule,
    integrate_imu,
    synthesize_imu,
    to_imu_samples,
    video_send_times,
)
from iloco.sim.motion import WalkStyle, make_motion, room_loop_waypoints

DEG = np.pi / 180.0


@pytest.fixture(scope="module")
def room() -> object:
    return make_motion("room-loop", duration=120.0, seed=3)


@pytest.fixture(scope="module")
def clean(room):
    return synthesize_imu(room, 0.0, 10.0, seed=5, noise=False)


# --- (1) exact integration ------------------------------------------------------------------
@pytest.mark.parametrize("scheme", ["rotating", "euler"])
def test_noise_free_samples_integrate_to_the_path(room, scheme):
    rec = synthesize_imu(room, 0.0, 10.0, seed=5, noise=False, scheme=scheme)
    R0, p0, v0 = rec.R_world_from_dev[0], rec.p_world_dev[0], rec.v_world_dev[0]
    for gyro, accel, removed in (
        (rec.raw_gyro, rec.specific_force, False),
        (rec.rotation_rate, rec.user_accel, True),
    ):
        R, p, v = integrate_imu(rec.knots, gyro, accel, R0, p0, v0, removed, scheme)
        pos_err = np.linalg.norm(p - rec.p_world_dev, axis=1).max()
        rot_err = rotation_angle(np.swapaxes(R, 1, 2) @ rec.R_world_from_dev).max()
        assert pos_err < 1e-4  # required: 1 cm over 10 s; measured ~2e-5 m
        assert np.abs(v - rec.v_world_dev).max() < 1e-6
        assert rot_err < 1e-9


def test_gyro_is_the_exact_interval_rotation(clean):
    from iloco.geometry import so3_log

    R = clean.R_world_from_dev
    dt = np.diff(clean.knots)
    for k in (0, 300, 777):
        np.testing.assert_allclose(
            clean.ideal_gyro[k] * dt[k], so3_log(R[k].T @ R[k + 1]), atol=1e-14
        )


def test_interval_means_match_the_midpoint_truth(room, clean):
    mid = clean.t + 0.5 * np.diff(clean.knots)
    assert np.abs(clean.ideal_gyro - room.angular_velocity_dev(mid)).max() < 1e-3
    T = room.pose_dev(mid)
    f_mid = np.einsum(
        "nji,nj->ni", T[:, :3, :3], room.accel_world(mid) - np.array([0.0, 0.0, -STANDARD_GRAVITY])
    )
    assert np.abs(clean.ideal_specific_force - f_mid).max() < 0.05


def test_the_other_scheme_does_not_fit(room, clean):
    R, p, _ = integrate_imu(
        clean.knots,
        clean.raw_gyro,
        clean.specific_force,
        clean.R_world_from_dev[0],
        clean.p_world_dev[0],
        clean.v_world_dev[0],
        scheme="euler",
    )
    assert np.linalg.norm(p - clean.p_world_dev, axis=1).max() > 1e-3


# --- (2) CoreMotion signs -------------------------------------------------------------------
def test_raw_is_gravity_plus_user_acceleration(room):
    rec = synthesize_imu(room, 0.0, 5.0, seed=1)
    # Exact up to the round-off of one subtraction.
    np.testing.assert_allclose(
        rec.raw_accel_g, rec.gravity_g + rec.user_accel_g, rtol=0, atol=1e-15
    )
    np.testing.assert_allclose(np.linalg.norm(rec.gravity_g, axis=1), 1.0, atol=1e-5)


def test_upright_portrait_at_rest_reads_minus_y():
    level = WalkStyle(pitch=0.0, look_pitch=0.0, look_yaw=0.0)
    m = make_motion("room-loop", 10.0, seed=0, stationary=2.0, style=level)
    rec = synthesize_imu(m, 0.0, 1.5, seed=0, noise=False)
    np.testing.assert_allclose(rec.raw_accel_g, np.tile([0.0, -1.0, 0.0], (len(rec), 1)), atol=1e-9)
    np.testing.assert_allclose(rec.user_accel_g, 0.0, atol=1e-9)
    # The default holds the phone pitched 5 deg down: the screen tilts up, z reads < 0.
    rec = synthesize_imu(make_motion("room-loop", 10.0, seed=0), 0.0, 1.0, noise=False)
    assert np.all(rec.raw_accel_g[:, 1] < -0.98) and np.all(rec.raw_accel_g[:, 2] < -0.05)


class _FaceUp:
    """A phone lying face up and still: device axes = world axes."""

    def pose_dev(self, t):
        return np.tile(np.eye(4), (len(t), 1, 1))

    def velocity(self, t, body="dev"):
        return np.zeros((len(t), 3))


def test_face_up_at_rest_reads_minus_z():
    rec = synthesize_imu(_FaceUp(), 0.0, 1.0, noise=False)
    np.testing.assert_allclose(
        rec.raw_accel_g, np.tile([0.0, 0.0, -1.0], (len(rec), 1)), atol=1e-12
    )
    np.testing.assert_allclose(rec.specific_force[:, 2], STANDARD_GRAVITY)


def test_frames_of_a_phone_filming_while_walking(room):
    t = np.linspace(20.0, 110.0, 400)
    Tc, Td = room.pose_cam(t), room.pose_dev(t)
    down, up = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    assert np.all(Tc[:, :3, 0] @ down > 0.9)  # camera x points at the floor
    assert np.all(np.abs(Tc[:, :3, 2] @ up) < 0.45)  # camera z roughly horizontal
    assert np.all(Td[:, :3, 1] @ up > 0.9)  # device y (top edge) up
    np.testing.assert_allclose(Td[:, :3, :3], Tc[:, :3, :3] @ R_CAM_FROM_DEV, atol=1e-12)
    np.testing.assert_allclose(Td, Tc @ room.T_cam_from_dev, atol=1e-12)
    # The camera looks along the walk on the straights (within the look-around).
    moving = room.speed(t) > 0.65
    v = room.velocity(t[moving], "cam")[:, :2]
    fwd = Tc[moving, :2, 2]
    cos = np.sum(v * fwd, 1) / np.linalg.norm(v, axis=1) / np.linalg.norm(fwd, axis=1)
    assert moving.sum() > 20 and np.all(cos > np.cos(25 * DEG))


def test_app_and_raw_samples(clean):
    raw = to_imu_samples(clean, "raw")
    app = to_imu_samples(clean, "app", stamps=clean.t + 0.005)
    assert len(raw) == len(app) == len(clean)
    assert not raw[0].gravity_removed and app[0].gravity_removed
    np.testing.assert_allclose(raw[10].accel, -STANDARD_GRAVITY * clean.raw_accel_g[10])
    np.testing.assert_allclose(app[10].accel, -STANDARD_GRAVITY * clean.user_accel_g[10])
    assert app[10].t == pytest.approx(clean.t[10] + 0.005)


# --- (3) the walk ---------------------------------------------------------------------------
def test_room_loop_walk_statistics(room):
    t = np.arange(0.0, 120.0, 0.01)
    T = room.pose_cam(t)
    speed = room.speed(t)
    assert speed.max() == pytest.approx(0.7, abs=0.01)
    assert np.mean(speed[speed > 0.05]) > 0.45
    z = T[:, 2, 3]
    assert z.mean() == pytest.approx(1.4, abs=0.01) and np.ptp(z) < 0.045
    # Within 1 m of the walls (corners cut inward), per the room's waypoints.
    xy = T[:, :2, 3]
    assert xy.min(0) == pytest.approx([1.0, 1.0], abs=0.02)
    assert xy.max(0) == pytest.approx([5.0, 4.0], abs=0.02)
    # One lap per 60 s: 120 s is two laps.
    starts = [a for a, _ in room.pause_intervals]
    assert np.diff(starts[:5]).sum() == pytest.approx(60.0, abs=1e-6)
    assert room.arc_length(120.0) == pytest.approx(2 * room.path.lap_length, rel=0.1)


@pytest.mark.parametrize(("scenario", "peak"), [("room-loop", 60.0), ("fast-turns", 120.0)])
def test_yaw_rate_peaks_at_every_corner(scenario, peak):
    m = make_motion(scenario, 70.0, seed=7)
    corners = m.corner_intervals
    assert len(corners) >= 4
    for a, b in corners:
        t = np.linspace(a, b, 300)
        assert np.degrees(np.abs(m.angular_velocity_world(t)[:, 2]).max()) >= peak


def test_head_bob_and_sway_on_a_straight_walk():
    m = make_motion("path", 40.0, seed=2, waypoints=[(0.0, 0.0), (25.0, 0.0)])
    t = np.arange(8.0, 28.0, 0.01)
    assert np.all(np.abs(m.speed(t) - 0.7) < 1e-9)
    z = m.pose_cam(t)[:, 2, 3] - 1.4
    spec = np.abs(np.fft.rfft(z, 16 * len(z)))
    freqs = np.fft.rfftfreq(16 * len(z), 0.01)
    k = np.argmax(spec)
    assert 1.85 < freqs[k] < 2.15
    basis = np.stack([np.sin(2 * np.pi * freqs[k] * t), np.cos(2 * np.pi * freqs[k] * t)], 1)
    amp = np.linalg.norm(np.linalg.lstsq(basis, z, rcond=None)[0])
    assert amp == pytest.approx(0.02, rel=0.1)
    y = m.pose_cam(t)[:, 1, 3]
    assert 0.005 < np.ptp(y) / 2 < 0.015  # lateral sway


def test_stationary_start_is_still_and_moving_start_moves():
    m = make_motion("room-loop", 20.0, seed=1, stationary=1.5)
    t = np.linspace(-0.5, 1.5, 200)
    assert np.abs(m.velocity(t)).max() < 1e-9
    assert np.abs(m.angular_velocity_dev(t)).max() < 1e-9
    assert np.abs(m.accel_world(t)).max() < 1e-6
    rec = synthesize_imu(m, 0.0, 1.4, noise=False)
    np.testing.assert_allclose(rec.ideal_gyro, 0.0, atol=1e-12)
    np.testing.assert_allclose(rec.raw_accel_g - rec.raw_accel_g[0], 0.0, atol=1e-12)
    assert m.speed(2.5) > 0.1
    m0 = make_motion("room-loop", 20.0, seed=1, stationary=0.0)
    assert m0.speed(0.0) == pytest.approx(0.7)


def test_room_loop_waypoints():
    w = room_loop_waypoints((6.0, 5.0), (2.0, -1.0))
    np.testing.assert_allclose(w, [(3, 0), (7, 0), (7, 3), (3, 3)])
    assert np.allclose(room_loop_waypoints(clockwise=True)[0], (1.0, 3.0 + 1.0))


# --- (4) smoothness -------------------------------------------------------------------------
@pytest.mark.parametrize("scenario", ["room-loop", "fast-turns"])
def test_acceleration_and_rate_are_continuous(scenario):
    m = make_motion(scenario, 70.0, seed=4)
    dt = 2e-3
    t = np.arange(0.0, 70.0, dt)
    a = m.accel_world(t)
    w = m.angular_velocity_world(t)
    assert np.abs(np.diff(a, axis=0)).max() / dt < 80.0  # jerk, m/s^3 (bob: ~40)
    assert np.abs(np.diff(w, axis=0)).max() / dt < 10.0  # angular acceleration, rad/s^2
    assert np.abs(a).max() < 5.0


# --- (5) noise ------------------------------------------------------------------------------
def test_noise_densities_on_a_stationary_segment():
    m = make_motion("room-loop", 100.0, seed=0, stationary=100.0)
    rec = synthesize_imu(m, 0.0, 90.0, seed=11)
    nm = ImuNoise()
    dt = np.mean(np.diff(rec.knots))
    # First differences remove the (slow) bias: var(diff) = 2 sigma^2 / dt.
    gyro_density = np.std(np.diff(rec.raw_gyro, axis=0)) * np.sqrt(dt / 2.0)
    assert gyro_density == pytest.approx(nm.gyro_noise, rel=0.1)
    acc_density = np.std(np.diff(rec.specific_force, axis=0)) * np.sqrt(dt / 2.0)
    assert acc_density == pytest.approx(nm.accel_noise, rel=0.1)
    walk = np.std(np.diff(rec.gyro_bias, axis=0)) / np.sqrt(dt)
    assert walk == pytest.approx(nm.gyro_bias_walk, rel=0.1)
    b0 = np.linalg.norm(rec.gyro_bias[0])
    assert 0.3 * nm.gyro_bias_max <= b0 <= nm.gyro_bias_max
    assert np.linalg.norm(rec.accel_bias[0]) <= nm.accel_bias_max
    # CoreMotion's rate keeps a residual of the bias (tests/sim/test_coremotion_residual.py).
    np.testing.assert_allclose(
        rec.rotation_rate, rec.raw_gyro - rec.gyro_bias + rec.rotation_rate_residual
    )
    # 100 Hz with timer jitter on the stamps.
    steps = np.diff(rec.t)
    assert steps.mean() == pytest.approx(0.01, rel=1e-3) and 0 < steps.std() < 1e-3


# --- (6) determinism ------------------------------------------------------------------------
def test_deterministic_by_seed():
    t = np.linspace(0.0, 30.0, 50)
    a, b = make_motion("room-loop", 30.0, seed=9), make_motion("room-loop", 30.0, seed=9)
    np.testing.assert_array_equal(a.pose_cam(t), b.pose_cam(t))
    assert not np.allclose(a.pose_cam(t), make_motion("room-loop", 30.0, seed=10).pose_cam(t))
    r1, r2 = synthesize_imu(a, 0, 3, seed=1), synthesize_imu(b, 0, 3, seed=1)
    np.testing.assert_array_equal(r1.raw_gyro, r2.raw_gyro)
    np.testing.assert_array_equal(r1.t, r2.t)
    assert not np.allclose(r1.raw_gyro, synthesize_imu(a, 0, 3, seed=2).raw_gyro)
    # The noise-free record shares the noisy one's stamps.
    np.testing.assert_array_equal(synthesize_imu(a, 0, 3, seed=1, noise=False).t, r1.t)


# --- (7) send-time stamps -------------------------------------------------------------------
def test_send_stamps_are_late_by_the_app_latencies(clean):
    frames = frame_times(0.0, 10.0, 30.0)
    assert len(frames) == 300
    send = video_send_times(frames, seed=3)
    lateness = send - frames
    assert np.all(lateness >= 0.020 - 1e-12) and np.all(lateness <= 0.040 + 1e-12)
    assert lateness.std() > 1e-3 and np.all(np.diff(send) > 0)
    imu_send, idx = imu_send_schedule(clean.t, seed=3)
    late = imu_send - clean.t[idx]
    assert np.all(late >= 0.0) and np.all(late <= 0.0145)
    assert np.all(np.diff(idx) >= 0)
    stamps = app_stamps(frames, clean.t, seed=3)
    assert stamps.mean_offset == pytest.approx(0.030 - 0.0055, abs=0.003)
    np.testing.assert_array_equal(stamps.video_send_t, send)


def test_lever_arm_is_along_camera_x():
    m = make_motion("room-loop", 10.0, seed=0, lever_arm=0.02)
    np.testing.assert_allclose(m.T_cam_from_dev, make_pose(R_CAM_FROM_DEV, [0.02, 0, 0]))
    t = np.array([3.0, 6.0])
    gap = m.pose_dev(t)[:, :3, 3] - m.pose_cam(t)[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(gap, axis=1), 0.02)
