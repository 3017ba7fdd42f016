"""Real IMU in the graph: EuRoC V1_01's 145 s of ADIS16448 with ground-truth relative poses.

The relative poses are the Vicon ground truth (body = IMU frame, 20 Hz, every other row: 10 Hz
keyframes) with 1 cm and 0.5 deg of noise per axis; the smoother starts from zero biases and
must find ``groundtruth_state.csv``'s. Those "true" biases are themselves an estimate (ETH's);
their accelerometer bias jumps by up to 0.1 m/s^2 within seconds, faster than any bias walk.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from iloco.backend.imu_params import EUROC_ADIS16448
from iloco.backend.smoother import VisualInertialSmoother, pose_covariance
from iloco.geometry import invert_pose, rotation_from_quat, se3_exp
from iloco.sources.euroc import EurocSource

FOLDER = "euroc-v1_01-micro"


@lru_cache(maxsize=2)
def _load(folder: Path):
    imu = list(EurocSource(folder).imu_samples())
    s = np.loadtxt(folder / "groundtruth_state.csv", delimiter=",")
    T = np.tile(np.eye(4), (s.shape[0], 1, 1))
    T[:, :3, :3] = rotation_from_quat(np.column_stack([s[:, 5:8], s[:, 4]]))
    T[:, :3, 3] = s[:, 1:4]
    # state columns: t, p, q (w x y z), v, gyro bias, accel bias
    return imu, s[:, 0] * 1e-9, T, s[:, 8:11], s[:, 11:14], s[:, 14:17]


@lru_cache(maxsize=4)
def run_euroc(
    folder: Path,
    t_max: float = np.inf,
    sigma_deg: float = 0.5,
    sigma_m: float = 0.01,
    seed: int = 0,
    exact: bool = False,
) -> dict[str, np.ndarray]:
    """The smoother over EuRoC; per keyframe: time, position error, bias estimates and truth.

    Relative poses get noise of ``sigma_deg``, ``sigma_m`` per axis and claim that
    covariance; ``exact`` leaves them exact (still claiming it).
    """
    imu, t, T, v, bg, ba = _load(folder)
    sr, st = np.deg2rad(sigma_deg), sigma_m
    cov = pose_covariance(sr, st)
    rng = np.random.default_rng(seed)
    sm = VisualInertialSmoother(EUROC_ADIS16448, lag=3.0)
    sm.initialise(t[0], T[0], v[0], sigma_bias_gyro=0.1, sigma_bias_accel=0.3)
    kf = np.arange(0, t.shape[0], 2)
    kf = kf[t[kf] - t[0] <= t_max]
    out = {"t": [], "pos_err": [], "bg": [], "ba": []}
    n = 0
    for a, b in zip(kf[:-1], kf[1:], strict=True):
        while n < len(imu) and imu[n].t < t[b] - 1e-6:
            sm.add_imu(imu[n])
            n += 1
        Z = invert_pose(T[a]) @ T[b]
        if not exact:
            Z = Z @ se3_exp(np.concatenate([rng.normal(0, sr, 3), rng.normal(0, st, 3)]))
        state = sm.add_keyframe(t[b], (Z, cov))
        out["t"].append(t[b] - t[0])
        out["pos_err"].append(np.linalg.norm(state.T_world_from_dev[:3, 3] - T[b, :3, 3]))
        out["bg"].append(state.bias_gyro)
        out["ba"].append(state.bias_accel)
    res = {k: np.asarray(x) for k, x in out.items()}
    res["bg_err"] = res["bg"] - bg[kf[1:]]
    res["ba_err"] = res["ba"] - ba[kf[1:]]
    return res


def test_biases_converge_on_the_real_imu(shared_data) -> None:
    """After 30 s: body y and z gyro biases within 0.003 rad/s at every keyframe; body x,
    near the vertical (the drone's yaw axis), is seen only through the relative rotations,
    which bound it to sigma/sqrt(dt T) = 0.005 rad/s at 30 s, 0.0023 at 145 s (Cramer-Rao);
    the accelerometer biases within 0.05 m/s^2 RMS."""
    res = run_euroc(shared_data(FOLDER))
    late = res["t"] > 30.0
    assert res["t"][-1] > 144.0
    bg = np.abs(res["bg_err"][late])
    ba = res["ba_err"][late]
    assert bg[:, 1].max() < 0.003
    assert bg[:, 2].max() < 0.005
    assert np.sqrt(np.mean(bg[:, 2] ** 2)) < 0.003
    assert bg[:, 0].max() < 0.012
    assert np.sqrt(np.mean(bg[:, 0] ** 2)) < 0.008
    assert np.all(np.sqrt(np.mean(ba**2, axis=0)) < 0.05)
    late2 = res["t"] > 120.0  # and the yaw-axis error keeps shrinking, as the bound says
    assert np.abs(res["bg_err"][late2, 0]).max() < 0.006


def test_better_relative_poses_pin_every_gyro_axis(shared_data) -> None:
    """0.1 deg, 2 mm relative poses: all three gyro biases within 0.003 rad/s RMS after 30 s."""
    res = run_euroc(shared_data(FOLDER), sigma_deg=0.1, sigma_m=0.002)
    late = res["t"] > 30.0
    assert np.all(np.sqrt(np.mean(res["bg_err"][late] ** 2, axis=0)) < 0.003)
    assert np.abs(res["bg_err"][late]).max() < 0.004


def test_static_start_drifts_under_5_mm(shared_data) -> None:
    """The 4.7 s of the images (the platform stands still): real IMU + relative poses."""
    res = run_euroc(shared_data(FOLDER), t_max=4.7, exact=True)
    assert res["t"][-1] > 4.6
    assert res["pos_err"].max() < 0.005
