"""Coming back from a loss, against the simulator's truth: a blackout (the camera covered
while the phone walks on, IMU on) and a kidnap (camera covered, IMU off, the phone carried
back >= 2 m and turned >= 90 deg to a place it saw before).

Each row is one ``iloco run`` (a subprocess, as a user runs it) of the 60 s room loop with
app stamps. Scored from the run's files:

- **back**: seconds from the camera's return to the first frame the front end tracked
  (``run.json`` ``fused.relocalisation.losses[].tracking_back_at``);
- **relocalised**: seconds from the camera's return to the relocalisation (a loop from the
  front end's new map to the map before the loss; none when the front end re-tracked its own
  map: "bridged");
- **error after**: ATE of the poses after the gap, aligned (SE(3)) on the poses before it
  (:func:`iloco.eval.recovery.error_after_gap`), final (pose graph) and online (causal; from
  the relocalisation on, or from the camera's return where it was bridged).

Accuracy is compared, so two runs may share the machine (``--jobs 2``).

    python bench/bench_relocalisation.py                       # blackout and kidnap, seeds 0-2
    python bench/bench_relocalisation.py --cases kidnap --seeds 0

Writes ``bench/results/relocalisation.json``; run folders go to ``--out``.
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

from rich.console import Console
from rich.table import Table

from iloco import __version__
from iloco.eval.recovery import error_after_gap
from iloco.trajectory_io import read_tum

ROOT = Path(__file__).resolve().parents[1]
#: case -> (source option, start s, seconds)
CASES = {"blackout": ("blackouts", 30.0, 2.0), "kidnap": ("kidnaps", 30.0, 3.0)}
#: The simulator's clock at the walk's t = 0 (SimOptions.clock_origin): times in the run's
#: outputs are on it.
CLOCK_ORIGIN = 100.0


def run_one(case: str, seed: int, out: Path, duration: float) -> dict:
    option, start, seconds = CASES[case]
    folder = out / f"{case}-seed{seed}"
    cmd = [
        sys.executable, "-m", "iloco", "run", "sim:room-loop", "--out", str(folder),
        "-o", f"duration={duration}", "-o", f"seed={seed}", "-o", "timing=app",
        "-o", f"{option}={start}:{seconds}",
    ]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    row = {"case": case, "seed": seed, "run_dir": str(folder), "wall_s": time.perf_counter() - t0}
    if proc.returncode != 0:
        row["status"] = "failed: " + (proc.stderr.strip().splitlines() or ["?"])[-1]
        return row
    row["status"] = "ok"
    row.update(score(folder, start, seconds))
    return row


def score(folder: Path, start: float, seconds: float) -> dict:
    run = json.loads((folder / "run.json").read_text())
    reloc = run.get("fused", {}).get("relocalisation", {})
    back_t = CLOCK_ORIGIN + start + seconds
    losses = [x for x in reloc.get("losses", []) if x["lost_at"] <= back_t]
    loss = losses[-1] if losses else None
    out: dict = {"loss": loss, "relocalisation_state": reloc.get("state")}
    tracking_back = loss and loss.get("tracking_back_at")
    relocalised = loss and loss.get("relocalised_at")
    out["back_s"] = tracking_back - back_t if tracking_back else None
    out["relocalised_s"] = relocalised - back_t if relocalised else None
    out["bridged"] = bool(loss and loss.get("bridged"))
    ref = read_tum(folder / "reference.tum")
    gap_start = CLOCK_ORIGIN + start
    final = error_after_gap(ref, read_tum(folder / "trajectory.tum"), gap_start, back_t, 0.02)
    online_from = relocalised or tracking_back or back_t
    online = error_after_gap(
        ref, read_tum(folder / "trajectory_online.tum"), gap_start, online_from, 0.02
    )
    out["final"] = final.as_dict()
    out["online"] = online.as_dict()
    out["online_from_s"] = online_from - back_t
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-relocalisation")
    p.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "relocalisation.json")
    args = p.parse_args()
    jobs = [(c, int(s)) for c in args.cases.split(",") for s in args.seeds.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = list(pool.map(lambda j: run_one(j[0], j[1], args.out, args.duration), jobs))
    table = Table(title="coming back from a loss: room loop 60 s, app stamps")
    for col in ("case", "seed", "status", "back (s)", "relocalised (s)", "final after (cm)",
                "online after (cm)"):  # fmt: skip
        table.add_column(col, justify="right")

    def num(v, scale=1.0, fmt=".2f"):
        return "-" if v is None else format(scale * v, fmt)

    for r in rows:
        ok = r["status"] == "ok"
        reloc = "bridged" if ok and r["bridged"] else num(r.get("relocalised_s"))
        table.add_row(
            r["case"], str(r["seed"]), r["status"], num(r.get("back_s")), reloc,
            num(r["final"]["ate_m"], 100) if ok else "-",
            num(r["online"]["ate_m"], 100) if ok else "-",
        )  # fmt: skip
    Console().print(table)
    meta = {
        "iloco": __version__,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "load_average": os.getloadavg(),
        "duration_s": args.duration,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
