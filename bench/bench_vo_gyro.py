"""The gyro as a rotation prior for RGB-D tracking: VO with and without the hint.

Run as ``python bench/bench_vo_gyro.py [--session /tmp/vo_sim/fast-turns-60.mcap]
[--seconds 60] [--every 1]``. The hint of each frame is the gyro integrated from the
previous frame (the session's own IMU samples, no ground truth): bias taken as the mean rate
over the still start, rotated into camera axes with ``R_CAM_FROM_DEV`` (or the source's
``T_body_from_camera``). ``--every 2`` keeps every 2nd frame (15 Hz: twice the turn per
frame). Prints, per variant, ATE, losses, keyframes and inliers per frame.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from iloco.eval import evaluate  # noqa: E402
from iloco.geometry import R_CAM_FROM_DEV  # noqa: E402
from iloco.odometry import TrackingState  # noqa: E402
from iloco.odometry.rgbd import RgbdOdometry, RgbdVoConfig, gyro_rotation  # noqa: E402
from iloco.recording import SessionReader  # noqa: E402
from iloco.types import ImuSample, RgbdFrame  # noqa: E402

cv2.setNumThreads(1)


class GyroHints:
    """Turns a session's IMU samples into per-frame camera rotation hints."""

    def __init__(self, R_cam_from_dev: np.ndarray, still_s: float) -> None:
        self.R_cd = R_cam_from_dev
        self.still_s = still_s
        self.samples: deque[ImuSample] = deque()
        self.bias: np.ndarray | None = None
        self._still: list[np.ndarray] = []
        self._t_first: float | None = None
        self._t_prev: float | None = None

    def add(self, s: ImuSample) -> None:
        if self._t_first is None:
            self._t_first = s.t
        if self.bias is None:
            if s.t - self._t_first < self.still_s:
                self._still.append(s.gyro)
            else:
                self.bias = np.mean(self._still, axis=0) if self._still else np.zeros(3)
        self.samples.append(s)

    def hint(self, t: float) -> np.ndarray | None:
        """Camera rotation from the previous frame's time to ``t`` (None for the first)."""
        t_prev, self._t_prev = self._t_prev, t
        bias = self.bias if self.bias is not None else np.zeros(3)
        if t_prev is None:
            return None
        while len(self.samples) > 1 and self.samples[1].t <= t_prev:
            self.samples.popleft()
        used = [s for s in self.samples if s.t < t]
        times = np.array([s.t for s in used])
        rates = np.array([s.gyro for s in used]).reshape(-1, 3)
        return gyro_rotation(times, rates, t_prev, t, bias, self.R_cd)


def run(path: Path, config: RgbdVoConfig, hints: bool, seconds: float, every: int) -> dict:
    reader = SessionReader(path)
    R_cd = R_CAM_FROM_DEV
    T_bc = reader.metadata.get("T_body_from_camera")
    if T_bc is not None:
        R_cd = np.asarray(T_bc, float).reshape(4, 4)[:3, :3].T
    still = float(reader.metadata.get("simulator", {}).get("stationary", 1.0))
    gyro = GyroHints(R_cd, still_s=min(still, 1.0))
    vo = RgbdOdometry(config)
    inliers, states, cpu = [], [], 0.0
    t_start, k = None, 0
    for event in reader.events():
        if isinstance(event, ImuSample):
            gyro.add(event)
            continue
        if not isinstance(event, RgbdFrame):
            continue
        t_start = event.t if t_start is None else t_start
        if event.t - t_start > seconds:
            break
        k += 1
        if (k - 1) % every:
            continue
        hint = gyro.hint(event.t)
        c0 = time.process_time()
        est = vo.process(event, rotation_hint=hint if hints else None)
        cpu += time.process_time() - c0
        if est is not None:
            states.append(est.state)
            inliers.append(est.inliers if est.state is not TrackingState.LOST else 0)
    ev = evaluate(reader.reference(), vo.trajectory())
    lost = [s is TrackingState.LOST for s in states]
    episodes = sum(1 for i, x in enumerate(lost) if x and (i == 0 or not lost[i - 1]))
    tracked = np.array([n for n, x in zip(inliers, lost, strict=True) if not x])
    return {
        "frames": len(states),
        "ate_cm": 100 * float(np.sqrt(np.mean(ev.ate_translation**2))),
        "lost_frames": int(sum(lost)),
        "loss_episodes": episodes,
        "keyframes": len(vo.keyframes),
        "inliers_median": float(np.median(tracked)) if len(tracked) else 0.0,
        "inliers_p10": float(np.percentile(tracked, 10)) if len(tracked) else 0.0,
        "cpu_ms_per_frame": 1000 * cpu / max(len(states), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--session", type=Path, default=Path("/tmp/vo_sim/fast-turns-60.mcap"))
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--no-icp", action="store_true")
    args = parser.parse_args()
    base = RgbdVoConfig()
    variants = {
        "constant velocity": (base, False),
        "gyro hint, 30 px window": (base, True),
        "gyro hint, 20 px window": (replace(base, hint_gate_px=20.0), True),
    }
    print(f"{args.session.name}, first {args.seconds:g} s, every {args.every} frame(s)")
    for name, (config, hints) in variants.items():
        if args.no_icp:
            config = replace(config, weak_inliers=0, joint_inliers=0)
        r = run(args.session, config, hints, args.seconds, args.every)
        print(
            f"  {name:26s} ATE {r['ate_cm']:5.2f} cm, lost {r['lost_frames']:3d} frames in "
            f"{r['loss_episodes']} episodes, {r['keyframes']} keyframes, inliers median "
            f"{r['inliers_median']:.0f} (p10 {r['inliers_p10']:.0f}), "
            f"{r['cpu_ms_per_frame']:.1f} ms cpu/frame ({r['frames']} frames)",
            flush=True,
        )


if __name__ == "__main__":
    main()
