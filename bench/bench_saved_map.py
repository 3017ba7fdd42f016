"""A saved map and a second session in it, against the simulator's truth.

Per seed: ``iloco run`` of the 60 s room loop (app stamps) with ``--save-map``, then a second
session of the same room from another start (``start_variant=1``) with ``--load-map`` (and
``--save-map`` again: the extended map). Scored:

- **found**: seconds from the second session's first frame to its finding itself in the map;
- **ATE in the map's frame**: the second session's final (and online) poses moved by the
  *first* session's alignment to the truth (its ``metrics.json``), against the truth, with no
  alignment of their own: what a user who measured the map once gets;
- its own-alignment ATE beside it, and the extended map's size.

    python bench/bench_saved_map.py                 # seeds 0-2
    python bench/bench_saved_map.py --seeds 0 --jobs 1

Writes ``bench/results/saved_map.json``; run folders go to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from iloco import __version__
from iloco.eval.align import Alignment
from iloco.eval.associate import matched_pair
from iloco.trajectory_io import read_tum

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str]) -> tuple[int, str, float]:
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "iloco", "run", *args], capture_output=True, text=True
    )
    return proc.returncode, proc.stderr.strip(), time.perf_counter() - t0


def in_map_ate(first: Path, second: Path, name: str, since: float | None = None) -> float:
    """RMS position error (m) of ``second``'s poses moved by ``first``'s alignment."""
    T = Alignment.from_dict(json.loads((first / "metrics.json").read_text())["alignment"]).matrix
    ref, est = matched_pair(
        read_tum(second / "reference.tum"), read_tum(second / name).transformed(T), 0.02
    )
    keep = est.timestamps >= (since if since is not None else -np.inf)
    d = np.linalg.norm(ref.positions[keep] - est.positions[keep], axis=1)
    return float(np.sqrt(np.mean(d**2)))


def one_seed(seed: int, out: Path, duration: float) -> dict:
    common = ["-o", f"duration={duration}", "-o", f"seed={seed}", "-o", "timing=app"]
    first, second = out / f"seed{seed}-first", out / f"seed{seed}-second"
    map1, map2 = out / f"seed{seed}.ilocomap", out / f"seed{seed}-extended.ilocomap"
    row: dict = {"seed": seed}
    rc, err, wall1 = _run(["sim:room-loop", *common, "--out", str(first), "--save-map", str(map1)])
    if rc != 0:
        return {**row, "status": "first run failed: " + (err.splitlines() or ["?"])[-1]}
    rc, err, wall2 = _run(
        ["sim:room-loop", *common, "-o", "start_variant=1", "--out", str(second),
         "--load-map", str(map1), "--save-map", str(map2)]
    )  # fmt: skip
    if rc != 0:
        return {**row, "status": "second run failed: " + (err.splitlines() or ["?"])[-1]}
    run2 = json.loads((second / "run.json").read_text())
    found = run2["fused"]["saved_map"]
    t0 = read_tum(second / "trajectory_online.tum").timestamps[0]
    row.update(
        status="ok",
        wall_s=[wall1, wall2],
        found=found["found"],
        found_after_s=None if not found["found"] else found["found_at"] - t0,
        ate_in_map_m=in_map_ate(first, second, "trajectory.tum") if found["found"] else None,
        ate_in_map_online_m=in_map_ate(first, second, "trajectory_online.tum", found["found_at"])
        if found["found"] else None,
        ate_own_alignment_m=json.loads((second / "metrics.json").read_text())["ate"]["rmse"],
        first_ate_m=json.loads((first / "metrics.json").read_text())["ate"]["rmse"],
        map_bytes=[map1.stat().st_size, map2.stat().st_size],
        map_keyframes=[
            json.loads((first / "run.json").read_text())["map"]["keyframes"],
            run2["map"]["keyframes"],
        ],
    )  # fmt: skip
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-saved-map")
    p.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "saved_map.json")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = list(pool.map(lambda s: one_seed(s, args.out, args.duration), seeds))
    table = Table(title=f"a saved map ({args.duration:.0f} s room loop) and a second session in it")
    for col in ("seed", "status", "found after (s)", "ATE in the map (cm)", "online (cm)",
                "own alignment (cm)", "first session (cm)", "map MB"):  # fmt: skip
        table.add_column(col, justify="right")

    def cm(v):
        return "-" if v is None else f"{100 * v:.2f}"

    for r in rows:
        ok = r["status"] == "ok"
        table.add_row(
            str(r["seed"]), r["status"],
            f"{r['found_after_s']:.2f}" if ok and r["found_after_s"] is not None else "-",
            cm(r.get("ate_in_map_m")), cm(r.get("ate_in_map_online_m")),
            cm(r.get("ate_own_alignment_m")), cm(r.get("first_ate_m")),
            " / ".join(f"{b / 1e6:.0f}" for b in r.get("map_bytes", [])) or "-",
        )  # fmt: skip
    Console().print(table)
    meta = {
        "iloco": __version__, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": platform.platform(), "cpus": os.cpu_count(), "load_average": os.getloadavg(),
    }  # fmt: skip
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
