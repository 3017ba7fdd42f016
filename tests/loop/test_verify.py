"""Registering one keyframe against another: rendered views of the simulator's room, where
the true relative pose is known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.config import LoopClosingConfig, SlamConfig
from iloco.geometry import invert_pose, make_pose, so3_exp
from iloco.keyframes import KeyframeStore
from iloco.loop.verify import verify_depth, verify_visual
from iloco.odometry.features import OrbExtractor
from iloco.odometry.pose_solvers import relative_motion
from iloco.odometry.rgbd_keyframe import keyframe_snapshot, prepare_frame
from iloco.sim.motion import make_motion
from iloco.sim.render import default_intrinsics, render_colour, render_depth
from iloco.sim.scene import build_scene
from iloco.types import RgbdFrame

CONFIG = SlamConfig()


@pytest.fixture(scope="module")
def room():
    """Views along the room loop's path (two laps of ~23 s each without pauses)."""
    scene = build_scene("room", seed=0, texture_set="test")
    motion = make_motion("room-loop", duration=50.0, seed=0, lap_time=None)
    return scene, motion


def _keyframe(store: KeyframeStore, scene, T_world_cam: np.ndarray, t: float, seed: int):
    K = default_intrinsics(640, 360)
    rng = np.random.default_rng(seed)
    colour = render_colour(scene, K, T_world_cam, rng)
    depth, conf = render_depth(scene, K.scaled(320, 180), T_world_cam, rng)
    frame = RgbdFrame(t, K, colour, depth, conf)
    prep = prepare_frame(frame, CONFIG.vo, OrbExtractor(CONFIG.vo.orb), {})
    index = len(store)
    store.add(index, t, t, T_world_cam, frame, keyframe_snapshot(prep, T_world_cam))
    return store[index], frame


def _error(T_true: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    dt, dr = relative_motion(T_true, T)
    return dt, float(np.degrees(dr))


def test_a_revisit_is_registered_by_vision_then_icp_to_the_truth(room) -> None:
    """The same place a lap later, from a slightly different pose: the relative pose within
    5 mm and 0.3 deg (noisy pictures and depth, not the true ones)."""
    scene, motion = room
    store = KeyframeStore()
    T_a = motion.pose_cam(8.0)
    T_b = T_a @ make_pose(so3_exp([0.0, 0.08, 0.02]), [0.12, -0.03, 0.10])
    a, fa = _keyframe(store, scene, T_a, 8.0, 1)
    b, fb = _keyframe(store, scene, T_b, 40.0, 2)
    loop, why = verify_visual(b, fb, a, fa, CONFIG.loops, CONFIG.vo, CONFIG.icp.icp)
    assert loop is not None, why
    dt, ddeg = _error(invert_pose(T_a) @ T_b, loop.T_match_from_query)
    assert dt < 0.005 and ddeg < 0.3, (dt, ddeg)
    assert loop.inliers >= CONFIG.loops.min_inliers and loop.icp_overlap > 0.5
    assert loop.method == "visual" and (loop.query, loop.match) == (1, 0)
    cov = loop.covariance
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_depth_icp_corrects_a_guess_centimetres_off_and_refuses_a_wrong_place(room) -> None:
    scene, motion = room
    store = KeyframeStore()
    T_a = motion.pose_cam(8.0)
    T_b = T_a @ make_pose(so3_exp([0.0, 0.05, 0.0]), [0.05, 0.0, 0.08])
    a, fa = _keyframe(store, scene, T_a, 8.0, 3)
    b, fb = _keyframe(store, scene, T_b, 40.0, 4)
    T_true = invert_pose(T_a) @ T_b
    guess = T_true @ make_pose(so3_exp([0.0, np.radians(3.0), 0.0]), [0.06, 0.02, -0.05])
    loop, why = verify_depth(b, fb, a, fa, guess, CONFIG.loops, CONFIG.icp.icp)
    assert loop is not None, why
    dt, ddeg = _error(T_true, loop.T_match_from_query)
    assert dt < 0.01 and ddeg < 0.5, (dt, ddeg)
    assert loop.method == "depth" and loop.inliers == 0
    # The other side of the room, with a guess that claims it is here: refused.
    c, fc = _keyframe(store, scene, motion.pose_cam(18.0), 50.0, 5)
    strict = LoopClosingConfig(min_icp_overlap=0.3)
    wrong, why = verify_depth(c, fc, a, fa, T_true, strict, CONFIG.icp.icp)
    assert wrong is None and why


@pytest.mark.parametrize(("t", "axis"), [(2.0, 2), (11.0, 0), (14.0, 2)])
def test_a_depth_guess_off_along_the_walls_is_restarted_to_the_truth(room, t, axis) -> None:
    """A density-image guess 22 cm off: ICP from it alone settles in a minimum that pairs
    less of the view and is more than 10 cm off; restarted from nearby starts, the loop is
    within 1 cm of the truth and pairs more."""
    scene, motion = room
    store = KeyframeStore()
    T_a = motion.pose_cam(t)
    T_b = T_a @ make_pose(so3_exp([0.0, 0.05, 0.0]), [0.05, 0.0, 0.08])
    a, fa = _keyframe(store, scene, T_a, t, 8)
    b, fb = _keyframe(store, scene, T_b, t + 30.0, 9)
    T_true = invert_pose(T_a) @ T_b
    shift = np.eye(4)
    shift[axis, 3] = 0.22
    guess = T_true @ shift
    single, _ = verify_depth(
        b,
        fb,
        a,
        fa,
        guess,
        CONFIG.loops.model_copy(update={"depth_restart_m": 0.0}),
        CONFIG.icp.icp,
    )
    loop, why = verify_depth(b, fb, a, fa, guess, CONFIG.loops, CONFIG.icp.icp)
    assert loop is not None, why
    assert _error(T_true, loop.T_match_from_query)[0] < 0.01
    if single is not None:
        assert _error(T_true, single.T_match_from_query)[0] > 0.10
        assert loop.icp_overlap > single.icp_overlap


def test_views_of_different_walls_are_not_a_loop(room) -> None:
    scene, motion = room
    store = KeyframeStore()
    a, fa = _keyframe(store, scene, motion.pose_cam(6.0), 6.0, 6)
    b, fb = _keyframe(store, scene, motion.pose_cam(16.0), 40.0, 7)
    loop, why = verify_visual(b, fb, a, fa, CONFIG.loops, CONFIG.vo, CONFIG.icp.icp)
    assert loop is None and why
