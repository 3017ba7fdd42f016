"""RGB-D visual odometry: accuracy on simulated and real sessions, and speed per stage.

Run as ``python bench/bench_vo.py [--sessions DIR] [--duration 60] [--speed-only]``; prints
tables and writes bench/results/vo.json (``--speed-only``: bench/results/vo_speed.json).
Simulated sessions are rendered into ``--sessions`` (reused when
present: rendering 60 s takes minutes). Targets (issue "Odometry front ends"): room-loop drift
<= 1 % per metre and ATE <= 5 cm; textureless ATE <= 10 cm with losses reported; fast-turns
losses reported and recovered; 3D Scanner App ATE <= 4 cm; Kinect steps within 6 cm / 1.5 deg;
median <= 15 ms per frame on one core at 640x360 + 320x180.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from iloco.eval import evaluate, relative_errors  # noqa: E402
from iloco.geometry import invert_pose, rotation_angle  # noqa: E402
from iloco.odometry import TrackingState  # noqa: E402
from iloco.odometry.rgbd import RgbdOdometry, RgbdVoConfig  # noqa: E402
from iloco.types import RgbdFrame  # noqa: E402

cv2.setNumThreads(1)
ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "vo.json"
SHARED = Path(os.environ.get("ILOCO_SHARED_DATA", ROOT.parent / "shared" / "data"))


def run(vo: RgbdOdometry, events) -> dict:
    """Feed every frame; collect states, reasons, wall and CPU time per frame and per stage."""
    states: Counter = Counter()
    methods: Counter = Counter()
    reasons: Counter = Counter()
    wall, cpu, stages = [], [], {}
    episodes = []  # (start, end) of each run of LOST frames
    joint = 0  # frames whose pose was solved from the matches and the depth together
    for event in events:
        if not isinstance(event, RgbdFrame):
            continue
        w0, c0 = time.perf_counter(), time.process_time()
        est = vo.process(event)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        for k, v in vo.timings.items():
            stages.setdefault(k, []).append(v)
        if est is None:
            continue
        states[est.state.value] += 1
        methods[est.info.get("method", "predicted")] += 1
        joint += bool(est.info.get("joint"))
        if est.state is TrackingState.LOST:
            reasons[est.info["reason"].split(" (")[0]] += 1
            if not episodes or episodes[-1][1] is not None:
                episodes.append([est.t, None])
        elif est.state is TrackingState.RECOVERED and episodes and episodes[-1][1] is None:
            episodes[-1][1] = est.t
    return {
        "frames": len(wall),
        "states": dict(states),
        "methods": dict(methods),
        "joint": joint,
        "loss_reasons": dict(reasons),
        "losses": len(episodes),
        "recoveries": sum(1 for e in episodes if e[1] is not None),
        "keyframes": len(vo.keyframes),
        "ms_median": 1000 * float(np.median(wall)),
        "ms_p90": 1000 * float(np.percentile(wall, 90)),
        "cpu_ms_median": 1000 * float(np.median(cpu)),
        "stage_ms_median": {k: 1000 * float(np.median(v)) for k, v in stages.items()},
    }


def speed(sessions: Path, duration: float, seconds: float = 20.0) -> dict:
    """Per-frame time by stage on the simulated room loop (640x360 colour + 320x180 depth).

    The first ``seconds`` of the ``duration`` session (the one the accuracy runs use). One
    thread (OpenCV, BLAS, numba), frames decoded beforehand, the first second (compiling and
    initialising) left out. Wall and CPU time of the whole frame; stages in wall time.
    """
    from iloco.recording import SessionReader
    from iloco.sim.session import SimOptions, write_session

    path = sessions / f"room-loop-{int(duration)}.mcap"
    if not path.exists():
        print(f"rendering room-loop ({duration:.0f} s) into {path} ...", flush=True)
        write_session(SimOptions(scenario="room-loop", duration=duration), path)
    frames = [e for e in SessionReader(path).events() if isinstance(e, RgbdFrame)]
    frames = [f for f in frames if f.t < frames[0].t + seconds]
    shape = frames[0].colour.shape[:2], frames[0].depth.shape
    vo = RgbdOdometry()
    wall, cpu, stages = [], [], {}
    for k, frame in enumerate(frames):
        w0, c0 = time.perf_counter(), time.process_time()
        vo.process(frame)
        if k < 30:
            continue
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        for name, v in vo.timings.items():
            stages.setdefault(name, []).append(v)
    n = len(wall)
    out = {
        "frames": n,
        "colour": list(shape[0][::-1]),
        "depth": list(shape[1][::-1]),
        "wall_ms": _spread(wall),
        "cpu_ms": _spread(cpu),
        # Median over all frames (0 where a stage did not run), and how often it ran.
        "stages": {
            name: {
                "median_ms": 1000 * float(np.median(np.r_[v, np.zeros(n - len(v))])),
                "mean_ms": 1000 * float(np.sum(v)) / n,
                "ran_percent": 100.0 * len(v) / n,
            }
            for name, v in stages.items()
        },
        "load_average": os.getloadavg(),
    }  # fmt: skip
    print(f"speed: room-loop {out['colour'][0]}x{out['colour'][1]} colour + "
          f"{out['depth'][0]}x{out['depth'][1]} depth, {n} frames, one thread, "
          f"load average {out['load_average'][0]:.1f} (target median <= 15 ms)")  # fmt: skip
    print(f"  {'stage':12s} {'median ms':>10s} {'mean ms':>8s} {'ran %':>6s}")
    for name, st in out["stages"].items():
        print(f"  {name:12s} {st['median_ms']:10.2f} {st['mean_ms']:8.2f} {st['ran_percent']:6.0f}")
    for name, key in (("frame wall", "wall_ms"), ("frame cpu", "cpu_ms")):
        print(f"  {name:12s} {out[key]['median']:10.2f}   p90 {out[key]['p90']:.2f}")
    return out


def _spread(seconds: list[float]) -> dict:
    return {
        "median": 1000 * float(np.median(seconds)),
        "p90": 1000 * float(np.percentile(seconds, 90)),
    }


def accuracy(reference, trajectory) -> dict:
    ev = evaluate(reference, trajectory)
    out = {
        "matched": len(ev.reference),
        "path_m": ev.reference.path_length,
        "ate_rmse_m": float(np.sqrt(np.mean(ev.ate_translation**2))),
        "ate_max_m": float(ev.ate_translation.max()),
    }
    if ev.reference.path_length > 1.5:
        out["drift_percent_per_m"] = relative_errors(
            ev.reference, ev.aligned, 1.0, "m"
        ).drift_percent
    return out


def simulated(sessions: Path, duration: float) -> dict:
    from iloco.recording import SessionReader
    from iloco.sim.session import SimOptions, write_session

    results = {}
    for scenario in ("room-loop", "textureless", "fast-turns"):
        path = sessions / f"{scenario}-{int(duration)}.mcap"
        if not path.exists():
            print(f"rendering {scenario} ({duration:.0f} s) into {path} ...", flush=True)
            write_session(SimOptions(scenario=scenario, duration=duration), path)
        reader = SessionReader(path)
        for fallback in ("auto", None):
            vo = RgbdOdometry(fallback=fallback)
            if fallback == "auto" and not vo.has_fallback:
                continue
            stats = run(vo, reader.events())
            stats.update(accuracy(reader.reference(), vo.trajectory()))
            key = f"{scenario}{'' if fallback else ' (no ICP)'}"
            results[key] = stats
            print_run(key, stats)
    return results


def scanner() -> dict | None:
    from iloco.sources.registry import open_source

    folder = SHARED / "iphone-3dscanner-head"
    if not folder.exists():
        return None
    source = open_source(folder)
    out = {}
    for fallback in ("auto", None):
        vo = RgbdOdometry(fallback=fallback)
        stats = run(vo, source.events())
        stats.update(accuracy(source.reference(), vo.trajectory()))
        key = "3dscanner" + ("" if fallback else " (no ICP)")
        print_run(key, stats)
        out[key] = stats
    return out


def kinect() -> dict | None:
    from iloco.sources.registry import open_source

    folder = SHARED / "kinect-rgbd-5"
    if not folder.exists():
        return None
    source = open_source(folder, fx=518.0, fy=519.0, cx=325.5, cy=253.5, depth_scale=1000)
    config = replace(RgbdVoConfig(), max_speed=None, max_angular_rate=None)
    vo = RgbdOdometry(config)
    stats = run(vo, source.events())
    est, ref = vo.trajectory().poses, source.reference().poses
    steps = []
    for i in range(min(len(est), len(ref)) - 1):
        true_step = invert_pose(ref[i]) @ ref[i + 1]
        err = invert_pose(true_step) @ (invert_pose(est[i]) @ est[i + 1])
        steps.append(
            {
                "step_m": float(np.linalg.norm(true_step[:3, 3])),
                "error_m": float(np.linalg.norm(err[:3, 3])),
                "error_deg": float(np.degrees(rotation_angle(err[:3, :3]))),
            }
        )
    stats["steps"] = steps
    print_run("kinect", stats)
    for i, s in enumerate(steps):
        print(
            f"  step {i}: {s['step_m']:.2f} m -> error {100 * s['error_m']:.1f} cm "
            f"{s['error_deg']:.2f} deg"
        )
    return stats


def print_run(name: str, s: dict) -> None:
    acc = f"ATE {100 * s['ate_rmse_m']:.1f} cm" if "ate_rmse_m" in s else ""
    if "drift_percent_per_m" in s:
        acc += f", drift {s['drift_percent_per_m']:.2f} %/m"
    print(
        f"{name:24s} {acc:32s} lost {s['states'].get('lost', 0):4d} frames in {s['losses']} "
        f"episodes, {s['recoveries']} recovered, {s['keyframes']} keyframes, {s['joint']} joint, "
        f"median {s['ms_median']:.1f} ms (cpu {s['cpu_ms_median']:.1f})"
    )
    if s["loss_reasons"]:
        print(f"{'':24s} reasons: {s['loss_reasons']}")
    stages = ", ".join(f"{k} {v:.2f}" for k, v in s["stage_ms_median"].items())
    print(f"{'':24s} stages (ms, median): {stages}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sessions", type=Path, default=Path(tempfile.gettempdir()) / "iloco-bench-sessions"
    )
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--no-sim", action="store_true", help="real recordings only")
    parser.add_argument("--speed-only", action="store_true", help="only the per-stage timing")
    args = parser.parse_args()
    args.sessions.mkdir(parents=True, exist_ok=True)
    if args.speed_only:
        path = RESULTS.with_name("vo_speed.json")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(speed(args.sessions, args.duration), indent=2, default=float))
        print(f"wrote {path}")
        return
    results: dict = {
        "machine": {"python": platform.python_version(), "cpu": platform.processor(),
                    "cores_used": 1, "load_average": os.getloadavg()},
    }  # fmt: skip
    results["speed"] = speed(args.sessions, args.duration)
    if not args.no_sim:
        results["simulated"] = simulated(args.sessions, args.duration)
    results["3dscanner"] = scanner()
    results["kinect"] = kinect()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2, default=float))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
