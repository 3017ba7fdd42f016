"""Depth-only place recognition (:mod:`iloco.loop.geometric`): its maths on small cases, and
loops found on simulated walks (a walk rendered here; the cached 120 s room loop)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from iloco.geometry import invert_pose, rotation_angle, so3_exp
from iloco.loop.geometric import (
    DepthPlaceRecognizer,
    density_image,
    depth_normals,
    estimate_up,
    fit_rigid_2d,
    gravity_frame,
    height_offset,
    horizontal_mask,
    plane_heights,
    ransac_rigid_2d,
    refine_rigid_2d,
    voxel_downsample,
)
from iloco.types import Intrinsics

VOXEL = 0.05


def _rot2(th: float) -> np.ndarray:
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(
        np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
    )


def _grid(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack(np.meshgrid(a, b, indexing="ij"), axis=-1).reshape(-1, 2)


def _l_walls(height: float = 2.0) -> np.ndarray:
    """Voxel-centred points of two 2 m walls meeting in an L: y = 0.025 for x in [0, 3),
    x = 0.025 for y in [0.1, 2) (not sharing the corner's floor cell)."""
    z = np.arange(0.0, height, VOXEL) + VOXEL / 2
    xs = np.arange(0.0, 3.0, VOXEL) + VOXEL / 2
    ys = np.arange(0.1, 2.0, VOXEL) + VOXEL / 2
    a = _grid(xs, z)
    b = _grid(ys, z)
    wall_a = np.c_[a[:, 0], np.full(len(a), 0.025), a[:, 1]]
    wall_b = np.c_[np.full(len(b), 0.025), b[:, 0], b[:, 1]]
    return np.concatenate([wall_a, wall_b])


# --- pure functions -------------------------------------------------------------------


def test_voxel_downsample_keeps_the_mean_of_each_voxel_and_moves_first():
    p = np.array([[0.01, 0.01, 0.01], [0.03, 0.02, 0.04], [0.06, 0.0, 0.0], [np.nan, 0, 0]])
    out = voxel_downsample(p, VOXEL)
    order = np.argsort(out[:, 0])
    np.testing.assert_allclose(out[order], [[0.02, 0.015, 0.025], [0.06, 0.0, 0.0]], atol=1e-6)
    T = np.eye(4)
    T[:3, :3] = so3_exp([0.0, 0.0, np.pi / 2])
    T[:3, 3] = [1.0, 2.0, 3.0]
    moved = voxel_downsample(p, VOXEL, T)
    expected = out @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(np.sort(moved, axis=0), np.sort(expected, axis=0), atol=1e-6)


def test_density_image_of_an_l_shaped_wall_lights_the_walls_not_the_floor():
    walls = _l_walls()
    floor = np.c_[_grid(np.arange(0.0, 3.0, VOXEL) + 0.025, np.arange(0.0, 2.0, VOXEL) + 0.025)]
    floor = np.c_[floor, np.full(len(floor), -0.025)]
    cloud = np.concatenate([walls, floor])
    origin, size = (-0.5, -0.5), (80, 60)
    # The floor is a crowded height slice: dropped, walls kept.
    keep = ~horizontal_mask(cloud[:, 2], VOXEL, 3.0)
    assert not keep[len(walls) :].any() and keep[: len(walls)].mean() > 0.9
    image = density_image(cloud[keep, :2], VOXEL, origin, size)
    assert image.shape == (60, 80) and image.dtype == np.uint8
    # Wall y = 0.025 is row 10, x in [0, 3) columns 10..69; wall x = 0.025 is column 10.
    assert (image[10, 10:70] == 255).all()
    assert (image[12:50, 10] == 255).all()
    lit = np.zeros_like(image, bool)
    lit[10, 10:70] = True
    lit[12:50, 10] = True
    assert (image[~lit] == 0).all()
    # Counts scale with the wall's height: a 1 m wall beside 2 m ones is half as bright.
    low = _grid(np.arange(0.5, 3.0, VOXEL) + VOXEL / 2, np.arange(0.0, 1.0, VOXEL) + VOXEL / 2)
    low = np.c_[low[:, 0], np.full(len(low), 1.025), low[:, 1]]  # row 30, off the x = 0 wall
    image = density_image(np.concatenate([walls, low])[:, :2], VOXEL, origin, size)
    assert image[30, 40] == 128 and image[10, 40] == 255
    # Without the mask the floor shows: one voxel per cell, 1/41 of a wall cell's.
    with_floor = density_image(cloud[:, :2], VOXEL, origin, size)
    assert 0 < with_floor[30, 40] < 10


def test_plane_heights_and_height_offset():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-3, 3, (4000, 2))
    floor = np.c_[xy[:2000], rng.normal(-1.42, 0.005, 2000)]
    ceiling = np.c_[xy[2000:3000], rng.normal(1.27, 0.005, 1000)]
    walls = np.c_[rng.uniform(-3, 3, (3000, 2)), rng.uniform(-1.42, 1.27, 3000)]
    z = np.concatenate([floor, ceiling, walls])[:, 2]
    lo, hi = plane_heights(z, VOXEL, 3.0)
    assert abs(lo + 1.42) < 0.01 and abs(hi - 1.27) < 0.01
    assert np.isnan(plane_heights(walls[:, 2], VOXEL, 3.0)[0])  # no floor: none made up
    # The floors, else the ceilings, when they agree with the prior; else the prior.
    assert height_offset((-1.40, 1.30), (-1.45, 1.20), prior=0.0, window=0.2) == pytest.approx(
        -0.05
    )
    assert height_offset((np.nan, 1.30), (-1.45, 1.20), 0.0, 0.2) == pytest.approx(-0.10)
    assert height_offset((-0.65, np.nan), (-1.45, np.nan), 0.03, 0.2) == pytest.approx(0.03)


def test_fit_rigid_2d_is_exact_on_exact_points():
    rng = np.random.default_rng(1)
    a = rng.uniform(-2, 2, (10, 2))
    R, t = _rot2(0.4), np.array([0.3, -0.2])
    R_fit, t_fit = fit_rigid_2d(a, a @ R.T + t)
    np.testing.assert_allclose(R_fit, R, atol=1e-12)
    np.testing.assert_allclose(t_fit, t, atol=1e-12)


def test_ransac_rigid_2d_recovers_x_y_yaw_among_outliers():
    rng = np.random.default_rng(2)
    n, n_out = 60, 25
    a = rng.uniform(-3, 3, (n, 2))
    yaw, t = np.radians(25.0), np.array([0.7, -1.2])
    b = a @ _rot2(yaw).T + t + rng.normal(0, 0.01, (n, 2))
    b[:n_out] = rng.uniform(-4, 4, (n_out, 2))  # wrong matches
    R, t_fit, inliers = ransac_rigid_2d(a, b, tol=0.05, iters=200, rng=rng)
    assert abs(np.degrees(np.arctan2(R[1, 0], R[0, 0])) - 25.0) < 0.5
    assert np.linalg.norm(t_fit - t) < 0.02
    assert inliers[n_out:].all() and inliers[:n_out].sum() <= 1
    # A yaw window that leaves the true turn out finds nothing it could trust.
    _, _, none = ransac_rigid_2d(
        a, b, tol=0.05, rng=rng, yaw_prior=np.radians(-60.0), max_yaw=np.radians(20.0)
    )
    assert none.sum() < 5


def test_refine_rigid_2d_pulls_a_rough_guess_onto_the_walls():
    cells = np.unique(np.floor(_l_walls()[:, :2] / VOXEL).astype(int), axis=0)
    a = (cells + 0.5) * VOXEL
    yaw, t = np.radians(2.0), np.array([0.04, -0.03])
    b = a @ _rot2(yaw).T + t
    R, t_fit, overlap = refine_rigid_2d(a, b, np.eye(2), np.zeros(2), max_dist=0.2)
    assert abs(np.degrees(np.arctan2(R[1, 0], R[0, 0])) - 2.0) < 0.1
    assert np.linalg.norm(t_fit - t) < 0.005
    assert overlap > 0.95
    _, _, apart = refine_rigid_2d(a, b + [2.0, 2.0], np.eye(2), np.zeros(2), max_dist=0.2)
    assert apart < 0.1


def test_gravity_frame_is_up_aligned_at_the_camera():
    T = np.eye(4)
    T[:3, :3] = so3_exp([0.3, -0.2, 1.0])
    T[:3, 3] = [1.0, 2.0, 3.0]
    up = np.array([0.0, 0.0, 1.0])
    G = gravity_frame(T, up)
    np.testing.assert_allclose(G[:3, 2], up, atol=1e-12)
    np.testing.assert_allclose(G[:3, 3], T[:3, 3])
    np.testing.assert_allclose(G[:3, :3].T @ G[:3, :3], np.eye(3), atol=1e-12)
    gaze = T[:3, 2] - T[2, 2] * up
    assert _angle_deg(G[:3, 0], gaze) < 1e-6  # x: the optical axis, flattened
    G_world = gravity_frame(T, up, heading=[1.0, 0.0, 0.2])
    np.testing.assert_allclose(G_world[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)


def test_depth_normals_of_a_wall_face_the_camera():
    K = Intrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)
    depth = np.full((48, 64), 2.0, np.float32)
    n = depth_normals(depth, K, step=2)
    assert len(n) > 200
    np.testing.assert_allclose(np.median(n, axis=0), [0.0, 0.0, -1.0], atol=1e-3)


# --- the up of the app's stream: a room seen by cameras turning about the vertical ----


def _room_views(holding: str, rng: np.random.Generator):
    """Cameras of the first metres of a walk (turning through 100 deg) looking slightly down
    (pitch -5 +- 3 deg, roll +- 1.5 deg), and what they see of a 6 x 5 x 2.7 m room: its
    points and normals (facing the cameras), more floor than ceiling, as a phone looking
    down sees."""
    n = 60
    yaw = np.linspace(0, np.radians(100.0), n) + rng.normal(0, 0.1, n)
    pitch = np.radians(-5.0 + rng.normal(0, 3.0, n))
    roll = np.radians(rng.normal(0, 1.5, n))
    # Body: x forward, y left, z up; camera z forward, and its x (portrait) or y
    # (landscape) along the picture's down.
    if holding == "portrait":
        R_body_from_cam = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    else:
        R_body_from_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R = np.stack(
        [
            so3_exp([0, 0, y]) @ so3_exp([0, -p, 0]) @ so3_exp([r, 0, 0]) @ R_body_from_cam
            for y, p, r in zip(yaw, pitch, roll, strict=True)
        ]
    )
    floor = np.c_[rng.uniform(0, 6, (3000, 2)), rng.normal(0.0, 0.01, 3000)]
    ceiling = np.c_[rng.uniform(0, 6, (1000, 2)), rng.normal(2.7, 0.01, 1000)]
    walls = []
    for axis, at, inward in ((0, 0.0, 1.0), (0, 6.0, -1.0), (1, 0.0, 1.0), (1, 5.0, -1.0)):
        w = np.c_[rng.uniform(0, 6, 1500), rng.uniform(0, 2.7, 1500)]
        p = np.zeros((1500, 3))
        p[:, axis], p[:, 1 - axis], p[:, 2] = at, w[:, 0], w[:, 1]
        normal = np.zeros(3)
        normal[axis] = inward
        walls.append((p, np.tile(normal, (1500, 1))))
    points = np.concatenate([floor, ceiling, *[p for p, _ in walls]])
    normals = np.concatenate(
        [np.tile([0, 0, 1.0], (3000, 1)), np.tile([0, 0, -1.0], (1000, 1))]
        + [nn for _, nn in walls]
    )
    # Depth noise (~3 deg), and a bias of 2 deg as grazing views of the floor give.
    normals = normals @ so3_exp([np.radians(2.0), 0.0, 0.0]).T
    normals = normals + rng.normal(0, 0.05, normals.shape)
    return R, normals, points


@pytest.mark.parametrize("holding", ["portrait", "landscape"])
def test_estimate_up_finds_the_up_of_a_room_in_a_turned_world(holding):
    rng = np.random.default_rng(3)
    R, normals, points = _room_views(holding, rng)
    Q = so3_exp(rng.normal(0, 2.0, 3))  # the app's world: any rotation of the true one
    R_w, n_w, p_w = Q @ R, normals @ Q.T, points @ Q.T
    true_up = Q @ np.array([0.0, 0.0, 1.0])
    est = estimate_up(R_w, n_w, p_w)
    assert _angle_deg(est.up, true_up) < 0.3
    assert est.snapped and est.sign_from == "planes"
    # Cameras alone: the dipping gaze over a part of the turn leaves degrees; the sign
    # from the gaze.
    alone = estimate_up(R_w)
    assert not alone.snapped and alone.sign_from == "gaze"
    assert 1.0 < _angle_deg(alone.up, true_up) < 10.0
    assert est.moved_deg == pytest.approx(_angle_deg(est.up, alone.up), abs=1e-6)
    # Normals alone snap to within their bias; the floor's and ceiling's points remove it.
    assert 1.5 < _angle_deg(estimate_up(R_w, n_w).up, true_up) < 2.5


# --- loops on simulated walks ---------------------------------------------------------


def _drifted(T_true: np.ndarray, t: np.ndarray, lap_s: float) -> np.ndarray:
    """The odometry: the truth with a heading drift of 2 deg and a position drift of 5 cm
    per lap, in the app's world (the first camera's frame)."""
    out = []
    T0_inv = invert_pose(T_true[0])
    for T, ti in zip(T_true, t, strict=True):
        f = ti / lap_s
        D = np.eye(4)
        D[:3, :3] = so3_exp([0.0, 0.0, np.radians(2.0) * f])
        D[:3, 3] = np.array([0.04, -0.03, 0.01]) * f
        out.append(T0_inv @ D @ T)
    return np.stack(out)


def _pose_error(c, T_true: np.ndarray) -> tuple[float, float]:
    truth = invert_pose(T_true[c.match_index]) @ T_true[c.query_index]
    E = invert_pose(truth) @ c.T_match_from_query
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))


def _run(det: DepthPlaceRecognizer, frames, poses) -> list:
    found = []
    for i, ((depth, conf, K), T) in enumerate(zip(frames, poses, strict=True)):
        found += det.add_keyframe(i, T, depth, K, conf)
    return found


def _second_lap_report(det, found, T_true, first_of_lap2: int, near: float = 0.75):
    """(revisits, the best candidates' pose errors (K, 2): m, deg) over the second lap's
    submaps that have a first-lap submap within ``near`` metres (by the truth)."""
    best: dict[int, object] = {}
    for c in found:
        best.setdefault(c.query_index, c)  # best first
    anchors = det.submap_anchors
    first = [i for i in anchors if i < first_of_lap2]
    revisits, errors = 0, []
    for i in anchors:
        if i < first_of_lap2:
            continue
        gap = min(np.linalg.norm(T_true[i][:3, 3] - T_true[j][:3, 3]) for j in first)
        if gap > near:
            continue
        revisits += 1
        if i in best:
            errors.append(_pose_error(best[i], T_true))
    return revisits, np.array(errors).reshape(-1, 2)


def test_rendered_room_walk_closes_its_loop_from_depth_alone():
    """Two laps (no pauses, ~22 s each) of the simulated room, depth rendered here at
    5 keyframes a second; the app's world (up unknown) and a drifting odometry."""
    from iloco.sim.motion import make_motion
    from iloco.sim.render import default_intrinsics, render_depth
    from iloco.sim.scene import build_scene

    scene = build_scene("room", seed=0, texture_set="test")
    K = default_intrinsics(640, 360).scaled(320, 180)
    motion = make_motion("room-loop", duration=46.0, seed=0, lap_time=None)
    t = np.arange(0.0, 46.0, 0.2)
    T_true = motion.pose_cam(t)
    rng = np.random.default_rng(0)
    frames = [(*render_depth(scene, K, T, rng), K) for T in T_true]
    det = DepthPlaceRecognizer()
    found = _run(det, frames, _drifted(T_true, t, lap_s=22.0))
    # The up, estimated from the first 3 m: within a fraction of a degree.
    true_up = T_true[0][:3, :3].T @ [0.0, 0.0, 1.0]
    assert det.info["up_source"]["source"] == "estimated"
    assert _angle_deg(det.up, true_up) < 0.5
    # Second lap (from 14 m of walking): each revisit finds its first-lap place, at the
    # true relative pose within 10 cm / 5 deg (measured: 13 of 14 answered, worst 4.6 cm /
    # 0.8 deg; seeds 1, 2: 12 and 14 of 14).
    lap2 = int(np.searchsorted(motion.arc_length(t), 14.0))
    revisits, errors = _second_lap_report(det, found, T_true, lap2)
    assert revisits >= 8
    assert len(errors) >= 0.75 * revisits
    assert (errors[:, 0] < 0.10).all() and (errors[:, 1] < 5.0).all()
    # Whatever is returned at all lies at its true place (one room: no twins to confuse),
    # and never within the last 4 m of travel.
    assert all(_pose_error(c, T_true)[0] < 0.3 for c in found)
    travel = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1))]
    assert all(travel[c.query_index] - travel[c.match_index] > 3.9 for c in found)
    # The caller's predicate decides which earlier submaps may be matched.
    again = range(lap2 + 10, lap2 + 40)
    poses = _drifted(T_true, t, lap_s=22.0)
    none = [
        det.add_keyframe(
            i, poses[i], frames[i][0], frames[i][2], frames[i][1], eligible=lambda m: False
        )
        for i in again
    ]
    assert not any(none)
    some = [
        c
        for i in again
        for c in det.add_keyframe(
            i, poses[i], frames[i][0], frames[i][2], frames[i][1], eligible=lambda m: m % 2 == 0
        )
    ]
    assert some and all(c.match_index % 2 == 0 for c in some)


def _cached_session(scenario: str, **options):
    """The simulated session if it is in the cache already (rendering it takes minutes)."""
    from iloco.sources.sim import cache_dir, cache_key, sim_options

    digest = hashlib.sha256(cache_key(sim_options(scenario, **options)).encode()).hexdigest()
    path = cache_dir() / "sim" / f"{scenario}-{digest[:16]}.mcap"
    if not path.exists():
        pytest.skip(f"sim:{scenario} {options} is not cached under {path.parent}")
    from iloco.sources.registry import open_source

    return open_source(f"sim:{scenario}", **options)


def test_cached_room_loop_second_lap_finds_the_first():
    """The 120 s room loop (app stamps; two 60 s laps with pauses and pans at the corners),
    every 6th frame a keyframe, depth only, up unknown, odometry drifting."""
    from iloco.types import RgbdFrame

    source = _cached_session("room-loop", duration=120, timing="app", seed=0)
    frames, index = [], 0
    for e in source.events(decode_video=False):
        if isinstance(e, RgbdFrame):
            if index % 6 == 0:
                frames.append((e.depth, e.confidence, e.depth_intrinsics))
            index += 1
    T_true = source.reference().poses[::6][: len(frames)]
    t = np.arange(len(frames)) * 0.2
    det = DepthPlaceRecognizer()
    found = _run(det, frames, _drifted(T_true, t, lap_s=60.0))
    true_up = T_true[0][:3, :3].T @ [0.0, 0.0, 1.0]
    assert _angle_deg(det.up, true_up) < 0.5  # measured 0.10
    # Recall over the second lap (frames from 60 s; keyframe 300): measured 18 of 26
    # (seeds 1, 2: 23 and 19 of 26).
    revisits, errors = _second_lap_report(det, found, T_true, first_of_lap2=300)
    assert revisits >= 20
    assert len(errors) >= 0.5 * revisits
    # Accepted best candidates: at least 90 % within 10 cm / 5 deg of the truth, all
    # within 30 cm / 10 deg (measured: all within 10 cm / 5 deg, median 1.2 cm / 0.2 deg).
    good = (errors[:, 0] < 0.10) & (errors[:, 1] < 5.0)
    assert good.mean() >= 0.9
    assert (errors[:, 0] < 0.3).all() and (errors[:, 1] < 10.0).all()
    assert np.median(errors[:, 0]) < 0.05
