"""``iloco mesh RUN_DIR``: the dense map of a finished run, made again from its source.

A run folder holds poses, not pictures; its ``config.yaml`` names the source it read, with its
options, so the frames are read from there again. The frames fused are chosen along the run's
own trajectory (one each ``every_m`` of travel or ``every_deg`` of turn), whichever trajectory
poses them, so that a mesh from another trajectory of the same session (``--trajectory``, e.g.
the reference) is built from the same frames, the same way.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from iloco.config import DenseMapConfig, load_config
from iloco.eval.mesh import depth_agreement
from iloco.geometry import rotation_angle
from iloco.mapping.export import View
from iloco.mapping.tsdf import DenseMap, Mesh
from iloco.run_files import RunFiles
from iloco.trajectory_io import read_tum
from iloco.types import RgbdFrame, Trajectory

FloatArray = NDArray[np.float64]


@dataclass
class RunMesh:
    """A run's dense map: the mesh, its volume, the frames fused (as views, when kept)."""

    mesh: Mesh
    dense: DenseMap
    frames: int
    integrate_s: float
    extract_s: float
    views: list[View] = field(default_factory=list)
    #: Median |depth rendered from the mesh - depth measured| and more
    #: (:func:`iloco.eval.mesh.depth_agreement`) over up to ``AGREEMENT_VIEWS`` fused frames.
    depth_agreement: dict = field(default_factory=dict)
    #: Each fused frame's time on the trajectory's clock, by its key.
    times: dict[int, float] = field(default_factory=dict)


#: Fused frames kept (depth only) to measure the mesh's agreement with the depth.
AGREEMENT_VIEWS = 40


def _time_offset(files: RunFiles) -> float:
    """The camera-IMU offset the run applied: a frame stamped ``s`` is at ``s - offset`` on
    the trajectory's clock (0 where the run estimated none)."""
    if not files.summary.is_file():
        return 0.0
    fused = json.loads(files.summary.read_text()).get("fused") or {}
    return float(fused.get("time_offset_applied_s") or 0.0)


def _source(files: RunFiles, spec: str, options: dict):
    """The run's source as its config names it; a live session's folder, whose config names
    the phone, has the recording beside it (``session.mcap``)."""
    from iloco.sources import SourceError
    from iloco.sources.registry import open_source

    try:
        return open_source(spec, **options)
    except SourceError:
        recording = files.folder / "session.mcap"
        if recording.is_file():
            return open_source(str(recording))
        raise


def _nearest(trajectory: Trajectory, t: float, max_diff: float) -> int | None:
    i = int(np.searchsorted(trajectory.timestamps, t))
    best = min(
        (j for j in (i - 1, i) if 0 <= j < len(trajectory)),
        key=lambda j: abs(trajectory.timestamps[j] - t),
        default=None,
    )
    if best is None or abs(trajectory.timestamps[best] - t) > max_diff:
        return None
    return best


def _moved(T_a: FloatArray, T_b: FloatArray) -> tuple[float, float]:
    """Distance (m) and angle (deg) between two poses."""
    angle = np.degrees(rotation_angle(T_a[:3, :3].T @ T_b[:3, :3]))
    return float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3])), float(angle)


def mesh_from_run(
    run_dir: str | Path,
    trajectory: str | Path | None = None,
    config: DenseMapConfig | None = None,
    every_m: float = 0.1,
    every_deg: float = 10.0,
    keep_views: bool = False,
    max_diff_s: float = 0.02,
    time_offset_s: float | None = None,
) -> RunMesh:
    """Fuse the run's source's frames, posed by ``trajectory`` (a TUM file; the run's own
    ``trajectory.tum`` by default). ``keep_views``: keep the fused frames for the exports;
    ``time_offset_s``: the camera-IMU offset the run applied (default: its ``run.json``'s;
    a run still finishing passes its own, its ``run.json`` is not written yet)."""
    files = RunFiles(Path(run_dir))
    if not files.config.is_file():
        raise ValueError(f"{run_dir}: no {files.config.name}: not a run folder of iloco run")
    run_config = load_config(files.config)
    spec = run_config.source.spec
    if spec is None:
        raise ValueError(f"{files.config}: it names no source to read the frames from")
    config = config or run_config.dense
    own = read_tum(files.trajectory)
    poses = own if trajectory is None else read_tum(trajectory)
    offset = _time_offset(files) if time_offset_s is None else float(time_offset_s)
    source = _source(files, spec, run_config.source.options)
    dense = DenseMap(config)
    views: list[View] = []
    times: dict[int, float] = {}
    checks: list[tuple[RgbdFrame, FloatArray]] = []  # every k-th fused frame, depth only
    stride = 1
    last: FloatArray | None = None
    integrate = 0.0
    for event in source.events():
        if not isinstance(event, RgbdFrame) or event.depth is None:
            continue
        t = event.t - offset
        i = _nearest(own, t, max_diff_s)
        if i is None:
            continue
        T_own = own.poses[i]
        if last is not None:
            metres, degrees = _moved(last, T_own)
            if metres < every_m and degrees < every_deg:
                continue
        j = i if trajectory is None else _nearest(poses, t, max_diff_s)
        if j is None:
            continue
        last = T_own
        start = time.perf_counter()
        times[len(dense)] = float(poses.timestamps[j])
        dense.add(len(dense), event, poses.poses[j])
        integrate += time.perf_counter() - start
        if keep_views:
            views.append(View(len(dense) - 1, event, poses.poses[j]))
        if (len(dense) - 1) % stride == 0:
            depth_only = RgbdFrame(
                event.t, event.depth_intrinsics, None, event.depth, event.confidence
            )
            checks.append((depth_only, poses.poses[j]))
            if len(checks) > 2 * AGREEMENT_VIEWS:  # keep half, take half as many from now on
                checks, stride = checks[::2], 2 * stride
    if not len(dense):
        raise ValueError(f"{run_dir}: no frame with depth matched the trajectory's times")
    start = time.perf_counter()
    mesh = dense.mesh()
    extract = time.perf_counter() - start
    agreement = depth_agreement(mesh, checks[:: max(1, len(checks) // AGREEMENT_VIEWS)])
    return RunMesh(mesh, dense, len(dense), integrate, extract, views, agreement, times)
