"""``iloco run``: one front end over one source, and every output a user expects from it.

Writes ``trajectory.tum`` (camera poses), ``trajectory.kitti``, and, when the source has a
reference, ``reference.tum``, ``metrics.json`` (the JSON of ``iloco eval``) and ``eval.png``;
``run.json`` says what ran, on what, how long it took, and what the front end reported.
The ``fused`` mode (:class:`iloco.slam.Slam`: visual front end + IMU in GTSAM) writes its
final (pose-graph) trajectory as ``trajectory.tum`` and also ``trajectory_online.tum`` (what
it emitted causally), ``timings.json`` (per frame and per stage) and ``config.yaml``.
"""

from __future__ import annotations

import importlib
import json
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iloco.eval import Evaluation, evaluate
from iloco.odometry.base import Odometry, PoseEstimate, TrackingState
from iloco.sources.base import Source
from iloco.trajectory_io import write_kitti, write_tum
from iloco.types import ImuSample, RgbdFrame, Trajectory

#: mode -> (module, class) of its front end, imported only when used.
FRONT_ENDS: dict[str, tuple[str, str]] = {
    "imu": ("iloco.odometry.imu", "ImuOdometry"),
    "vo": ("iloco.odometry.rgbd", "RgbdOdometry"),
    "icp": ("iloco.odometry.icp", "DepthIcpOdometry"),
    "fused": ("iloco.slam", "Slam"),
}


def make_front_end(mode: str, metadata: dict | None = None, config=None) -> Odometry:
    if mode not in FRONT_ENDS:
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(FRONT_ENDS)}")
    module, cls = FRONT_ENDS[mode]
    if mode == "fused":
        from iloco.slam import Slam

        return Slam(config, metadata=metadata)
    try:
        return getattr(importlib.import_module(module), cls)()
    except ModuleNotFoundError as err:
        if err.name != module:
            raise
        raise ValueError(f"the {mode} front end ({module}) is not part of this install") from None


def up_axis(metadata: dict) -> tuple[float, float, float]:
    """The reference world's up axis, from the source's stated world frame."""
    frame = str(metadata.get("world_frame", "")).lower()
    return (0.0, 1.0, 0.0) if "y-up" in frame else (0.0, 0.0, 1.0)


@dataclass
class RunResult:
    out_dir: Path
    trajectory: Trajectory
    evaluation: Evaluation | None
    summary: dict


def run_source(
    source: Source,
    mode: str,
    out_dir: str | Path,
    front_end: Odometry | None = None,
    progress: Callable[[float], None] | None = None,
    reference: Trajectory | None = None,
    config=None,
) -> RunResult:
    """Run ``mode``'s front end over every event of ``source``; write the outputs.

    ``reference`` overrides the source's own (e.g. a live recording of a simulated session);
    ``config``: the fused mode's :class:`iloco.config.SlamConfig`.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    odometry = front_end or make_front_end(mode, source.metadata, config)
    states: Counter[str] = Counter()
    counts: Counter[str] = Counter()
    per_event: list[float] = []
    lost_times: list[float] = []
    start = time.perf_counter()
    for event in source.events():
        counts["frames" if isinstance(event, RgbdFrame) else "imu"] += 1
        t0 = time.perf_counter()
        estimate: PoseEstimate | None = odometry.process(event)
        if isinstance(event, RgbdFrame) or mode == "imu" and isinstance(event, ImuSample):
            per_event.append(time.perf_counter() - t0)
        if estimate is not None:
            states[estimate.state.value] += 1
            if estimate.state == TrackingState.LOST:
                lost_times.append(estimate.t)
        if progress is not None:
            progress(event.t)
    wall = time.perf_counter() - start
    trajectory = odometry.trajectory()
    if len(trajectory) == 0:
        raise ValueError(f"the {mode} front end produced no pose from {source.name}")
    write_tum(out / "trajectory.tum", trajectory, header=f"iloco run --mode {mode}: camera poses")
    write_kitti(out / "trajectory.kitti", trajectory)
    extra = _write_fused_outputs(odometry, out)
    duration = float(trajectory.timestamps[-1] - trajectory.timestamps[0])
    summary = {
        "mode": mode,
        "source": source.name,
        "source_metadata": source.metadata,
        "events": dict(counts),
        "estimates": len(trajectory),
        "tracking_states": dict(states),
        "lost_at": lost_times[:1000],
        "wall_s": wall,
        "real_time_factor": duration / wall if wall > 0 else None,
        "per_event_ms": {
            "median": float(np.median(per_event) * 1e3) if per_event else None,
            "p90": float(np.percentile(per_event, 90) * 1e3) if per_event else None,
        },
    }
    summary.update(extra)
    evaluation = None
    if reference is None:
        reference = source.reference()
    if reference is not None:
        write_tum(out / "reference.tum", reference, header="reference camera poses")
        try:
            evaluation = evaluate(reference, trajectory, up=up_axis(source.metadata))
        except ValueError as err:
            summary["evaluation_error"] = str(err)
        else:
            (out / "metrics.json").write_text(json.dumps(evaluation.as_dict(), indent=2) + "\n")
            from iloco.eval.plot import plot_evaluation

            plot_evaluation(
                evaluation,
                out / "eval.png",
                up=up_axis(source.metadata),
                labels=("reference", mode),
            )
    (out / "run.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return RunResult(out, trajectory, evaluation, summary)


def _write_fused_outputs(odometry: Odometry, out: Path) -> dict:
    """The fused mode's own files; what it reports goes into run.json."""
    if not hasattr(odometry, "online_trajectory"):
        return {}
    from iloco.config import write_config

    online = odometry.online_trajectory()
    if len(online):
        write_tum(
            out / "trajectory_online.tum",
            online,
            header="iloco run --mode fused: online (causal) camera poses",
        )
    (out / "timings.json").write_text(json.dumps(odometry.timings(), indent=1) + "\n")
    write_config(odometry.config, out / "config.yaml")
    return {"fused": odometry.summary(), "world_frame": odometry.world_frame}
