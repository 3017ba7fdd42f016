"""The dense map and the keyframes in the formats people take them elsewhere in.

Meshes: PLY (binary, with colours and normals; a point cloud too), OBJ (vertex colours as the
common ``v x y z r g b`` extension) and GLB (binary glTF 2.0: positions, normals, colours,
indices), all written here with no engine, so that what is written is exactly what is said.
Keyframes for view synthesis: a nerfstudio ``transforms.json`` and a COLMAP text model, both
from the keyframes' pictures and our poses.

Conventions (the usual source of silent mistakes): our poses are camera-to-world with OpenCV
camera axes (x right, y down, z forward), and our pixel coordinates put the first pixel's
centre at (0, 0), as OpenCV does; COLMAP and nerfstudio put it at (0.5, 0.5), so their
principal points (and COLMAP's keypoints) are ours plus half a pixel (:data:`PIXEL_CENTRE`).
nerfstudio wants camera-to-world with OpenGL axes (x right, y up, z back), so its matrix is
ours times diag(1, -1, -1, 1). COLMAP wants world-to-camera, OpenCV axes, as a quaternion
(w, x, y, z) and a translation. GLB keeps the run's world axes (a gravity-aligned world is
z-up; glTF viewers take y as up, so a room may lie on its side there).
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from iloco.mapping.tsdf import Mesh
from iloco.types import RgbdFrame

FloatArray = NDArray[np.float64]

MESH_FORMATS = ("ply", "obj", "glb")
#: Our pixel coordinates to COLMAP's and nerfstudio's (the first pixel's centre at 0.5).
PIXEL_CENTRE = 0.5
#: OpenCV camera axes to OpenGL's (nerfstudio, Blender): y and z flipped.
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def decimated(mesh: Mesh, target_triangles: int) -> Mesh:
    """The mesh simplified to about ``target_triangles`` (quadric decimation, Open3D)."""
    if target_triangles <= 0 or len(mesh) <= target_triangles:
        return mesh
    from iloco.optional import require

    o3d = require("dense", "mesh decimation")
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles)
    )
    if mesh.colours is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(mesh.colours / 255.0)
    m = m.simplify_quadric_decimation(int(target_triangles))
    m.compute_vertex_normals()
    colours = None
    if mesh.colours is not None and m.has_vertex_colors():
        colours = np.clip(np.asarray(m.vertex_colors) * 255 + 0.5, 0, 255).astype(np.uint8)
    return Mesh(
        np.asarray(m.vertices), np.asarray(m.triangles, dtype=np.int64), colours,
        np.asarray(m.vertex_normals),
    )  # fmt: skip


def read_mesh(path: str | Path) -> Mesh:
    """A mesh file (PLY, OBJ, GLB: what Open3D reads) as a :class:`Mesh`, with its colours."""
    from iloco.optional import require

    o3d = require("dense", "reading a mesh")
    m = o3d.io.read_triangle_mesh(str(path))
    colours = None
    if m.has_vertex_colors():
        colours = np.clip(np.asarray(m.vertex_colors) * 255 + 0.5, 0, 255).astype(np.uint8)
    return Mesh(np.asarray(m.vertices), np.asarray(m.triangles, dtype=np.int64), colours)


def write_mesh(path: str | Path, mesh: Mesh) -> Path:
    """Write ``mesh`` as its suffix says (.ply, .obj, .glb)."""
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    writers = {"ply": write_ply, "obj": write_obj, "glb": write_glb}
    if kind not in writers:
        raise ValueError(f"{path.name}: a mesh is written as {', '.join(MESH_FORMATS)}")
    if not len(mesh):
        raise ValueError(f"{path.name}: the mesh is empty (no surface was seen twice)")
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    writers[kind](partial, mesh)
    partial.replace(path)  # a cut-off write never leaves a half file under the name
    return path


def write_ply(path: str | Path, mesh: Mesh, points_only: bool = False) -> None:
    """Binary little-endian PLY: float32 positions, float32 normals and uint8 colours where
    the mesh has them, int32 triangles (none with ``points_only``: a point cloud)."""
    n = len(mesh.vertices)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if mesh.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.colours is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.zeros(n, dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = mesh.vertices.T
    if mesh.normals is not None:
        vertex["nx"], vertex["ny"], vertex["nz"] = mesh.normals.T
    if mesh.colours is not None:
        vertex["red"], vertex["green"], vertex["blue"] = mesh.colours.T
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by iloco"]
    header.append(f"element vertex {n}")
    header += [f"property {types[t]} {name}" for name, t in fields]
    faces = None
    if not points_only:
        faces = np.zeros(len(mesh.triangles), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        faces["n"] = 3
        faces["v"] = mesh.triangles
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertex.tobytes())
        if faces is not None:
            f.write(faces.tobytes())


def write_obj(path: str | Path, mesh: Mesh) -> None:
    """Wavefront OBJ: ``v x y z [r g b]`` (colours in [0, 1]), ``vn``, 1-based ``f``."""
    with open(path, "w", encoding="ascii") as f:
        f.write("# written by iloco\n")
        if mesh.colours is not None:
            rows = np.hstack([mesh.vertices, mesh.colours / 255.0])
            np.savetxt(f, rows, fmt="v %.6f %.6f %.6f %.4f %.4f %.4f")
        else:
            np.savetxt(f, mesh.vertices, fmt="v %.6f %.6f %.6f")
        if mesh.normals is not None:
            np.savetxt(f, mesh.normals, fmt="vn %.5f %.5f %.5f")
            t = mesh.triangles + 1
            np.savetxt(f, np.repeat(t, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")
        else:
            np.savetxt(f, mesh.triangles + 1, fmt="f %d %d %d")


def write_glb(path: str | Path, mesh: Mesh) -> None:
    """Binary glTF 2.0, one mesh primitive: POSITION, NORMAL, COLOR_0 (normalised uint8,
    padded to 4 bytes a vertex as glTF requires), uint32 indices."""
    positions = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
    blobs: list[bytes] = []
    views: list[dict] = []
    accessors: list[dict] = []
    attributes: dict[str, int] = {}

    def add(data: np.ndarray, target: int, accessor: dict) -> int:
        offset = sum(len(b) for b in blobs)
        raw = data.tobytes()
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw), "target": target})
        blobs.append(raw + b"\0" * (-len(raw) % 4))
        accessors.append({"bufferView": len(views) - 1, **accessor})
        return len(accessors) - 1

    n = len(positions)
    lo = positions.min(axis=0).tolist() if n else [0, 0, 0]
    hi = positions.max(axis=0).tolist() if n else [0, 0, 0]
    attributes["POSITION"] = add(
        positions, 34962,
        {"componentType": 5126, "count": n, "type": "VEC3", "min": lo, "max": hi},
    )  # fmt: skip
    if mesh.normals is not None:
        normals = np.ascontiguousarray(mesh.normals, dtype=np.float32)
        vec3 = {"componentType": 5126, "count": n, "type": "VEC3"}
        attributes["NORMAL"] = add(normals, 34962, vec3)
    if mesh.colours is not None:
        rgba = np.full((n, 4), 255, np.uint8)
        rgba[:, :3] = mesh.colours
        attributes["COLOR_0"] = add(
            rgba, 34962,
            {"componentType": 5121, "normalized": True, "count": n, "type": "VEC4"},
        )  # fmt: skip
    indices = np.ascontiguousarray(mesh.triangles, dtype=np.uint32).reshape(-1)
    index = add(indices, 34963, {"componentType": 5125, "count": len(indices), "type": "SCALAR"})
    binary = b"".join(blobs)
    doc = {
        "asset": {"version": "2.0", "generator": "iloco"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": attributes, "indices": index, "mode": 4}]}],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": views,
        "accessors": accessors,
    }
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, total))
        f.write(struct.pack("<I4s", len(text), b"JSON") + text)
        f.write(struct.pack("<I4s", len(binary), b"BIN\0") + binary)


@dataclass(frozen=True, eq=False)
class View:
    """A keyframe as the view-synthesis exports take it: its pictures, its camera-to-world
    pose (OpenCV axes), and optionally its features' pixels (in the colour picture) and their
    world points (for COLMAP's ``points3D.txt``)."""

    key: int
    frame: RgbdFrame
    T_world_from_cam: FloatArray
    keypoints: NDArray[np.float32] | None = None
    points_world: FloatArray | None = None

    @property
    def name(self) -> str:
        return f"keyframe-{self.key:06d}.png"


def _write_pictures(folder: Path, views: Sequence[View]) -> None:
    """Colour as PNG under ``images/``, depth as uint16 millimetres under ``depth/`` at the
    colour's size (nearest neighbour: what nerfstudio's depth loader expects)."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    for v in views:
        f = v.frame
        if f.colour is None:
            raise ValueError(f"keyframe {v.key} has no colour: the view exports need pictures")
        cv2.imwrite(str(folder / "images" / v.name), np.ascontiguousarray(f.colour[:, :, ::-1]))
        if f.depth is not None:
            K = f.intrinsics
            d = cv2.resize(f.depth, (K.width, K.height), interpolation=cv2.INTER_NEAREST)
            mm = np.where(np.isfinite(d), np.clip(d * 1000.0 + 0.5, 0, 65535), 0)
            cv2.imwrite(str(folder / "depth" / v.name), mm.astype(np.uint16))


def write_nerfstudio(folder: str | Path, views: Sequence[View]) -> Path:
    """``transforms.json`` (nerfstudio's format) and the pictures it names; one camera per
    frame (``fl_x`` ... per frame), so views of differing intrinsics are exact."""
    folder = Path(folder)
    _write_pictures(folder, views)
    frames = []
    for v in views:
        K = v.frame.intrinsics
        entry = {
            "file_path": f"images/{v.name}",
            "transform_matrix": (np.asarray(v.T_world_from_cam) @ CV_TO_GL).tolist(),
            "fl_x": K.fx, "fl_y": K.fy, "cx": K.cx + PIXEL_CENTRE, "cy": K.cy + PIXEL_CENTRE,
            "w": K.width, "h": K.height,
        }  # fmt: skip
        if v.frame.depth is not None:
            entry["depth_file_path"] = f"depth/{v.name}"
        frames.append(entry)
    doc = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0}
    doc["depth_unit_scale_factor"] = 0.001
    doc["frames"] = frames
    path = folder / "transforms.json"
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def write_colmap(
    folder: str | Path, views: Sequence[View], cloud: Mesh | None = None, max_points: int = 100_000
) -> Path:
    """A COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) under
    ``sparse/0`` and the pictures under ``images/``; each view its own PINHOLE camera, each
    feature point seen by its own keyframe (track of one); ``cloud``: a mesh whose vertices
    (at most ``max_points``, evenly picked) join the points with no track (the start a
    Gaussian-splatting trainer takes where there are no features)."""
    folder = Path(folder)
    _write_pictures(folder, views)
    model = folder / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    cameras, images, points = [], [], []
    next_point = 1
    for i, v in enumerate(views, start=1):
        K = v.frame.intrinsics
        cx, cy = K.cx + PIXEL_CENTRE, K.cy + PIXEL_CENTRE
        params = f"{K.fx:.6f} {K.fy:.6f} {cx:.6f} {cy:.6f}"
        cameras.append(f"{i} PINHOLE {K.width} {K.height} {params}")
        T_cw = np.linalg.inv(np.asarray(v.T_world_from_cam, dtype=float))
        x, y, z, w = Rotation.from_matrix(T_cw[:3, :3]).as_quat()
        t = T_cw[:3, 3]
        images.append(
            f"{i} {w:.9f} {x:.9f} {y:.9f} {z:.9f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {i} {v.name}"
        )
        observations = []
        if v.keypoints is not None and v.points_world is not None:
            colour = v.frame.colour
            for j, (uv, X) in enumerate(zip(v.keypoints, v.points_world, strict=True)):
                x, y = uv[0] + PIXEL_CENTRE, uv[1] + PIXEL_CENTRE
                observations.append(f"{x:.3f} {y:.3f} {next_point}")
                u = int(np.clip(round(float(uv[0])), 0, K.width - 1))
                r = int(np.clip(round(float(uv[1])), 0, K.height - 1))
                rgb = colour[r, u] if colour is not None else (128, 128, 128)
                points.append(
                    f"{next_point} {X[0]:.6f} {X[1]:.6f} {X[2]:.6f} "
                    f"{int(rgb[0])} {int(rgb[1])} {int(rgb[2])} 0 {i} {j}"
                )
                next_point += 1
        images.append(" ".join(observations))
    if cloud is not None and len(cloud.vertices):
        pick = np.unique(np.linspace(0, len(cloud.vertices) - 1, max_points).astype(int))
        grey = np.full((len(cloud.vertices), 3), 128, np.uint8)
        rgb = cloud.colours if cloud.colours is not None else grey
        for X, c in zip(cloud.vertices[pick], rgb[pick], strict=True):
            points.append(f"{next_point} {X[0]:.6f} {X[1]:.6f} {X[2]:.6f} {c[0]} {c[1]} {c[2]} 0")
            next_point += 1
    header = "# written by iloco\n"
    (model / "cameras.txt").write_text(header + "\n".join(cameras) + "\n")
    (model / "images.txt").write_text(header + "\n".join(images) + "\n")
    (model / "points3D.txt").write_text(header + "\n".join(points) + ("\n" if points else ""))
    return model
