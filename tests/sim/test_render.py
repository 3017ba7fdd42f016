"""The simulator's scenes and renderer: exact geometry, sensor models, textures, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.geometry import backproject, invert_pose, make_pose, project, so3_exp, transform_points
from iloco.sim.render import (
    LidarModel,
    default_intrinsics,
    raycast,
    render_colour,
    render_depth,
    sample_texture,
    shade,
)
from iloco.sim.scene import SCENES, Scene, build_scene
from iloco.sim.textures import TEST_TEXTURES, VOCABULARY_TEXTURES, load_texture, pack_textures

COLOUR = default_intrinsics()
DEPTH = COLOUR.scaled(320, 180)


def looking(yaw: float, position, pitch: float = 0.0) -> np.ndarray:
    """Camera pose (OpenCV axes) at ``position`` looking along heading ``yaw`` (rad from +x)."""
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    return make_pose(np.column_stack([right, down, forward]), position)


def box_scene() -> Scene:
    """A 4 x 4 x 3 m room as one inside box, with a solid 0.5 m cube in it."""
    lo = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0]])
    hi = np.array([[4.0, 4.0, 3.0], [2.5, 1.5, 0.5]])
    return Scene(
        name="box",
        seed=0,
        texture_set="test",
        lo=lo,
        hi=hi,
        inside=np.array([True, False]),
        face_texture=np.zeros((2, 6), np.int64),
        face_scale=np.ones((2, 6)),
        texture_names=("noise:0",),
        lights=np.array([[2.0, 2.0, 2.5, 0.8]]),
        ambient=0.3,
        regions=((0.0, 0.0, 4.0, 4.0),),
        waypoints=np.array([[1.0, 1.0, 1.4]]),
        closed=False,
    )


def test_depth_of_a_known_face_is_analytic():
    scene = box_scene()
    T = looking(0.3, [1.0, 2.0, 1.5], pitch=0.1)  # towards the wall x = 4, slightly up
    hits = raycast(scene, DEPTH, T)
    v, u = np.mgrid[0 : DEPTH.height, 0 : DEPTH.width]
    d = T[:3, :3] @ np.stack(
        [(u - DEPTH.cx) / DEPTH.fx, (v - DEPTH.cy) / DEPTH.fy, np.ones(u.shape)]
    ).reshape(3, -1)
    z_wall = ((4.0 - T[0, 3]) / d[0]).reshape(u.shape)
    on_wall = (hits.box == 0) & (hits.face == 1)  # the +x face of the inside box
    assert on_wall.mean() > 0.5
    np.testing.assert_allclose(hits.z[on_wall], z_wall[on_wall], rtol=0, atol=1e-9)
    # The same through render_depth, noise-free, where the sensor returns.
    depth, conf = render_depth(scene, DEPTH, T)
    ok = on_wall & np.isfinite(depth)
    assert ok.sum() > 1000
    np.testing.assert_allclose(depth[ok], z_wall[ok], rtol=1e-6)
    # The cube's top face seen from above: z = height difference when looking straight down.
    T_down = make_pose(np.diag([1.0, -1.0, -1.0]), [2.25, 1.25, 2.0])
    centre = raycast(scene, DEPTH, T_down, u=DEPTH.cx, v=DEPTH.cy)
    assert centre.box == 1 and centre.face == 5
    assert centre.z == pytest.approx(1.5, abs=1e-12)


def test_depth_reprojects_into_a_moved_camera():
    scene = build_scene("room", seed=0)
    T1 = looking(0.4, [1.5, 1.5, 1.4], pitch=-0.15)
    T2 = T1 @ make_pose(so3_exp([0.05, -0.17, 0.03]), [0.3, -0.05, 0.1])
    depth1, _ = render_depth(scene, DEPTH, T1)
    v, u = np.mgrid[0 : DEPTH.height : 3, 0 : DEPTH.width : 3]
    z = depth1[v, u]
    keep = np.isfinite(z)
    u, v, z = u[keep], v[keep], z[keep]
    X_world = transform_points(T1, backproject(u, v, z, DEPTH))
    X_cam2 = transform_points(invert_pose(T2), X_world)
    uv2 = project(X_cam2, DEPTH)
    inside = (
        (uv2[:, 0] > 0)
        & (uv2[:, 0] < DEPTH.width - 1)
        & (uv2[:, 1] > 0)
        & (uv2[:, 1] < DEPTH.height - 1)
    )
    assert inside.sum() > 1000
    uv2, X_cam2, u, v = uv2[inside], X_cam2[inside], u[inside], v[inside]
    seen = raycast(scene, DEPTH, T2, u=uv2[:, 0], v=uv2[:, 1])
    visible = np.abs(seen.z - X_cam2[:, 2]) < 1e-3  # not occluded in camera 2
    assert visible.mean() > 0.9
    # Camera 2's own ray through that pixel meets the same point: back in camera 1 it lands
    # on the pixel it came from.
    X2_world = transform_points(T2, backproject(uv2[:, 0], uv2[:, 1], seen.z, DEPTH))
    back = project(transform_points(invert_pose(T1), X2_world), DEPTH)
    err = np.linalg.norm(back - np.stack([u, v], axis=1), axis=1)[visible]
    assert np.max(err) < 0.5
    assert np.median(err) < 1e-3


def test_tile_culling_matches_testing_every_box():
    scene = build_scene("long_walk", seed=1)
    for T in (looking(0.0, [1.0, 2.5, 1.4]), looking(2.5, [14.0, 1.0, 1.4], pitch=0.3)):
        grid = raycast(scene, DEPTH, T)
        v, u = np.mgrid[0 : DEPTH.height, 0 : DEPTH.width]
        brute = raycast(scene, DEPTH, T, u=u, v=v)
        np.testing.assert_array_equal(grid.box, brute.box)
        np.testing.assert_allclose(grid.z, brute.z, rtol=1e-12)


def test_scenes_and_renders_are_deterministic_by_seed():
    a, b, c = build_scene("room", 3), build_scene("room", 3), build_scene("room", 4)
    for name in ("lo", "hi", "face_texture", "face_scale", "waypoints"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.texture_names == b.texture_names
    assert not (a.lo.shape == c.lo.shape and np.array_equal(a.lo, c.lo))
    T = looking(1.0, [1.2, 1.2, 1.4])
    img1 = render_colour(a, COLOUR, T, np.random.default_rng(7))
    img2 = render_colour(b, COLOUR, T, np.random.default_rng(7))
    np.testing.assert_array_equal(img1, img2)
    d1, c1 = render_depth(a, DEPTH, T, np.random.default_rng(7))
    d2, c2 = render_depth(b, DEPTH, T, np.random.default_rng(7))
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(c1, c2)
    assert load_texture("bricks:1").tobytes() == load_texture("bricks:1").tobytes()


def test_texture_sets_are_disjoint_and_test_scenes_use_the_test_set():
    assert not set(TEST_TEXTURES) & set(VOCABULARY_TEXTURES)
    for name in SCENES:
        assert build_scene(name, seed=2).used_textures <= set(TEST_TEXTURES), name
        vocab = build_scene(name, seed=2, texture_set="vocabulary")
        assert vocab.used_textures <= set(VOCABULARY_TEXTURES), name


@pytest.mark.parametrize("name", sorted(SCENES))
def test_scenes_are_closed_and_their_paths_clear(name):
    scene = build_scene(name, seed=0)
    wp = scene.waypoints
    path = np.vstack([wp, wp[:1]]) if scene.closed else wp
    steps = [
        np.linspace(p, q, max(2, int(np.linalg.norm(q - p) / 0.05)))
        for p, q in zip(path[:-1], path[1:], strict=True)
    ]
    assert scene.clearance(np.vstack(steps)).min() >= 0.35
    # From the first waypoint, every ray in every direction hits something.
    for yaw in np.linspace(0, 2 * np.pi, 6, endpoint=False):
        hits = raycast(scene, DEPTH, looking(yaw, wp[0], pitch=0.2))
        assert np.all(hits.box >= 0)


def test_no_return_beyond_range_or_at_grazing_angles():
    scene = build_scene("corridor", seed=0)
    T = looking(0.05, [1.0, 1.2, 1.4])  # down the 20 m corridor, walls at grazing angles
    hits = raycast(scene, DEPTH, T)
    depth, conf = render_depth(scene, DEPTH, T, np.random.default_rng(0))
    model = LidarModel()
    assert (hits.distance > model.max_range_m).mean() > 0.1
    assert np.all(np.isnan(depth[hits.distance > model.max_range_m]))
    assert np.nanmax(depth) <= model.max_range_m * 1.05
    grazing = hits.cos_incidence < np.cos(np.deg2rad(model.max_incidence_deg))
    assert grazing.sum() > 100
    assert np.all(np.isnan(depth[grazing]))
    assert np.all(conf[np.isnan(depth)] == 0)
    assert np.all(np.isfinite(depth[conf > 0]))
    assert set(np.unique(conf)) == {0, 1, 2}
    # Depth edges (the cupboards against the walls) have no return either.
    near = looking(0.0, [3.0, 0.8, 1.4], pitch=-0.5)
    h2 = raycast(scene, DEPTH, near)
    d2, _ = render_depth(scene, DEPTH, near)
    jump = np.abs(np.diff(h2.z, axis=1)) > 0.3
    assert jump.sum() > 10
    assert np.all(np.isnan(d2[:, :-1][jump]) | np.isnan(d2[:, 1:][jump]))


def test_noise_statistics_on_a_flat_wall():
    scene = box_scene()
    T = looking(0.0, [2.0, 2.5, 1.5])  # 2 m from the wall x = 4, square on
    clean, _ = render_depth(scene, DEPTH, T)
    noisy, _ = render_depth(scene, DEPTH, T, np.random.default_rng(1))
    err = (noisy - clean)[np.isfinite(clean)]
    assert err.size > 20000
    expected = 0.005 + 0.005 * 2.0
    assert abs(np.std(err) / expected - 1) < 0.05
    assert abs(np.mean(err)) < 0.1 * expected
    sharp = render_colour(scene, COLOUR, T).astype(float)
    grainy = render_colour(scene, COLOUR, T, np.random.default_rng(2)).astype(float)
    diff = (grainy - sharp)[(sharp > 5) & (sharp < 250)]
    assert abs(np.std(diff) - 2.0) < 0.2  # sigma 2/255, plus a little rounding
    assert abs(np.mean(diff)) < 0.05


def test_motion_blur_is_the_mean_over_the_exposure():
    scene = build_scene("room", seed=0)
    T = looking(0.2, [1.0, 1.0, 1.4])
    still = shade(scene, COLOUR, T)
    np.testing.assert_allclose(shade(scene, COLOUR, np.stack([T, T, T])), still, atol=1e-6)
    moving = np.stack([T @ make_pose(so3_exp([0, 0.01 * k, 0])) for k in (-1, 0, 1)])
    blurred = shade(scene, COLOUR, moving)
    mean = np.mean([shade(scene, COLOUR, P) for P in moving], axis=0)
    np.testing.assert_allclose(blurred, mean, atol=1e-5)
    assert np.abs(blurred - still).mean() > 1e-3


def test_bilinear_lookup_of_a_tiny_texture():
    tex = np.zeros((2, 3, 3), np.float32)
    tex[..., 0] = [[0.0, 0.3, 0.6], [0.9, 0.1, 0.2]]
    tex[..., 1] = 0.5
    red = lambda x, y: sample_texture(tex, x, y)[0]  # noqa: E731
    assert red(0, 0) == pytest.approx(0.0)
    assert red(2, 1) == pytest.approx(0.2)
    assert red(0.5, 0) == pytest.approx(0.15)
    assert red(1, 0.5) == pytest.approx(0.2)
    expected = 0.75 * (0.75 * 0.0 + 0.25 * 0.3) + 0.25 * (0.75 * 0.9 + 0.25 * 0.1)
    assert red(0.25, 0.25) == pytest.approx(expected)
    # The texture repeats: past the last texel the lookup wraps to the first.
    assert red(2.5, 0) == pytest.approx(0.3)
    assert red(-0.5, 0) == pytest.approx(0.3)
    assert red(3 + 0.5, 2) == pytest.approx(0.15)
    assert sample_texture(tex, 1.3, 0.7)[1] == pytest.approx(0.5)


def test_mip_levels_keep_the_mean_colour_of_distant_surfaces():
    atlas = pack_textures(("bricks:0",))
    assert atlas.levels[0] >= 6
    scene = box_scene()
    near = shade(scene, COLOUR, looking(0.0, [3.0, 2.0, 1.5]))
    far = shade(scene, COLOUR, looking(0.0, [0.2, 2.0, 1.5]))
    assert np.all(np.isfinite(near)) and np.all(np.isfinite(far))
    assert 0.05 < far.mean() < 1.0
