"""The VO's local map (windowed bundle adjustment) on and off, side by side, per session.

Each row runs ``iloco run`` (``run_source``, the process workers, prefetch: as a user runs
it) on one session twice, with ``vo.local_ba`` on and off, and prints ATE, RPE over 1 m and
its drift in % of distance, their ratios (on / off), and the local map's cost: median and
95th-percentile time per keyframe on its worker, and its share of a core (its compute over
the session's duration). Accuracy is deterministic offline (results applied two keyframes
late, waited for), so rows may run while the machine is busy; the cost figures are only fair
when nothing else runs.

    python bench/bench_local_ba.py                                 # room loop 120 s, seeds 0-2
    python bench/bench_local_ba.py --scenario long-walk --duration 300 --seeds 0
    python bench/bench_local_ba.py --source ../shared/data/iphone-3dscanner-head --mode vo

Writes ``bench/results/local_ba[-NAME].json`` (``--name``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.table import Table

from iloco import __version__
from iloco.config import SlamConfig
from iloco.run import run_source
from iloco.sources.registry import open_source

ROOT = Path(__file__).resolve().parents[1]


def one_run(spec: str, options: dict, mode: str, local_ba: bool, out: Path) -> dict:
    cfg = SlamConfig()
    cfg = cfg.model_copy(update={"vo": replace(cfg.vo, local_ba=local_ba)})
    src = open_source(spec, **options)
    t0 = time.perf_counter()
    result = run_source(src, mode, out, config=cfg)
    wall = time.perf_counter() - t0
    ev = result.evaluation.as_dict()
    summary = result.summary
    local = (summary.get("fused") or summary).get("local_map") or {}
    duration = ev["duration"]
    return {
        "ate_m": ev["ate"]["rmse"],
        "rpe_1m_m": ev["rpe"]["translation"]["rmse"],
        "drift_percent": ev["rpe"]["drift_percent"],
        "path_m": ev["path_length"],
        "duration_s": duration,
        "wall_s": wall,
        "real_time": duration / wall,
        "local_map": local,
        "core_share": local.get("total_s", 0.0) / duration if duration else None,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="room-loop")
    p.add_argument("--duration", type=float, default=120.0)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--timing", default="app")
    p.add_argument("--source", default=None, help="a recording or dataset instead of sim:")
    p.add_argument("--mode", default="fused")
    p.add_argument("--modes", default=None, help="comma-separated modes (default: --mode)")
    p.add_argument("--name", default=None)
    args = p.parse_args()
    modes = (args.modes or args.mode).split(",")
    if args.source:
        sessions = [(args.source, {}, Path(args.source).name)]
    else:
        sessions = [
            (
                f"sim:{args.scenario}",
                {"duration": args.duration, "timing": args.timing, "seed": float(s)},
                f"{args.scenario} {args.duration:.0f} s seed {s}",
            )
            for s in args.seeds.split(",")
        ]
    console = Console()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec, options, label in sessions:
            for mode in modes:
                pair = {}
                for on in (True, False):
                    out = Path(tmp) / f"{len(rows)}-{mode}-{on}"
                    pair["on" if on else "off"] = one_run(spec, options, mode, on, out)
                row = {"session": label, "mode": mode, **pair}
                row["ate_ratio"] = pair["on"]["ate_m"] / pair["off"]["ate_m"]
                row["rpe_ratio"] = pair["on"]["rpe_1m_m"] / pair["off"]["rpe_1m_m"]
                rows.append(row)
                console.print(
                    f"{label} {mode}: ATE {100 * pair['on']['ate_m']:.2f} / "
                    f"{100 * pair['off']['ate_m']:.2f} cm, RPE/1m "
                    f"{100 * pair['on']['rpe_1m_m']:.2f} / {100 * pair['off']['rpe_1m_m']:.2f} cm"
                )
    table = Table(title="local BA on / off")
    for col in (
        "session", "mode", "ATE on (cm)", "ATE off", "ratio", "RPE/1m on (cm)", "RPE off",
        "ratio", "drift on %", "drift off %", "LBA median ms/kf", "p95", "core share",
        "x real time on / off",
    ):  # fmt: skip
        table.add_column(col, justify="right")
    for r in rows:
        on, off, lm = r["on"], r["off"], r["on"]["local_map"]
        table.add_row(
            r["session"],
            r["mode"],
            f"{100 * on['ate_m']:.2f}",
            f"{100 * off['ate_m']:.2f}",
            f"{r['ate_ratio']:.2f}",
            f"{100 * on['rpe_1m_m']:.2f}",
            f"{100 * off['rpe_1m_m']:.2f}",
            f"{r['rpe_ratio']:.2f}",
            f"{on['drift_percent']:.2f}",
            f"{off['drift_percent']:.2f}",
            f"{lm.get('median_ms', 0):.0f}",
            f"{lm.get('p95_ms', 0):.0f}",
            f"{on['core_share'] or 0:.2f}",
            f"{on['real_time']:.2f} / {off['real_time']:.2f}",
        )
    console.print(table)
    name = "local_ba" + (f"-{args.name}" if args.name else "")
    path = ROOT / "bench" / "results" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "version": __version__,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_1min": os.getloadavg()[0],
    }
    path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    console.print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
