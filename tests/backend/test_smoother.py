"""The visual-inertial smoother on simulated walks, where the truth is known exactly."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pytest

from iloco.backend.imu_params import EUROC_ADIS16448, SIM_PHONE
from iloco.backend.replay import noisy_relative_poses, replay
from iloco.backend.smoother import VisualInertialSmoother, pose_covariance
from iloco.geometry import invert_pose, rotation_angle, se3_exp
from iloco.sim.imu import ImuNoise, synthesize_imu, to_imu_samples
from iloco.sim.motion import make_motion
from iloco.types import ImuSample

RATE = 100.0
EVERY = 10  # one keyframe every 10 IMU samples: 10 Hz
SIGMA_ROT = np.deg2rad(0.5)
SIGMA_POS = 0.01


@lru_cache(maxsize=4)
def _walk(duration: float, noise: bool, seed: int = 1):
    motion = make_motion("room-loop", duration=duration, seed=seed)
    return motion, synthesize_imu(motion, 0.0, duration, rate=RATE, seed=seed, noise=noise)


@dataclass
class Run:
    t: np.ndarray
    index: np.ndarray  # knot index of each keyframe
    poses: np.ndarray
    velocities: np.ndarray
    bias_gyro: np.ndarray
    bias_accel: np.ndarray
    truth: np.ndarray
    smoother: VisualInertialSmoother


def _run(
    duration: float,
    noise: bool,
    kind: str = "raw",
    rel_noise: bool = False,
    blackout: tuple[float, float] | None = None,
    outlier_at: int | None = None,
    seed: int = 0,
    kernel: str | None = "cauchy",
    exact_poses: bool = False,
    imu_gap: tuple[float, float] | None = None,
    max_imu_gap_s: float = 0.5,
) -> Run:
    """Feed the smoother a simulated walk: IMU, and camera-frame relative poses at 10 Hz.

    ``rel_noise``: relative poses get 1 cm, 0.5 deg noise and that covariance (with
    ``exact_poses`` they are exact but still claim that covariance).
    """
    motion, rec = _walk(duration, noise)
    knots = rec.knots
    T_wd = np.tile(np.eye(4), (knots.shape[0], 1, 1))
    T_wd[:, :3, :3], T_wd[:, :3, 3] = rec.R_world_from_dev, rec.p_world_dev
    T_dev_from_cam = invert_pose(motion.T_cam_from_dev)
    T_wc = T_wd @ T_dev_from_cam
    samples = to_imu_samples(rec, kind)
    if imu_gap is not None:  # the IMU off: no samples at all
        samples = [s for s in samples if not imu_gap[0] < s.t < imu_gap[1]]
    sm = VisualInertialSmoother(
        SIM_PHONE,
        gravity_removed=kind == "app",
        T_dev_from_cam=T_dev_from_cam,
        lag=3.0,
        kernel=kernel,
        max_imu_gap_s=max_imu_gap_s,
    )
    sr, st = (SIGMA_ROT, SIGMA_POS) if rel_noise else (1e-4, 1e-4)
    kf = np.arange(0, len(rec) + 1, EVERY)
    kind_of_noise = "relative" if rel_noise and not exact_poses else "none"
    relatives: list[np.ndarray | None] = list(
        noisy_relative_poses(T_wc[kf], sr, st, kind_of_noise, seed)
    )
    if outlier_at is not None:
        relatives[outlier_at - 1] = relatives[outlier_at - 1] @ se3_exp(
            [0.0, 0.3, 0.0, 0.5, 0.0, -0.3]
        )  # 17 deg and 58 cm off
    if blackout is not None:
        for k in range(len(relatives)):
            if blackout[0] < knots[kf[k + 1]] <= blackout[1]:
                relatives[k] = None
    states = [sm.initialise(knots[0], T_wd[0], rec.v_world_dev[0])]
    states += replay(sm, samples, knots[kf], relatives, pose_covariance(sr, st)).states
    idx = np.minimum(kf, len(rec) - 1)
    return Run(
        t=knots[kf],
        index=kf,
        poses=np.stack([s.T_world_from_dev for s in states]),
        velocities=np.stack([s.v_world for s in states]),
        bias_gyro=np.stack([s.bias_gyro for s in states]) - rec.gyro_bias[idx],
        bias_accel=np.stack([s.bias_accel for s in states]) - rec.accel_bias[idx],
        truth=T_wd[kf],
        smoother=sm,
    )


def _position_error(run: Run) -> np.ndarray:
    return np.linalg.norm(run.poses[:, :3, 3] - run.truth[:, :3, 3], axis=1)


def _rotation_error(run: Run) -> np.ndarray:
    R = np.swapaxes(run.truth[:, :3, :3], 1, 2) @ run.poses[:, :3, :3]
    return rotation_angle(R)


def test_sim_phone_params_are_the_simulators() -> None:
    noise = ImuNoise()
    assert SIM_PHONE.gyro_noise == noise.gyro_noise
    assert SIM_PHONE.gyro_bias_walk == noise.gyro_bias_walk
    assert SIM_PHONE.accel_noise == noise.accel_noise
    assert SIM_PHONE.accel_bias_walk == noise.accel_bias_walk
    assert SIM_PHONE.gyro_noise == pytest.approx(2 * EUROC_ADIS16448.gyro_noise, rel=0.01)


@pytest.mark.parametrize("kind", ["raw", "app"])
def test_noise_free_imu_and_exact_poses_reproduce_the_truth(kind: str) -> None:
    """Raw specific force with real gravity, and userAcceleration with gravity 0, alike."""
    run = _run(20.0, noise=False, kind=kind)
    assert _position_error(run).max() < 1e-3
    assert np.rad2deg(_rotation_error(run).max()) < 0.01
    motion, rec = _walk(20.0, False)
    v_true = rec.v_world_dev[run.index]
    assert np.abs(run.velocities - v_true).max() < 1e-3


def test_predict_follows_the_imu_between_keyframes() -> None:
    motion, rec = _walk(20.0, False)
    samples = to_imu_samples(rec, "raw")
    T_dev_from_cam = invert_pose(motion.T_cam_from_dev)
    sm = VisualInertialSmoother(SIM_PHONE, T_dev_from_cam=T_dev_from_cam)
    knots = rec.knots
    T0 = np.eye(4)
    T0[:3, :3], T0[:3, 3] = rec.R_world_from_dev[0], rec.p_world_dev[0]
    sm.initialise(knots[0], T0, rec.v_world_dev[0])
    worst = 0.0
    for k in range(1, 400):  # no keyframe after the first: 4 s of prediction alone
        sm.add_imu(samples[k - 1])
        if k >= 2:
            T, _ = sm.predict(knots[k - 1])
            worst = max(worst, float(np.linalg.norm(T[:3, 3] - rec.p_world_dev[k - 1])))
    assert worst < 1e-3


def test_noisy_imu_and_poses_biases_converge() -> None:
    """1 cm, 0.5 deg relative poses at 10 Hz: the biases settle within 30 s.

    The gyro bias about the vertical (device y, the phone upright) is seen only through the
    camera's rotations: from N relative rotations of sigma s over T seconds it is known to
    s / sqrt(dt T) = 0.005 rad/s after 30 s. The two tilt axes are seen by gravity as well.
    """
    run = _run(60.0, noise=True, rel_noise=True)
    late = run.t > 30.0
    gyro = np.abs(run.bias_gyro[late])
    accel = np.linalg.norm(run.bias_accel[late], axis=1)
    assert gyro[:, [0, 2]].max() < 0.0015  # tilt axes
    assert gyro[:, 1].max() < 0.01  # vertical axis (2 sigma of the bound above)
    assert accel.max() < 0.1
    assert np.sqrt(np.mean(accel**2)) < 0.05
    initial = np.linalg.norm(run.bias_gyro[0]), np.linalg.norm(run.bias_accel[0])
    assert np.linalg.norm(run.bias_gyro[late], axis=1).mean() < 0.5 * initial[0]
    assert accel.mean() < 0.6 * initial[1]  # the accelerometer bias walks 0.05 m/s^2 a minute


def test_imu_only_blackout_drifts_little() -> None:
    """No relative poses for 1 s (40-41 s): the IMU carries the pose through."""
    run = _run(60.0, noise=True, rel_noise=True, blackout=(40.0, 41.0))
    a = int(np.searchsorted(run.t, 40.0)) - 1
    b = int(np.searchsorted(run.t, 41.0))
    moved_est = run.poses[b, :3, 3] - run.poses[a, :3, 3]
    moved_true = run.truth[b, :3, 3] - run.truth[a, :3, 3]
    drift = float(np.linalg.norm(moved_est - moved_true))
    assert drift < 0.08  # measured 5.6 cm over the second, walking at ~1 m/s


def test_one_grossly_wrong_relative_pose_moves_the_trajectory_little() -> None:
    """A 58 cm, 17 deg wrong relative pose among exact ones (claiming 1 cm, 0.5 deg)."""
    good = _run(20.0, noise=True, rel_noise=True, exact_poses=True)
    bad = _run(20.0, noise=True, rel_noise=True, exact_poses=True, outlier_at=100)
    gaussian = _run(20.0, noise=True, rel_noise=True, exact_poses=True, outlier_at=100, kernel=None)
    moved = np.linalg.norm(bad.poses[:, :3, 3] - good.poses[:, :3, 3], axis=1)
    assert moved.max() < 0.02  # measured 2.5 mm
    bent = np.linalg.norm(gaussian.poses[:, :3, 3] - good.poses[:, :3, 3], axis=1)
    assert bent.max() > 5 * moved.max()  # without the kernel it does bend


def test_window_stays_bounded_and_relative_has_a_covariance() -> None:
    run = _run(20.0, noise=False)
    sm = run.smoother
    window = sm.window()
    assert len(window) <= 32  # 3 s of 10 Hz keyframes, plus the newest
    assert sm.num_keyframes == len(run.t)
    i, j = window[-2], window[-1]
    T_ij, cov = sm.relative(i, j)
    expected = invert_pose(sm.estimate(i).T_world_from_dev) @ sm.estimate(j).T_world_from_dev
    np.testing.assert_allclose(T_ij, expected, atol=1e-9)
    assert cov.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    with pytest.raises(KeyError):
        sm.estimate(0)


def test_reference_keyframe_by_time_and_errors() -> None:
    motion, rec = _walk(20.0, False)
    samples = to_imu_samples(rec, "raw")
    sm = VisualInertialSmoother(SIM_PHONE)
    T0 = np.eye(4)
    T0[:3, :3], T0[:3, 3] = rec.R_world_from_dev[0], rec.p_world_dev[0]
    with pytest.raises(RuntimeError):
        sm.add_keyframe(0.1)
    sm.initialise(rec.knots[0], T0, rec.v_world_dev[0])
    with pytest.raises(ValueError):
        sm.add_imu(to_imu_samples(rec, "app")[0])
    for s in samples[:10]:
        sm.add_imu(s)
        sm.add_imu(s)  # sent twice, as the app does: ignored
    assert sm.duplicates == 10
    sm.add_keyframe(rec.knots[10])
    for s in samples[10:20]:
        sm.add_imu(s)
    with pytest.raises(ValueError):  # older than the IMU integrated since
        sm.add_keyframe(rec.knots[19] - 0.003)
    T_w = np.eye(4)
    T_w[:3, :3], T_w[:3, 3] = rec.R_world_from_dev[20], rec.p_world_dev[20]
    rel = invert_pose(T0) @ T_w  # from keyframe 0, by its time (T_dev_from_cam = I)
    state = sm.add_keyframe(rec.knots[20], (rel, pose_covariance(1e-3, 1e-3)), ref_t=rec.t[0])
    assert np.linalg.norm(state.T_world_from_dev[:3, 3] - T_w[:3, 3]) < 1e-3
    for s in samples[20:25]:
        sm.add_imu(s)
    with pytest.raises(KeyError):
        sm.add_keyframe(rec.knots[24], (rel, pose_covariance(1e-3, 1e-3)), ref_t=123.0)
    with pytest.raises(ValueError):
        sm.add_keyframe(rec.knots[20])


def _chain_with_anchors(with_anchors: bool, late: bool = False) -> float:
    """Keyframes at 10 Hz whose chain measurements each carry the same small error, and
    exact measurements from two keyframes back; the IMU (noisy, weakly trusted) barely
    constrains them. Returns the last keyframe's position error (m)."""
    motion, rec = _walk(6.0, True)
    samples = to_imu_samples(rec, "raw")
    knots = rec.knots
    T_wd = np.tile(np.eye(4), (knots.shape[0], 1, 1))
    T_wd[:, :3, :3], T_wd[:, :3, 3] = rec.R_world_from_dev, rec.p_world_dev
    sm = VisualInertialSmoother(SIM_PHONE.scaled(100.0), lag=3.0)
    sm.initialise(knots[0], T_wd[0], rec.v_world_dev[0])
    kf = np.arange(0, len(rec) + 1, EVERY)
    step_error = se3_exp([0.0, 0.0, 0.002, 0.004, 0.0, 0.0])  # 0.1 deg and 4 mm a step
    cov = pose_covariance(3e-3, 5e-3)
    j = 0
    for k in range(1, len(kf)):
        while j < kf[k]:
            sm.add_imu(samples[j])
            j += 1
        chain = invert_pose(T_wd[kf[k - 1]]) @ T_wd[kf[k]] @ step_error
        more = []
        if with_anchors and k >= 2 and not late:
            more = [(knots[kf[k - 2]], invert_pose(T_wd[kf[k - 2]]) @ T_wd[kf[k]], cov)]
        state = sm.add_keyframe(knots[kf[k]], (chain, cov), ref_t=knots[kf[k - 1]], more=more)
        if with_anchors and late and k >= 4:  # keyframe k-2 from k-4, two keyframes late
            T = invert_pose(T_wd[kf[k - 4]]) @ T_wd[kf[k - 2]]
            assert sm.add_between(k - 4, k - 2, T, cov)
    assert not sm.add_between(0, 1, np.eye(4), cov)  # long out of the window
    return float(np.linalg.norm(state.T_world_from_dev[:3, 3] - T_wd[kf[-1]][:3, 3]))


def test_anchor_measurements_hold_a_biased_chain() -> None:
    """A keyframe measured from an older keyframe as well (the VO's anchors) is no longer a
    bare chain: the chain's error no longer adds up step by step."""
    bare, anchored = _chain_with_anchors(False), _chain_with_anchors(True)
    assert bare > 0.1  # 60 steps of 4 mm, bent by the 0.1 deg ones
    assert anchored < 0.4 * bare, (bare, anchored)


def test_measurements_between_earlier_keyframes_hold_the_chain_too() -> None:
    """The same measurements two keyframes late (``add_between``, as the local map's
    refinements arrive), between keyframes already in the window: they hold it as well."""
    bare, late = _chain_with_anchors(False), _chain_with_anchors(True, late=True)
    assert late < 0.4 * bare, (bare, late)


def _braking_then_gap(max_imu_gap_s: float) -> tuple[VisualInertialSmoother, list]:
    """1 s at 1 m/s decelerating at 0.5 m/s^2 (IMU alone, 10 Hz keyframes), then the IMU
    off for 2 s, then 0.5 s still: a pocketed phone. Gravity-removed samples, 100 Hz."""
    sm = VisualInertialSmoother(SIM_PHONE, gravity_removed=True, max_imu_gap_s=max_imu_gap_s)
    sm.initialise(0.0, np.eye(4), v_world=(1.0, 0.0, 0.0), sigma_velocity=0.01)
    states = []
    for k in range(1, 351):
        t = k / RATE
        if 1.0 < t < 3.0:
            continue
        accel = (-0.5, 0.0, 0.0) if t <= 1.0 else (0.0, 0.0, 0.0)
        sm.add_imu(ImuSample(t, np.zeros(3), np.asarray(accel), gravity_removed=True))
        if k % EVERY == 0 and (t <= 1.0 or t > 3.05):
            states.append(sm.add_keyframe(t))
    return sm, states


def test_an_imu_gap_is_not_integrated_and_says_it_knows_nothing_of_it() -> None:
    """The last sample before the gap is not held over it (held, its braking over 2 s is
    integrated as if measured); across the gap the smoother claims nothing, metres of
    position sigma, so that a pose graph or a loop may place what comes after."""
    sm, states = _braking_then_gap(0.5)
    held, held_states = _braking_then_gap(1e9)
    assert sm.imu_gaps == 1 and held.imu_gaps == 0
    before, after = 10, 15  # the keyframes at 1.0 s (before the gap) and at 3.5 s
    x = [s.T_world_from_dev[0, 3] for s in (states[before - 1], states[after - 1])]
    assert abs(x[1] - x[0]) < 0.05, x  # nothing measured the gap: it stands still
    x_held = [s.T_world_from_dev[0, 3] for s in (held_states[before - 1], held_states[after - 1])]
    assert x_held[1] - x_held[0] < -0.2, x_held  # 2 s more of braking: back it goes
    sigma = np.sqrt(np.diag(sm.relative(before, after)[1])[3:])
    sigma_held = np.sqrt(np.diag(held.relative(before, after)[1])[3:])
    # The gap factor's 10 m, where the held sample's IMU-alone integration claims ~1 m.
    assert sigma.min() > 5.0 and sigma.min() > 5.0 * sigma_held.max(), (sigma, sigma_held)
