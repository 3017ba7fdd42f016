"""Following a revisit from depth alone: after one loop, the loop closer carries its relative
pose along the odometry and registers later keyframes by ICP against the old place.

Rendered depth of the simulator's room: a first pass, then the same stretch 30 s later from
poses a few centimetres and degrees aside, whose odometry is exact between them but offset
as a whole (the drift the first loop found), so the true relative poses are known."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.config import SlamConfig
from iloco.geometry import invert_pose, make_pose, so3_exp
from iloco.keyframes import KeyframeImages, KeyframeStore
from iloco.loop.closer import LoopCloser
from iloco.loop.verify import VerifiedLoop
from iloco.odometry.pose_solvers import relative_motion
from iloco.sim.motion import make_motion
from iloco.sim.render import default_intrinsics, render_depth
from iloco.sim.scene import build_scene
from iloco.types import RgbdFrame

CONFIG = SlamConfig()
PASS = 10  # keyframes in each pass, 0.4 s apart
#: Where the second pass really is, against the first (camera frame), and its odometry's
#: offset as a whole (world frame).
ASIDE = make_pose(so3_exp([0.0, 0.05, 0.02]), [0.08, -0.02, 0.06])
DRIFT = make_pose(so3_exp([0.0, 0.0, np.radians(2.0)]), [0.12, -0.07, 0.01])


@pytest.fixture(scope="module")
def passes():
    """The two passes: ``(t, true pose, odometry pose, frame)`` per keyframe, in order."""
    scene = build_scene("room", seed=0, texture_set="test")
    motion = make_motion("room-loop", duration=50.0, seed=0, lap_time=None)
    K = default_intrinsics(320, 180)
    rng = np.random.default_rng(3)
    out = []
    for lap, dt in ((0, 0.0), (1, 30.0)):
        for i in range(PASS):
            t = 5.6 + 0.4 * i  # before 5.6 s the view is a wall (ICP degenerate)
            T_true = motion.pose_cam(t) @ (ASIDE if lap else np.eye(4))
            T_odom = DRIFT @ T_true if lap else T_true
            depth, conf = render_depth(scene, K, T_true, rng)
            out.append((t + dt, T_true, T_odom, RgbdFrame(t + dt, K, None, depth, conf)))
    return out


def _closer(passes, tmp_path, **loops):
    """A closer over the passes' keyframes (no features: the depth-only path; nearby loops
    alone, not the density images), the first pass and the second's first keyframe through
    it."""
    update = {"cooldown_s": 0.0, "min_keyframes": 5, "depth_places": False, **loops}
    config = CONFIG.loops.model_copy(update=update)
    store = KeyframeStore(images=KeyframeImages(tmp_path))
    for t, _, T_odom, frame in passes:
        store.add(len(store), t, t, T_odom, frame)
    closer = LoopCloser(store, config, CONFIG.vo, CONFIG.icp.icp, up=np.array([0.0, -1.0, 0.0]))
    for k in range(PASS + 1):
        assert closer.keyframe(k) == []  # nothing old enough yet
    return closer


def _true(passes, query: int, match: int) -> np.ndarray:
    return invert_pose(passes[match][1]) @ passes[query][1]


def _seed_loop(closer: LoopCloser, passes, error: np.ndarray) -> None:
    """The first loop, as the detector would confirm it: the second pass's first keyframe
    in the first's, ``error`` off the truth."""
    T = _true(passes, PASS, 0) @ error
    loop = VerifiedLoop(PASS, 0, T, np.eye(6) * 1e-4, "depth", 0, 0.9, 0.005)
    closer._hand_out([loop])


def _loops(closer: LoopCloser, first: int, before: int | None = None) -> list[VerifiedLoop]:
    return [loop for k in range(first, 2 * PASS) for loop in closer.keyframe(k, before)]


def _assert_true(passes, loops: list[VerifiedLoop]) -> None:
    for loop in loops:
        assert loop.method == "depth" and loop.info["nearby"] and loop.info["degenerate"] == 0
        assert loop.match < PASS <= loop.query
        dt, dr = relative_motion(_true(passes, loop.query, loop.match), loop.T_match_from_query)
        assert dt < 0.01 and np.degrees(dr) < 0.5, (loop.query, loop.match, dt, np.degrees(dr))


def test_a_revisit_is_followed_to_the_truth_from_a_loop_centimetres_off(passes, tmp_path):
    """The first loop 3 cm and 1 deg off: each later keyframe whose ICP is well conditioned
    (6 of the 9; the last three look at too little to fix every direction) is registered
    and handed out at once, within 1 cm and 0.5 deg of its true relative pose (ICP refines,
    and each loop is the next one's start)."""
    closer = _closer(passes, tmp_path)
    _seed_loop(closer, passes, make_pose(so3_exp([0.0, np.radians(1.0), 0.0]), [0.03, 0.0, 0.0]))
    loops = _loops(closer, PASS + 1)
    assert len(loops) >= PASS - 4, closer.report()
    assert all(loop.info.get("followed") for loop in loops)
    _assert_true(passes, loops)
    assert closer.report()["followed"] == len(loops)


def test_a_revisit_is_found_near_where_the_odometry_puts_it(passes, tmp_path):
    """No loop yet, and the odometry 12 cm and 2 deg off: the keyframes near where it puts
    the view are registered to the truth; the first is a detection that waits for the next
    to agree, then the revisit is followed."""
    closer = _closer(passes, tmp_path)
    assert closer.keyframe(PASS + 1) == []
    loops = _loops(closer, PASS + 2)
    assert len(loops) >= PASS - 4, closer.report()
    assert not loops[0].info.get("followed") and loops[-1].info.get("followed")
    _assert_true(passes, loops)


def test_a_wrong_first_loop_is_not_followed(passes, tmp_path):
    """A loop 1 m off: where it puts the keyframes, ICP finds nothing that fits."""
    closer = _closer(passes, tmp_path)
    _seed_loop(closer, passes, make_pose(np.eye(3), [1.0, 0.0, 0.0]))
    assert _loops(closer, PASS + 1) == []


def test_a_revisit_is_not_followed_past_its_bounds(passes, tmp_path):
    """Past ``track_revisit_m`` of travel a nearby loop is a detection again: handed out
    only as the detections are, confirmed by another that agrees (here the last loop's)."""
    closer = _closer(passes, tmp_path, track_revisit_m=0.01)
    _seed_loop(closer, passes, np.eye(4))
    loops = _loops(closer, PASS + 1)
    assert loops and not any(loop.info.get("followed") for loop in loops)
    _assert_true(passes, loops)


@pytest.mark.parametrize("case", ["relocalising", "off"])
def test_no_nearby_loop_while_relocalising_or_when_off(passes, tmp_path, case):
    """Relocalising, the odometry's world is not the map's (its guess across the loss is
    the IMU's, if any); ``nearby_radius_m`` 0 turns nearby loops off."""
    closer = _closer(passes, tmp_path, nearby_radius_m=0.0 if case == "off" else 0.5)
    _seed_loop(closer, passes, np.eye(4))
    assert _loops(closer, PASS + 1, PASS + 1 if case == "relocalising" else None) == []


def test_a_revisit_the_pose_graph_refused_is_no_longer_followed(passes, tmp_path):
    """The graph's gates refused one loop of the revisit: the closer stops following it (the
    verdict comes in the requests' order); a refusal of a loop it never handed out changes
    nothing."""
    closer = _closer(passes, tmp_path)
    _seed_loop(closer, passes, np.eye(4))
    first = closer.keyframe(PASS + 1)
    assert len(first) == 1 and first[0].info["followed"]
    closer.handle("verdict", (PASS + 1, first[0].match + 1, False))  # not one of its loops
    assert len(closer.keyframe(PASS + 2)) == 1
    closer.handle("verdict", (first[0].query, first[0].match, False))
    assert closer.keyframe(PASS + 3) == []  # a detection again, waiting to be confirmed


def test_a_followed_keyframe_is_itself_a_place_for_later_passes(passes, tmp_path):
    """A third pass over the second's poses, 30 s later: its nearest old views are the
    second pass's keyframes, which were followed, not detected (each keyframe with depth
    becomes a place, however its own loop came)."""
    closer = _closer(passes, tmp_path)
    _seed_loop(closer, passes, np.eye(4))
    assert _loops(closer, PASS + 1)
    store = closer.store
    for t, _, T_odom, frame in passes[PASS:]:
        store.add(len(store), t + 30.0, t + 30.0, T_odom, frame)
    third = [loop for k in range(2 * PASS, 3 * PASS) for loop in closer.keyframe(k)]
    assert third and all(PASS <= loop.match < 2 * PASS for loop in third), [
        (loop.query, loop.match) for loop in third
    ]
