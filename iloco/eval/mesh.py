"""How good a dense map is: against the simulator's true surfaces, against another mesh, and
against the depth it was made from.

Distances to a mesh are exact point-to-triangle distances (Open3D's ``RaycastingScene``, the
``dense`` extra), not to its vertices, so a coarse mesh is not penalised for its spacing.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from iloco.geometry import backproject, transform_points
from iloco.mapping.tsdf import Mesh
from iloco.optional import require
from iloco.types import Intrinsics, RgbdFrame

FloatArray = NDArray[np.float64]


def _scene_of(mesh: Mesh):
    o3d = require("dense", "mesh checks")
    scene = o3d.t.geometry.RaycastingScene()
    if len(mesh):
        scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(mesh.triangles.astype(np.uint32)),
        )
    return o3d, scene


def distance_to_mesh(points: FloatArray, mesh: Mesh) -> FloatArray:
    """Distance (m) from each point (N, 3) to the mesh's surface (inf for an empty mesh)."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if not len(mesh):
        return np.full(len(p), np.inf)
    o3d, scene = _scene_of(mesh)
    return scene.compute_distance(o3d.core.Tensor(p)).numpy().astype(float)


def _summary(d: FloatArray) -> dict:
    d = d[np.isfinite(d)]
    if not len(d):
        return {"n": 0, "median_m": None, "mean_m": None, "p90_m": None}
    return {
        "n": int(len(d)),
        "median_m": float(np.median(d)),
        "mean_m": float(np.mean(d)),
        "p90_m": float(np.percentile(d, 90)),
    }


def accuracy(mesh: Mesh, surface_distance) -> dict:
    """Distances of the mesh's vertices from the true surfaces (``surface_distance``: points
    -> metres, e.g. :meth:`iloco.sim.scene.Scene.surface_distance`)."""
    return _summary(np.asarray(surface_distance(mesh.vertices), dtype=float))


def completeness(true_points: FloatArray, mesh: Mesh, within_m: float = 0.03) -> dict:
    """The share of the true visible surface (points on it) within ``within_m`` of the mesh."""
    d = distance_to_mesh(true_points, mesh)
    return {
        "within_m": within_m,
        "fraction": float(np.mean(d <= within_m)) if len(d) else None,
        "points": int(len(d)),
        "median_m": float(np.median(d)) if len(d) else None,
    }


def mesh_difference(a: Mesh, b: Mesh, samples: int = 100_000, seed: int = 0) -> dict:
    """Points sampled on ``a``'s surface, their distance to ``b``'s."""
    return _summary(distance_to_mesh(a.sample(samples, seed), b))


def back_project(
    depth: NDArray, K: Intrinsics, T_world_from_cam: FloatArray, stride: int = 1
) -> FloatArray:
    """The depth map's valid pixels (every ``stride``-th) as world points (N, 3)."""
    d = np.asarray(depth, dtype=float)[::stride, ::stride]
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    ok = np.isfinite(d) & (d > 0)
    return transform_points(T_world_from_cam, backproject(u[ok], v[ok], d[ok], K))


def depth_agreement(
    mesh: Mesh,
    views: Iterable[tuple[RgbdFrame, FloatArray]],
    stride: int = 4,
    max_depth_m: float = 4.0,
) -> dict:
    """Median |depth rendered from the mesh - depth measured| over the frames' pixels that
    have both (each frame seen from its pose); what the report calls the mesh's agreement
    with the depth."""
    o3d, scene = _scene_of(mesh)
    diffs: list[FloatArray] = []
    for frame, T in views:
        if frame.depth is None or not len(mesh):
            continue
        K = frame.depth_intrinsics
        d = np.asarray(frame.depth, dtype=float)[::stride, ::stride]
        v, u = np.mgrid[0 : frame.depth.shape[0] : stride, 0 : frame.depth.shape[1] : stride]
        ok = np.isfinite(d) & (d > 0) & (d <= max_depth_m)
        if frame.confidence is not None:
            ok &= frame.confidence[::stride, ::stride] >= 1
        rays_cam = backproject(u[ok], v[ok], np.ones(ok.sum()), K)  # z = 1: t_hit is depth
        T = np.asarray(T, dtype=float)
        dirs = rays_cam @ T[:3, :3].T  # unnormalised: t_hit is then the depth along z
        origins = np.broadcast_to(T[:3, 3], dirs.shape)
        rays = np.hstack([origins, dirs]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
        good = np.isfinite(hit)
        diffs.append(np.abs(hit[good] - d[ok][good]))
    all_d = np.concatenate(diffs) if diffs else np.zeros(0)
    out = _summary(all_d)
    out["frames"] = len(diffs)
    return out
