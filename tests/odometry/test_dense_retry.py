"""The dense retry: a frame vision cannot track at the configured feature count is detected
again, with its keyframe, with more features, when the keyframe's view has moved on."""

from dataclasses import replace

import numpy as np
import pytest
from wall_views import K, wall_view

from iloco.geometry import invert_pose
from iloco.odometry import TrackingState
from iloco.odometry.rgbd import RgbdOdometry, RgbdVoConfig, view_overlap
from iloco.odometry.settings import config_for_source
from iloco.types import RgbdFrame


def _config(**changes) -> RgbdVoConfig:
    """300 features (the wall's overlap then holds too few of them at 1.8 m), times nominal."""
    base = RgbdVoConfig()
    config = replace(
        base, max_speed=None, max_angular_rate=None, orb=replace(base.orb, n_features=300)
    )
    return replace(config, **changes)


def _two_views(config: RgbdVoConfig, steps=(0.0, 1.8)):
    vo = RgbdOdometry(config, fallback=None)
    return vo, [vo.process(RgbdFrame(i / 30, K, *wall_view(tx))) for i, tx in enumerate(steps)]


@pytest.mark.parametrize("factor", [1.0, 3.0])
def test_a_wide_step_is_tracked_with_more_features(factor):
    """A 1.8 m step along the wall (450 px, 30 % of the keyframe's view left): at 300
    features the overlap holds 18 inliers (fewer than ``min_inliers``); with three times as
    many in both pictures it tracks, to within 2 cm, and the frame becomes the keyframe."""
    vo, (_, est) = _two_views(_config(retry_features_factor=factor))
    assert "too few inliers" in (est.info.get("vision_failed") or est.info.get("reason", ""))
    if factor == 1.0:
        assert est.state is TrackingState.LOST
        return
    assert est.state is TrackingState.OK and est.info["dense_retry"]
    assert est.info["overlap"] <= vo.config.retry_max_overlap
    assert est.keyframe
    assert abs(est.T_world_from_cam[0, 3] - 1.8) < 0.02
    assert np.allclose(est.T_world_from_cam[1:3, 3], 0.0, atol=0.02)


def test_a_retry_whose_keyframe_is_still_in_view_is_not_taken():
    """With the keyframe's view still in the picture, failing vision means weak texture,
    where denser features are fainter corners: the retry's pose is refused (here by a limit
    below the step's 30 % overlap), and not tried again against the same keyframe."""
    vo, (_, est) = _two_views(_config(retry_max_overlap=0.1))
    assert est.state is TrackingState.LOST
    assert "still in the picture" in est.info["reason"]
    kf = vo._kf
    assert kf is not None and kf.retry_failures == 1 and kf.dense is not None
    again = vo.process(RgbdFrame(2 / 30, K, *wall_view(1.8)))
    assert again.state is TrackingState.LOST
    assert "dense retry" not in again.info["reason"]  # once per keyframe
    assert kf.retry_failures == 1


def test_view_overlap_counts_the_points_a_camera_sees():
    """Points on a wall 2 m ahead spanning the picture: moved half a picture along the wall
    a camera sees half of them; turned away it sees none."""
    u, v = np.meshgrid(np.linspace(0, 639, 40), np.linspace(0, 359, 20))
    z = 2.0
    points = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, np.full_like(u, z)], -1)
    points = points.reshape(-1, 3)
    assert view_overlap(np.eye(4), points, K) == 1.0
    T_ref_from_cam = np.eye(4)
    T_ref_from_cam[0, 3] = 320 / K.fx * z  # half the picture's width at 2 m
    assert view_overlap(invert_pose(T_ref_from_cam), points, K) == pytest.approx(0.5, abs=0.03)
    behind = np.diag([-1.0, 1.0, -1.0, 1.0])  # turned 180 deg about y
    assert view_overlap(behind, points, K) == 0.0
    assert view_overlap(np.eye(4), np.zeros((0, 3)), K) == 0.0


def test_nominal_frame_times_turn_the_rate_checks_off():
    """Frame times a source invented say nothing of speed; real ones keep the checks."""
    nominal = config_for_source({"timing": "nominal"})
    assert nominal.max_speed is None and nominal.max_angular_rate is None
    assert nominal.retry_features_factor == RgbdVoConfig().retry_features_factor
    for metadata in ({"timing": "capture"}, {}, None):
        assert config_for_source(metadata) == RgbdVoConfig()
    mine = replace(RgbdVoConfig(), min_inliers=30)
    assert config_for_source({"timing": "nominal"}, mine).min_inliers == 30
