"""Acceptance run of the simulator and the session format (the issue's "must show").

Simulates a full-length session, reads it back, and checks it against what was generated:
frame and IMU counts and rates, colour PSNR through H.264, depth and IMU bit-exactness,
ground truth, and that the noise-free IMU integrates back onto the path. Prints a table and
writes ``bench/results/simulate.json``.

    python bench/bench_simulate.py                # 60 s room-loop
    python bench/bench_simulate.py --duration 20 --scenario fast-turns
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from iloco.geometry import rotation_angle
from iloco.recording import SessionReader
from iloco.recording.info import summarise_session
from iloco.sim.imu import integrate_imu, synthesize_imu
from iloco.sim.session import SimOptions, plan_session, render_frames, write_session
from iloco.types import ImuSample
from iloco.video import psnr


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="room-loop")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    options = SimOptions(scenario=args.scenario, duration=args.duration, seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    console = Console()

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "session.mcap"
        t0 = time.perf_counter()
        write_session(options, path)
        write_s = time.perf_counter() - t0
        summary = summarise_session(path)

        # Compare frame by frame as they stream in: a 60 s session does not fit in memory whole.
        t0 = time.perf_counter()
        reader = SessionReader(path)
        plan = plan_session(options)
        expected = render_frames(plan)
        psnrs, depth_exact, samples, n_read = [], True, [], 0
        for event in reader.events():
            if isinstance(event, ImuSample):
                samples.append(event)
                continue
            want = next(expected)
            n_read += 1
            psnrs.append(psnr(event.colour, want.colour))
            depth_exact &= bool(
                np.array_equal(event.depth, want.depth.astype(np.float32), equal_nan=True)
            )
        read_s = time.perf_counter() - t0
        imu = synthesize_imu(plan.motion, 0.0, options.duration, seed=options.seed)
        imu_exact = len(samples) == len(imu) and all(
            np.array_equal(s.gyro, imu.raw_gyro[k])
            and np.array_equal(s.accel, imu.specific_force[k])
            for k, s in enumerate(samples)
        )
        reference = reader.reference()
        truth_err = float(np.abs(reference.poses - plan.motion.pose_cam(plan.frame_t)).max())

        # The noise-free IMU, integrated exactly, lands back on the path (first 10 s).
        clean = synthesize_imu(
            plan.motion, 0.0, min(10.0, options.duration), seed=options.seed, noise=False
        )
        R, p, _ = integrate_imu(
            clean.knots,
            clean.raw_gyro,
            clean.specific_force,
            clean.R_world_from_dev[0],
            clean.p_world_dev[0],
            clean.v_world_dev[0],
        )
        integration_m = float(np.linalg.norm(p - clean.p_world_dev, axis=1).max())
        integration_deg = float(
            np.degrees(rotation_angle(np.swapaxes(R, 1, 2) @ clean.R_world_from_dev).max())
        )

    n_frames = len(plan.frame_t)
    results = {
        "scenario": options.scenario,
        "duration_s": options.duration,
        "frames": n_read,
        "frames_expected": n_frames,
        "imu_samples": len(samples),
        "imu_expected": len(imu),
        "colour_rate_hz": summary["streams"]["colour (H.264)"]["rate_hz"],
        "imu_rate_hz": summary["streams"]["IMU raw"]["rate_hz"],
        "psnr_min_db": float(np.min(psnrs)),
        "psnr_mean_db": float(np.mean(psnrs)),
        "depth_bit_exact": depth_exact,
        "imu_bit_exact": bool(imu_exact),
        "reference_max_abs_error": truth_err,
        "imu_integration_10s_max_m": integration_m,
        "imu_integration_10s_max_deg": integration_deg,
        "simulate_seconds": write_s,
        "simulate_frames_per_s": n_frames / write_s,
        "read_and_compare_seconds": read_s,
        "size_mb": summary["size_bytes"] / 1e6,
        "size_per_minute_mb": summary["size_per_minute_mb"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    table = Table(
        title=f"simulator: {options.scenario}, {options.duration:g} s, seed {options.seed}"
    )
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key, value in results.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
    out = args.out / "simulate.json"
    out.write_text(json.dumps(results, indent=2) + "\n")
    console.print(f"written {out}")


if __name__ == "__main__":
    main()
