"""The fused SLAM as sinks and later parts see it: its keyframe store (one record per pose-graph
keyframe, pictures back from disk, covisibility) and its read model (the map in the fused world,
the optimised keyframes, the counts), on 10 simulated seconds with the app's stamps."""

import numpy as np
import pytest

from iloco.geometry import invert_pose, transform_points
from iloco.recording import SessionReader
from iloco.slam import Slam
from iloco.types import RgbdFrame
from iloco.view import SlamView


@pytest.fixture(scope="module")
def ran(simulated):
    reader = SessionReader(simulated("room-loop", duration=10.0, timing="app"))
    slam = Slam(metadata=reader.metadata)
    frames, last = {}, None
    for event in reader.events():
        est = slam.process(event)
        if isinstance(event, RgbdFrame):
            frames[event.t] = event
            if est is not None:
                last = (event, est, slam.view.map_points(max_points=10**6))
    slam.finish()
    yield slam, frames, last
    slam.close()


def test_one_record_per_pose_graph_keyframe_with_pictures_and_covisibility(ran):
    slam, frames, _ = ran
    store = slam.keyframes
    assert len(store) == len(slam.graph) == slam.stats.keyframes > 10
    assert [kf.t for kf in store] == slam.keyframe_times()
    with_features = [kf for kf in store if kf.has_features]
    assert len(with_features) >= len(store) // 3  # the VO's own keyframes
    # By default only the front end's keyframes keep their pictures (the smoother's own
    # spacing adds keyframes between them whose pictures would be near copies).
    assert all(kf.has_images == kf.has_features for kf in store)
    for kf in with_features[:5]:
        assert kf.descriptors.shape == (len(kf.keypoints), 32) and kf.K is not None
        back = store.frame(kf.index)  # from disk, to the bit
        np.testing.assert_array_equal(back.colour, frames[kf.stamp].colour)
        np.testing.assert_array_equal(back.depth, frames[kf.stamp].depth)
    covisible = [kf for kf in store if kf.covisible]
    assert len(covisible) >= len(with_features) - 1
    for kf in covisible:
        assert all(kf.index in store[j].covisible for j in kf.covisible)  # symmetric
    # The pose is the pose graph's, optimised, in camera axes.
    for kf in list(store)[:: max(1, len(store) // 5)]:
        expected = slam.graph.pose(kf.index) @ slam.T_dev_from_cam
        np.testing.assert_allclose(store.pose(kf.index), expected)
    cost = store.cost()
    assert cost["keyframes"] == len(store) and cost["disk_bytes"] > 0


def test_the_map_is_shown_in_the_fused_world_where_the_camera_sees_it(ran):
    slam, _, (frame, est, pts) = ran
    assert isinstance(slam.view, SlamView)
    assert est.info["phase"] == "fused" and len(pts) > 50
    front = slam.front_end
    own = front.map_points_world()
    T_fe = front.trajectory().poses[-1]  # the front end's pose of the same (last) frame
    # The camera sees each point where the front end saw it.
    np.testing.assert_allclose(
        transform_points(invert_pose(est.T_world_from_cam), pts),
        transform_points(invert_pose(T_fe), own[np.all(np.isfinite(own), axis=1)]),
        atol=1e-9,
    )
    assert len(slam.view.map_points(max_points=20)) <= 20


def test_the_view_gives_optimised_keyframes_and_counts(ran):
    slam, _, _ = ran
    kfs = slam.view.optimised_keyframes()
    graph = slam.graph.trajectory()
    np.testing.assert_allclose(kfs.poses, graph.poses @ slam.T_dev_from_cam)
    counts = slam.view.counts()
    assert counts.keyframes == len(slam.keyframes) and counts.loops == 0
    assert slam.view.world_frame == slam.world_frame and "gravity-removed" in slam.world_frame


def test_a_loop_closure_shows_in_the_view_with_its_keyframes(simulated):
    """Runs its own Slam (the loop moves the graph): a loop between the first keyframe and the
    latest, as loop closing will add it, is a loop event with both keyframes' times."""
    reader = SessionReader(simulated("room-loop", duration=10.0, timing="app"))
    slam = Slam(metadata=reader.metadata)
    for event in reader.events():
        slam.process(event)
    last = len(slam.keyframes) - 1
    T = invert_pose(slam.graph.pose(0)) @ slam.graph.pose(last)
    slam.add_loop(0, last, T, np.diag([1e-4] * 3 + [1e-3] * 3))
    assert slam.view.counts().loops == 1
    (event,) = slam.view.loop_events()
    assert (event.i, event.j) == (0, last)
    assert (event.t_i, event.t_j) == (slam.keyframes[0].t, slam.keyframes[last].t)
    assert slam.view.loop_events(since=1) == []
    slam.close()
