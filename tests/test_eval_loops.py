"""The loop-closure yardstick: true revisits from depth overlap, and loops scored against them.

Depth here is ray-cast from planes (an axis-aligned box room, seen from inside), so every
expected overlap follows from the geometry alone.
"""

import json
import math

import numpy as np
import pytest

from iloco.eval.loops import (
    Episode,
    GroundTruth,
    depth_overlap,
    loop_errors,
    read_truth,
    revisit_episodes,
    score_loops,
    score_run,
)
from iloco.geometry import invert_pose, make_pose, so3_exp
from iloco.types import ImuSample, Intrinsics, RgbdFrame, Trajectory

K = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
ROOM_LO = np.array([-3.0, -2.0, 0.0])
ROOM_HI = np.array([3.0, 2.0, 2.5])


def looking(yaw: float, position=(0.0, 0.0, 1.2)) -> np.ndarray:
    """T_world_from_cam of an upright camera (OpenCV axes) looking along ``yaw`` (rad)."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])  # columns: right, down, fwd
    return make_pose(R, position)


def room_depth(T_world_cam: np.ndarray, k: Intrinsics = K) -> np.ndarray:
    """Depth (z along the optical axis) of the box room's walls, floor and ceiling."""
    v, u = np.mgrid[0 : k.height, 0 : k.width]
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], axis=-1)
    d = rays @ T_world_cam[:3, :3].T  # world direction per unit of depth
    o = T_world_cam[:3, 3]
    with np.errstate(divide="ignore"):
        exit_t = np.where(d > 0, (ROOM_HI - o) / d, np.where(d < 0, (ROOM_LO - o) / d, np.inf))
    return exit_t.min(axis=-1).astype(np.float32)  # ray z = 1, so t is the depth


def plane_depth(z: float, k: Intrinsics = K) -> np.ndarray:
    return np.full((k.height, k.width), z, np.float32)


# --- depth_overlap ---------------------------------------------------------------------


def test_a_view_overlaps_itself_fully():
    T = looking(0.3, (0.5, -0.4, 1.1))
    depth = room_depth(T)
    assert depth_overlap(depth, K, T, depth, K, T) == pytest.approx(1.0)


def test_a_plane_half_shifted_out_of_view_overlaps_half():
    # At 2 m a sideways step of 1.28 m moves the plane by 32 px: half the 64 px width.
    Ta = np.eye(4)
    Tb = make_pose(np.eye(3), (2.0 * 32.0 / K.fx, 0.0, 0.0))
    depth = plane_depth(2.0)
    assert depth_overlap(depth, K, Ta, depth, K, Tb) == pytest.approx(0.5)
    assert depth_overlap(depth, K, Ta, depth, K, Tb, stride=1) == pytest.approx(0.5)
    # b stepping the other way sees the other half: still half of a's pixels.
    assert depth_overlap(depth, K.matrix, Tb, depth, K.matrix, Ta) == pytest.approx(0.5)


def test_overlap_needs_the_same_surface_not_just_the_same_direction():
    T = np.eye(4)
    a = plane_depth(2.0)
    assert depth_overlap(a, K, T, plane_depth(2.04), K, T) == pytest.approx(1.0)
    assert depth_overlap(a, K, T, plane_depth(1.5), K, T) == 0.0  # something in front
    b = plane_depth(2.0)
    b[:, :32] = np.nan  # b has no depth on its left half
    assert depth_overlap(a, K, T, b, K, T) == pytest.approx(0.5)
    # A camera behind, looking away, sees none of it; a has no depth: nothing to share.
    behind = make_pose(so3_exp([0.0, np.pi, 0.0]), (0.0, 0.0, -1.0))
    assert depth_overlap(a, K, T, a, K, behind) == 0.0
    assert depth_overlap(np.full_like(a, np.nan), K, T, a, K, T) == 0.0


def test_overlap_across_resolutions():
    # b's depth at half the resolution of a's: the same camera, so everything is seen.
    T = looking(1.0, (0.2, 0.3, 1.3))
    small = K.scaled(32, 24)
    assert depth_overlap(room_depth(T), K, T, room_depth(T, small), small, T) > 0.95


# --- revisit_episodes ------------------------------------------------------------------


def two_laps(lap_s: float = 40.0, step_s: float = 1.0):
    """Round the box room twice on an ellipse, looking outwards, a keyframe a second."""
    times = np.arange(0.0, 2 * lap_s, step_s)
    yaw = 2 * np.pi * times / lap_s
    poses = np.array([looking(a, (1.5 * math.cos(a), math.sin(a), 1.2)) for a in yaw])
    return times, poses, [room_depth(T) for T in poses]


def test_the_second_lap_round_a_room_is_one_revisit_episode():
    times, poses, depths = two_laps()
    episodes = revisit_episodes(times, poses, depths, K)
    assert len(episodes) == 1
    (e,) = episodes
    second_lap = np.nonzero(times >= 40.0)[0]
    assert e.first <= second_lap[0] and e.last == len(times) - 1
    assert e.stamps == tuple(times[e.first : e.last + 1])
    # Its keyframes revisit their twins of the first lap...
    assert set(second_lap - 40) <= set(e.revisits)
    assert e.best_overlap == pytest.approx(1.0)
    # ... and the first lap, while it looks away from all it saw 20 s before, has none.
    assert e.first > np.nonzero(times >= 28.0)[0][0]
    assert all(times[j] <= times[e.last] - 20.0 for j in e.revisits)


def test_stricter_age_or_overlap_finds_fewer_revisits():
    times, poses, depths = two_laps()
    (loose,) = revisit_episodes(times, poses, depths, K)
    (strict,) = revisit_episodes(times, poses, depths, K, min_overlap=0.9)
    assert strict.first > loose.first and strict.last == loose.last
    assert revisit_episodes(times, poses, depths, K, min_age_s=100.0) == []


def test_consecutive_revisits_merge_into_episodes():
    # Keyframe k at t = k s looks at one wall: east 0-9, north 10-19, west 20-29, east
    # 30-32 (back after >= 20 s), south 33-35 (never seen), east 36-39.
    walls = [0] * 10 + [1] * 10 + [2] * 10 + [0] * 3 + [3] * 3 + [0] * 4
    times = np.arange(len(walls), dtype=float)
    poses = np.array([looking(w * np.pi / 2, (0.01 * k, 0.0, 1.2)) for k, w in enumerate(walls)])
    stamps = times + 100.03  # what an episode reports: the source's stamps
    episodes = revisit_episodes(times, poses, [room_depth(T) for T in poses], K, stamps=stamps)
    assert [(e.first, e.last) for e in episodes] == [(30, 32), (36, 39)]
    assert episodes[0].stamps == tuple(stamps[30:33])
    # 30-32 revisit 0-12 at most (>= 20 s older), 36-39 the whole first east block.
    assert set(episodes[0].revisits) <= set(range(10)) and 0 in episodes[0].revisits
    assert set(episodes[1].revisits) == set(range(10))
    assert len(episodes[1]) == 4
    assert episodes[1].contains(stamps[37]) and not episodes[1].contains(stamps[35])


def test_revisit_episodes_checks_its_inputs():
    times, poses, depths = two_laps()
    with pytest.raises(ValueError, match="one pose and one depth"):
        revisit_episodes(times, poses, depths[:-1], K)
    with pytest.raises(ValueError, match="stamps"):
        revisit_episodes(times, poses, depths, K, stamps=times[:-1])


# --- ground truth and loop errors ------------------------------------------------------


def truth_of(poses: np.ndarray, lag_s: float = 0.03) -> GroundTruth:
    """Frames at 30 Hz whose stamps lag their capture times, as the app's send stamps do."""
    times = 100.0 + np.arange(len(poses)) / 30.0
    return GroundTruth(times + lag_s, times, poses)


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array(
        [make_pose(so3_exp(rng.normal(0, 1, 3)), rng.normal(0, 2, 3)) for _ in range(n)]
    )


def loop(truth: GroundTruth, q: int, m: int, perturb=np.eye(4), **extra) -> dict:
    T = invert_pose(truth.poses[m]) @ truth.poses[q] @ perturb
    return {
        "query": q,
        "match": m,
        "t_query": float(truth.times[q]) + 0.001,
        "t_match": float(truth.times[m]) - 0.001,
        "stamp_query": float(truth.stamps[q]),
        "stamp_match": float(truth.stamps[m]),
        "method": "visual",
        "inliers": 50,
        "T_match_from_query": T.tolist(),
        "removed": False,
        **extra,
    }


def test_loop_errors_of_a_perturbed_loop():
    truth = truth_of(random_poses(20))
    P = make_pose(so3_exp(np.radians(3.0) * np.array([0.0, 0.6, 0.8])), (0.03, -0.04, 0.06))
    trans, rot = loop_errors([loop(truth, 15, 2, P), loop(truth, 10, 1)], truth)
    assert trans == pytest.approx([math.sqrt(0.03**2 + 0.04**2 + 0.06**2), 0.0], abs=1e-9)
    assert rot == pytest.approx([3.0, 0.0], abs=1e-6)


def test_loops_find_their_frames_by_stamp_else_by_time():
    truth = truth_of(random_poses(20), lag_s=0.02)
    P = make_pose(np.eye(3), (0.2, 0.0, 0.0))
    by_stamp = loop(truth, 12, 3, P)
    by_time = {k: v for k, v in by_stamp.items() if not k.startswith("stamp_")}
    trans, _ = loop_errors([by_stamp, by_time], truth)
    assert trans == pytest.approx([0.2, 0.2])
    # Send stamps lag capture by 20 ms: a stamp read as a capture time names no frame.
    wrong = {**by_time, "t_query": by_stamp["stamp_query"]}
    with pytest.raises(ValueError, match="query frame"):
        loop_errors([wrong], truth)


# --- precision and recall --------------------------------------------------------------


def episode(truth: GroundTruth, first: int, last: int) -> Episode:
    stamps = tuple(float(s) for s in truth.stamps[first : last + 1])
    return Episode(first, last, stamps, (0,), 0.8)


def test_precision_and_recall_of_hand_made_loops():
    truth = truth_of(random_poses(60))
    episodes = [episode(truth, 30, 34), episode(truth, 40, 44), episode(truth, 50, 54)]
    off = make_pose(so3_exp([0.0, 0.0, np.radians(8.0)]))  # 8 deg: false
    loops = [
        loop(truth, 32, 2, make_pose(np.eye(3), (0.05, 0.0, 0.0))),  # right, in episode 0
        loop(truth, 41, 11, off),  # false, in episode 1
        loop(truth, 52, 22, removed=True),  # right but removed: episode 2 stays missed
    ]
    score = score_loops(loops, truth, episodes)
    assert (score.accepted, score.false, score.removed) == (2, 1, 1)
    assert score.precision == pytest.approx(0.5)
    assert (score.episodes, score.detected_episodes) == (3, 2)
    assert score.recall == pytest.approx(2 / 3)
    assert score.recall_correct == pytest.approx(1 / 3)
    assert score.outside_episodes == 0
    assert [p["false"] for p in score.per_loop] == [False, True, False]
    assert [p["episode"] for p in score.per_loop] == [0, 1, 2]
    assert score.per_loop[1]["rotation_error_deg"] == pytest.approx(8.0)
    d = score.as_dict()
    assert json.loads(json.dumps(d))["precision"] == pytest.approx(0.5)
    assert len(d["episode_list"]) == 3


def test_a_loop_is_false_past_10_cm_or_5_deg():
    truth = truth_of(random_poses(40))
    episodes = [episode(truth, 25, 39)]
    loops = [
        loop(truth, 30, 1, make_pose(np.eye(3), (0.099, 0.0, 0.0))),
        loop(truth, 31, 1, make_pose(np.eye(3), (0.0, 0.101, 0.0))),
        loop(truth, 32, 1, make_pose(so3_exp([np.radians(4.9), 0.0, 0.0]))),
        loop(truth, 33, 1, make_pose(so3_exp([0.0, np.radians(5.1), 0.0]))),
        loop(truth, 10, 1),  # right, but outside every episode
    ]
    score = score_loops(loops, truth, episodes)
    assert [p["false"] for p in score.per_loop] == [False, True, False, True, False]
    assert score.precision == pytest.approx(3 / 5)
    assert score.outside_episodes == 1 and score.recall == 1.0


def test_no_loops_and_no_episodes_give_no_shares():
    truth = truth_of(random_poses(5))
    score = score_loops([], truth, [])
    assert math.isnan(score.recall) and math.isnan(score.precision)
    assert score.as_dict()["recall"] is None and score.as_dict()["precision"] is None


# --- reading a source's truth and a run folder -----------------------------------------


class FakeSource:
    """Depth frames at send stamps and a reference at capture times, as the simulator's."""

    name = "fake"

    def __init__(self, poses, lag_s=0.03, timing="send", reference_every=1, times=None):
        self.poses = poses
        self.capture = 100.0 + (np.arange(len(poses)) / 30.0 if times is None else times)
        self.lag_s = lag_s
        self.metadata = {"timing": timing}
        self.reference_every = reference_every

    def events(self):
        for t, T in zip(self.capture, self.poses, strict=True):
            yield ImuSample(t, np.zeros(3), np.zeros(3), False)
            yield RgbdFrame(t + self.lag_s, K, depth=room_depth(T))

    def reference(self):
        keep = slice(None, None, self.reference_every)
        return Trajectory(self.capture[keep], self.poses[keep])


def test_read_truth_pairs_send_stamps_by_order():
    times, poses, _ = two_laps(step_s=4.0)
    src = FakeSource(poses)
    truth, views = read_truth(src, every=3)
    assert truth.stamps == pytest.approx(src.capture + 0.03)
    assert truth.times == pytest.approx(src.capture)
    assert len(views) == len(range(0, len(poses), 3))
    assert views.poses == pytest.approx(poses[::3])
    chosen = truth.stamps[[1, 4, 7]]
    truth2, views2 = read_truth(src, keyframe_stamps=chosen)
    assert views2.stamps == pytest.approx(chosen)
    assert np.array_equal(views2.depths[1], room_depth(poses[4]))
    with pytest.raises(ValueError, match="name no frame"):
        read_truth(src, keyframe_stamps=[chosen[0], 55.0])


def test_read_truth_pairs_by_time_only_where_stamps_are_capture_times():
    _, poses, _ = two_laps(step_s=4.0)
    truth, _ = read_truth(FakeSource(poses, lag_s=0.0, timing="capture", reference_every=2))
    assert len(truth.stamps) == (len(poses) + 1) // 2
    assert truth.poses == pytest.approx(poses[::2])
    with pytest.raises(ValueError, match="send-time"):
        read_truth(FakeSource(poses, reference_every=2))
    with pytest.raises(ValueError, match="send-time"):  # one pose a frame, but not theirs
        read_truth(FakeSource(poses, lag_s=0.5))


def test_score_run_reads_the_loop_section(tmp_path):
    times, poses, _ = two_laps(step_s=2.0)
    truth, views = read_truth(FakeSource(poses, times=times), every=1)
    q, m = 30, 10  # second lap, its twin of the first
    section = {"events": [loop(truth, q, m)], "keyframe_stamps": list(views.stamps)}
    (tmp_path / "run.json").write_text(json.dumps({"fused": {"loops": section}}))
    score = score_run(tmp_path, truth, views)
    assert score.episodes == 1 and score.recall == 1.0 and score.precision == 1.0
    for fused in ({"keyframes": 3}, {"loops": {"enabled": False}}):
        (tmp_path / "run.json").write_text(json.dumps({"fused": fused}))
        assert score_run(tmp_path, truth, views) is None
