"""The pieces the sinks share: throttling, the background worker, careful reads of the SLAM."""

from __future__ import annotations

import threading

import numpy as np

from iloco.estimator import FrontEndView
from iloco.geometry import (
    make_pose,
    quat_from_rotation,
    rotation_from_quat,
    so3_exp,
)
from iloco.publish.common import (
    LatestWorker,
    Throttle,
    decimate,
    inlier_pixels,
    jpeg,
    keyframe_count,
    loop_count,
    map_points,
    optimised_keyframes,
    pose_fields,
    world_frame,
)
from iloco.types import Trajectory
from iloco.view import NoView, ViewCounts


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


class _View(NoView):
    """A read model with points, pixels, optimised keyframes and two loops."""

    def __init__(self, points, keyframes=None) -> None:
        self.points = points
        self.keyframes = keyframes

    def map_points(self, max_points=50_000):
        return self.points[:max_points]

    def inlier_pixels(self):
        return np.array([[1.0, 2.0], [3.0, 4.0]])

    def optimised_keyframes(self):
        return self.keyframes

    def counts(self):
        return ViewCounts(keyframes=5, loops=2)


def test_the_sinks_read_the_view_and_reads_never_raise():
    pts = np.random.default_rng(1).normal(size=(50, 3))
    kfs = Trajectory(np.array([0.0, 0.5]), np.array([np.eye(4), make_pose(None, [1.0, 0, 0])]))
    view = _View(pts, kfs)
    np.testing.assert_allclose(map_points(view, max_points=20), pts[:20])
    np.testing.assert_allclose(inlier_pixels(view), [[1.0, 2.0], [3.0, 4.0]])
    assert optimised_keyframes(view) is kfs
    assert loop_count(view) == 2 and keyframe_count(view) == 5

    class Broken(NoView):
        def map_points(self, max_points=50_000):
            raise RuntimeError("not now")

        def counts(self):
            raise RuntimeError("not now")

    assert map_points(Broken()) is None
    assert loop_count(Broken()) == 0 and keyframe_count(Broken()) is None
    assert world_frame(object()) == "first camera (OpenCV axes)"


def test_a_front_ends_view_thins_its_map_and_counts_its_keyframes():
    class Front:
        keyframes = [0.0, 1.0, 2.0]
        last_inlier_pixels = np.array([1.0, 2.0, 3.0, 4.0])

        def map_points_world(self):
            return np.vstack([np.arange(300.0).reshape(100, 3), [[np.nan, 0, 0]]])

    view = FrontEndView(Front())
    pts = view.map_points(max_points=30)
    assert 25 <= len(pts) <= 30 and np.all(np.isfinite(pts))
    np.testing.assert_allclose(view.inlier_pixels(), [[1.0, 2.0], [3.0, 4.0]])
    assert view.counts() == ViewCounts(keyframes=3) and view.optimised_keyframes() is None
