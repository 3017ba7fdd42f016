"""The offline fused run, serial against prefetched (reading and frame preparation on a worker
thread ahead of the tracker), side by side: speed (wall and CPU) and accuracy.

Each repetition runs both, alternating which goes first, so that the machine's load (shared
machines) falls on both alike; the load average is printed with every run. Besides the wall
time, the CPU time of each thread is reported: on an otherwise idle two-core machine the
prefetched run takes about the larger of the two (the critical path).

    python bench/bench_pipeline.py                        # sim:room-loop 60 s, app stamps
    python bench/bench_pipeline.py --duration 20 --reps 2
    python bench/bench_pipeline.py --source ../shared/data/iphone-stray-16s

Prints a table and writes ``bench/results/pipeline.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from iloco.eval import evaluate
from iloco.pipeline import PrefetchStats, prefetched
from iloco.slam import Slam
from iloco.sources.registry import open_source


def _open(source: str, duration: float):
    if source.startswith("sim:"):
        return open_source(source, duration=duration, timing="app")
    return open_source(source)


#: How the events reach the tracker: in turn on one thread; read and prepared on a worker
#: thread; read on one worker and prepared on another; read on one and prepared on a pool of
#: two (``iloco run``'s).
MODES = ("serial", "prefetch", "prefetch+reader", "prefetch+reader+2")


def run_once(
    source: str,
    duration: float,
    mode: str,
    limit: float | None = None,
    frames_ahead: int | None = None,
) -> dict:
    """One fused run over the source (its first ``limit`` s when given); times, thread CPU
    and ATE. ``frames_ahead``: the prefetch's queue of frames (None: its default)."""
    prefetch = mode != "serial"
    src = _open(source, duration)
    slam = Slam(metadata=src.metadata)
    stats = PrefetchStats()
    load = os.getloadavg()[0]
    wall0, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
    events = src.events()
    if prefetch:
        ahead = {} if frames_ahead is None else {"frames_ahead": frames_ahead}
        events = prefetched(
            events,
            slam.prepare,
            stats=stats,
            separate_reader=mode.startswith("prefetch+reader"),
            preparers=2 if mode == "prefetch+reader+2" else 1,
            **ahead,
        )
    t0 = None
    for event in events:
        t0 = event.t if t0 is None else t0
        if limit is not None and event.t - t0 > limit:
            break
        slam.process(event)
    slam.finish()
    if prefetch:
        events.close()  # type: ignore[attr-defined]
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    main = time.thread_time() - main0
    ref = src.reference()
    final = slam.final_trajectory()
    span = float(final.timestamps[-1] - final.timestamps[0])
    stages = slam.timings()["stages_ms"]
    out = {
        "cpu_ms_per_frame": cpu_by_stage(slam, mode, main, stats),
        "mode": mode,
        "frames_ahead": frames_ahead,
        "load_1min_before": load,
        "load_1min_after": os.getloadavg()[0],
        "wall_s": wall,
        "cpu_s": cpu,
        "main_thread_cpu_s": main,
        "worker_cpu_s": stats.worker_cpu_s,
        "reader_cpu_s": stats.reader_cpu_s,
        "worker_waited_s": stats.worker_wait_s,
        "tracker_waited_s": stats.consumer_wait_s,
        "real_time_factor": span / wall,
        # On an idle two-core machine: the busier thread sets the pace.
        "critical_path_real_time_factor": span
        / max(main, stats.worker_cpu_s, stats.reader_cpu_s, cpu / 2),
        "front_end_ms_median": stages["front_end_ms"]["median"],
        "back_end_ms_median": stages.get("back_end_ms", {}).get("median"),
        "frames": slam.stats.frames,
        "poses": final.poses,
        "times": final.timestamps,
    }
    if ref is not None:
        out["ate_final_m"] = float(evaluate(ref, final).as_dict()["ate"]["rmse"])
    return out


def cpu_by_stage(slam: Slam, mode: str, main_cpu_s: float, stats: PrefetchStats) -> dict:
    """CPU (ms) per colour frame, by stage and the thread (or process) it runs on."""
    per_frame = slam.timings()["per_frame"]
    n = max(slam.stats.frames, 1)
    tracking = sum(r.get("front_end_cpu_ms", 0.0) for r in per_frame) / n
    back_end = sum(r.get("back_end_cpu_ms", 0.0) for r in per_frame) / n
    worker = slam.summary()["workers"]["pose_graph"]
    out = {}
    if mode.startswith("prefetch+reader"):
        out["reading + decoding (reader thread)"] = 1e3 * stats.reader_cpu_s / n
        out["preparing: ORB, depth look-up (prefetch threads)"] = 1e3 * stats.worker_cpu_s / n
    elif mode == "prefetch":
        out["reading + decoding + preparing (prefetch thread)"] = 1e3 * stats.worker_cpu_s / n
    out["tracking (front end; ORB too when serial)"] = tracking
    out["smoother + graph feed (main thread)"] = back_end
    out["IMU samples, the rest (main thread; reading too when serial)"] = (
        1e3 * main_cpu_s / n - tracking - back_end
    )
    out[f"pose graph ({worker['executor']} worker)"] = 1e3 * worker["compute_s"] / n
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", default="sim:room-loop")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--reps", type=int, default=1)
    parser.add_argument(
        "--switch-interval", type=float, default=None, help="sys.setswitchinterval (s)"
    )
    parser.add_argument(
        "--limit", type=float, default=None, help="only the first LIMIT s (a cached session)"
    )
    parser.add_argument(
        "--modes", default=",".join(MODES), help="comma-separated: " + ", ".join(MODES)
    )
    parser.add_argument(
        "--frames-ahead",
        default="",
        help="comma-separated prefetch queue lengths to compare (default: the prefetch's)",
    )
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    modes = [m for m in args.modes.split(",") if m]
    if any(m not in MODES for m in modes):
        parser.error(f"modes: choose from {', '.join(MODES)}")
    aheads = [int(a) for a in args.frames_ahead.split(",") if a] or [None]
    variants = [(m, a) for m in modes for a in (aheads if m != "serial" else [None])]
    runs = []
    for rep in range(args.reps):
        for mode, ahead in variants if rep % 2 == 0 else variants[::-1]:
            r = run_once(args.source, args.duration, mode, args.limit, ahead)
            r["rep"] = rep
            runs.append(r)
            label = mode if ahead is None else f"{mode} ahead {ahead}"
            print(
                f"rep {rep} {label}: wall {r['wall_s']:.1f} s, cpu {r['cpu_s']:.1f} s"
                f" (main {r['main_thread_cpu_s']:.1f}, worker {r['worker_cpu_s']:.1f},"
                f" reader {r['reader_cpu_s']:.1f}), waits worker {r['worker_waited_s']:.1f}"
                f" tracker {r['tracker_waited_s']:.1f} s, load {r['load_1min_before']:.2f}",
                flush=True,
            )
    same = all(
        np.array_equal(a["poses"], runs[0]["poses"])
        and np.array_equal(a["times"], runs[0]["times"])
        for a in runs
    )
    table = Table(title=f"fused, {args.source} ({args.duration:g} s): serial vs prefetched")
    cols = ("run", "wall", "real time", "CPU", "main/worker/reader CPU", "idle 2-core est.", "ATE")
    for col in cols:
        table.add_column(col)
    for r in runs:
        ate = f"{100 * r['ate_final_m']:.2f} cm" if "ate_final_m" in r else "-"
        ahead = "" if r["frames_ahead"] is None else f" ahead {r['frames_ahead']}"
        table.add_row(
            f"{r['mode']}{ahead} #{r['rep']} (load {r['load_1min_before']:.1f})",
            f"{r['wall_s']:.1f} s",
            f"{r['real_time_factor']:.2f}x",
            f"{r['cpu_s']:.1f} s",
            f"{r['main_thread_cpu_s']:.1f} / {r['worker_cpu_s']:.1f} / {r['reader_cpu_s']:.1f} s",
            f"{r['critical_path_real_time_factor']:.2f}x",
            ate,
        )
    Console().print(table)
    stages = Table(title="CPU per colour frame (ms), by stage: the mean over the runs of each mode")
    stages.add_column("stage")
    labels = list(dict.fromkeys(m for m, _ in variants))
    for label in labels:
        stages.add_column(label, justify="right")
    names = list(dict.fromkeys(k for r in runs for k in r["cpu_ms_per_frame"]))
    for name in names:
        cells = []
        for label in labels:
            vals = [r["cpu_ms_per_frame"].get(name) for r in runs if r["mode"] == label]
            cells.append("-" if None in vals else f"{np.mean(vals):.2f}")
        stages.add_row(name, *cells)
    Console().print(stages)
    print(f"same trajectory in every run: {same}")
    args.out.mkdir(parents=True, exist_ok=True)
    for r in runs:
        r.pop("poses"), r.pop("times")
    record = {
        "source": args.source,
        "duration_s": args.duration,
        "limit_s": args.limit,
        "identical": same,
        "runs": runs,
    }
    (args.out / "pipeline.json").write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
