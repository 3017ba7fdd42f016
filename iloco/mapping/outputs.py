"""The dense map at the end of a run: ``mesh.ply`` in the run folder and ``run.json``'s
``dense`` (what it cost, its size, its agreement with the depth, and on the simulator its
accuracy against the true surfaces)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from iloco.config import DenseMapConfig
from iloco.eval import Evaluation
from iloco.eval.mesh import accuracy, completeness, depth_agreement
from iloco.keyframes import KeyframeStore
from iloco.mapping.export import write_mesh
from iloco.mapping.keyframe_map import fuse_keyframes
from iloco.mapping.tsdf import DenseMap, Mesh
from iloco.run_files import MESH

FloatArray = NDArray[np.float64]
log = logging.getLogger("iloco.mapping")
#: Keyframes the depth agreement is measured over (spread over the session).
AGREEMENT_VIEWS = 40


def dense_outputs(
    config: DenseMapConfig, metadata: dict, estimator, evaluation: Evaluation | None, out: Path
) -> dict:
    """Fuse the session's keyframes at their final poses, write ``mesh.ply``, and say how
    good it is (``run.json``'s ``dense``). A failure here costs the mesh, never the run's
    other outputs: it is said in ``run.json`` and logged."""
    try:
        return _dense_outputs(config, metadata, estimator, evaluation, out)
    except Exception as err:  # noqa: BLE001 - the run's outputs come first
        log.exception("the dense map failed")
        return {"dense": {"mesh": None, "why": f"it failed: {err}"}}


def _applied_offset(estimator) -> float | None:
    """The camera-IMU offset the estimator applied (None: it estimates none)."""
    try:
        fused = (estimator.report() or {}).get("fused") or {}
    except Exception:  # noqa: BLE001 - a front end without a report
        return None
    offset = fused.get("time_offset_applied_s")
    return None if offset is None else float(offset)


def _dense_outputs(
    config: DenseMapConfig, metadata: dict, estimator, evaluation: Evaluation | None, out: Path
) -> dict:
    store: KeyframeStore | None = getattr(estimator, "keyframes", None)
    offset = _applied_offset(estimator) or 0.0
    if store is None or not any(kf.has_images for kf in store):
        return _from_trajectory(config, metadata, evaluation, out, offset)
    T_map = getattr(estimator, "T_map_from_session", None)
    dense, cost = fuse_keyframes(store, config, T_out_from_world=T_map)
    if not len(dense):
        return _from_trajectory(config, metadata, evaluation, out, offset)
    start = time.perf_counter()
    mesh = dense.mesh()
    extract_s = time.perf_counter() - start
    if not len(mesh):
        return {"dense": {"mesh": None, "why": "no surface was seen by two keyframes"}}
    path = write_mesh(Path(out) / MESH, mesh)
    report = {
        "mesh": str(path),
        "voxel_m": config.voxel_m,
        **describe(mesh, dense),
        "extract_s": extract_s,
        **cost.as_dict(),
        "depth_agreement": depth_agreement(mesh, _views(store, dense)),
    }
    if evaluation is not None:
        times = {key: store[key].t for key in dense.poses}
        report["truth"] = against_truth(mesh, dense, times, metadata, evaluation)
        if store.moves and "accuracy" in report["truth"]:
            # What following the loops bought: the same keyframes at their poses as made.
            unfollowed, _ = fuse_keyframes(store, config, online=True, T_out_from_world=T_map)
            report["truth_without_following"] = against_truth(
                unfollowed.mesh(), unfollowed, times, metadata, evaluation
            )
    return {"dense": report}


def _from_trajectory(
    config: DenseMapConfig,
    metadata: dict,
    evaluation: Evaluation | None,
    out: Path,
    offset: float = 0.0,
) -> dict:
    """No keyframes with pictures (a front end alone, or a fused run that never fused): the
    source's frames along the run's trajectory instead, as ``iloco mesh`` makes it."""
    from iloco.mapping.from_run import mesh_from_run

    try:
        made = mesh_from_run(out, config=config, time_offset_s=offset)
    except (ValueError, OSError) as err:
        return {"dense": {"mesh": None, "why": f"no keyframes with pictures, and {err}"}}
    path = write_mesh(Path(out) / MESH, made.mesh)
    report = {
        "mesh": str(path),
        "from": "the run's trajectory and its source's frames (no keyframes kept pictures)",
        "voxel_m": config.voxel_m,
        **describe(made.mesh, made.dense),
        "extract_s": made.extract_s,
        "fused": made.frames,
        "integrate_ms_mean": 1e3 * made.integrate_s / made.frames,
        "depth_agreement": made.depth_agreement,
    }
    if evaluation is not None:
        report["truth"] = against_truth(made.mesh, made.dense, made.times, metadata, evaluation)
    return {"dense": report}


def view_outputs(
    nerfstudio: Path | None, colmap: Path | None, estimator, evaluation, out: Path
) -> dict:
    """``iloco run --nerfstudio DIR --colmap DIR``: the keyframes (their pictures, optimised
    poses, features) for view synthesis; the source's frames along the trajectory where the
    run kept no keyframe pictures. ``run.json``'s ``views``."""
    from iloco.mapping.export import write_colmap, write_nerfstudio
    from iloco.mapping.keyframe_map import keyframe_views

    store: KeyframeStore | None = getattr(estimator, "keyframes", None)
    T_map = getattr(estimator, "T_map_from_session", None)
    views = keyframe_views(store, T_map) if store is not None else []
    made_from = "keyframes"
    if not views:
        from iloco.mapping.from_run import mesh_from_run

        try:
            offset = _applied_offset(estimator)
            views = mesh_from_run(out, keep_views=True, time_offset_s=offset).views
        except Exception as err:  # noqa: BLE001 - the run's outputs come first
            return {"views": {"written": None, "why": str(err)}}
        made_from = "the source's frames along the run's trajectory"
    views = [v for v in views if v.frame.colour is not None]
    if not views:
        return {"views": {"written": None, "why": "no frame has colour"}}
    report: dict = {"from": made_from, "views": len(views)}
    if nerfstudio is not None:
        report["nerfstudio"] = str(write_nerfstudio(nerfstudio, views))
    if colmap is not None:
        report["colmap"] = str(write_colmap(colmap, views))
    return {"views": report}


def describe(mesh: Mesh, dense: DenseMap) -> dict:
    """Size and extent of a mesh and the memory its volume holds."""
    lo, hi = mesh.extent()
    volume = float(np.prod(np.maximum(hi - lo, 0)))
    memory = dense.volume.memory_bytes()
    return {
        "vertices": len(mesh.vertices),
        "triangles": len(mesh),
        "area_m2": mesh.area(),
        "extent_m": (hi - lo).round(3).tolist(),
        "blocks": dense.volume.blocks,
        "memory_bytes": memory,
        "memory_bytes_per_m3": memory / volume if volume > 0 else None,
    }


def _views(store: KeyframeStore, dense: DenseMap):
    keys = sorted(dense.poses)
    pick = np.unique(np.linspace(0, len(keys) - 1, min(AGREEMENT_VIEWS, len(keys))).astype(int))
    for i in pick:
        key = keys[i]
        yield store.frame(key), dense.poses[key]


def against_truth(
    mesh: Mesh, dense: DenseMap, times: dict[int, float], metadata: dict, evaluation: Evaluation
) -> dict:
    """On the simulator: the mesh (moved by the run's own alignment to the reference) against
    the true surfaces, and the share of the surface its keyframes saw (from their true poses,
    ``times``: each fused frame's time on the reference's clock) that it covers."""
    from iloco.mapping.truth import SimTruth

    truth = SimTruth.of(metadata)
    if truth is None:
        return {"why": "the true surfaces are known on the simulator only"}
    aligned = mesh.transformed(evaluation.alignment.matrix)
    ref = evaluation.reference
    wanted = np.array([times[key] for key in dense.poses])
    after = np.clip(np.searchsorted(ref.timestamps, wanted), 1, len(ref) - 1)
    nearer_before = wanted - ref.timestamps[after - 1] < ref.timestamps[after] - wanted
    at = np.where(nearer_before, after - 1, after) if len(ref) > 1 else np.zeros(len(wanted), int)
    seen = truth.visible_surface(ref.poses[at], max_depth_m=dense.config.max_depth_m)
    return {
        "accuracy": accuracy(aligned, truth.surface_distance),
        "completeness": completeness(seen, aligned, within_m=0.03),
    }
