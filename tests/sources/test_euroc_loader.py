"""EuRoC ASL: stereo depth on the real (static) micro sequence, IMU, and the camera's truth."""

import numpy as np
import pytest

from iloco.geometry import invert_pose, rotation_angle
from iloco.sources.euroc import EurocSource
from iloco.trajectory_io import read_tum


@pytest.fixture(scope="module")
def euroc():
    from conftest import shared_data_dir

    path = shared_data_dir() / "euroc-v1_01-micro"
    if not path.exists():
        pytest.skip(f"real data 'euroc-v1_01-micro' not found under {shared_data_dir()}")
    return EurocSource(path)


def test_counts_and_warnings(euroc):
    meta = euroc.metadata
    warnings = " | ".join(meta["warnings"])
    assert "imu0/data.csv:29088: last line cut short" in warnings
    assert "4 camera stamps without both images on disk dropped" in warnings
    times = euroc.stream_times()
    assert times["colour"].size == 95
    assert np.ptp(times["colour"]) == pytest.approx(4.7, abs=1e-6)
    assert times["IMU raw"].size == 29086
    assert np.ptp(times["IMU raw"]) == pytest.approx(145.4, abs=0.1)
    assert meta["world_frame"] == "Vicon world, gravity z-up"
    assert meta["intrinsics"]["width"] == 752 and 400 < meta["intrinsics"]["fx"] < 460
    assert euroc.baseline == pytest.approx(0.110, abs=0.002)


def test_stereo_depth_is_plausible(euroc):
    frame = next(euroc.frames())
    assert frame.colour.shape == (480, 752, 3)
    assert np.array_equal(frame.colour[:, :, 0], frame.colour[:, :, 2])  # grey replicated
    valid = np.isfinite(frame.depth)
    median = float(np.nanmedian(frame.depth))
    print(f"euroc stereo depth: median {median:.2f} m, {valid.mean():.0%} valid pixels")
    assert 1.0 < median < 8.0
    assert valid.mean() > 0.5


def test_reference_is_the_rectified_camera(euroc, shared_data):
    ref = euroc.reference()
    assert len(ref) == 2895
    # The camera-rate TUM file (body poses) moved by T_body_from_camera gives the same poses.
    body = read_tum(shared_data("euroc-v1_01-micro") / "groundtruth_camrate_tum.txt")
    moved = body.poses @ euroc.T_body_from_camera
    assert np.allclose(ref.timestamps, body.timestamps, atol=1e-4)
    assert np.abs(moved[:, :3, 3] - ref.positions).max() < 1e-5
    assert (
        np.degrees(rotation_angle(np.swapaxes(moved[:, :3, :3], 1, 2) @ ref.rotations)).max() < 0.01
    )
    # The platform stands still while the images run: 2 mm, 0.2 deg.
    t = euroc.stream_times()["colour"]
    during = ref.select((ref.timestamps >= t[0]) & (ref.timestamps <= t[-1]))
    assert np.ptp(during.positions, axis=0).max() < 0.01


def test_specific_force_points_up_at_the_static_start(euroc):
    ref = euroc.reference()
    t_img = euroc.stream_times()["colour"]
    samples = [s for s in euroc.imu_samples() if s.t <= t_img[-1]]
    f = np.mean([s.accel for s in samples], axis=0)
    body = ref.poses[0] @ invert_pose(euroc.T_body_from_camera)
    f_world = body[:3, :3] @ f
    angle = np.degrees(np.arccos(f_world[2] / np.linalg.norm(f_world)))
    print(f"euroc gravity angle: {angle:.2f} deg")
    assert angle < 5.0
    assert np.linalg.norm(f) == pytest.approx(9.81, abs=0.1)
