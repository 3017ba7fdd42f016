"""Scaling with the session's length: per-frame CPU and memory at 10 s, 60 s and 600 s of the
simulator's ``long-walk`` through the whole Slam with its real front end (issue #25).

Each length runs :mod:`bench_long_walk` (``--source sim``) in a process of its own, one at a
time, so that each peak memory is its own. The colour is 320x180 without motion blur by
default: ten minutes at 640x360 with blur take about 50 minutes to render here, which is the
renderer's cost, not iloco's (``--size`` to change it; renders are cached like any ``sim:``
source). Per length: frames, x real time, CPU per frame (the whole process, every thread;
and the tracking path's own, front end + back end, median and p90), peak and final resident
memory, keyframes, ATE.

Prints a table and writes ``bench/results/scaling.json``.

    python bench/bench_scaling.py                       # 10, 60, 600 s
    python bench/bench_scaling.py --durations 10,60
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

HERE = Path(__file__).parent


def run_length(duration: float, size: str, seed: int) -> dict:
    """One length in its own process: bench_long_walk's JSON, or why there is none."""
    with tempfile.TemporaryDirectory() as out:
        args = [
            sys.executable,
            str(HERE / "bench_long_walk.py"),
            "--source",
            "sim",
            "--duration",
            f"{duration:g}",
            "--size",
            size,
            "--seed",
            str(seed),
            "--out",
            out,
            "--name",
            "run.json",
        ]
        t0 = time.perf_counter()
        done = subprocess.run(args, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        path = Path(out) / "run.json"
        if done.returncode != 0 or not path.exists():
            tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
            return {"duration_s": duration, "error": tail[0][:300]}
        result = json.loads(path.read_text())
    result["command_wall_s"] = wall  # rendering (unless cached) and start-up included
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", default="10,60,600", help="seconds, comma-separated")
    parser.add_argument("--size", default="320x180", help="colour size (depth is half)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=HERE / "results")
    args = parser.parse_args()
    rows = []
    for d in (float(v) for v in args.durations.split(",")):
        rows.append(run_length(d, args.size, args.seed))
        print(f"{d:g} s done", flush=True)
    table = Table(title=f"sim:long-walk, {args.size} no blur, fused (VO + IMU, local BA, loops)")
    cols = ("length", "frames", "x real time", "CPU/frame (process)", "tracking CPU/frame",
            "peak RSS", "RSS at end", "keyframes", "ATE")  # fmt: skip
    for col in cols:
        table.add_column(col, justify="right")
    for r in rows:
        if "error" in r:
            table.add_row(f"{r['duration_s']:g} s", f"failed: {r['error']}", *[""] * 7)
            continue
        fc = r["frame_cpu_ms"]
        table.add_row(
            f"{r['duration_s']:g} s",
            str(r["frames"]),
            f"{r['real_time_factor']:.2f}",
            f"{r['process_cpu_ms_per_frame']:.1f} ms",
            f"{fc['median']:.1f} ms (p90 {fc['p90']:.1f})",
            f"{r['peak_rss_mb']:.0f} MB",
            f"{r['rss_mb'][-1][1]:.0f} MB",
            str(r["keyframes"]),
            f"{100 * r['ate_final_m']:.1f} cm",
        )
    Console().print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "scaling.json").write_text(json.dumps({"rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
