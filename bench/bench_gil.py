"""Which of the SLAM's heavy calls hold Python's GIL, measured: can a worker thread run beside them?

A probe thread counts in pure Python while the main thread makes one kind of call over and
over for ``--seconds``, each call batched to several ms; the probe's rate against its rate
beside an idle main thread (``time.sleep``) is the share of the time the call left the GIL
free. The switch interval is cut to 0.2 ms meanwhile, so that the probe's turns in the gaps
between calls are short. About 1: the call releases the GIL (a worker thread could run it
beside the tracker on a second core); near 0: it holds it (a worker thread would only take
turns with the tracker: it needs a process). Each call's time alone and beside the probe is
printed too: a call that releases the GIL but returns to Python often is slowed by the probe
(each return waits for the GIL).

The calls: GTSAM's (the fixed-lag smoother's update, iSAM2's update of a pose graph with a
loop, its estimate and a marginal, IMU preintegration), and for comparison OpenCV's ORB,
one of our numba kernels (compiled ``nogil``) and numpy's matrix product.

    python bench/bench_gil.py            # 2 s per call
    python bench/bench_gil.py --seconds 1

Prints a table and writes ``bench/results/gil.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import gtsam
import numpy as np
from rich.console import Console
from rich.table import Table

RESULTS = Path(__file__).resolve().parent / "results" / "gil.json"


def probe_rate(work: Callable[[], None], seconds: float) -> tuple[float, int]:
    """The probe thread's count per second while the main thread repeats ``work``; and how
    many times ``work`` ran."""
    stop = threading.Event()
    count = [0]

    def probe() -> None:
        n = 0
        while not stop.is_set():
            for _ in range(1000):
                n += 1
            count[0] = n

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    time.sleep(0.05)
    c0, t0, calls = count[0], time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        work()
        calls += 1
    rate = (count[0] - c0) / (time.perf_counter() - t0)
    stop.set()
    thread.join()
    return rate, calls


def _chain(n: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """A noisy chain of ``n`` poses (a walk around a loop) and the loop's closure."""
    rng = np.random.default_rng(0)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3] * 3 + [1e-2] * 3))
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), noise))
    step = gtsam.Pose3(gtsam.Rot3.Yaw(2 * np.pi / n), np.array([0.1, 0.0, 0.0]))
    pose = gtsam.Pose3()
    for k in range(n):
        values.insert(k, pose.compose(gtsam.Pose3.Expmap(rng.normal(0, 1e-3, 6))))
        if k:
            graph.add(gtsam.BetweenFactorPose3(k - 1, k, step, noise))
        pose = pose.compose(step)
    graph.add(gtsam.BetweenFactorPose3(n - 1, 0, step, noise))
    return graph, values


def gtsam_calls() -> dict[str, Callable[[], None]]:
    graph, values = _chain(300)
    batch = gtsam.ISAM2()
    batch.update(graph, values)

    def isam2_update() -> None:
        isam = gtsam.ISAM2()
        isam.update(graph, values)

    def fixed_lag_update() -> None:
        smoother = gtsam.IncrementalFixedLagSmoother(3.0)
        g, v = _chain(60)
        stamps = {k: 0.1 * k for k in range(60)}
        smoother.update(g, v, stamps)

    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    acc, gyro = np.array([0.1, 0.2, 9.8]), np.array([0.01, 0.02, 0.3])

    def preintegrate() -> None:
        for _ in range(1000):
            pim.integrateMeasurement(acc, gyro, 0.01)

    def estimates() -> None:
        for _ in range(20):
            batch.calculateEstimate()

    def marginals() -> None:
        for _ in range(100):
            batch.marginalCovariance(150)

    return {
        "gtsam ISAM2.update (300-pose loop, from scratch)": isam2_update,
        "gtsam IncrementalFixedLagSmoother.update (60 poses)": fixed_lag_update,
        "gtsam ISAM2.calculateEstimate (300 poses) x20": estimates,
        "gtsam ISAM2.marginalCovariance x100": marginals,
        "gtsam integrateMeasurement x1000": preintegrate,
    }


def reference_calls() -> dict[str, Callable[[], None]]:
    from iloco.odometry.features import OrbExtractor

    rng = np.random.default_rng(1)
    picture = cv2.GaussianBlur(rng.integers(0, 255, (360, 640), dtype=np.uint8), (3, 3), 0)
    orb = cv2.ORB_create(1000)
    ours = OrbExtractor()
    a = rng.normal(size=(200, 200))

    def matmul() -> None:
        for _ in range(5):
            a @ a

    return {
        "OpenCV ORB detectAndCompute (640x360)": lambda: orb.detectAndCompute(picture, None),
        "iloco OrbExtractor.detect (numba nogil kernels + OpenCV)": lambda: ours.detect(picture),
        "numpy 200x200 matmul x5": matmul,
        "pure Python loop (holds it, for scale)": lambda: sum(range(200_000)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args()
    sys.setswitchinterval(2e-4)
    idle, _ = probe_rate(lambda: time.sleep(0.001), args.seconds)
    rows = []
    for name, call in {**gtsam_calls(), **reference_calls()}.items():
        call()  # warm (numba compiles, GTSAM allocates)
        t0, alone = time.perf_counter(), 0
        while time.perf_counter() - t0 < args.seconds / 2:
            call()
            alone += 1
        rate, calls = probe_rate(call, args.seconds)
        rows.append({
            "call": name,
            "gil_free_share": rate / idle,
            "ms_alone": 1e3 * (args.seconds / 2) / max(alone, 1),
            "ms_beside_probe": 1e3 * args.seconds / max(calls, 1),
        })  # fmt: skip
    table = Table(title=f"GIL left free while the call runs (load {os.getloadavg()[0]:.2f})")
    for column in ("call", "ms alone", "ms beside the probe", "GIL free"):
        table.add_column(column, justify="left" if column == "call" else "right")
    for row in rows:
        table.add_row(
            row["call"],
            f"{row['ms_alone']:.2f}",
            f"{row['ms_beside_probe']:.2f}",
            f"{row['gil_free_share']:.2f}",
        )
    Console().print(table)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    out = {"load_average": os.getloadavg(), "cores": os.cpu_count(), "rows": rows}
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
