"""A 10-minute ``long-walk`` through the whole :class:`iloco.slam.Slam`: flat time, bounded memory.

Rendering 10 minutes of the simulator takes ~50 minutes on this machine, so by default the
frames are a **stand-in front end** on the simulator's own walk: the ``long-walk`` scenario's
motion, its IMU as the iLoco app sends it (``rotationRate`` and ``userAcceleration`` at
100 Hz, send-time stamps, video ~30 ms late with 4 ms of jitter: the session metadata's true
offset), and at every 30 Hz frame a VO-like estimate: the true motion from the current
front-end keyframe (every 0.3 s) with 0.1 deg and 5 mm of noise, claimed as its covariance,
chained into a drifting pose. Everything after the front end runs for real: the time-offset
estimator, the smoother, the pose graph, the IMU-rate live pose, the outputs.
``--source sim`` runs the real simulator and VO instead (``--size`` sets the colour
resolution, blur is off; the session is cached like any ``sim:`` source).

Per minute: the median and p90 of the back end's time on keyframe frames (smoother + pose
graph + the rest of Slam), all frames' median, the IMU-rate estimates' median, and the
resident memory at the minute's end. The claim: the last minute's keyframe median within
1.5x of the first's, and memory that stops growing but for the outputs (a few hundred bytes a
frame).

Prints a table and writes ``bench/results/long_walk.json``.

    python bench/bench_long_walk.py                    # 600 s, stand-in front end
    python bench/bench_long_walk.py --duration 120
    python bench/bench_long_walk.py --source sim --duration 60 --size 320x180
"""

from __future__ import annotations

import argparse
import heapq
import json
import resource
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from bench_backend import _rss_mb  # the script's folder is on the path
from rich.console import Console
from rich.table import Table

from iloco.eval import evaluate
from iloco.geometry import invert_pose, se3_exp
from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.slam import Slam
from iloco.types import Event, ImuSample, Intrinsics, RgbdFrame, Trajectory

SIGMA_ROT = np.deg2rad(0.1)
SIGMA_POS = 0.005
KEYFRAME_EVERY_S = 0.3
_K = Intrinsics(2.0, 2.0, 0.5, 0.5, 2, 2)
_DEPTH = np.ones((2, 2), np.float32)


class NoisyOdometry:
    """A VO stand-in: the true camera motion from its keyframe, with noise; causal.

    ``truth``: the true ``T_world_from_cam`` of each frame, in order; frames are told apart
    by their order only (their stamps are the app's send times).
    """

    mode = "vo"

    def __init__(self, truth: np.ndarray, seed: int = 0) -> None:
        self._truth = truth
        self._rng = np.random.default_rng(seed)
        self._k = 0
        self._cov = np.diag([SIGMA_ROT**2] * 3 + [SIGMA_POS**2] * 3)
        self._kf: tuple[float, np.ndarray, np.ndarray] | None = None  # stamp, true, estimated

    def process(self, event: Event) -> PoseEstimate | None:
        if not isinstance(event, RgbdFrame):
            return None
        T_true = self._truth[self._k]
        self._k += 1
        if self._kf is None:
            self._kf = (event.t, T_true, T_true.copy())
            return PoseEstimate(event.t, T_true.copy(), TrackingState.INITIALISING, keyframe=True)
        kf_t, kf_true, kf_est = self._kf
        noise = np.concatenate(
            [self._rng.normal(0, SIGMA_ROT, 3), self._rng.normal(0, SIGMA_POS, 3)]
        )
        Z = invert_pose(kf_true) @ T_true @ se3_exp(noise)
        T_est = kf_est @ Z
        is_kf = event.t - kf_t >= KEYFRAME_EVERY_S
        if is_kf:
            self._kf = (event.t, T_true, T_est)
        return PoseEstimate(
            event.t,
            T_est,
            TrackingState.OK,
            ref_t=kf_t,
            T_ref_from_cam=Z,
            covariance=self._cov,
            inliers=200,
            keyframe=is_kf,
        )

    def trajectory(self) -> Trajectory:
        raise NotImplementedError("the stand-in keeps no trajectory")


def stand_in_session(
    duration: float, seed: int
) -> tuple[Iterator[Event], dict, Trajectory, np.ndarray]:
    """(events in stamp order, metadata, reference camera trajectory, frames' true poses)."""
    from iloco.sim.imu import app_stamps, synthesize_imu
    from iloco.sim.session import SimOptions, plan_session

    plan = plan_session(SimOptions("long-walk", duration=duration, seed=seed, timing="app"))
    imu = synthesize_imu(plan.motion, 0.0, duration, rate=100.0, seed=seed)
    frame_t = plan.frame_t
    stamps = app_stamps(frame_t, imu.t, seed=seed)
    keep = np.concatenate([[True], np.diff(stamps.imu_index) != 0])
    imu_stamp, imu_index = stamps.imu_send_t[keep], stamps.imu_index[keep]
    truth = plan.motion.ground_truth(frame_t).T_world_from_cam
    metadata = dict(plan.metadata, camera_imu_offset_s=stamps.mean_offset)
    user = -9.80665 * imu.user_accel_g

    def imu_events() -> Iterator[tuple[float, int, Event]]:
        for s, i in zip(imu_stamp, imu_index, strict=True):
            yield float(s), 0, ImuSample(float(s), imu.rotation_rate[i], user[i], True)

    def frame_events() -> Iterator[tuple[float, int, Event]]:
        for s in stamps.video_send_t:
            yield float(s), 1, RgbdFrame(float(s), _K, depth=_DEPTH)

    merged = heapq.merge(imu_events(), frame_events(), key=lambda e: (e[0], e[1]))
    events = (e for _, _, e in merged)
    reference = Trajectory(frame_t, truth, {"kind": "reference"})
    return events, metadata, reference, truth


def run(source: str, duration: float, seed: int, size: tuple[int, int]) -> dict:
    if source == "stand-in":
        events, metadata, reference, truth = stand_in_session(duration, seed)
        slam = Slam(metadata=metadata, front_end=NoisyOdometry(truth, seed))
        label = f"long-walk {duration:g} s, stand-in front end (truth + noise), app IMU and stamps"
    else:
        from iloco.sources.registry import open_source

        w, h = size
        src = open_source(
            "sim:long-walk",
            duration=duration,
            seed=seed,
            timing="app",
            colour_size=(w, h),
            depth_size=(w // 2, h // 2),
            blur_samples=1,
        )
        events, metadata, reference = src.events(), src.metadata, src.reference()
        slam = Slam(metadata=metadata)
        label = f"sim:long-walk {duration:g} s, {w}x{h} no blur, VO front end"
    rss = [(0.0, _rss_mb())]
    t_first = None
    next_sample = 10.0
    start, cpu_start = time.perf_counter(), time.process_time()
    for event in events:
        slam.process(event)
        if t_first is None:
            t_first = event.t
        if event.t - t_first >= next_sample:
            rss.append((next_sample, _rss_mb()))
            next_sample += 10.0
    slam.finish()
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu_start  # every thread of this process; workers apart
    rss.append((duration, _rss_mb()))
    final, online = slam.final_trajectory(), slam.online_trajectory()
    per_frame = slam.timings()["per_frame"]
    t = np.array([r["t"] for r in per_frame]) - t_first
    back = np.array([r.get("back_end_ms", np.nan) for r in per_frame])
    is_kf = np.array(["pose_graph_ms" in r for r in per_frame])
    smoother = np.array([r.get("smoother_ms", np.nan) for r in per_frame])
    graph = np.array([r.get("pose_graph_ms", np.nan) for r in per_frame])
    minutes = []
    for m in range(int(np.ceil(duration / 60.0))):
        sel = (t >= 60.0 * m) & (t < 60.0 * (m + 1)) & np.isfinite(back)
        kf = sel & is_kf
        if kf.sum() < 10:
            continue
        rss_m = [r for s, r in rss if s <= 60.0 * (m + 1)]
        minutes.append(
            {
                "minute": m + 1,
                "keyframe_median_ms": float(np.median(back[kf])),
                "keyframe_p90_ms": float(np.percentile(back[kf], 90)),
                "frame_median_ms": float(np.median(back[sel])),
                "smoother_median_ms": float(np.median(smoother[kf])),
                "pose_graph_median_ms": float(np.median(graph[kf])),
                "keyframes": int(kf.sum()),
                "rss_mb": rss_m[-1],
            }
        )
    frame_cpu = np.array(
        [r.get("front_end_cpu_ms", 0.0) + r.get("back_end_cpu_ms", 0.0) for r in per_frame]
    )
    summary = slam.summary()
    truth_offset = metadata.get("camera_imu_offset_s")
    stages = slam.timings()["stages_ms"]
    return {
        "session": label,
        "duration_s": duration,
        "wall_s": wall,
        "real_time_factor": duration / wall,
        "frames": summary["frames"],
        "process_cpu_ms_per_frame": 1e3 * cpu / max(summary["frames"], 1),
        "frame_cpu_ms": {
            "mean": float(frame_cpu.mean()),
            "median": float(np.median(frame_cpu)),
            "p90": float(np.percentile(frame_cpu, 90)),
        },
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "keyframes": summary["keyframes"],
        "imu_rate_estimates": summary["imu_rate_estimates"],
        "minutes": minutes,
        "last_over_first_keyframe_median": minutes[-1]["keyframe_median_ms"]
        / minutes[0]["keyframe_median_ms"],
        "rss_mb": rss,
        "rss_growth_mb_after_first_minute": rss[-1][1] - minutes[0]["rss_mb"],
        "imu_estimate_ms": stages.get("imu_estimate_ms"),
        "ate_final_m": float(evaluate(reference, final).as_dict()["ate"]["rmse"]),
        "ate_online_m": float(evaluate(reference, online).as_dict()["ate"]["rmse"]),
        "time_offset_true_s": truth_offset,
        "time_offset_start_s": summary["time_offset_start_s"],
        "time_offset_final_s": summary["time_offset_applied_s"],
        "smoother_window_keyframes": len(slam.smoother.window()) if slam.smoother else None,
        "smoother_factors": slam.smoother.num_factors() if slam.smoother else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--source", choices=("stand-in", "sim"), default="stand-in")
    parser.add_argument("--size", default="320x180", help="colour size for --source sim")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--name", help="the JSON file's name in --out (default by --source)")
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    r = run(args.source, args.duration, args.seed, size)
    table = Table(title=r["session"])
    cols = ("minute", "keyframe median", "keyframe p90", "smoother", "pose graph", "frame median")
    for col in (*cols, "RSS"):
        table.add_column(col, justify="right")
    for m in r["minutes"]:
        table.add_row(
            str(m["minute"]),
            f"{m['keyframe_median_ms']:.2f} ms",
            f"{m['keyframe_p90_ms']:.2f} ms",
            f"{m['smoother_median_ms']:.2f} ms",
            f"{m['pose_graph_median_ms']:.2f} ms",
            f"{m['frame_median_ms']:.2f} ms",
            f"{m['rss_mb']:.0f} MB",
        )
    console = Console()
    console.print(table)
    imu = r["imu_estimate_ms"] or {}
    console.print(
        f"last/first minute keyframe median {r['last_over_first_keyframe_median']:.2f}x; "
        f"RSS +{r['rss_growth_mb_after_first_minute']:.1f} MB after minute 1; "
        f"IMU-rate estimate median {imu.get('median', float('nan')):.3f} ms "
        f"(p90 {imu.get('p90', float('nan')):.3f}); "
        f"ATE final {100 * r['ate_final_m']:.1f} cm, online {100 * r['ate_online_m']:.1f} cm; "
        f"offset start {1e3 * r['time_offset_start_s']:.1f} ms, final "
        f"{1e3 * r['time_offset_final_s']:.1f} (true {1e3 * (r['time_offset_true_s'] or 0):.1f}); "
        f"{r['real_time_factor']:.1f}x real time"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    name = "long_walk.json" if args.source == "stand-in" else "long_walk_sim.json"
    if args.name:
        name = args.name
    (args.out / name).write_text(json.dumps(r, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
