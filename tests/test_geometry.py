"""Closed-form checks of the SE(3)/SO(3) maths and the camera model."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from iloco.geometry import (
    R_ARKITCAM_FROM_DEV,
    R_CAM_FROM_ARKITCAM,
    R_CAM_FROM_DEV,
    backproject,
    backproject_depth_map,
    invert_pose,
    project,
    quat_from_rotation,
    rotation_angle,
    rotation_from_quat,
    se3_exp,
    se3_log,
    skew,
    so3_exp,
    so3_interval_jacobians,
    so3_left_jacobian,
    so3_left_jacobian_inverse,
    so3_log,
    wrap_angle,
    yaw_about,
)
from iloco.types import Intrinsics

unit_vectors = (
    st.lists(st.floats(-1, 1, allow_nan=False), min_size=3, max_size=3)
    .filter(lambda v: np.linalg.norm(v) > 1e-3)
    .map(lambda v: np.array(v) / np.linalg.norm(v))
)


@settings(max_examples=300, deadline=None)
@given(axis=unit_vectors, angle=st.floats(0.0, np.pi - 1e-9))
def test_so3_exp_log_round_trip_over_the_whole_range(axis, angle):
    omega = axis * angle
    R = so3_exp(omega)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(so3_log(R), omega, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-6, 1e-5, 1e-4, 1e-2])
def test_so3_near_zero_matches_scipy(angle):
    omega = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * angle
    assert np.allclose(so3_exp(omega), Rotation.from_rotvec(omega).as_matrix(), atol=1e-15)
    assert np.allclose(so3_log(so3_exp(omega)), omega, rtol=1e-9, atol=1e-18)


@pytest.mark.parametrize("eps", [0.0, 1e-12, 1e-9, 1e-6, 1e-3])
def test_so3_log_near_pi_keeps_the_axis(eps):
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    omega = axis * (np.pi - eps)
    log = so3_log(so3_exp(omega))
    # At exactly pi, +axis and -axis are the same rotation.
    assert np.allclose(log, omega, atol=1e-8) or (eps == 0 and np.allclose(log, -omega, atol=1e-8))
    assert np.allclose(so3_exp(log), so3_exp(omega), atol=1e-12)


def test_so3_matches_scipy_on_random_rotations():
    for rotvec in Rotation.random(200, random_state=3).as_rotvec():
        assert np.allclose(so3_exp(rotvec), Rotation.from_rotvec(rotvec).as_matrix(), atol=1e-12)
        assert np.allclose(so3_log(Rotation.from_rotvec(rotvec).as_matrix()), rotvec, atol=1e-9)


def test_skew_is_the_cross_product():
    a, b = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.7, -1.1])
    assert np.allclose(skew(a) @ b, np.cross(a, b))


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-5, 1e-4, 1e-3, 5e-3, 1e-2, 0.3, 2.0, 3.1])
def test_left_jacobian_inverse_to_machine_precision(angle):
    # Small angles are where the closed forms cancel; the product must stay exact there too.
    omega = np.array([0.2, 0.9, -0.4]) / np.linalg.norm([0.2, 0.9, -0.4]) * angle
    product = so3_left_jacobian(omega) @ so3_left_jacobian_inverse(omega)
    assert np.abs(product - np.eye(3)).max() < 1e-14


def test_se3_exp_of_pure_translation_and_pure_rotation():
    T = se3_exp([0, 0, 0, 1.0, -2.0, 3.0])
    assert np.allclose(T[:3, :3], np.eye(3)) and np.allclose(T[:3, 3], [1, -2, 3])
    # A rotation of pi/2 about z with v = (1, 0, 0) moves along a quarter circle of radius 2/pi.
    T = se3_exp([0, 0, np.pi / 2, 1.0, 0.0, 0.0])
    assert np.allclose(T[:3, 3], [2 / np.pi, 2 / np.pi, 0.0])


@settings(max_examples=200, deadline=None)
@given(
    axis=unit_vectors,
    angle=st.floats(0.0, np.pi - 1e-6),
    v=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
)
def test_se3_exp_log_round_trip(axis, angle, v):
    xi = np.concatenate([axis * angle, v])
    assert np.allclose(se3_log(se3_exp(xi)), xi, atol=1e-7)


def test_se3_is_a_one_parameter_group():
    xi = np.array([0.1, -0.2, 0.3, 0.5, 0.1, -0.4])
    assert np.allclose(se3_exp(xi) @ se3_exp(xi), se3_exp(2 * xi), atol=1e-12)
    assert np.allclose(invert_pose(se3_exp(xi)), se3_exp(-xi), atol=1e-12)


def test_quaternions_round_trip_and_agree_with_scipy():
    rotations = Rotation.random(500, random_state=7)
    R = rotations.as_matrix()
    q = quat_from_rotation(R)
    expected = rotations.as_quat()  # (x, y, z, w), like ours
    expected[expected[:, 3] < 0] *= -1
    assert np.allclose(q, expected, atol=1e-12)
    assert np.allclose(rotation_from_quat(q), R, atol=1e-12)
    # 180-degree rotations, where w = 0 and naive formulas divide by zero.
    for axis in np.eye(3):
        Rpi = so3_exp(axis * np.pi)
        assert np.allclose(rotation_from_quat(quat_from_rotation(Rpi)), Rpi, atol=1e-12)


def test_rotation_from_quat_rejects_zero():
    with pytest.raises(ValueError, match="zero"):
        rotation_from_quat([0, 0, 0, 0])


def test_rotation_angle_small_and_large():
    for angle in [1e-9, 1e-4, 1.0, np.pi - 1e-6]:
        assert rotation_angle(so3_exp([0, angle, 0])) == pytest.approx(angle, rel=1e-6)


def test_yaw_about_up_reads_the_heading():
    R = so3_exp([0, 0, 0.7]) @ so3_exp([0.2, 0, 0])  # heading 0.7 rad, then a small pitch
    assert yaw_about(so3_exp([0, 0, 0.7])) == pytest.approx(0.7)
    assert yaw_about(R @ so3_exp([0, 0, 0]), up=(0, 0, 1)) == pytest.approx(0.7, abs=0.02)
    assert yaw_about(so3_exp([0, -0.4, 0]), up=(0, 1, 0)) == pytest.approx(-0.4)
    assert wrap_angle(3 * np.pi) == pytest.approx(-np.pi)


def test_iphone_frames_are_rotations_and_consistent():
    for R in (R_CAM_FROM_DEV, R_ARKITCAM_FROM_DEV):
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R_CAM_FROM_ARKITCAM @ R_ARKITCAM_FROM_DEV, R_CAM_FROM_DEV)
    # The spec: x_cam = -y_dev, y_cam = -x_dev, z_cam = -z_dev.
    assert np.allclose(R_CAM_FROM_DEV @ [0, 1, 0], [-1, 0, 0])
    assert np.allclose(R_CAM_FROM_DEV @ [0, 0, 1], [0, 0, -1])


def test_backproject_then_project_returns_the_pixel():
    K = Intrinsics(500.0, 510.0, 319.5, 179.5, 640, 360)
    u, v = np.meshgrid(np.arange(0, 640, 37.0), np.arange(0, 360, 23.0))
    depth = 0.5 + (u + v) / 300.0
    points = backproject(u, v, depth, K)
    assert np.allclose(points[..., 2], depth)
    assert np.allclose(project(points, K), np.stack([u, v], axis=-1))
    assert np.isnan(project(np.array([0.0, 0.0, -1.0]), K)).all()


def test_backproject_depth_map_keeps_nan_and_checks_resolution():
    K = Intrinsics(200.0, 200.0, 3.5, 2.5, 8, 6)
    depth = np.full((6, 8), 2.0, dtype=np.float32)
    depth[1, 2] = np.nan
    pts = backproject_depth_map(depth, K)
    assert pts.shape == (6, 8, 3) and np.isnan(pts[1, 2]).all()
    assert np.allclose(pts[2, 3], [(3 - 3.5) / 200 * 2, (2 - 2.5) / 200 * 2, 2.0])
    with pytest.raises(ValueError, match="scale them"):
        backproject_depth_map(np.ones((3, 4)), K)


@pytest.mark.parametrize("angle", [0.0, 1e-4, 0.03, 0.05, 0.3, 2.0])
def test_interval_jacobians_are_the_integrals_of_a_uniform_turn(angle):
    phi = np.array([0.3, -0.7, 0.2]) / np.linalg.norm([0.3, -0.7, 0.2]) * angle
    s = (np.arange(4000) + 0.5) / 4000  # midpoint rule over [0, 1]
    R = np.array([so3_exp(x * phi) for x in s])
    J_num = R.mean(axis=0)
    # B = int_0^1 (1 - u) R(u) du, the double integral with the order swapped.
    B_num = np.einsum("n,nij->ij", 1.0 - s, R) / len(s)
    J, B = so3_interval_jacobians(phi)
    assert np.allclose(J, J_num, atol=1e-7) and np.allclose(B, B_num, atol=1e-7)
