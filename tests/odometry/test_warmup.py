"""The warm-up frames must exercise the tracking path, or the kernels stay uncompiled."""

from iloco.odometry.base import TrackingState
from iloco.odometry.icp import DepthIcpOdometry
from iloco.odometry.rgbd import RgbdOdometry
from iloco.odometry.warmup import synthetic_frames


def test_synthetic_frames_are_tracked_by_both_front_ends():
    frames = synthetic_frames()
    odometry = RgbdOdometry()
    vo = [odometry.process(f) for f in frames]
    assert all(e is not None for e in vo)
    assert all(e.state == TrackingState.OK and e.inliers >= 30 for e in vo[1:])
    assert vo[-1].info["method"] == "vo" and vo[-1].info["guided"]  # the tracking kernels
    icp = DepthIcpOdometry()
    states = [icp.process(f) for f in frames]
    assert states[-1] is not None and states[-1].ref_t is not None  # ICP measured a motion
