"""Pictures of a mesh with no display: rays cast into it (Open3D's ``RaycastingScene``),
shaded by the light on each face and its colour.

Two views, as a report shows a room: from above (orthographic, the ceiling cut away so that
the floor plan shows) and in perspective (from above a corner of the bounding box, looking at
its middle, the ceiling cut away too).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from iloco.mapping.tsdf import Mesh
from iloco.optional import require

FloatArray = NDArray[np.float64]
#: The top part of the mesh (along "up") left out, so that the inside shows.
CUTAWAY = 0.25


def _cut_ceiling(mesh: Mesh, up: FloatArray, cutaway: float) -> Mesh:
    """The mesh without the triangles in the top ``cutaway`` of its height."""
    height = mesh.vertices @ up
    lo, hi = float(height.min()), float(height.max())
    keep = (height[mesh.triangles] <= hi - cutaway * (hi - lo)).all(axis=1)
    return Mesh(mesh.vertices, mesh.triangles[keep], mesh.colours, mesh.normals)


def _basis(up: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors spanning the plane normal to ``up``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ up) * up
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def _shade(mesh: Mesh, hits: dict, rays: NDArray, light: FloatArray) -> NDArray[np.uint8]:
    """RGB per ray: the face's colour (its vertices' mean, grey without colours) times a
    Lambert term; white where nothing is hit."""
    ids = hits["primitive_ids"].numpy().astype(np.int64)
    hit = ids != np.iinfo(np.uint32).max
    out = np.full((*ids.shape, 3), 255, np.uint8)
    if not hit.any():
        return out
    tri = mesh.triangles[ids[hit]]
    normals = hits["primitive_normals"].numpy()[hit].astype(float)
    view = -rays[hit][:, 3:6]
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    normals *= np.sign(np.sum(normals * view, axis=1, keepdims=True))  # faces lit from our side
    lambert = 0.35 + 0.65 * np.clip(normals @ light, 0, 1)
    if mesh.colours is not None:
        base = mesh.colours[tri].astype(float).mean(axis=1)
    else:
        base = np.full((len(tri), 3), 200.0)
    out[hit] = np.clip(base * lambert[:, None], 0, 255).astype(np.uint8)
    return out


def render(
    mesh: Mesh,
    view: str = "top",
    up: Sequence[float] = (0.0, 0.0, 1.0),
    width: int = 640,
    height: int = 480,
    cutaway: float = CUTAWAY,
) -> NDArray[np.uint8]:
    """The mesh as an RGB picture (height, width, 3): ``view`` "top" or "perspective"."""
    o3d = require("dense", "rendering the mesh")
    up_v = np.asarray(up, dtype=float)
    up_v /= np.linalg.norm(up_v)
    shown = _cut_ceiling(mesh, up_v, cutaway) if len(mesh) else mesh
    if not len(shown):
        return np.full((height, width, 3), 255, np.uint8)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(shown.vertices.astype(np.float32)),
        o3d.core.Tensor(shown.triangles.astype(np.uint32)),
    )
    lo, hi = shown.vertices.min(axis=0), shown.vertices.max(axis=0)
    centre, size = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    e1, e2 = _basis(up_v)
    if view == "top":
        # Orthographic, looking down: the bounding box's footprint fills the picture.
        span1 = np.ptp(shown.vertices @ e1)
        span2 = np.ptp(shown.vertices @ e2)
        scale = 1.05 * max(span1 / width, span2 / height)
        u = (np.arange(width) - width / 2 + 0.5) * scale
        v = (np.arange(height) - height / 2 + 0.5) * scale
        uu, vv = np.meshgrid(u, -v)
        origins = centre + size * up_v + uu[..., None] * e1 + vv[..., None] * e2
        dirs = np.broadcast_to(-up_v, origins.shape)
    elif view == "perspective":
        eye = centre + 0.6 * size * (0.7 * e1 + 0.5 * e2) / np.linalg.norm(0.7 * e1 + 0.5 * e2)
        eye = eye + 0.45 * size * up_v
        forward = centre - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up_v)
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        f = 0.9 * width  # about 58 degrees across
        u = np.arange(width) - width / 2 + 0.5
        v = np.arange(height) - height / 2 + 0.5
        uu, vv = np.meshgrid(u, v)
        dirs = forward + (uu[..., None] * right + vv[..., None] * down) / f
        origins = np.broadcast_to(eye, dirs.shape)
    else:
        raise ValueError(f"view must be top or perspective, not {view!r}")
    rays = np.concatenate([origins, dirs], axis=-1).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    light = up_v * 0.8 + 0.45 * e1 + 0.3 * e2
    return _shade(shown, hits, rays, light / np.linalg.norm(light))


def png_bytes(image: NDArray[np.uint8]) -> bytes:
    """An RGB picture as PNG."""
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:
        raise OSError("PNG encoding failed")
    return data.tobytes()
