"""The two trajectories from the frames' kept estimates, and the run's counters and timings."""

from __future__ import annotations

import numpy as np

from iloco.backend.pose_graph import PoseGraph
from iloco.geometry import make_pose
from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.slam.keyframe_fusion import Keyframe
from iloco.slam.outputs import FrameLog, trajectory_meta, world_frame
from iloco.slam.records import FrameRecord
from iloco.slam.stats import Stats


def _at(x: float) -> np.ndarray:
    return make_pose(np.eye(3), np.array([x, 0.0, 0.0]))


def test_online_moves_the_warmup_once_and_keeps_the_fused_as_emitted():
    log = FrameLog()
    meta = {"kind": "online"}
    assert len(log.online_trajectory(np.eye(4), None, 0.0, meta)) == 0
    warm = [FrameRecord(t, PoseEstimate(t, _at(x), keyframe=True)) for t, x in [(1, 0), (2, 0.1)]]
    est = log.warmup(warm[0], 1.00)  # the warm-up's poses as the front end gave them
    assert est.info == {"phase": "warmup", "front_end_state": "ok"} and est.keyframe
    log.warmup(warm[1], 1.04)
    log.emitted(1.05, _at(5.0), "fused")  # before the second warm-up frame once moved
    traj = log.online_trajectory(_at(2.0), 0.03, 0.01, meta)
    np.testing.assert_allclose(traj.timestamps, [0.98, 1.02, 1.05])
    np.testing.assert_allclose(traj.poses[:, 0, 3], [2.0, 2.1, 5.0])
    assert traj.meta is meta and "time_offset_note" in meta
    # Stamps that come out of order after the shift are sorted (stably).
    traj = log.online_trajectory(np.eye(4), 0.0, 0.02, meta)
    np.testing.assert_allclose(traj.timestamps, [1.02, 1.05, 1.06])
    np.testing.assert_allclose(traj.poses[:, 0, 3], [0.0, 5.0, 0.1])
    assert len(log.online_trajectory(np.eye(4), None, 0.02, meta)) == 3  # never fused


def test_fused_frames_are_kept_for_the_final_pass_and_emitted_unless_replayed():
    log = FrameLog()
    rec = FrameRecord(2.0, PoseEstimate(2.0, np.eye(4), TrackingState.RECOVERED), 1.99)
    est = log.fused_frame(rec, 1.97, _at(1.0), 4, "imu prediction", False, replay=True)
    assert log.online == [] and log.fused[0].stamp == 1.99 and log.fused[0].keyframe == 4
    assert est.t == 1.97 and not est.keyframe and est.state is TrackingState.RECOVERED
    assert est.info["pose_from"] == "imu prediction" and est.info["phase"] == "fused"
    assert est.info["front_end_state"] == "recovered"
    log.fused_frame(rec, 1.97, _at(1.0), 4, "fused", True)
    assert [(t, phase) for t, _, phase in log.online] == [(1.97, "fused")]


def test_final_moves_each_frame_with_its_keyframes_correction():
    graph = PoseGraph()
    graph.add_keyframe(0, 0.0, _at(0.0))
    graph.add_keyframe(1, 1.0, _at(1.0))
    graph.add_odometry(0, 1, _at(1.5), np.eye(6) * 1e-6)  # the graph moves keyframe 1
    graph.optimise()
    keyframes = [
        Keyframe(0, 0.0, 0.0, np.eye(4), None, _at(0.0)),
        Keyframe(1, 1.0, 1.0, np.eye(4), None, _at(1.0)),
    ]
    log = FrameLog()
    for capture, kf, x in [(1.03, 0, 0.2), (2.03, 1, 1.2), (1.53, 0, 0.7)]:
        rec = FrameRecord(capture, PoseEstimate(capture, np.eye(4)))
        log.fused_frame(rec, capture - 0.03, _at(x), kf, "fused", False)
    traj = log.final_trajectory(keyframes, graph, 0.03, {"kind": "final"})
    np.testing.assert_allclose(traj.timestamps, [1.0, 1.5, 2.0])
    np.testing.assert_allclose(traj.poses[:, 0, 3], [0.2, 0.7, 1.7], atol=1e-6)


def test_meta_says_what_the_poses_are():
    assert world_frame(False, True).startswith("gravity-aligned z-up")
    assert world_frame(True, True).startswith("first camera")
    assert world_frame(False, False).startswith("first camera")  # not fused (yet)
    meta = trajectory_meta("fused", "online", "the world", 1, 0.02)
    assert meta["gravity_removed"] is True and meta["time_offset_s"] == 0.02
    assert meta["clock"] == "capture time on the IMU clock" and meta["world_frame"] == "the world"


def test_stats_counts_and_timings():
    stats = Stats(frames=3, imu=10, keyframes=2, relative_direct=1, anchors=1)
    stats.per_frame = [{"t": 0.0, "front_end_ms": 2.0}, {"t": 0.1, "front_end_ms": 4.0}]
    for ms in (1.0, 3.0):
        stats.add_imu_estimate(ms)
    counts = stats.counts()
    assert counts["frames"] == 3 and counts["imu_rate_estimates"] == 2
    assert counts["relative_factors"] == {"direct": 1, "composed": 0, "imu_only": 0, "anchors": 1}
    table = stats.timings()["stages_ms"]
    assert set(table) == {"front_end_ms", "imu_estimate_ms"}
    assert table["front_end_ms"]["mean"] == 3.0 and table["front_end_ms"]["count"] == 2
    assert table["imu_estimate_ms"]["max"] == 3.0 and table["imu_estimate_ms"]["count"] == 2
