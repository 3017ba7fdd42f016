"""The live demo's frame latency with a feature on and off, in alternated pairs.

Each run is ``iloco demo`` (a subprocess, as a user runs it: simulated phone -> loopback TCP
-> live server -> SLAM), saving the viewer's recording (``--viewer rrd:...``) in every variant
so that only the feature differs. The pairs alternate (off, on, off, on, ...) so that a slow
spell of the shared machine falls on both; runs never overlap. Reported per run: the frame
latency p50/p95 from the session's ``run.json``, frames kept; and the ratio of the mean p95s.

    python bench/bench_demo_latency.py                          # --mesh against off, 2 pairs
    python bench/bench_demo_latency.py --variants off,no-loops --pairs 4 --duration 120

Writes ``bench/results/demo_latency.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {"off": [], "mesh": ["--mesh"], "no-loops": ["--no-loops"]}


def run_one(variant: str, duration: float, work: Path, k: int) -> dict:
    out = work / f"{variant}-{k}"
    cmd = [
        sys.executable, "-m", "iloco", "demo", "--duration", str(duration), "--out", str(out),
        "--viewer", f"rrd:{out}/viewer.rrd", *VARIANTS[variant],
    ]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    summary = json.loads(next((out / "sessions").glob("session-*/run.json")).read_text())
    frame = summary["latency_ms"]["frame"]
    return {
        "variant": variant, "run": k, "wall_s": wall, "p50_ms": frame["p50"],
        "p95_ms": frame["p95"], "frames": summary["events"]["frames"],
        "dense": {k: v for k, v in (summary.get("dense") or {}).items() if k != "truth"},
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="off,mesh", help=f"two of {', '.join(VARIANTS)}")
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--duration", type=float, default=60.0)
    args = parser.parse_args()
    variants = args.variants.split(",")
    rows = []
    with tempfile.TemporaryDirectory(prefix="iloco-demo-latency-") as tmp:
        for k in range(args.pairs):
            for variant in variants:
                rows.append(run_one(variant, args.duration, Path(tmp), k))
    table = Table(title=f"iloco demo --duration {args.duration:g}: frame latency")
    for col in ("variant", "run", "p50 ms", "p95 ms", "frames", "wall s"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["variant"], str(r["run"]), f"{r['p50_ms']:.1f}", f"{r['p95_ms']:.1f}",
            str(r["frames"]), f"{r['wall_s']:.0f}",
        )  # fmt: skip
    means = {v: sum(r["p95_ms"] for r in rows if r["variant"] == v) / args.pairs for v in variants}
    ratio = means[variants[1]] / means[variants[0]]
    console = Console()
    console.print(table)
    console.print(
        f"mean p95: {variants[0]} {means[variants[0]]:.1f} ms, {variants[1]} "
        f"{means[variants[1]]:.1f} ms: {ratio:.2f}x"
    )
    result = {
        "bench": "demo_latency", "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "load_average": os.getloadavg(), "duration_s": args.duration,
        "rows": rows, "mean_p95_ms": means, "ratio": ratio,
    }  # fmt: skip
    path = ROOT / "bench" / "results" / "demo_latency.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
