"""Rigid-body maths and the frame conventions of the whole project, in one place.

Conventions (see docs/architecture.md):

* Poses are 4x4 ``T_a_from_b`` matrices: ``T_a_from_b @ p_b = p_a``.
* Tangent vectors of SE(3) are ordered ``(omega, v)`` — rotation first, as GTSAM does,
  so that vectors cross into the back end unchanged.
* Quaternions are ``(x, y, z, w)`` — the order of the TUM trajectory format.
* Camera frames follow OpenCV: x right, y down, z forward.
* World frames are gravity-aligned with z up, unless a source cannot know gravity.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.types import Intrinsics

FloatArray = NDArray[np.float64]

#: Standard gravity (m/s^2); CoreMotion reports accelerations in units of this.
STANDARD_GRAVITY = 9.80665
#: Gravity in the z-up world frame.
GRAVITY_WORLD = np.array([0.0, 0.0, -STANDARD_GRAVITY])

#: iPhone rear camera (OpenCV axes, native landscape picture) from the CoreMotion device
#: frame (x right of the portrait screen, y to its top edge, z out of the screen).
#: Measured on real recordings to 0.006 (shared/spec/iphone-stream-v1.md).
R_CAM_FROM_DEV = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: ARKit's camera axes (x right, y up, z toward the viewer) from the device frame.
R_ARKITCAM_FROM_DEV = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
#: OpenCV camera axes from ARKit camera axes (flip y and z).
R_CAM_FROM_ARKITCAM = np.diag([1.0, -1.0, -1.0])

# Below this angle (rad) the closed forms lose precision and Taylor series take over.
_SMALL_ANGLE = 1e-5


def skew(v: ArrayLike) -> FloatArray:
    """The matrix ``[v]x`` with ``[v]x @ u == cross(v, u)``."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(omega: ArrayLike) -> FloatArray:
    """Rotation matrix of the rotation vector ``omega`` (Rodrigues, Taylor terms near 0)."""
    omega = np.asarray(omega, dtype=float)
    theta2 = float(omega @ omega)
    theta = np.sqrt(theta2)
    K = skew(omega)
    if theta < _SMALL_ANGLE:
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        a = np.sin(theta) / theta
        # 1 - cos(theta) = 2 sin^2(theta/2), without the cancellation.
        b = 2.0 * (np.sin(theta / 2.0) / theta) ** 2
    return np.eye(3) + a * K + b * (K @ K)


def so3_log(R: ArrayLike) -> FloatArray:
    """Rotation vector of ``R``; accurate near 0 and near pi, where the closed form is not."""
    R = np.asarray(R, dtype=float)
    cos_theta = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    # atan2 of sine and cosine is accurate over the whole range; arccos alone is not.
    theta = float(np.arctan2(np.linalg.norm(vee) / 2.0, cos_theta))
    if theta < _SMALL_ANGLE:
        return 0.5 * vee * (1.0 + theta * theta / 6.0)
    if cos_theta < -0.99:
        # theta -> pi: the antisymmetric part vanishes; read the axis off the symmetric
        # part, (R + R^T)/2 - cos(theta) I = (1 - cos(theta)) a a^T.
        S = (R + R.T) / 2.0 - cos_theta * np.eye(3)
        k = int(np.argmax(np.diag(S)))
        axis = S[:, k] / np.linalg.norm(S[:, k])
        # Fix the sign with the (small but informative) antisymmetric part.
        if axis @ vee < 0.0:
            axis = -axis
        return axis * theta
    return vee * (theta / (2.0 * np.sin(theta)))


def so3_left_jacobian(omega: ArrayLike) -> FloatArray:
    """Left Jacobian of SO(3); maps the translation part of an SE(3) tangent vector."""
    omega = np.asarray(omega, dtype=float)
    theta2 = float(omega @ omega)
    theta = np.sqrt(theta2)
    K = skew(omega)
    if theta < 1e-2:
        # theta - sin(theta) cancels for small angles; the series is exact to double here.
        b = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
        c = 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0
    else:
        b = 2.0 * (np.sin(theta / 2.0) / theta) ** 2
        c = (theta - np.sin(theta)) / (theta2 * theta)
    return np.eye(3) + b * K + c * (K @ K)


def so3_left_jacobian_inverse(omega: ArrayLike) -> FloatArray:
    """Inverse of :func:`so3_left_jacobian`."""
    omega = np.asarray(omega, dtype=float)
    theta2 = float(omega @ omega)
    theta = np.sqrt(theta2)
    K = skew(omega)
    # (1 - (theta/2) cot(theta/2)) / theta^2 cancels badly for small angles: below 1e-2 the
    # series is exact to double precision (next term theta^4 / 30240).
    if theta < 1e-2:
        d = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
    else:
        half = theta / 2.0
        d = (1.0 - half * np.cos(half) / np.sin(half)) / theta2
    return np.eye(3) - 0.5 * K + d * (K @ K)


def so3_interval_jacobians(phi: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``(J, B)`` of a rotation that turns uniformly through ``phi`` over an interval.

    With ``R(s) = Exp(s phi)`` for ``s`` in [0, 1]: ``J = int_0^1 R(s) ds`` (the left Jacobian)
    carries a constant body-frame acceleration into velocity, and
    ``B = int_0^1 int_0^s R(u) du ds = I/2 + c1 [phi]x + c2 [phi]x^2`` into position. The
    simulator's IMU and the IMU odometry both integrate with these, so they agree exactly.
    """
    phi = np.asarray(phi, dtype=float)
    th2 = float(phi @ phi)
    th = np.sqrt(th2)
    if th < 0.05:
        # The closed forms cancel catastrophically near 0; these series are exact to double
        # precision below 0.05 rad (next terms th^6 / 362880 and th^6 / 3628800).
        c1 = 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0
        c2 = 1.0 / 24.0 - th2 / 720.0 + th2 * th2 / 40320.0
    else:
        c1 = (th - np.sin(th)) / (th2 * th)
        c2 = (0.5 * th2 - 1.0 + np.cos(th)) / (th2 * th2)
    K = skew(phi)
    return so3_left_jacobian(phi), 0.5 * np.eye(3) + c1 * K + c2 * (K @ K)


#: How a strapdown integrator turns the body during one IMU interval: "rotating" (uniformly,
#: exact for the simulator's samples) or "euler" (held at the start, as GTSAM preintegrates).
IMU_SCHEMES: tuple[str, ...] = ("rotating", "euler")


def interval_coefficients(
    phi: ArrayLike, scheme: str = "rotating"
) -> tuple[FloatArray, FloatArray]:
    """``(J, B)`` of the velocity and position updates for the rotation increment ``phi``."""
    if scheme == "euler":
        return np.eye(3), 0.5 * np.eye(3)
    if scheme != "rotating":
        raise ValueError(f"scheme must be one of {IMU_SCHEMES}, not {scheme!r}")
    return so3_interval_jacobians(phi)


def se3_exp(xi: ArrayLike) -> FloatArray:
    """Pose of the tangent vector ``xi = (omega, v)``."""
    xi = np.asarray(xi, dtype=float)
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[:3])
    T[:3, 3] = so3_left_jacobian(xi[:3]) @ xi[3:]
    return T


def se3_log(T: ArrayLike) -> FloatArray:
    """Tangent vector ``(omega, v)`` of the pose ``T``."""
    T = np.asarray(T, dtype=float)
    omega = so3_log(T[:3, :3])
    v = so3_left_jacobian_inverse(omega) @ T[:3, 3]
    return np.concatenate([omega, v])


def adjoint(T: ArrayLike) -> FloatArray:
    """SE(3) adjoint in ``(omega, v)`` order: ``T exp(xi) T^-1 = exp(Ad(T) xi)``; moves a
    right-tangent covariance between frames (``Ad C Ad^T``)."""
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def make_pose(R: ArrayLike | None = None, t: ArrayLike | None = None) -> FloatArray:
    """4x4 pose from a rotation and a translation (identity where omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def invert_pose(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid pose (or a stack of them), without a general matrix inverse."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: ArrayLike, points: ArrayLike) -> FloatArray:
    """Apply ``T`` (4x4) to points of shape (..., 3)."""
    T = np.asarray(T, dtype=float)
    points = np.asarray(points, dtype=float)
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_angle(R: ArrayLike) -> FloatArray:
    """Angle (rad) of rotation matrices of shape (..., 3, 3), stable for small angles."""
    R = np.asarray(R, dtype=float)
    cos_theta = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin_theta = np.linalg.norm(vee, axis=-1) / 2.0
    return np.arctan2(sin_theta, np.clip(cos_theta, -1.0, 1.0))


def quat_from_rotation(R: ArrayLike) -> FloatArray:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    # Shepperd: build from the largest of (w, x, y, z) to avoid dividing by a small number.
    d0, d1, d2 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    s21, s02, s10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    a01, a02, a12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    four = 4.0 * np.stack(
        [1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2, 1 + d0 + d1 + d2], axis=1
    )  # (4x)^2, (4y)^2, (4z)^2, (4w)^2
    k = np.argmax(four, axis=1)
    s = np.sqrt(np.maximum(np.take_along_axis(four, k[:, None], axis=1)[:, 0], 1e-300))
    # Row j: the quaternion times s when component j is the largest one.
    cases = np.stack(
        [
            np.stack([s * s / 4, a01, a02, s21], axis=1),
            np.stack([a01, s * s / 4, a12, s02], axis=1),
            np.stack([a02, a12, s * s / 4, s10], axis=1),
            np.stack([s21, s02, s10, s * s / 4], axis=1),
        ],
        axis=1,
    )
    q = cases[np.arange(len(k)), k] / s[:, None]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(*batch, 4)


def rotation_from_quat(q: ArrayLike) -> FloatArray:
    """Rotation matrices of quaternions ``(x, y, z, w)`` of shape (..., 4); normalises them."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(norm)):
        raise ValueError("quaternion with zero or non-finite norm")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def project_to_so3(M: ArrayLike) -> FloatArray:
    """Nearest rotation matrix (Frobenius) to ``M``, e.g. after accumulating round-off."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def yaw_about(R: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> FloatArray:
    """Heading (rad) of rotations (..., 3, 3) about the world axis ``up``.

    The heading is the swing-twist "twist" angle about ``up``; it is what a compass on the
    body would read, and it is well defined except when the body's reference axis is
    parallel to ``up``.
    """
    R = np.asarray(R, dtype=float)
    up = np.asarray(up, dtype=float)
    up = up / np.linalg.norm(up)
    q = quat_from_rotation(R)
    proj = q[..., :3] @ up
    return 2.0 * np.arctan2(proj, q[..., 3])


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def backproject(u: ArrayLike, v: ArrayLike, depth: ArrayLike, intrinsics: Intrinsics) -> FloatArray:
    """Camera-frame points (..., 3) of pixels ``(u, v)`` with depth along the optical axis.

    Depth is the z coordinate (what LiDAR depth maps hold), not the ray length. NaN depth
    gives NaN points, so invalid pixels never turn into plausible-looking points.
    """
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    z = np.asarray(depth, dtype=float)
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=-1)


def backproject_depth_map(depth: ArrayLike, intrinsics: Intrinsics) -> FloatArray:
    """Camera-frame point for every pixel of a depth map (H, W) -> (H, W, 3).

    ``intrinsics`` must describe the depth map's own resolution; use
    :meth:`Intrinsics.scaled` when colour and depth differ.
    """
    depth = np.asarray(depth, dtype=float)
    h, w = depth.shape
    if (w, h) != (intrinsics.width, intrinsics.height):
        raise ValueError(
            f"depth map is {w}x{h} but intrinsics are for "
            f"{intrinsics.width}x{intrinsics.height}; scale them first"
        )
    v, u = np.mgrid[0:h, 0:w]
    return backproject(u, v, depth, intrinsics)


def project(points: ArrayLike, intrinsics: Intrinsics) -> FloatArray:
    """Pixel coordinates (..., 2) of camera-frame points (..., 3); z <= 0 gives NaN."""
    p = np.asarray(points, dtype=float)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zi = np.where(z > 0.0, 1.0 / z, np.nan)
    u = intrinsics.fx * p[..., 0] * zi + intrinsics.cx
    v = intrinsics.fy * p[..., 1] * zi + intrinsics.cy
    return np.stack([u, v], axis=-1)
