"""The IMU sign and axis conventions, pinned on the real iPhone recordings.

The gyro, rotated into the camera, must match the reference poses' angular rate, and the
mean specific force, rotated into ARKit's world, must point up (+y): together they fix the
device-to-camera rotation and the accelerometer's sign.
"""

import numpy as np
import pytest

from iloco.geometry import R_ARKITCAM_FROM_DEV, R_CAM_FROM_ARKITCAM, R_CAM_FROM_DEV, so3_log
from iloco.sources.ios_logger import IosLoggerSource
from iloco.sources.stray import StraySource
from iloco.types import Trajectory


def reference_rates(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Angular rate in the camera frame by central differences of the camera rotations."""
    t, R = traj.timestamps, traj.rotations
    w = np.array(
        [so3_log(R[i - 1].T @ R[i + 1]) / (t[i + 1] - t[i - 1]) for i in range(1, len(t) - 1)]
    )
    return t[1:-1], w


def gyro_rms(samples, traj: Trajectory, R_cam_from_dev: np.ndarray) -> tuple[float, float]:
    """RMS of (rotated gyro - reference rate) and RMS of the reference rate itself."""
    ti = np.array([s.t for s in samples])
    gyro = np.array([s.gyro for s in samples]) @ R_cam_from_dev.T
    tr, wr = reference_rates(traj)
    inside = (tr > ti[0]) & (tr < ti[-1])
    g = np.stack([np.interp(tr[inside], ti, gyro[:, k]) for k in range(3)], axis=1)
    err = np.sqrt(np.mean(np.sum((g - wr[inside]) ** 2, axis=1)))
    motion = np.sqrt(np.mean(np.sum(wr[inside] ** 2, axis=1)))
    return float(err), float(motion)


def up_angle_deg(t_imu, specific_force, traj: Trajectory, R_cam_from_dev) -> float:
    """Angle between ARKit's +y and the mean specific force rotated into the world."""
    inside = (t_imu > traj.timestamps[0]) & (t_imu < traj.timestamps[-1])
    idx = np.searchsorted(traj.timestamps, t_imu[inside])
    f_world = np.einsum(
        "nij,jk,nk->ni", traj.rotations[idx], R_cam_from_dev, specific_force[inside]
    )
    mean = f_world.mean(axis=0)
    return float(np.degrees(np.arccos(mean[1] / np.linalg.norm(mean))))


def arkit_axes(traj: Trajectory) -> Trajectory:
    """The same poses with ARKit's camera axes (x right, y up, z back)."""
    poses = traj.poses.copy()
    poses[:, :3, :3] = poses[:, :3, :3] @ R_CAM_FROM_ARKITCAM
    return Trajectory(traj.timestamps, poses)


def test_stray_gyro_matches_reference_rates(shared_data):
    src = StraySource(shared_data("iphone-stray-16s"))
    samples = list(src.imu_samples())
    rms, motion = gyro_rms(samples, src.reference(), R_CAM_FROM_DEV)
    print(f"stray gyro fit: {rms:.4f} rad/s RMS against {motion:.3f} rad/s of motion")
    assert motion > 0.2
    assert rms < 0.03


def test_stray_specific_force_points_up(shared_data):
    src = StraySource(shared_data("iphone-stray-16s"))
    samples = list(src.imu_samples())
    t = np.array([s.t for s in samples])
    f = np.array([s.accel for s in samples])
    angle = up_angle_deg(t, f, src.reference(), R_CAM_FROM_DEV)
    print(f"stray gravity angle: {angle:.2f} deg")
    assert angle < 5.0
    # And the magnitude is gravity's: the unit was detected as m/s^2.
    assert 9.5 < np.linalg.norm(f.mean(axis=0)) < 10.1


@pytest.mark.parametrize("imu", ["raw", "fused"])
def test_ios_logger_gyro_matches_arkit_rates(shared_data, imu):
    src = IosLoggerSource(shared_data("iphone-arkit-imu-44s"), imu=imu)
    samples = list(src.imu_samples())
    assert all(s.gravity_removed == (imu == "fused") for s in samples[:10])
    rms, motion = gyro_rms(samples, arkit_axes(src.reference()), R_ARKITCAM_FROM_DEV)
    print(f"ios_logger {imu} gyro fit (ARKit axes): {rms:.4f} rad/s RMS against {motion:.3f}")
    assert motion > 0.3
    assert rms < 0.05
    # The converted (OpenCV-axes) reference fits R_CAM_FROM_DEV exactly as well.
    rms_cv, _ = gyro_rms(samples, src.reference(), R_CAM_FROM_DEV)
    assert rms_cv == pytest.approx(rms, abs=1e-9)


def test_ios_logger_specific_force_points_up(shared_data):
    src = IosLoggerSource(shared_data("iphone-arkit-imu-44s"), imu="both")
    ref = src.reference()
    raw = [s for s in src.imu_samples() if not s.gravity_removed]
    fused = [s for s in src.imu_samples() if s.gravity_removed]
    t = np.array([s.t for s in raw])
    angle = up_angle_deg(t, np.array([s.accel for s in raw]), ref, R_CAM_FROM_DEV)
    # CoreMotion's gravity vector (g, Apple's sign) gives the same up as the raw sensor.
    tg = np.array([s.t for s in fused])
    f_gravity = -9.80665 * np.array([s.gravity_g for s in fused])
    angle_fused = up_angle_deg(tg, f_gravity, ref, R_CAM_FROM_DEV)
    print(f"ios_logger gravity angle: raw {angle:.2f} deg, fused gravity {angle_fused:.2f} deg")
    assert angle < 5.0
    assert angle_fused < 5.0
    # userAcceleration has gravity removed: its mean is small.
    assert np.linalg.norm(np.mean([s.accel for s in fused], axis=0)) < 0.5
