"""Depth ICP odometry: accuracy against the reference and time per frame on one core.

Run as ``python bench/bench_icp.py [--sim-duration 10]``; prints a table and writes
bench/results/icp.json. Runs on the real Stray Scanner walk (256x192 LiDAR at 60 Hz, ARKit
reference; target ATE <= 12 cm, Open3D's frame-to-frame ICP gets 13.5 cm) when
``../shared/data`` is there, and on a freshly simulated room loop (320x180; target median
<= 15 ms per frame on one core).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

# One core, as the target says; must be set before numba and numpy start their threads.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from iloco.eval import evaluate  # noqa: E402
from iloco.odometry.icp import DepthIcpOdometry, IcpOdometryConfig  # noqa: E402
from iloco.types import RgbdFrame, Trajectory  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "icp.json"
SHARED = Path(os.environ.get("ILOCO_SHARED_DATA", ROOT.parent / "shared" / "data"))


def track(frames: list[RgbdFrame], reference: Trajectory, config: IcpOdometryConfig) -> dict:
    """ATE and time per frame of one run (frames already in memory: decoding not timed)."""
    odo = DepthIcpOdometry(config)
    odo.process(frames[0])  # compiles the kernels (cached on disk after the first run)
    odo = DepthIcpOdometry(config)
    times = []
    for f in frames:
        t0 = time.perf_counter()
        if odo.process(f) is not None:  # skipped frames cost nothing: not counted
            times.append(time.perf_counter() - t0)
    ms = 1e3 * np.array(times[1:])
    ev = evaluate(reference, odo.trajectory()).as_dict()
    h, w = frames[0].depth.shape
    return {
        "frames": odo.counts["processed"],
        "depth": f"{w}x{h}",
        "path_m": ev["path_length"],
        "ate_rmse_m": ev["ate"]["rmse"],
        "ate_max_m": ev["ate"]["max"],
        "ate_rotation_rmse_deg": ev["ate_rotation_deg"]["rmse"],
        "ms_median": float(np.median(ms)),
        "ms_p90": float(np.percentile(ms, 90)),
        "counts": dict(odo.counts),
    }


def stray() -> tuple[list[RgbdFrame], Trajectory] | None:
    path = SHARED / "iphone-stray-16s"
    if not path.exists():
        return None
    from iloco.sources.registry import open_source

    src = open_source(path)
    return list(src.frames()), src.reference()


def simulated(duration: float) -> tuple[list[RgbdFrame], Trajectory]:
    from iloco.recording import SessionReader
    from iloco.sim.session import SimOptions, write_session

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "room-loop.mcap"
        write_session(SimOptions(scenario="room-loop", duration=duration), out)
        reader = SessionReader(out)
        frames = [e for e in reader.events(decode_video=False) if isinstance(e, RgbdFrame)]
        return frames, reader.reference()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-duration", type=float, default=10.0)
    args = parser.parse_args()
    config = IcpOdometryConfig()
    rows = {}
    data = stray()
    if data is not None:
        rows["iphone-stray-16s"] = track(*data, config)
        rows["iphone-stray-16s, 30 Hz"] = track(*data, IcpOdometryConfig(min_frame_interval=0.03))
    rows[f"sim room-loop {args.sim_duration:g} s"] = track(*simulated(args.sim_duration), config)

    header = f"{'run':30s} {'frames':>6s} {'depth':>8s} {'path m':>7s} {'ATE cm':>7s} "
    header += f"{'max cm':>7s} {'rot deg':>7s} {'ms med':>7s} {'ms p90':>7s}"
    print(header)
    for name, r in rows.items():
        print(
            f"{name:30s} {r['frames']:6d} {r['depth']:>8s} {r['path_m']:7.2f} "
            f"{100 * r['ate_rmse_m']:7.2f} {100 * r['ate_max_m']:7.1f} "
            f"{r['ate_rotation_rmse_deg']:7.2f} {r['ms_median']:7.1f} {r['ms_p90']:7.1f}"
        )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    out = {
        "machine": {"python": platform.python_version(), "cpu": platform.processor()},
        "load_average": os.getloadavg(),
        "config": repr(config),
        "runs": rows,
    }
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
