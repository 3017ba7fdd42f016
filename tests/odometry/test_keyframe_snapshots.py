"""Every new keyframe a front end makes comes with its snapshot: its pose, its frame and
(for the VO) its features, as copies the front end no longer touches."""

import numpy as np
import pytest

from iloco.odometry.icp import DepthIcpOdometry
from iloco.odometry.rgbd import RgbdOdometry

FRAMES = 90  # 3 s of the simulated room loop: a few keyframes of each front end


@pytest.fixture(scope="module")
def frames(simulated_frames):
    return simulated_frames("room-loop", duration=10.0)[0][:FRAMES]


def _run(odometry, frames, scribble=False):
    """The estimates of a run; ``scribble``: every snapshot's arrays are overwritten as soon
    as it comes (a keyframe store may do what it likes with them)."""
    estimates = []
    for frame in frames:
        estimate = odometry.process(frame)
        if estimate is None:
            continue
        estimates.append(estimate)
        snap = estimate.snapshot
        if scribble and snap is not None:
            for array in (snap.T_world_from_cam, snap.keypoints, snap.points_cam):
                array[...] = 7
            snap.descriptors[...] = 0
    return estimates


def test_each_vo_keyframe_carries_a_snapshot_whose_points_project_onto_its_keypoints(frames):
    estimates = _run(RgbdOdometry(), frames)
    keyframes = [e for e in estimates if e.keyframe]
    assert len(keyframes) >= 3
    assert all(e.snapshot is None for e in estimates if not e.keyframe)
    by_t = {f.t: f for f in frames}
    for e in keyframes:
        snap = e.snapshot
        assert snap is not None and snap.t == e.t
        assert snap.frame is by_t[e.t]
        np.testing.assert_array_equal(snap.T_world_from_cam, e.T_world_from_cam)
        assert snap.T_world_from_cam is not e.T_world_from_cam
        n = len(snap.keypoints)
        assert n >= 100 and snap.K is not None
        assert snap.keypoints.dtype == np.float32 and snap.keypoints.shape == (n, 2)
        assert snap.descriptors.dtype == np.uint8 and snap.descriptors.shape == (n, 32)
        assert snap.points_cam.shape == (n, 3)
        # NaN where there is no depth, all three coordinates alike.
        has = np.isfinite(snap.points_cam[:, 2])
        assert np.array_equal(np.isfinite(snap.points_cam).all(axis=1), has)
        assert has.sum() >= 100 and np.all(snap.points_cam[has, 2] > 0)
        # The points are the keypoints seen at their depth, in the working picture's pixels.
        uv = (snap.points_cam[has] @ snap.K.matrix.T)[:, :2] / snap.points_cam[has, 2:]
        np.testing.assert_allclose(uv, snap.keypoints[has], atol=1e-3)


def test_each_icp_keyframe_carries_a_snapshot_without_features(frames):
    estimates = _run(DepthIcpOdometry(), frames)
    keyframes = [e for e in estimates if e.keyframe]
    assert len(keyframes) >= 2
    assert all(e.snapshot is None for e in estimates if not e.keyframe)
    for e in keyframes:
        snap = e.snapshot
        assert snap is not None and snap.t == e.t and snap.frame.t == e.t
        np.testing.assert_array_equal(snap.T_world_from_cam, e.T_world_from_cam)
        assert snap.T_world_from_cam is not e.T_world_from_cam
        assert snap.K is None
        assert snap.keypoints.shape == (0, 2) and snap.keypoints.dtype == np.float32
        assert snap.descriptors.shape == (0, 32) and snap.descriptors.dtype == np.uint8
        assert snap.points_cam.shape == (0, 3)


@pytest.mark.parametrize("make", [RgbdOdometry, DepthIcpOdometry], ids=["vo", "icp"])
def test_snapshots_are_copies(frames, make):
    """Overwriting every snapshot changes nothing the front end estimates afterwards."""
    clean = _run(make(), frames)
    scribbled = _run(make(), frames, scribble=True)
    assert len(clean) == len(scribbled)
    for a, b in zip(clean, scribbled, strict=True):
        assert a.t == b.t and a.keyframe == b.keyframe
        np.testing.assert_array_equal(a.T_world_from_cam, b.T_world_from_cam)
