"""The exports read back by their own formats' readers, and the reprojection check: a view's
depth points projected with the exported poses and intrinsics into another view land where
our own projection puts them (an axis or convention mistake moves them by far more)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from iloco.optional import MissingPart, require

try:  # the dense extra (Open3D) and its system libraries; without them, say what mends it
    require("dense", "the dense map's tests")
except MissingPart as err:
    pytest.skip(str(err), allow_module_level=True)

from iloco.config import DenseMapConfig
from iloco.geometry import invert_pose, transform_points
from iloco.mapping.export import (
    CV_TO_GL,
    PIXEL_CENTRE,
    View,
    write_colmap,
    write_mesh,
    write_nerfstudio,
    write_ply,
)
from iloco.mapping.tsdf import DenseMap
from iloco.sim.render import default_intrinsics, render_colour, render_depth
from iloco.sim.scene import build_scene
from iloco.types import RgbdFrame

COLOUR_K = default_intrinsics(320, 180)
DEPTH_K = COLOUR_K.scaled(160, 90)


def _pose(yaw_deg: float, x: float) -> np.ndarray:
    """A camera at (x, 1.5, 1.4) in the room, looking along +x turned by ``yaw_deg``."""
    R0 = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R0
    T[:3, 3] = (x, 1.5, 1.4)
    return T


@pytest.fixture(scope="module")
def views() -> list[View]:
    """Two covisible views of the simulator's room, from its real renderer."""
    scene = build_scene("room", seed=0)
    out = []
    for key, (yaw, x) in enumerate([(0.0, 3.0), (15.0, 3.3)]):
        T = _pose(yaw, x)
        colour = render_colour(scene, COLOUR_K, T)
        depth, confidence = render_depth(scene, DEPTH_K, T)
        frame = RgbdFrame(float(key), COLOUR_K, colour, depth, confidence)
        # Features: a grid of pixels with depth, and their world points.
        v, u = np.mgrid[10:180:20, 10:320:20]
        d = depth[v // 2, u // 2]
        ok = np.isfinite(d)
        pix = np.stack([u[ok], v[ok]], 1).astype(np.float32)
        cam = np.stack(
            [
                (pix[:, 0] - COLOUR_K.cx) / COLOUR_K.fx * d[ok],
                (pix[:, 1] - COLOUR_K.cy) / COLOUR_K.fy * d[ok],
                d[ok],
            ],
            1,
        )
        out.append(View(key, frame, T, pix, transform_points(T, cam)))
    return out


@pytest.fixture(scope="module")
def mesh(views):
    dense = DenseMap(DenseMapConfig(voxel_m=0.04))
    for v in views:
        dense.add(v.key, v.frame, v.T_world_from_cam)
    return dense.mesh()


def _project(K, T_cam_from_world, points):
    cam = transform_points(T_cam_from_world, points)
    return np.stack([K[0] * cam[:, 0] / cam[:, 2] + K[2], K[1] * cam[:, 1] / cam[:, 2] + K[3]], 1)


def _depth_points(view: View) -> np.ndarray:
    """The view's depth pixels as world points, with our pose."""
    d = view.frame.depth
    v, u = np.mgrid[0 : d.shape[0] : 4, 0 : d.shape[1] : 4]
    z = d[::4, ::4]
    ok = np.isfinite(z)
    K = DEPTH_K
    cam = np.stack([(u[ok] - K.cx) / K.fx * z[ok], (v[ok] - K.cy) / K.fy * z[ok], z[ok]], 1)
    return transform_points(view.T_world_from_cam, cam)


def _ours(points, view: View) -> np.ndarray:
    K = view.frame.intrinsics
    return _project((K.fx, K.fy, K.cx, K.cy), invert_pose(view.T_world_from_cam), points)


@pytest.mark.parametrize("suffix", ["ply", "obj", "glb"])
def test_each_mesh_format_reads_back_in_open3d(tmp_path, mesh, suffix) -> None:
    import open3d as o3d

    path = write_mesh(tmp_path / f"room.{suffix}", mesh)
    back = o3d.io.read_triangle_mesh(str(path))
    assert len(back.triangles) == len(mesh) > 1000
    # A reader may order (or split) the vertices its own way: each vertex read back is one of
    # ours, with its colour, and each triangle has our corners.
    from scipy.spatial import cKDTree

    positions = np.asarray(back.vertices)
    dist, which = cKDTree(mesh.vertices).query(positions)
    assert dist.max() < 1e-5 and len(np.unique(which)) == len(mesh.vertices)
    corners = np.sort(which[np.asarray(back.triangles)], axis=1)
    assert {tuple(t) for t in corners} == {tuple(t) for t in np.sort(mesh.triangles, axis=1)}
    assert back.has_vertex_colors()
    colours = np.asarray(back.vertex_colors) * 255
    assert np.abs(colours - mesh.colours[which]).max() <= 1.0


def test_an_empty_mesh_is_refused_not_written_as_an_invalid_file(tmp_path) -> None:
    from iloco.mapping.tsdf import Mesh

    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    for suffix in ("ply", "obj", "glb"):
        with pytest.raises(ValueError, match="empty"):
            write_mesh(tmp_path / f"none.{suffix}", empty)
        assert not (tmp_path / f"none.{suffix}").exists()


def test_the_point_cloud_reads_back_and_a_bad_suffix_is_refused(tmp_path, mesh) -> None:
    import open3d as o3d

    write_ply(tmp_path / "cloud.ply", mesh, points_only=True)
    cloud = o3d.io.read_point_cloud(str(tmp_path / "cloud.ply"))
    assert len(cloud.points) == len(mesh.vertices) and cloud.has_colors()
    with pytest.raises(ValueError, match="ply, obj, glb"):
        write_mesh(tmp_path / "room.stl", mesh)


def test_nerfstudio_transforms_follow_its_schema_and_reproject_within_2_px(tmp_path, views):
    path = write_nerfstudio(tmp_path / "ns", views)
    doc = json.loads(path.read_text())
    assert doc["camera_model"] == "OPENCV" and len(doc["frames"]) == len(views)
    for entry, view in zip(doc["frames"], views, strict=True):
        for key in (
            "file_path",
            "depth_file_path",
            "transform_matrix",
            "fl_x",
            "fl_y",
            "cx",
            "cy",
            "w",
            "h",
        ):
            assert key in entry
        image = cv2.imread(str(path.parent / entry["file_path"]))
        assert image.shape[:2] == (entry["h"], entry["w"])
        depth = cv2.imread(str(path.parent / entry["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == image.shape[:2]
        # Depth in millimetres (depth_unit_scale_factor 0.001) where the view has depth.
        z = view.frame.depth[45, 80]
        assert depth[90, 160] * doc["depth_unit_scale_factor"] == pytest.approx(z, abs=0.002)
        M = np.array(entry["transform_matrix"])
        assert M.shape == (4, 4) and np.allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-9)
    # The reprojection check, view 0's depth into view 1.
    points = _depth_points(views[0])
    entry = doc["frames"][1]
    T_world_from_cam = np.array(entry["transform_matrix"]) @ CV_TO_GL  # OpenGL axes undone
    theirs = _project(
        (entry["fl_x"], entry["fl_y"], entry["cx"], entry["cy"]),
        invert_pose(T_world_from_cam),
        points,
    )
    ours = _ours(points, views[1])
    inside = (ours[:, 0] >= 0) & (ours[:, 0] < 320) & (ours[:, 1] >= 0) & (ours[:, 1] < 180)
    assert inside.sum() > 100  # covisible
    # Within 2 px, and exactly half a pixel off: their first pixel's centre is at 0.5.
    assert np.abs(theirs[inside] - ours[inside] - PIXEL_CENTRE).max() < 0.05


def test_the_colmap_model_reads_back_in_pycolmap_and_reprojects_within_2_px(tmp_path, views, mesh):
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap reads the COLMAP model back")
    model = write_colmap(tmp_path / "colmap", views, cloud=mesh, max_points=500)
    rec = pycolmap.Reconstruction(str(model))
    assert len(rec.images) == len(views) and len(rec.cameras) == len(views)
    features = sum(len(v.keypoints) for v in views)
    assert len(rec.points3D) == features + 500
    points = _depth_points(views[0])
    by_name = {im.name: im for im in rec.images.values()}
    image = by_name[views[1].name]
    assert (tmp_path / "colmap" / "images" / image.name).is_file()
    pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
    cam = rec.cameras[image.camera_id]
    in_cam = transform_points(np.vstack([pose.matrix(), [0, 0, 0, 1]]), points)
    theirs = cam.img_from_cam(in_cam)
    ours = _ours(points, views[1])
    inside = (ours[:, 0] >= 0) & (ours[:, 0] < 320) & (ours[:, 1] >= 0) & (ours[:, 1] < 180)
    assert inside.sum() > 100
    # Within 2 px, and exactly half a pixel off: their first pixel's centre is at 0.5.
    assert np.abs(theirs[inside] - ours[inside] - PIXEL_CENTRE).max() < 0.05
    # A feature's 3D point, seen by its own keyframe, projects onto its keypoint.
    point = next(p for p in rec.points3D.values() if p.track.length() == 1)
    element = point.track.elements[0]
    seen = rec.images[element.image_id]
    xy = seen.points2D[element.point2D_idx].xy
    pose = seen.cam_from_world() if callable(seen.cam_from_world) else seen.cam_from_world
    uv = rec.cameras[seen.camera_id].img_from_cam(
        transform_points(np.vstack([pose.matrix(), [0, 0, 0, 1]]), point.xyz[None])
    )
    assert np.abs(uv[0] - xy).max() < 0.01
