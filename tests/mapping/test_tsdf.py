"""TSDF fusion on small known geometry: a wall seen from a few poses comes out where it is,
the masks keep what they should, and a refusion moves the surface with the poses."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.optional import MissingPart, require

try:  # the dense extra (Open3D) and its system libraries; without them, say what mends it
    require("dense", "the dense map's tests")
except MissingPart as err:
    pytest.skip(str(err), allow_module_level=True)

from iloco.config import DenseMapConfig
from iloco.eval.mesh import distance_to_mesh
from iloco.geometry import se3_exp
from iloco.mapping.tsdf import DenseMap, Mesh, fusable_depth
from iloco.sim.render import render_depth
from iloco.sim.scene import build_scene
from iloco.types import Intrinsics, RgbdFrame

K = Intrinsics(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120)


def _wall_frame(distance: float = 1.5, colour=(200, 40, 40)) -> RgbdFrame:
    """A flat wall ``distance`` in front of the camera, filling the view."""
    depth = np.full((K.height, K.width), distance, np.float32)
    rgb = np.empty((K.height, K.width, 3), np.uint8)
    rgb[:] = colour
    return RgbdFrame(0.0, K, rgb, depth, np.full(depth.shape, 2, np.uint8))


def _pose(x: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return se3_exp(np.array([0.0, yaw, 0.0, x, 0.0, 0.0]))


def test_a_wall_seen_from_three_poses_is_meshed_where_it_is() -> None:
    dense = DenseMap(DenseMapConfig(voxel_m=0.02))
    for i, x in enumerate((-0.1, 0.0, 0.1)):
        frame = _wall_frame(1.5)
        # Each camera is x metres to the side, so the wall stays at z = 1.5 in the world.
        dense.add(i, frame, _pose(x))
    mesh = dense.mesh()
    assert len(mesh) > 1000
    z = mesh.vertices[:, 2]
    assert np.median(np.abs(z - 1.5)) < 0.005  # the surface, not the truncation band
    # Its colour is the wall's.
    assert np.all(np.abs(np.median(mesh.colours, axis=0) - (200, 40, 40)) <= 2)
    # Mesh helpers: an area of the wall's size, points sampled on it lie on it.
    width = 1.5 * K.width / K.fx
    assert 0.5 * width**2 < mesh.area() < 1.5 * width * (width + 0.2)
    assert np.abs(mesh.sample(500)[:, 2] - 1.5).max() < 0.02


def test_the_depth_fused_drops_nan_far_near_and_doubtful_pixels() -> None:
    frame = _wall_frame(2.0)
    depth = frame.depth.copy()
    depth[0, 0], depth[0, 1], depth[0, 2] = np.nan, 9.0, 0.05
    confidence = frame.confidence.copy()
    confidence[1, 0], confidence[1, 1] = 0, 1
    frame = RgbdFrame(0.0, K, frame.colour, depth, confidence)
    kept = fusable_depth(frame, DenseMapConfig(min_confidence=1, max_depth_m=4.0))
    assert kept[0, :3].tolist() == [0.0, 0.0, 0.0] and kept[1, 0] == 0.0
    assert kept[1, 1] == pytest.approx(2.0) and kept[5, 5] == pytest.approx(2.0)
    strict = fusable_depth(frame, DenseMapConfig(min_confidence=2))
    assert strict[1, 1] == 0.0


def test_a_frame_with_no_usable_depth_adds_nothing_and_one_view_alone_is_not_surface() -> None:
    nothing = _wall_frame(9.0)  # all beyond the 4 m range
    dense = DenseMap(DenseMapConfig(voxel_m=0.03))
    dense.add(0, nothing, _pose())
    assert len(dense.mesh()) == 0
    dense.add(1, _wall_frame(1.5), _pose())
    assert len(dense.mesh()) == 0  # seen once: min_weight 2 keeps it out
    dense.add(2, _wall_frame(1.5), _pose())
    assert len(dense.mesh()) > 100
    once = DenseMap(DenseMapConfig(voxel_m=0.03, min_weight=1))
    once.add(0, _wall_frame(1.5), _pose())
    assert len(once.mesh()) > 100


def test_refusing_with_moved_poses_moves_the_surface_and_max_shift_sees_it() -> None:
    frames = {i: _wall_frame(1.5) for i in range(2)}
    dense = DenseMap(DenseMapConfig(voxel_m=0.03))
    for i, frame in frames.items():
        dense.add(i, frame, _pose())
    before = dense.mesh()
    moved = {i: _pose() @ se3_exp(np.array([0, 0, 0, 0, 0, -0.2])) for i in frames}
    assert dense.max_shift(moved) == pytest.approx(0.2, abs=1e-9)
    # A turn moves a point 2 m ahead more than the camera: max_shift counts it.
    turned = {i: _pose(yaw=np.radians(5)) for i in frames}
    assert dense.max_shift(turned) == pytest.approx(2 * 2 * np.sin(np.radians(2.5)), rel=1e-6)
    dense.refuse(moved, frames.__getitem__)
    after = dense.mesh()
    assert dense.refusions == 1
    assert np.median(before.vertices[:, 2]) == pytest.approx(1.5, abs=0.01)
    assert np.median(after.vertices[:, 2]) == pytest.approx(1.3, abs=0.01)


def test_a_room_rendered_from_true_poses_is_within_a_centimetre_of_its_boxes() -> None:
    """The real renderer's depth (no noise) of the simulator's room: the fused surface is
    on the scene's boxes, point-to-triangle distances are exact."""
    scene = build_scene("room", seed=0)
    cam_k = Intrinsics(fx=200.0, fy=200.0, cx=159.5, cy=119.5, width=320, height=240)
    # The room is 6 x 5 m, z up; cameras at 1.4 m looking along +x, then turning.
    R0 = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    dense = DenseMap(DenseMapConfig(voxel_m=0.02, colour=False))
    for i, yaw in enumerate(np.radians([0, 30, 60, 90])):
        c, s = np.cos(yaw), np.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R0
        T[:3, 3] = (2.0, 1.5, 1.4)
        depth, confidence = render_depth(scene, cam_k, T)
        dense.add(i, RgbdFrame(0.0, cam_k, None, depth, confidence), T)
    mesh = dense.mesh()
    d = scene.surface_distance(mesh.vertices)
    assert len(mesh) > 1000 and np.median(d) < 0.01 and np.percentile(d, 90) < 0.02
    # And the distances to a mesh: a point on it is 0, one 10 cm along its normal is 10 cm.
    on = mesh.vertices[::500]
    assert distance_to_mesh(on, mesh).max() < 1e-4
    off = on + 0.1 * mesh.normals[::500] / np.linalg.norm(mesh.normals[::500], axis=1)[:, None]
    assert np.median(distance_to_mesh(off, mesh)) == pytest.approx(0.1, abs=0.01)


def test_a_mesh_moved_by_a_transform_and_back_is_the_same() -> None:
    rng = np.random.default_rng(0)
    mesh = Mesh(rng.normal(size=(10, 3)), np.array([[0, 1, 2], [3, 4, 5]]), None, None)
    T = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, -0.5]))
    back = mesh.transformed(T).transformed(np.linalg.inv(T))
    assert np.allclose(back.vertices, mesh.vertices)
    assert mesh.transformed(T).area() == pytest.approx(mesh.area())


def test_box_size_measures_a_room_however_it_lies_in_the_axes() -> None:
    """Corners of a 6 x 4 x 2.5 m box turned 30 deg about z: its size, not the axes' box."""
    corners = np.array([[x, y, z] for x in (0, 6) for y in (0, 4) for z in (0, 2.5)], float)
    edges = np.vstack(
        [
            corners[i] + t * (corners[j] - corners[i])
            for i in range(8)
            for j in range(8)
            for t in np.linspace(0, 1, 30)
            if np.sum(corners[i] != corners[j]) == 1
        ]
    )
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    turned = edges @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    mesh = Mesh(turned, np.zeros((0, 3), np.int64))
    a, b, h = mesh.box_size((0, 0, 1))
    assert (a, b, h) == pytest.approx((6.0, 4.0, 2.5), abs=1e-6)
