"""The core value types check what they are given."""

import numpy as np
import pytest

from iloco.types import ImuSample, Intrinsics, RgbdFrame, Trajectory, clean_depth


def test_intrinsics_scale_keeps_the_image_corners():
    K = Intrinsics(1500.0, 1500.0, 959.5, 539.5, 1920, 1080)
    k = K.scaled(320, 180)
    assert (k.width, k.height) == (320, 180)
    assert k.fx == pytest.approx(250.0) and k.fy == pytest.approx(250.0)
    # The principal point at the exact image centre stays at the centre.
    assert k.cx == pytest.approx(159.5) and k.cy == pytest.approx(89.5)
    # The same ray: pixel (u, v) at 1920 maps to ((u + .5) s - .5) at 320.
    u = 100.0
    assert ((u - K.cx) / K.fx) == pytest.approx((((u + 0.5) / 6 - 0.5) - k.cx) / k.fx)
    assert np.allclose(K.scaled(1920, 1080).matrix, K.matrix)


@pytest.mark.parametrize(
    "args", [(0, 1, 1, 1, 10, 10), (1, 1, np.nan, 1, 10, 10), (1, 1, 1, 1, 0, 10)]
)
def test_intrinsics_reject_nonsense(args):
    with pytest.raises(ValueError):
        Intrinsics(*args)


def test_clean_depth_marks_every_kind_of_missing_depth():
    d = clean_depth(np.array([[1.5, 0.0, -1.0], [np.inf, np.nan, 2.0]], dtype=np.float16))
    assert d.dtype == np.float32
    assert np.isnan(d).tolist() == [[False, True, True], [True, True, False]]


def test_rgbd_frame_checks_shapes_and_gives_depth_intrinsics():
    K = Intrinsics(500.0, 500.0, 319.5, 179.5, 640, 360)
    colour = np.zeros((360, 640, 3), np.uint8)
    depth = np.ones((180, 320), np.float32)
    f = RgbdFrame(1.0, K, colour, depth, np.full((180, 320), 2, np.uint8))
    assert f.depth_intrinsics == K.scaled(320, 180)
    with pytest.raises(ValueError, match="intrinsics"):
        RgbdFrame(1.0, K, np.zeros((180, 320, 3), np.uint8))
    with pytest.raises(ValueError, match="float32"):
        RgbdFrame(1.0, K, colour, depth.astype(np.float64))
    with pytest.raises(ValueError, match="confidence"):
        RgbdFrame(1.0, K, colour, depth, np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="colour, depth"):
        RgbdFrame(1.0, K)
    with pytest.raises(ValueError, match="depth-only"):
        RgbdFrame(1.0, K, None, depth)


def test_imu_sample_and_trajectory_validation():
    s = ImuSample(0.5, [0.0, 0.1, 0.2], [0.0, 0.0, 9.81])
    assert s.gyro.dtype == np.float64 and not s.gravity_removed
    with pytest.raises(ValueError, match="3 components"):
        ImuSample(0.5, [0.0, 0.1], [0.0, 0.0, 9.81])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 3.0]
    traj = Trajectory(np.array([0.0, 1.0, 2.0]), poses)
    assert len(traj) == 3 and traj.path_length == pytest.approx(3.0)
    assert traj.duration == pytest.approx(2.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        Trajectory(np.array([0.0, 2.0, 1.0]), poses)
    with pytest.raises(ValueError, match="4x4"):
        Trajectory(np.array([0.0, 1.0]), poses)
    bad = poses.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        Trajectory(np.array([0.0, 1.0, 2.0]), bad)
