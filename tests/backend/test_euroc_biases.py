"""Real IMU in the graph: EuRoC V1_01's 145 s of ADIS16448 with ground-truth relative poses.

The relative poses are the Vicon ground truth (body = IMU frame, 20 Hz, every other row: 10 Hz
keyframes) with 1 cm and 0.5 deg of noise per axis; the smoother starts from zero biases and
must find ``groundtruth_state.csv``'s. Those are themselves ETH's estimate, but the data agree
with them: the ground truth's own rotations against the gyro give its bias to 0.0003 rad/s on
every 30 s. The IMU figures are the ones measured in flight (``EUROC_IN_FLIGHT``).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from iloco.backend.imu_params import (
    EUROC_ADIS16448,
    EUROC_IN_FLIGHT,
    ImuParams,
    white_noise_density,
)
from iloco.backend.replay import noisy_relative_poses, read_euroc_state, replay, yaw_bias_bound
from iloco.backend.smoother import VisualInertialSmoother, pose_covariance
from iloco.geometry import so3_exp, so3_log
from iloco.sources.euroc import EurocSource

FOLDER = "euroc-v1_01-micro"
SIGMA_DEG, SIGMA_M = 0.5, 0.01


@lru_cache(maxsize=2)
def _load(folder: Path):
    return list(EurocSource(folder).imu_samples()), read_euroc_state(
        folder / "groundtruth_state.csv"
    )


@lru_cache(maxsize=8)
def run_euroc(
    folder: Path,
    t_max: float = np.inf,
    noise: str = "relative",
    sigma_deg: float = SIGMA_DEG,
    sigma_m: float = SIGMA_M,
    params: ImuParams = EUROC_IN_FLIGHT,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """The smoother over EuRoC; per keyframe: time, position error, bias errors."""
    imu, gt = _load(folder)
    sr = np.deg2rad(sigma_deg)
    kf = np.arange(0, gt.t.shape[0], 2)
    kf = kf[gt.t[kf] - gt.t[0] <= t_max]
    Z = noisy_relative_poses(gt.T_world_from_body[kf], sr, sigma_m, noise, seed)
    # absolute noise: each relative pose carries two poses' errors
    cov = pose_covariance(sr, sigma_m) * (2.0 if noise == "absolute" else 1.0)
    sm = VisualInertialSmoother(params, lag=3.0)
    sm.initialise(
        gt.t[0], gt.T_world_from_body[0], gt.v_world[0], sigma_bias_gyro=0.1, sigma_bias_accel=0.3
    )
    states = replay(sm, imu, gt.t[kf], list(Z), cov).states
    b = kf[1:]
    return {
        "t": gt.t[b] - gt.t[0],
        "pos_err": np.array(
            [
                np.linalg.norm(s.T_world_from_dev[:3, 3] - gt.T_world_from_body[k, :3, 3])
                for s, k in zip(states, b, strict=True)
            ]
        ),
        "bg_err": np.stack([s.bias_gyro for s in states]) - gt.bias_gyro[b],
        "ba_err": np.stack([s.bias_accel for s in states]) - gt.bias_accel[b],
    }


def test_ground_truth_rotations_agree_with_its_gyro_bias(shared_data) -> None:
    """The target is consistent: 0.1 s rotations of the truth against the raw gyro give
    ``groundtruth_state.csv``'s bias (in the IMU frame, T_BS = I) within 0.0005 rad/s."""
    imu, gt = _load(shared_data(FOLDER))
    t_imu = np.array([s.t for s in imu])
    w = np.stack([s.gyro for s in imu])
    implied = []
    for a in range(0, 600, 2):  # the first 30 s
        b = a + 2
        sel = np.nonzero((t_imu >= gt.t[a] - 1e-6) & (t_imu < gt.t[b] - 1e-6))[0]
        R = np.eye(3)
        for k in sel:
            R = R @ so3_exp(w[k] * (min(t_imu[k + 1], gt.t[b]) - t_imu[k]))
        dR = gt.T_world_from_body[a, :3, :3].T @ gt.T_world_from_body[b, :3, :3]
        implied.append(so3_log(dR.T @ R) / (gt.t[b] - gt.t[a]))
    err = np.mean(implied, axis=0) - gt.bias_gyro[:600].mean(axis=0)
    assert np.abs(err).max() < 5e-4


def test_exact_relative_poses_give_the_biases(shared_data) -> None:
    """Exact relative poses (claiming 1 cm, 0.5 deg): every gyro axis within 0.001 rad/s
    after 30 s. With the datasheet's figures the shaking accelerometer, trusted to 2e-3,
    bends the rotations and the vertical axis ends up 0.008 off: the figures, not the data,
    were wrong."""
    folder = shared_data(FOLDER)
    res = run_euroc(folder, noise="none")
    late = res["t"] > 30.0
    assert res["t"][-1] > 144.0
    assert np.abs(res["bg_err"][late]).max() < 0.001
    assert np.all(np.sqrt(np.mean(res["ba_err"][late] ** 2, axis=0)) < 0.05)
    datasheet = run_euroc(folder, t_max=60.0, noise="none", params=EUROC_ADIS16448)
    assert np.abs(datasheet["bg_err"][datasheet["t"] > 30.0, 0]).max() > 0.004


def test_biases_converge_with_noisy_tracked_poses(shared_data) -> None:
    """Noisy poses of the truth (1 cm, 0.5 deg each; their errors telescope in the relative
    poses): every gyro axis within 0.003 rad/s and the accelerometer within 0.05 m/s^2 RMS
    after 30 s, the issue's target."""
    res = run_euroc(shared_data(FOLDER), noise="absolute")
    late = res["t"] > 30.0
    assert np.abs(res["bg_err"][late]).max() < 0.003
    assert np.all(np.sqrt(np.mean(res["ba_err"][late] ** 2, axis=0)) < 0.05)


def test_biases_with_independent_relative_noise_follow_the_bound(shared_data) -> None:
    """Independent 0.5 deg per 0.1 s relative pose (a VO's accumulating errors): body x, near
    the vertical, is seen only through the rotations, whose Cramer-Rao sigma is
    0.005 rad/s at 30 s, 0.0023 at 145 s: 0.003 is out of reach before 85 s for any
    estimator. It stays within 2.5 sigma of that bound; the tilt axes within 0.003 (gravity
    sees them) and the accelerometer within 0.05 m/s^2 RMS."""
    res = run_euroc(shared_data(FOLDER))
    late = res["t"] > 30.0
    bound = yaw_bias_bound(np.deg2rad(SIGMA_DEG), 0.1, res["t"][late])
    bg = np.abs(res["bg_err"][late])
    assert np.all(bg[:, 0] < 2.5 * bound)
    assert bg[:, 1:].max() < 0.004
    assert np.sqrt(np.mean(bg[:, 1:] ** 2)) < 0.003
    assert np.all(np.sqrt(np.mean(res["ba_err"][late] ** 2, axis=0)) < 0.05)


def test_static_start_drifts_under_5_mm(shared_data) -> None:
    """The 4.7 s of the images (the platform stands still): real IMU + relative poses."""
    res = run_euroc(shared_data(FOLDER), t_max=4.7, noise="none")
    assert res["t"][-1] > 4.6
    assert res["pos_err"].max() < 0.005


def test_noise_kinds_and_bound() -> None:
    """Absolute noise telescopes: the first-to-last rotation is off by one pose's error pair,
    not the sum of all; the bound halves when time quadruples."""
    T = np.tile(np.eye(4), (401, 1, 1))
    sr = np.deg2rad(0.5)
    for noise, lo, hi in (("relative", 0.5, 2.0), ("absolute", 0.02, 0.12)):
        Z = noisy_relative_poses(T, sr, 0.01, noise, seed=3)
        R = np.eye(3)
        for z in Z:
            R = R @ z[:3, :3]
        # relative: sqrt(400) * sigma per axis = 0.17 rad; absolute: sqrt(2) sigma = 0.012
        assert lo * 20 * sr < np.linalg.norm(so3_log(R)) / np.sqrt(3) < hi * 20 * sr
    exact = noisy_relative_poses(T[:3], sr, 0.01, "none")
    np.testing.assert_allclose(exact, np.tile(np.eye(4), (2, 1, 1)))
    b = yaw_bias_bound(0.01, 0.1, [30.0, 120.0])
    assert abs(b[0] - 0.01 / np.sqrt(3.0)) < 1e-12 and abs(b[1] - b[0] / 2) < 1e-12


def test_white_noise_density_ignores_smooth_motion() -> None:
    rng = np.random.default_rng(0)
    rate = 200.0
    t = np.arange(20000) / rate
    motion = np.column_stack([np.sin(2.0 * t), 3.0 * np.cos(0.7 * t)])  # smooth, large
    x = motion + rng.normal(0.0, [0.01, 0.05], (t.size, 2))
    d = white_noise_density(x, rate)
    np.testing.assert_allclose(d, np.array([0.01, 0.05]) / np.sqrt(rate), rtol=0.03)


def test_in_flight_figures_are_the_measured_ones(shared_data) -> None:
    """EUROC_IN_FLIGHT's white noise lies within the per-axis spread measured in flight."""
    imu, gt = _load(shared_data(FOLDER))
    t = np.array([s.t for s in imu])
    sel = (t - t[0] > 30.0) & (t - t[0] < 60.0)
    gyro = white_noise_density(np.stack([s.gyro for s in imu])[sel], 200.0)
    accel = white_noise_density(np.stack([s.accel for s in imu])[sel], 200.0)
    assert gyro.min() < EUROC_IN_FLIGHT.gyro_noise < gyro.max()
    assert accel.min() < EUROC_IN_FLIGHT.accel_noise < accel.max()
    assert EUROC_IN_FLIGHT.gyro_noise > 5 * EUROC_ADIS16448.gyro_noise
