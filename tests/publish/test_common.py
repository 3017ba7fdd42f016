"""The pieces the sinks share: throttling, the background worker, careful reads of the SLAM."""

from __future__ import annotations

import threading

import numpy as np

from iloco.geometry import (
    invert_pose,
    make_pose,
    quat_from_rotation,
    rotation_from_quat,
    so3_exp,
    transform_points,
)
from iloco.odometry.base import PoseEstimate
from iloco.publish.common import (
    LatestWorker,
    Throttle,
    decimate,
    inlier_pixels,
    jpeg,
    loop_count,
    map_points,
    optimised_keyframes,
    pose_fields,
)
from iloco.types import Trajectory


def test_throttle_lets_one_through_per_period_and_restarts_when_time_goes_back():
    th = Throttle(0.25)
    times = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.05, 0.1]
    assert [th.ready(t) for t in times] == [1, 0, 0, 1, 0, 0, 1, 1, 0]


def test_decimate_keeps_the_ends_and_at_most_the_count():
    assert decimate(5, 10).tolist() == [0, 1, 2, 3, 4]
    idx = decimate(10_001, 100)
    assert len(idx) <= 100 and idx[0] == 0 and idx[-1] == 10_000
    assert np.all(np.diff(idx) > 0)


def test_pose_fields_are_the_position_and_the_xyzw_quaternion():
    T = make_pose(so3_exp([0.3, -0.2, 1.0]), [1.0, 2.0, 3.0])
    position, quat = pose_fields(T)
    assert position == [1.0, 2.0, 3.0]
    np.testing.assert_allclose(quat, quat_from_rotation(T[:3, :3]))
    np.testing.assert_allclose(rotation_from_quat(quat), T[:3, :3], atol=1e-12)
    assert pose_fields(T) is pose_fields(T)  # the same estimate is converted once
    other = T.copy()
    assert pose_fields(other) is not pose_fields(T)


def test_the_worker_runs_the_latest_job_of_each_slot_and_drops_the_older():
    worker = LatestWorker()
    gate = threading.Event()
    ran: list[str] = []
    worker.submit("a", lambda: (gate.wait(5), ran.append("a0")))
    while worker._jobs:  # the first job has started and blocks the worker
        pass
    for k in range(1, 4):
        worker.submit("a", lambda k=k: ran.append(f"a{k}"))
    worker.submit("b", lambda: ran.append("b"))
    worker.submit("c", lambda: 1 / 0)  # a failing job is counted, not raised
    gate.set()
    worker.close()
    assert ran == ["a0", "a3", "b"]
    assert (worker.done, worker.dropped, worker.failed) == (3, 2, 1)
    worker.submit("a", lambda: ran.append("late"))  # after close: ignored
    assert ran[-1] == "b"


def test_jpeg_downscales_to_the_width_asked():
    image = np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    data, scale = jpeg(image, 80, 80)
    assert data[:2] == b"\xff\xd8" and scale == 0.5
    data, scale = jpeg(image, 1000, 80)
    assert scale == 1.0


class _Front:
    """A front end in its own world: map points and its trajectory."""

    def __init__(self, points, times, poses) -> None:
        self.points = points
        self.traj = Trajectory(np.array(times), np.array(poses))
        self.last_inlier_pixels = np.array([[1.0, 2.0], [3.0, 4.0]])

    def map_points_world(self):
        return self.points

    def trajectory(self):
        return self.traj


class _Graph:
    num_loops = 2

    def __init__(self, traj):
        self.traj = traj

    def __len__(self):
        return len(self.traj)

    def trajectory(self):
        return self.traj


class _Slam:
    """What the sinks read of :class:`iloco.slam.Slam`: ``_front``, ``graph``, extrinsics."""

    def __init__(self, front, graph=None) -> None:
        self._front = front
        self.graph = graph
        self.T_dev_from_cam = make_pose(so3_exp([0.0, 0.0, np.pi / 2]), [0.01, 0.0, 0.0])

    def trajectory(self):  # the real one would end the run: the sinks must never call it
        raise AssertionError("Slam.trajectory() called by a sink")


def test_map_points_are_moved_from_the_front_ends_world_into_the_slams():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(50, 3))
    T_fe = make_pose(so3_exp([0.1, 0.2, 0.3]), [0.5, 0.0, 0.2])  # front end's pose of the frame
    T_world = make_pose(so3_exp([-0.4, 0.0, 0.1]), [2.0, 1.0, 0.0])  # the Slam's pose of it
    slam = _Slam(_Front(pts, [0.9, 1.0], [np.eye(4), T_fe]))
    fused = PoseEstimate(1.0 - 0.02, T_world, info={"phase": "fused"})  # time offset applied
    moved = map_points(slam, fused, frame_t=1.0)
    np.testing.assert_allclose(moved, transform_points(T_world @ invert_pose(T_fe), pts))
    # The camera sees the map points where the front end saw them.
    np.testing.assert_allclose(
        transform_points(invert_pose(T_world), moved), transform_points(invert_pose(T_fe), pts)
    )
    warmup = PoseEstimate(1.0, T_fe, info={"phase": "warmup"})  # the front end's own world
    np.testing.assert_allclose(map_points(slam, warmup, frame_t=1.0), pts)
    assert map_points(slam, fused, frame_t=1.1) is None  # no front-end pose of that frame
    assert len(map_points(slam, warmup, max_points=20)) <= 20
    np.testing.assert_allclose(inlier_pixels(slam), [[1.0, 2.0], [3.0, 4.0]])


def test_optimised_keyframes_are_camera_poses_and_reads_never_raise():
    dev = Trajectory(np.array([0.0, 0.5]), np.array([np.eye(4), make_pose(None, [1.0, 0, 0])]))
    slam = _Slam(_Front(np.zeros((0, 3)), [0.0], [np.eye(4)]), graph=_Graph(dev))
    cams = optimised_keyframes(slam)
    np.testing.assert_allclose(cams.poses, dev.poses @ slam.T_dev_from_cam)
    assert loop_count(slam) == 2

    class Broken:
        graph = None

        def map_points_world(self):
            raise RuntimeError("not now")

    assert map_points(Broken()) is None
    assert optimised_keyframes(Broken()) is None and loop_count(Broken()) == 0
    assert inlier_pixels(Broken()) is None
