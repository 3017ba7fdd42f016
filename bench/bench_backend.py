"""Back-end figures: flat per-keyframe cost over a long run, and EuRoC's biases.

1. A long simulated walk (10 min by default): noisy phone IMU at 100 Hz and ground-truth
   relative poses with 1 cm, 0.5 deg of noise at 10 Hz keyframes go through the fixed-lag
   smoother, whose relative estimates build the global pose graph (one iSAM2 update per
   keyframe). Per-minute median and p90 update times, resident memory and factor counts show
   that the smoother's cost stays flat (last minute's median within 1.5x of the first's).
2. EuRoC V1_01 (145 s of real ADIS16448 IMU, Vicon relative poses with the same noise): bias
   errors against ``groundtruth_state.csv`` after 30 s, and the drift of the 4.7 s static
   start. Skipped when ``../shared/data`` is absent.

Prints tables and writes ``bench/results/backend.json``.

    python bench/bench_backend.py                 # 600 s
    python bench/bench_backend.py --duration 120
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from iloco.backend.imu_params import EUROC_ADIS16448, SIM_PHONE
from iloco.backend.pose_graph import PoseGraph
from iloco.backend.smoother import VisualInertialSmoother, pose_covariance
from iloco.geometry import invert_pose, rotation_from_quat, se3_exp
from iloco.sim.imu import synthesize_imu, to_imu_samples
from iloco.sim.motion import make_motion

SIGMA_ROT = np.deg2rad(0.5)
SIGMA_POS = 0.01


def _rss_mb() -> float:
    """Resident memory now (Linux /proc), MB: GTSAM's C++ heap included."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def long_run(duration: float, seed: int) -> dict:
    """The smoother and the pose graph over a long simulated walk; per-minute timings."""
    motion = make_motion("room-loop", duration=duration, seed=seed)
    rec = synthesize_imu(motion, 0.0, duration, rate=100.0, seed=seed, noise=True)
    knots = rec.knots
    T_wd = np.tile(np.eye(4), (knots.shape[0], 1, 1))
    T_wd[:, :3, :3], T_wd[:, :3, 3] = rec.R_world_from_dev, rec.p_world_dev
    T_dc = invert_pose(motion.T_cam_from_dev)
    T_wc = T_wd @ T_dc
    samples = to_imu_samples(rec, "raw")
    sm = VisualInertialSmoother(SIM_PHONE, T_dev_from_cam=T_dc, lag=3.0)
    graph = PoseGraph()
    rng = np.random.default_rng(seed)
    cov = pose_covariance(SIGMA_ROT, SIGMA_POS)
    state = sm.initialise(knots[0], T_wd[0], rec.v_world_dev[0])
    graph.add_keyframe(state.index, state.t, state.T_world_from_dev)
    kf = np.arange(0, len(rec) + 1, 10)
    t_kf, smoother_s, graph_s, rss, factors, pos_err = [], [], [], [], [], []
    n = 0
    for a, b in zip(kf[:-1], kf[1:], strict=True):
        while n < len(samples) and samples[n].t < knots[b] - 1e-9:
            sm.add_imu(samples[n])
            n += 1
        Z = invert_pose(T_wc[a]) @ T_wc[b]
        Z = Z @ se3_exp(np.concatenate([rng.normal(0, SIGMA_ROT, 3), rng.normal(0, SIGMA_POS, 3)]))
        t0 = time.perf_counter()
        state = sm.add_keyframe(knots[b], (Z, cov))
        t1 = time.perf_counter()
        T_ij, cov_ij = sm.relative(state.index - 1, state.index)
        graph.add_keyframe(state.index, state.t, state.T_world_from_dev)
        graph.add_odometry(state.index - 1, state.index, T_ij, cov_ij)
        graph.optimise(iterations=1)
        t2 = time.perf_counter()
        t_kf.append(knots[b])
        smoother_s.append(t1 - t0)
        graph_s.append(t2 - t1)
        pos_err.append(float(np.linalg.norm(state.T_world_from_dev[:3, 3] - T_wd[b, :3, 3])))
        if len(t_kf) % 100 == 0:
            rss.append(_rss_mb())
            factors.append(sm.num_factors())
    t_kf, smoother_s, graph_s = np.array(t_kf), np.array(smoother_s), np.array(graph_s)
    minutes = []
    for m in range(int(np.ceil(duration / 60.0))):
        sel = (t_kf >= 60.0 * m) & (t_kf < 60.0 * (m + 1))
        if sel.sum() < 10:
            continue
        minutes.append(
            {
                "minute": m + 1,
                "smoother_median_ms": 1e3 * float(np.median(smoother_s[sel])),
                "smoother_p90_ms": 1e3 * float(np.percentile(smoother_s[sel], 90)),
                "graph_median_ms": 1e3 * float(np.median(graph_s[sel])),
                "graph_p90_ms": 1e3 * float(np.percentile(graph_s[sel], 90)),
            }
        )
    traj = graph.trajectory()
    graph_err = np.linalg.norm(traj.positions - T_wd[kf][:, :3, 3], axis=1)
    return {
        "duration_s": duration,
        "keyframes": int(len(t_kf) + 1),
        "minutes": minutes,
        "last_over_first_median": minutes[-1]["smoother_median_ms"]
        / minutes[0]["smoother_median_ms"],
        "rss_mb_first": rss[0] if rss else None,
        "rss_mb_last": rss[-1] if rss else None,
        "smoother_factors_min": int(min(factors)) if factors else None,
        "smoother_factors_max": int(max(factors)) if factors else None,
        "smoother_window_keyframes": len(sm.window()),
        "pose_graph_keyframes": len(graph),
        "causal_position_error_final_m": pos_err[-1],
        "pose_graph_position_error_final_m": float(graph_err[-1]),
        "path_length_m": float(np.linalg.norm(np.diff(T_wd[kf][:, :3, 3], axis=0), axis=1).sum()),
    }


def euroc(folder: Path, t_max: float, sigma_deg: float, sigma_m: float, exact: bool) -> dict:
    """Bias and position errors of the smoother on EuRoC with noisy Vicon relative poses."""
    from iloco.sources.euroc import EurocSource

    imu = list(EurocSource(folder).imu_samples())
    s = np.loadtxt(folder / "groundtruth_state.csv", delimiter=",")
    t = s[:, 0] * 1e-9
    T = np.tile(np.eye(4), (s.shape[0], 1, 1))
    T[:, :3, :3] = rotation_from_quat(np.column_stack([s[:, 5:8], s[:, 4]]))
    T[:, :3, 3] = s[:, 1:4]
    sr, st = np.deg2rad(sigma_deg), sigma_m
    rng = np.random.default_rng(0)
    sm = VisualInertialSmoother(EUROC_ADIS16448, lag=3.0)
    sm.initialise(t[0], T[0], s[0, 8:11], sigma_bias_gyro=0.1, sigma_bias_accel=0.3)
    kf = np.arange(0, t.shape[0], 2)
    kf = kf[t[kf] - t[0] <= t_max]
    rows, n, times = [], 0, []
    for a, b in zip(kf[:-1], kf[1:], strict=True):
        while n < len(imu) and imu[n].t < t[b] - 1e-6:
            sm.add_imu(imu[n])
            n += 1
        Z = invert_pose(T[a]) @ T[b]
        if not exact:
            Z = Z @ se3_exp(np.concatenate([rng.normal(0, sr, 3), rng.normal(0, st, 3)]))
        t0 = time.perf_counter()
        k = sm.add_keyframe(t[b], (Z, pose_covariance(sr, st)))
        times.append(time.perf_counter() - t0)
        rows.append(
            [
                t[b] - t[0],
                np.linalg.norm(k.T_world_from_dev[:3, 3] - T[b, :3, 3]),
                *(k.bias_gyro - s[b, 11:14]),
                *(k.bias_accel - s[b, 14:17]),
            ]
        )
    r = np.array(rows)
    late = r[:, 0] > 30.0
    out = {
        "relative_noise": {"deg": sigma_deg, "m": sigma_m, "exact": exact},
        "seconds": float(r[-1, 0]),
        "position_error_max_m": float(r[:, 1].max()),
        "update_median_ms": 1e3 * float(np.median(times)),
    }
    if late.any():
        e = r[late]
        out["gyro_bias_err_max_after_30s"] = np.abs(e[:, 2:5]).max(0).tolist()
        out["gyro_bias_err_rms_after_30s"] = np.sqrt((e[:, 2:5] ** 2).mean(0)).tolist()
        out["accel_bias_err_max_after_30s"] = np.abs(e[:, 5:8]).max(0).tolist()
        out["accel_bias_err_rms_after_30s"] = np.sqrt((e[:, 5:8] ** 2).mean(0)).tolist()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    console = Console()

    result = {"long_run": long_run(args.duration, args.seed)}
    lr = result["long_run"]
    table = Table(title=f"Per-keyframe update, {args.duration:.0f} s simulated walk (10 Hz)")
    for col in ("minute", "smoother median ms", "p90", "pose graph median ms", "p90"):
        table.add_column(col, justify="right")
    for m in lr["minutes"]:
        table.add_row(
            str(m["minute"]),
            f"{m['smoother_median_ms']:.2f}",
            f"{m['smoother_p90_ms']:.2f}",
            f"{m['graph_median_ms']:.2f}",
            f"{m['graph_p90_ms']:.2f}",
        )
    console.print(table)
    console.print(
        f"last/first minute median: {lr['last_over_first_median']:.2f}x; RSS "
        f"{lr['rss_mb_first']:.0f} -> {lr['rss_mb_last']:.0f} MB; smoother factors "
        f"{lr['smoother_factors_min']}-{lr['smoother_factors_max']}, window "
        f"{lr['smoother_window_keyframes']} keyframes; pose graph {lr['pose_graph_keyframes']}"
    )

    root = Path(__file__).resolve().parents[1]
    data = Path(os.environ.get("ILOCO_SHARED_DATA", root.parent / "shared" / "data"))
    folder = data / "euroc-v1_01-micro"
    if folder.is_dir():
        runs = {
            "full_1cm_0.5deg": euroc(folder, np.inf, 0.5, 0.01, False),
            "full_2mm_0.1deg": euroc(folder, np.inf, 0.1, 0.002, False),
            "static_exact": euroc(folder, 4.7, 0.5, 0.01, True),
            "static_1cm_0.5deg": euroc(folder, 4.7, 0.5, 0.01, False),
            "static_2mm_0.1deg": euroc(folder, 4.7, 0.1, 0.002, False),
        }
        result["euroc"] = runs
        t2 = Table(title="EuRoC V1_01: errors against groundtruth_state.csv after 30 s")
        for col in ("run", "gyro bias max (x y z) rad/s", "accel bias RMS m/s^2", "pos max m"):
            t2.add_column(col)
        for name, r in runs.items():
            g = r.get("gyro_bias_err_max_after_30s")
            a = r.get("accel_bias_err_rms_after_30s")
            t2.add_row(
                name,
                " ".join(f"{v:.4f}" for v in g) if g else "-",
                " ".join(f"{v:.3f}" for v in a) if a else "-",
                f"{r['position_error_max_m']:.4f}",
            )
        console.print(t2)
    else:
        console.print(f"[yellow]EuRoC skipped: {folder} not found")

    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "backend.json"
    path.write_text(json.dumps(result, indent=2))
    console.print(f"wrote {path}")


if __name__ == "__main__":
    main()
