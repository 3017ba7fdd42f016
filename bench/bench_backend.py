"""Back-end figures: flat per-keyframe cost over a long run, and EuRoC's biases.

1. A long simulated walk (10 min by default): noisy phone IMU at 100 Hz and ground-truth
   relative poses with 1 cm, 0.5 deg of noise at 10 Hz keyframes go through the fixed-lag
   smoother, whose relative estimates build the global pose graph (one iSAM2 update per
   keyframe). Per-minute median and p90 update times, resident memory and factor counts show
   that the smoother's cost stays flat (last minute's median within 1.5x of the first's).
2. EuRoC V1_01 (145 s of real ADIS16448 IMU, Vicon relative poses with the same noise, made
   independently per relative pose or per pose, or exact; the datasheet's IMU figures against
   the ones measured in flight): bias errors against ``groundtruth_state.csv`` after 30 s, and
   the drift of the 4.7 s static start. Skipped when ``../shared/data`` is absent.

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

from iloco.backend.imu_params import EUROC_ADIS16448, EUROC_IN_FLIGHT, SIM_PHONE, ImuParams
from iloco.backend.pose_graph import PoseGraph
from iloco.backend.replay import noisy_relative_poses, read_euroc_state, replay, yaw_bias_bound
from iloco.backend.smoother import KeyframeState, VisualInertialSmoother, pose_covariance
from iloco.geometry import invert_pose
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
    state = sm.initialise(knots[0], T_wd[0], rec.v_world_dev[0])
    graph.add_keyframe(state.index, state.t, state.T_world_from_dev)
    kf = np.arange(0, len(rec) + 1, 10)
    relatives = noisy_relative_poses(T_wc[kf], SIGMA_ROT, SIGMA_POS, "relative", seed)
    graph_s, rss, factors, pos_err = [], [], [], []

    def to_graph(state: KeyframeState) -> None:
        t1 = time.perf_counter()
        T_ij, cov_ij = sm.relative(state.index - 1, state.index)
        graph.add_keyframe(state.index, state.t, state.T_world_from_dev)
        graph.add_odometry(state.index - 1, state.index, T_ij, cov_ij)
        graph.optimise(iterations=1)
        graph_s.append(time.perf_counter() - t1)
        truth = T_wd[kf[state.index], :3, 3]
        pos_err.append(float(np.linalg.norm(state.T_world_from_dev[:3, 3] - truth)))
        if len(graph_s) % 100 == 0:
            rss.append(_rss_mb())
            factors.append(sm.num_factors())

    run = replay(
        sm, samples, knots[kf], list(relatives), pose_covariance(SIGMA_ROT, SIGMA_POS), to_graph
    )
    t_kf, smoother_s = knots[kf[1:]], run.update_s
    graph_s = np.array(graph_s)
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


def euroc(
    folder: Path,
    t_max: float,
    sigma_deg: float,
    sigma_m: float,
    noise: str,
    params: ImuParams = EUROC_IN_FLIGHT,
) -> dict:
    """Bias and position errors of the smoother on EuRoC with noisy Vicon relative poses."""
    from iloco.sources.euroc import EurocSource

    imu = list(EurocSource(folder).imu_samples())
    gt = read_euroc_state(folder / "groundtruth_state.csv")
    sr, st = np.deg2rad(sigma_deg), sigma_m
    sm = VisualInertialSmoother(params, lag=3.0)
    sm.initialise(
        gt.t[0], gt.T_world_from_body[0], gt.v_world[0], sigma_bias_gyro=0.1, sigma_bias_accel=0.3
    )
    kf = np.arange(0, gt.t.shape[0], 2)
    kf = kf[gt.t[kf] - gt.t[0] <= t_max]
    Z = noisy_relative_poses(gt.T_world_from_body[kf], sr, st, noise, seed=0)
    cov = pose_covariance(sr, st) * (2.0 if noise == "absolute" else 1.0)
    run = replay(sm, imu, gt.t[kf], list(Z), cov)
    b = kf[1:]
    t = gt.t[b] - gt.t[0]
    pos = np.array([s.T_world_from_dev[:3, 3] for s in run.states]) - gt.T_world_from_body[b, :3, 3]
    bg = np.array([s.bias_gyro for s in run.states]) - gt.bias_gyro[b]
    ba = np.array([s.bias_accel for s in run.states]) - gt.bias_accel[b]
    late = t > 30.0
    out = {
        "imu_params": params.name,
        "relative_noise": {"deg": sigma_deg, "m": sigma_m, "kind": noise},
        "seconds": float(t[-1]),
        "position_error_max_m": float(np.linalg.norm(pos, axis=1).max()),
        "update_median_ms": 1e3 * float(np.median(run.update_s)),
    }
    if late.any():
        out["gyro_bias_err_max_after_30s"] = np.abs(bg[late]).max(0).tolist()
        out["gyro_bias_err_rms_after_30s"] = np.sqrt((bg[late] ** 2).mean(0)).tolist()
        out["gyro_x_bound_at_30s"] = float(yaw_bias_bound(sr, 0.1, 30.0))
        out["accel_bias_err_max_after_30s"] = np.abs(ba[late]).max(0).tolist()
        out["accel_bias_err_rms_after_30s"] = np.sqrt((ba[late] ** 2).mean(0)).tolist()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    console = Console(width=120)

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
            "full_exact_datasheet": euroc(folder, np.inf, 0.5, 0.01, "none", EUROC_ADIS16448),
            "full_exact": euroc(folder, np.inf, 0.5, 0.01, "none"),
            "full_1cm_0.5deg_relative_datasheet": euroc(
                folder, np.inf, 0.5, 0.01, "relative", EUROC_ADIS16448
            ),
            "full_1cm_0.5deg_relative": euroc(folder, np.inf, 0.5, 0.01, "relative"),
            "full_1cm_0.5deg_absolute": euroc(folder, np.inf, 0.5, 0.01, "absolute"),
            "full_2mm_0.1deg_relative": euroc(folder, np.inf, 0.1, 0.002, "relative"),
            "static_exact": euroc(folder, 4.7, 0.5, 0.01, "none"),
            "static_1cm_0.5deg_relative": euroc(folder, 4.7, 0.5, 0.01, "relative"),
            "static_2mm_0.1deg_relative": euroc(folder, 4.7, 0.1, 0.002, "relative"),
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
