"""Loop closure against the simulator's truth: recall of true revisits, precision of the
accepted loops, and what the loops do to ATE.

Each row is one ``iloco run`` (a subprocess, as a user runs it) of a simulated session with
app stamps, scored by :mod:`iloco.eval.loops`: ATE from the run's ``metrics.json``, loops
accepted / false (> 10 cm or > 5 deg off the true relative pose) / removed, and recall over
the true revisit episodes found on the run's own keyframes (``keyframe_stamps``; runs without
a loop section: every 15th frame, about a run's keyframe rate). Sessions and variants:

- room-loop 120 s (two laps: true revisits), seeds 0-2: ``default`` (loops on), ``no-loops``,
  ``depth`` (``-o colour=false``, loops from depth alone) and ``depth-no-loops``;
- corridor and two-rooms 60 s (two identical rooms: a loop between them is false), seeds
  0-2, loops on, with colour and from depth alone.

Accuracy is what is compared here, so two runs may share the machine (``--jobs 2``); their
wall times are then not fair. A session not yet cached is rendered first, once.

    python bench/bench_loops.py                                   # everything (an hour or so)
    python bench/bench_loops.py --scenarios room-loop --seeds 0 --variants default,no-loops
    python bench/bench_loops.py --reuse                           # score the folders of --out
    python bench/bench_loops.py --scenarios room-loop --seeds 0 --duration 20   # a smoke test

Writes ``bench/results/loops[-NAME].json`` (``--name``); run folders go to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from iloco import __version__
from iloco.eval.loops import read_truth, run_loops, score_loops
from iloco.sources.registry import open_source

ROOT = Path(__file__).resolve().parents[1]

#: scenario -> (duration s, variants run by default).
SCENARIOS = {
    "room-loop": (120.0, ("default", "no-loops", "depth", "depth-no-loops")),
    "corridor": (60.0, ("default", "depth")),
    "two-rooms": (60.0, ("default", "depth")),
}
#: variant -> extra ``iloco run`` arguments.
VARIANTS = {
    "default": [],
    "no-loops": ["--no-loops"],
    "depth": ["-o", "colour=false"],
    "depth-no-loops": ["-o", "colour=false", "--no-loops"],
}
#: What a run without a loop section scores its episodes on: every N-th frame.
FALLBACK_EVERY = 15
#: An ``iloco run`` that does not know an option of a variant says so in one of these.
_UNKNOWN = re.compile(r"no such option|unknown option", re.I)
#: The line of a failed run that says why: an exception's, or ``iloco``'s own error line.
_WHY = re.compile(r"^(\w+(Error|Exception)\b|error:)")


@dataclass(frozen=True)
class Job:
    scenario: str
    duration: float
    seed: int
    variant: str
    out: Path

    @property
    def session(self) -> tuple[str, float, int]:
        return (self.scenario, self.duration, self.seed)

    @property
    def label(self) -> str:
        return f"{self.scenario} {self.duration:g} s seed {self.seed}"

    def command(self) -> list[str]:
        return [
            sys.executable,
            "-m",
            "iloco",
            "run",
            f"sim:{self.scenario}",
            "-o",
            f"duration={self.duration:g}",
            "-o",
            "timing=app",
            "-o",
            f"seed={self.seed}",
            *VARIANTS[self.variant],
            "--out",
            str(self.out),
        ]


def source_options(duration: float, seed: int) -> dict:
    return {"duration": duration, "timing": "app", "seed": seed}


def run_one(job: Job) -> dict:
    """One ``iloco run``; its status, and why it failed where it did."""
    t0 = time.perf_counter()
    proc = subprocess.run(job.command(), capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if proc.returncode == 0:
        return {"status": "ok", "bench_wall_s": wall}
    lines = [line.strip() for line in (proc.stderr + proc.stdout).splitlines() if line.strip()]
    why = [line for line in lines if _WHY.match(line)]
    last = (why or lines or [f"exit code {proc.returncode}"])[-1]
    if _UNKNOWN.search(proc.stderr + proc.stdout):
        extra = " ".join(VARIANTS[job.variant])
        return {
            "status": "unavailable",
            "reason": f"`iloco run` does not take {extra!r} yet: {last}",
        }
    return {"status": "failed", "reason": last, "bench_wall_s": wall}


def run_summary(folder: Path) -> dict:
    """What the run folder says of itself: ATE, speed, the loop section's counters."""
    out: dict = {}
    metrics = folder / "metrics.json"
    if metrics.exists():
        ev = json.loads(metrics.read_text())
        out["ate_m"] = ev["ate"]["rmse"]
        out["ate_rotation_deg"] = ev["ate_rotation_deg"]["rmse"]
        out["drift_percent"] = ev["rpe"].get("drift_percent")
    summary = json.loads((folder / "run.json").read_text())
    out["wall_s"] = summary.get("wall_s")
    out["real_time_factor"] = summary.get("real_time_factor")
    loops = run_loops(folder)
    if loops is not None:
        out["loop_counters"] = {
            k: v for k, v in loops.items() if k not in ("events", "keyframe_stamps")
        }
    return out


def score_session(session: tuple[str, float, int], folders: list[Path]) -> dict[Path, dict]:
    """Every run of one session scored on one read of its truth (depth of all the runs'
    keyframes, and of every ``FALLBACK_EVERY``-th frame for runs without a loop section)."""
    scenario, duration, seed = session
    sections = {f: run_loops(f) for f in folders}
    wanted: set[float] = set()
    for section in sections.values():
        if section is not None:
            wanted.update(float(s) for s in section.get("keyframe_stamps", []))
    source = open_source(f"sim:{scenario}", **source_options(duration, seed))
    t0 = time.perf_counter()
    truth, fallback = read_truth(source, every=FALLBACK_EVERY)
    views = read_truth(source, keyframe_stamps=sorted(wanted))[1] if wanted else None
    read_s = time.perf_counter() - t0
    fallback_episodes = None
    scores: dict[Path, dict] = {}
    for folder, section in sections.items():
        t0 = time.perf_counter()
        row: dict = {"truth_read_s": read_s}
        if section is not None and section.get("keyframe_stamps"):
            episodes = views.select(section["keyframe_stamps"]).episodes()
            row["episodes_on"] = f"the run's {len(section['keyframe_stamps'])} keyframes"
        else:
            if fallback_episodes is None:
                fallback_episodes = fallback.episodes()
            episodes = fallback_episodes
            row["episodes_on"] = f"every {FALLBACK_EVERY}th frame ({len(fallback)})"
        if section is not None:
            row["loops"] = score_loops(section.get("events", []), truth, episodes).as_dict()
        else:
            row["loops"] = None
            row["episode_list"] = [e.as_dict() for e in episodes]
        row["episodes"] = len(episodes)
        row["score_s"] = time.perf_counter() - t0
        scores[folder] = row
    return scores


def _fmt(x, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if x is None else f"{scale * x:.{digits}f}"


def print_table(rows: list[dict], console: Console) -> None:
    table = Table(title="loop closure vs the simulator's truth (app stamps)")
    for col in (
        "session", "variant", "status", "ATE (cm)", "loops acc.", "false", "removed",
        "episodes", "detected", "recall", "precision", "x real time",
    ):  # fmt: skip
        table.add_column(col, justify="right")
    for r in rows:
        loops = r.get("loops") or {}
        table.add_row(
            r["session"],
            r["variant"],
            r["status"],
            _fmt(r.get("ate_m"), 100),
            str(loops.get("accepted", "-")),
            str(loops.get("false", "-")),
            str(loops.get("removed", "-")),
            str(r.get("episodes", "-")),
            str(loops.get("detected_episodes", "-")),
            _fmt(loops.get("recall")),
            _fmt(loops.get("precision")),
            _fmt(r.get("real_time_factor")),
        )
    console.print(table)
    for r in rows:
        if r["status"] != "ok":
            console.print(f"[yellow]{r['session']} {r['variant']}: {r.get('reason')}[/]")


def pooled_by_variant(rows: list[dict]) -> list[dict]:
    """Per scenario and variant, over its seeds: mean ATE, and recall and precision of all
    its episodes and loops together (one seed's single episode makes its recall 0 or 1)."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        if r["status"] == "ok":
            groups[(r["session"].split(" ")[0], r["variant"])].append(r)
    out = []
    for (scenario, variant), group in groups.items():
        scored = [r["loops"] for r in group if r.get("loops")]
        acc = sum(s["accepted"] for s in scored)
        false = sum(s["false"] for s in scored)
        episodes = sum(s["episodes"] for s in scored)
        detected = sum(s["detected_episodes"] for s in scored)
        ates = [r["ate_m"] for r in group if r.get("ate_m") is not None]
        out.append(
            {
                "scenario": scenario,
                "variant": variant,
                "runs": len(group),
                "ate_mean_m": float(np.mean(ates)) if ates else None,
                "ate_max_m": float(np.max(ates)) if ates else None,
                "accepted": acc,
                "false": false,
                "episodes": episodes,
                "detected_episodes": detected,
                "recall": detected / episodes if scored and episodes else None,
                "precision": (acc - false) / acc if acc else None,
            }
        )
    return out


def print_pooled(pooled: list[dict], console: Console) -> None:
    table = Table(title="over the seeds")
    for col in (
        "scenario", "variant", "runs", "ATE mean (cm)", "max", "loops", "false", "episodes",
        "detected", "recall", "precision",
    ):  # fmt: skip
        table.add_column(col, justify="right")
    for g in pooled:
        table.add_row(
            g["scenario"],
            g["variant"],
            str(g["runs"]),
            _fmt(g["ate_mean_m"], 100),
            _fmt(g["ate_max_m"], 100),
            str(g["accepted"]),
            str(g["false"]),
            str(g["episodes"]),
            str(g["detected_episodes"]),
            _fmt(g["recall"]),
            _fmt(g["precision"]),
        )
    console.print(table)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--variants", default=None, help=f"subset of {', '.join(VARIANTS)}")
    p.add_argument("--duration", type=float, default=None, help="s, for every scenario")
    p.add_argument("--jobs", type=int, default=1, help="runs at once (accuracy only: 2 is fine)")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench-loops")
    p.add_argument("--reuse", action="store_true", help="score the run folders there, run none")
    p.add_argument("--name", default=None)
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    only = set(args.variants.split(",")) if args.variants else None
    unknown = (only or set()) - set(VARIANTS)
    scenarios = args.scenarios.split(",")
    if unknown or set(scenarios) - set(SCENARIOS):
        p.error(f"choose variants of {list(VARIANTS)} and scenarios of {list(SCENARIOS)}")
    durations = {sc: args.duration or SCENARIOS[sc][0] for sc in scenarios}
    jobs = [
        Job(sc, durations[sc], s, v, args.out / f"{sc}-{durations[sc]:g}s-seed{s}-{v}")
        for sc in scenarios
        for s in seeds
        for v in SCENARIOS[sc][1]
        if only is None or v in only
    ]
    console = Console(width=160)
    results: dict[Job, dict] = {}
    if args.reuse:
        for job in jobs:
            ok = (job.out / "run.json").exists()
            results[job] = {"status": "ok"} if ok else {"status": "missing", "reason": "no run"}
    else:
        for session in dict.fromkeys(job.session for job in jobs):  # render once, not per run
            open_source(f"sim:{session[0]}", **source_options(session[1], session[2]))
        unavailable: dict[str, str] = {}

        def launch(job: Job) -> dict:
            if job.variant in unavailable:
                return {"status": "unavailable", "reason": unavailable[job.variant]}
            res = run_one(job)
            if res["status"] == "unavailable":
                unavailable[job.variant] = res["reason"]
            console.print(f"{job.label} {job.variant}: {res['status']} {res.get('reason', '')}")
            return res

        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            for job, res in zip(jobs, pool.map(launch, jobs), strict=True):
                results[job] = res
    by_session: dict[tuple, list[Job]] = defaultdict(list)
    for job, res in results.items():
        if res["status"] == "ok":
            res.update(run_summary(job.out))
            by_session[job.session].append(job)
    for session, session_jobs in by_session.items():
        scores = score_session(session, [j.out for j in session_jobs])
        for job in session_jobs:
            results[job].update(scores[job.out])
    rows = [
        {"session": j.label, "variant": j.variant, "run_dir": str(j.out), **results[j]}
        for j in jobs
    ]
    print_table(rows, console)
    name = "loops" + (f"-{args.name}" if args.name else "")
    path = ROOT / "bench" / "results" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "version": __version__,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_1min": os.getloadavg()[0],
        "jobs": args.jobs,
        "reused": args.reuse,
    }
    pooled = pooled_by_variant(rows)
    print_pooled(pooled, console)
    path.write_text(json.dumps({"meta": meta, "pooled": pooled, "rows": rows}, indent=1))
    console.print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
