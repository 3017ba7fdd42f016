"""IMU strapdown odometry: exact on ideal samples, sane on a real phone, robust to bad stamps."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.geometry import R_CAM_FROM_DEV, rotation_angle, so3_exp
from iloco.odometry.base import Odometry, TrackingState
from iloco.odometry.imu import (
    ImuOdometry,
    ImuState,
    gravity_aligned_attitude,
    imu_step,
    integrate,
)
from iloco.sim.imu import integrate_imu, synthesize_imu, to_imu_samples
from iloco.sim.motion import make_motion
from iloco.types import ImuSample


@pytest.fixture(scope="module")
def walk():
    return make_motion("room-loop", duration=12.0, seed=2)


@pytest.fixture(scope="module")
def ideal(walk):
    return synthesize_imu(walk, 0.0, 12.0, seed=2, noise=False)


def _device_track(odo: ImuOdometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times, R_world_from_dev, p) of the odometry's camera trajectory."""
    tr = odo.trajectory()
    return tr.timestamps, tr.rotations @ R_CAM_FROM_DEV, tr.positions


def _truth_start(rec) -> ImuState:
    return ImuState(rec.R_world_from_dev[0], rec.p_world_dev[0], rec.v_world_dev[0])


@pytest.mark.parametrize("kind", ["raw", "app"])
def test_ideal_samples_reproduce_the_ground_truth(ideal, kind):
    """Noise-free samples (interval means, "rotating" scheme) integrate back to the path.

    The simulator's velocities are exact by construction and positions agree to O(dt^2) per
    walk, so the bound is tens of micrometres over 12 s, and 1e-9 rad in attitude.
    """
    odo = ImuOdometry(initial=_truth_start(ideal), gravity_removed=kind == "app")
    assert isinstance(odo, Odometry)
    for s in to_imu_samples(ideal, kind):
        odo.process(s)
    t, R, p = _device_track(odo)
    n = len(t)
    assert n == len(ideal)  # the first sample's time and one estimate per later sample
    np.testing.assert_allclose(t, ideal.t)
    assert np.max(rotation_angle(np.swapaxes(R, 1, 2) @ ideal.R_world_from_dev[:n])) < 1e-9
    assert np.max(np.linalg.norm(p - ideal.p_world_dev[:n], axis=1)) < 1e-4
    np.testing.assert_allclose(odo.state.v, ideal.v_world_dev[n - 1], atol=1e-9)


def test_matches_the_reference_integrator_to_round_off(ideal):
    knots = ideal.knots
    R, p, v = integrate_imu(
        knots,
        ideal.ideal_gyro,
        ideal.ideal_specific_force,
        ideal.R_world_from_dev[0],
        ideal.p_world_dev[0],
        ideal.v_world_dev[0],
    )
    states = integrate(knots, ideal.ideal_gyro, ideal.ideal_specific_force, _truth_start(ideal))
    np.testing.assert_allclose(np.array([s.p for s in states]), p, atol=1e-10)
    np.testing.assert_allclose(np.array([s.v for s in states]), v, atol=1e-10)
    np.testing.assert_allclose(np.array([s.R for s in states]), R, atol=1e-12)


def test_euler_scheme_matches_samples_made_for_it(walk):
    rec = synthesize_imu(walk, 0.0, 4.0, seed=1, noise=False, scheme="euler")
    states = integrate(
        rec.knots, rec.ideal_gyro, rec.ideal_specific_force, _truth_start(rec), scheme="euler"
    )
    np.testing.assert_allclose(np.array([s.v for s in states]), rec.v_world_dev, atol=1e-9)


def test_exact_exponential_for_one_large_step():
    """One 0.5 s step at 2 rad/s: the attitude is the exact exponential, no small-angle error."""
    w = np.array([0.3, -2.0, 0.5])
    s = imu_step(ImuState(np.eye(3), np.zeros(3), np.zeros(3)), w, np.zeros(3), 0.5, np.zeros(3))
    assert rotation_angle(s.R.T @ so3_exp(w * 0.5)) < 1e-14


def test_initialises_from_a_still_start(walk):
    """Raw noisy samples with the simulator's 1.5 s still start: tilt from gravity, gyro bias
    from the mean rate, world z up with the first camera at the origin."""
    rec = synthesize_imu(walk, 0.0, 6.0, seed=4, noise=True)
    odo = ImuOdometry()
    for s in to_imu_samples(rec, "raw"):
        odo.process(s)
    info = odo.trajectory().meta
    assert info["init"] == "still"
    assert "gravity z-up" in info["world_frame"]
    np.testing.assert_allclose(info["gyro_bias"], rec.gyro_bias[0], atol=2e-3)
    t, R, p = _device_track(odo)
    # Tilt: the device's "up" seen in the body frame agrees with the truth (heading is free).
    up_est = R[0].T @ [0.0, 0.0, 1.0]
    up_true = rec.R_world_from_dev[0].T @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(np.clip(up_est @ up_true, -1, 1))) < 1.0
    np.testing.assert_allclose(p[0], 0.0, atol=1e-12)
    # Still for the first 1.5 s: it stays put to a few millimetres.
    still = t - t[0] < 1.4
    assert np.max(np.linalg.norm(p[still], axis=1)) < 0.01
    assert odo.estimates[0].state == TrackingState.INITIALISING


def test_a_corrected_rate_keeps_its_bias_prior(walk):
    """The app's rotationRate is already bias-corrected (the simulator's exactly): a still
    start's mean of it is white noise, and taken as the bias it turns the heading at that
    rate. Weighed against the device's prior (1e-5 rad/s) it stays near zero; with no prior
    (None) the mean is the bias, as before."""
    from iloco.backend.imu_params import SIM_PHONE
    from iloco.odometry.imu import ImuOdometryConfig

    rec = synthesize_imu(walk, 0.0, 6.0, seed=4, noise=True)
    samples = to_imu_samples(rec, "app")
    biases = {}
    for prior in (None, SIM_PHONE.corrected_gyro_bias_sigma):
        odo = ImuOdometry(ImuOdometryConfig(corrected_gyro_bias_sigma=prior))
        for s in samples:
            odo.process(s)
        assert odo.trajectory().meta["init"] == "still"
        biases[prior] = np.asarray(odo.init_info["gyro_bias"])
    n = odo.init_info["init_samples"]
    mean = np.mean([s.gyro for s in samples[:n]], axis=0)
    assert np.linalg.norm(mean) > 1e-4  # the white noise's mean: ~3e-4 rad/s per axis
    np.testing.assert_allclose(biases[None], mean, rtol=0.05)
    assert np.linalg.norm(biases[SIM_PHONE.corrected_gyro_bias_sigma]) < 1e-5


def test_gravity_aligned_attitude_points_the_camera_along_x():
    R_true = so3_exp([0.2, -0.1, 0.7])
    f = -R_true.T @ [0.0, 0.0, -9.80665]
    R = gravity_aligned_attitude(f)
    np.testing.assert_allclose(R @ f / np.linalg.norm(f), [0.0, 0.0, 1.0], atol=1e-12)
    optical_axis = R @ R_CAM_FROM_DEV.T @ [0.0, 0.0, 1.0]
    assert abs(optical_axis[1]) < 1e-12 and optical_axis[0] > 0


def test_gravity_removed_world_is_the_first_camera(ideal):
    odo = ImuOdometry()
    for s in to_imu_samples(ideal, "app")[:300]:
        odo.process(s)
    tr = odo.trajectory()
    np.testing.assert_allclose(tr.poses[0], np.eye(4), atol=1e-12)
    assert tr.meta["gravity_removed"] is True
    assert "first camera" in tr.meta["world_frame"]
    assert "first camera" in odo.estimates[-1].info["world_frame"]


def test_bad_stamps_are_dropped_counted_and_survived(ideal):
    samples = to_imu_samples(ideal, "raw")[:600]
    stream = list(samples)
    stream.insert(100, samples[99])  # a repeat (same stamp)
    stream.insert(200, samples[150])  # late, out of order
    del stream[300:303]  # three lost samples: a gap of four intervals
    stream.insert(400, ImuSample(samples[400].t, [np.nan] * 3, [0.0] * 3))
    odo = ImuOdometry(initial=_truth_start(ideal), gravity_removed=False)
    for s in stream:
        odo.process(s)
    c = odo.counts
    assert (c["duplicates"], c["out_of_order"], c["gaps"]) == (1, 1, 1)
    assert c["ignored_events"] == 1
    assert odo.estimates[-1].t == samples[-1].t
    gap = [e for e in odo.estimates if "gap_s" in e.info]
    assert len(gap) == 1 and 0.035 < gap[0].info["gap_s"] < 0.045
    # The held sample bridges 40 ms: a velocity error of a few cm/s, so after 3 more seconds
    # the position is off by centimetres and the attitude by far less than a degree.
    k = len(samples) - 1
    assert np.linalg.norm(odo.state.p - ideal.p_world_dev[k]) < 0.2
    assert np.degrees(rotation_angle(odo.state.R.T @ ideal.R_world_from_dev[k])) < 0.5


def test_stream_break_holds_the_pose(ideal):
    samples = to_imu_samples(ideal, "raw")[:300]
    odo = ImuOdometry(initial=_truth_start(ideal), gravity_removed=False)
    for s in samples[:150]:
        odo.process(s)
    late = samples[150]
    est = odo.process(ImuSample(late.t + 2.0, late.gyro, late.accel))
    assert est.state == TrackingState.LOST and odo.counts["stream_breaks"] == 1


@pytest.mark.parametrize("imu", ["raw", "fused"])
def test_real_phone_first_seconds_are_sane(shared_data, imu):
    """iphone-arkit-imu-44s: the strapdown runs on the whole recording; over its first
    seconds (aligned on the first 2 s, as the drift table does) it stays near ARKit."""
    from iloco.eval.drift import error_over_time
    from iloco.sources.registry import open_source

    src = open_source(shared_data("iphone-arkit-imu-44s"), imu=imu)
    odo = ImuOdometry()
    for s in src.imu_samples():
        odo.process(s)
    tr = odo.trajectory()
    assert tr.duration > 41.0 and odo.counts["used"] > 4000
    if imu == "raw":
        assert 9.6 < tr.meta["gravity_norm"] < 10.0
    run = error_over_time(src.reference(), tr, align_seconds=2.0, up=(0.0, 1.0, 0.0))
    first = run.elapsed <= 2.0
    assert np.max(run.translation[first]) < 0.3
    assert np.max(np.abs(run.yaw_deg[run.elapsed <= 10.0])) < 3.0


def test_real_corrected_rate_keeps_heading_within_a_degree(shared_data):
    """What the iLoco app streams (CoreMotion's bias-corrected rotationRate and
    userAcceleration, ios_logger's MotARH.txt), integrated alone: its heading stays within
    1 deg of ARKit's at 10, 20, 30 and 40 s (measured 0.12 / 0.39 / 0.38 / 0.76 deg), far less
    than its position (metres after 10 s). This is why an IMU alone is not the worst in yaw
    against a VO whose video is stamped at send time (1 deg at 10 s in a turn: see
    ``bench/bench_fusion_seeds.py``'s ``vo@capture``)."""
    from iloco.eval.drift import error_over_time, errors_at_times
    from iloco.sources.registry import open_source

    src = open_source(shared_data("iphone-arkit-imu-44s"), imu="fused")
    odo = ImuOdometry()
    for s in src.imu_samples():
        odo.process(s)
    run = error_over_time(src.reference(), odo.trajectory(), up=(0.0, 1.0, 0.0))
    cells = errors_at_times(run, (10.0, 20.0, 30.0, 40.0))
    assert all(c is not None for c in cells)
    translation, yaw = np.array(cells).T
    assert np.all(yaw < 1.0), yaw
    assert translation[0] > 0.5, translation  # the position, by contrast, is metres off
