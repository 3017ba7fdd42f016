"""Visual-inertial fusion (``iloco run --mode fused``) against vision alone.

1. The simulator's room-loop with the iLoco app's stamps (video late by ~30 ms, userAcceleration
   without gravity): the Slam object's final (pose-graph) and online trajectories against the
   same run's VO front end alone, and the estimated camera-IMU time offset (at the start
   and the final one the outputs carry) against the truth; real-time factor and the back
   end's share of the time (everything in Slam but the front end).
2. ``iphone-stray-16s`` (real LiDAR depth and iPhone IMU, moving start, no colour): fused
   (ICP + IMU) against ICP alone, both against ARKit. Skipped when the shared data is absent.

Reading and frame preparation run on worker threads ahead of the tracker, as in ``iloco run``
(:func:`iloco.pipeline.prefetched`); the CPU time of each thread is reported beside the wall
time (a shared machine's load shows in the wall time, much less in the CPU time).

Prints a table and writes ``bench/results/fused.json``.

    python bench/bench_fused.py                  # 60 s of simulation
    python bench/bench_fused.py --duration 20
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from iloco.eval import evaluate
from iloco.pipeline import PrefetchStats, prefetched
from iloco.slam import Slam
from iloco.sources.registry import open_source

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _ate(ref, traj) -> float:
    return float(evaluate(ref, traj).as_dict()["ate"]["rmse"])


def _back_end_share(slam: Slam) -> dict:
    """Per frame: the front end's and the back end's (everything else in Slam) time, and
    the back end's share of the total, from :meth:`Slam.timings`."""
    stages = slam.timings()["stages_ms"]
    front, back = stages["front_end_ms"], stages.get("back_end_ms", {"mean": 0.0, "median": 0.0})
    imu = stages.get("imu_estimate_ms", {"mean": 0.0, "count": 0})
    total = front["mean"] * front["count"] + back["mean"] * back.get("count", 0)
    total += imu["mean"] * imu["count"]
    return {
        "front_end_ms_per_frame": front["mean"],
        "back_end_ms_per_frame": back["mean"],
        "back_end_median_ms": back["median"],
        "imu_estimate_median_ms": imu.get("median"),
        "back_end_share": (total - front["mean"] * front["count"]) / total if total else None,
    }


def run(source, prefetch: bool = True) -> tuple[Slam, float, dict]:
    """The whole source through Slam as ``iloco run`` does it (reading and frame preparation
    on worker threads ahead of the tracker unless ``prefetch`` is off); wall time and CPU."""
    slam = Slam(metadata=source.metadata)
    stats = PrefetchStats()
    start, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
    events = source.events()
    if prefetch:
        events = prefetched(events, slam.prepare, stats=stats, separate_reader=True)
    for event in events:
        slam.process(event)
    slam.finish()
    wall = time.perf_counter() - start
    cpu = {
        "cpu_s": time.process_time() - cpu0,
        "main_thread_cpu_s": time.thread_time() - main0,
        "prepare_thread_cpu_s": stats.worker_cpu_s,
        "read_thread_cpu_s": stats.reader_cpu_s,
        "load_1min": os.getloadavg()[0],
    }
    return slam, wall, cpu


def simulated(duration: float) -> dict:
    src = open_source("sim:room-loop", duration=duration, timing="app")
    slam, wall, cpu = run(src)
    ref = src.reference()
    vo = slam.front_end.trajectory()
    truth = src.metadata["camera_imu_offset_s"]
    out = {
        "session": f"sim:room-loop {duration:g} s, app stamps",
        "ate_front_end_m": _ate(ref, vo),
        "ate_fused_final_m": _ate(ref, slam.final_trajectory()),
        "ate_fused_online_m": _ate(ref, slam.online_trajectory()),
        "time_offset_true_s": truth,
        "time_offset_start_s": slam.offset_start_s,
        "time_offset_applied_s": slam.offset_s,
        "time_offset_refined_s": slam.time_offset_refined.offset_s,
        "wall_s": wall,
        "real_time_factor": duration / wall,
        **cpu,
        **_back_end_share(slam),
        "summary": slam.summary(),
        "stages_ms": slam.timings()["stages_ms"],
    }
    out["ratio_final_to_front_end"] = out["ate_fused_final_m"] / out["ate_front_end_m"]
    return out


def stray() -> dict | None:
    folder = SHARED / "iphone-stray-16s"
    if not folder.exists():
        return None
    src = open_source(folder)
    slam, wall, cpu = run(src)
    ref = src.reference()
    icp = slam.front_end.trajectory()
    out = {
        "session": "iphone-stray-16s (ICP + IMU), vs ARKit",
        "ate_front_end_m": _ate(ref, icp),
        "ate_fused_final_m": _ate(ref, slam.final_trajectory()),
        "ate_fused_online_m": _ate(ref, slam.online_trajectory()),
        "time_offset_start_s": slam.offset_start_s,
        "time_offset_applied_s": slam.offset_s,
        "time_offset_refined_s": slam.time_offset_refined.offset_s,
        "wall_s": wall,
        "real_time_factor": float(ref.timestamps[-1] - ref.timestamps[0]) / wall,
        **cpu,
        **_back_end_share(slam),
        "summary": slam.summary(),
        "stages_ms": slam.timings()["stages_ms"],
    }
    out["ratio_final_to_front_end"] = out["ate_fused_final_m"] / out["ate_front_end_m"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    results = [simulated(args.duration)]
    real = stray()
    if real is not None:
        results.append(real)
    table = Table(title="fused vs front end alone (ATE RMSE, SE(3)-aligned)")
    cols = ("session", "front end", "fused final", "fused online", "ratio", "offset", "speed")
    cols += ("CPU",)
    for col in cols:
        table.add_column(col)
    for r in results:
        offset = (
            f"{1e3 * r['time_offset_start_s']:.1f} -> {1e3 * r['time_offset_applied_s']:.1f} ms"
        )
        if "time_offset_true_s" in r:
            offset += f" (true {1e3 * r['time_offset_true_s']:.1f})"
        table.add_row(
            r["session"],
            f"{100 * r['ate_front_end_m']:.2f} cm",
            f"{100 * r['ate_fused_final_m']:.2f} cm",
            f"{100 * r['ate_fused_online_m']:.2f} cm",
            f"{r['ratio_final_to_front_end']:.2f}x",
            offset,
            f"{r['real_time_factor']:.2f}x real time, back end {100 * r['back_end_share']:.0f} %",
            f"{r['cpu_s']:.1f} s (threads: track {r['main_thread_cpu_s']:.1f}, prepare"
            f" {r['prepare_thread_cpu_s']:.1f}, read {r['read_thread_cpu_s']:.1f}),"
            f" load {r['load_1min']:.1f}",
        )
    Console().print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fused.json").write_text(json.dumps(results, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
