"""IMU strapdown odometry: exactness on ideal samples, drift on a real phone, time per sample.

Run as ``python bench/bench_imu.py``; prints tables and writes bench/results/imu.json. The
real recording (``iphone-arkit-imu-44s``, raw and CoreMotion-fused IMU, ARKit reference) is
used when ``../shared/data`` is there: its drift is a baseline for the fused modes, not a goal.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from iloco.eval import evaluate
from iloco.eval.drift import error_over_time
from iloco.geometry import R_CAM_FROM_DEV, rotation_angle
from iloco.odometry.imu import ImuOdometry, ImuState
from iloco.sim.imu import synthesize_imu, to_imu_samples
from iloco.sim.motion import make_motion

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "imu.json"
SHARED = Path(os.environ.get("ILOCO_SHARED_DATA", ROOT.parent / "shared" / "data"))
DRIFT_TIMES = (1.0, 2.0, 5.0, 10.0, 20.0, 40.0)


def ideal(duration: float = 60.0) -> dict:
    """Largest error against the simulator's truth on noise-free samples."""
    rec = synthesize_imu(make_motion("room-loop", duration, seed=0), 0.0, duration, noise=False)
    out = {}
    for kind in ("raw", "app"):
        start = ImuState(rec.R_world_from_dev[0], rec.p_world_dev[0], rec.v_world_dev[0])
        odo = ImuOdometry(initial=start, gravity_removed=kind == "app")
        samples = to_imu_samples(rec, kind)
        t0 = time.perf_counter()
        for s in samples:
            odo.process(s)
        us = 1e6 * (time.perf_counter() - t0) / len(samples)
        tr = odo.trajectory()
        n = len(tr)
        R = tr.rotations @ R_CAM_FROM_DEV
        out[kind] = {
            "seconds": duration,
            "samples": len(samples),
            "max_position_error_m": float(
                np.max(np.linalg.norm(tr.positions - rec.p_world_dev[:n], axis=1))
            ),
            "max_rotation_error_rad": float(
                np.max(rotation_angle(np.swapaxes(R, 1, 2) @ rec.R_world_from_dev[:n]))
            ),
            "us_per_sample": us,
        }
    return out


def real() -> dict | None:
    path = SHARED / "iphone-arkit-imu-44s"
    if not path.exists():
        return None
    from iloco.sources.registry import open_source

    out = {}
    for imu in ("raw", "fused"):
        src = open_source(path, imu=imu)
        odo = ImuOdometry()
        for s in src.imu_samples():
            odo.process(s)
        tr = odo.trajectory()
        ref = src.reference()
        run = error_over_time(ref, tr, align_seconds=2.0, up=(0.0, 1.0, 0.0))
        at = {}
        for t in DRIFT_TIMES:
            k = int(np.argmin(np.abs(run.elapsed - t)))
            at[f"{t:g}"] = {"m": float(run.translation[k]), "yaw_deg": float(run.yaw_deg[k])}
        out[imu] = {
            "init": tr.meta.get("init"),
            "counts": tr.meta["counts"],
            "ate_se3_rmse_m": evaluate(ref, tr).as_dict()["ate"]["rmse"],
            "drift_aligned_on_first_2s": at,
        }
    return out


def main() -> None:
    results = {"ideal": ideal(), "iphone-arkit-imu-44s": real()}
    head = f"{'ideal samples':16s} {'s':>4s} {'max pos m':>10s} {'max rot rad':>12s}"
    print(f"{head} {'us/sample':>10s}")
    for kind, r in results["ideal"].items():
        print(
            f"{kind:16s} {r['seconds']:4.0f} {r['max_position_error_m']:10.2e} "
            f"{r['max_rotation_error_rad']:12.2e} {r['us_per_sample']:10.1f}"
        )
    if results["iphone-arkit-imu-44s"]:
        cols = " ".join(f"{t:>9g}s" for t in DRIFT_TIMES)
        print(f"\niphone-arkit-imu-44s, error (m) aligned on the first 2 s:\n{'imu':8s} {cols}")
        for imu, r in results["iphone-arkit-imu-44s"].items():
            row = " ".join(
                f"{r['drift_aligned_on_first_2s'][f'{t:g}']['m']:10.3f}" for t in DRIFT_TIMES
            )
            print(f"{imu:8s} {row}   (init: {r['init']})")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    results["machine"] = {"python": platform.python_version(), "load_average": os.getloadavg()}
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
