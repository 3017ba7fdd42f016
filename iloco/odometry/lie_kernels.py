"""SE(3) exponential, logarithm and product, and a small linear solve, as numba kernels for
the Gauss-Newton loops that run inside compiled code (ICP's levels, the pose refinement).

The same formulas as :mod:`iloco.geometry` (Rodrigues with Taylor terms near 0, the
symmetric-part axis near pi, the same series thresholds), written out on scalars so that a
compiled Gauss-Newton loop (:func:`iloco.odometry.icp._gauss_newton_level`) needs no Python
call per iteration: there each numpy call on a 3x3 matrix cost more than the iteration's
arithmetic. ``tests/odometry/test_lie_kernels.py`` holds them to :mod:`iloco.geometry`'s.
"""

from __future__ import annotations

import numpy as np

from iloco.odometry.normals import jit_cached

#: :mod:`iloco.geometry`'s thresholds: closed forms below these angles lose precision.
_SMALL_ANGLE = 1e-5
_SERIES_ANGLE = 1e-2


@jit_cached
def _skew_square_terms(w, a, b, out):
    """``out = I + a [w]x + b [w]x^2`` (3x3)."""
    x, y, z = w[0], w[1], w[2]
    xx, yy, zz = x * x, y * y, z * z
    out[0, 0] = 1.0 - b * (yy + zz)
    out[1, 1] = 1.0 - b * (xx + zz)
    out[2, 2] = 1.0 - b * (xx + yy)
    out[0, 1] = -a * z + b * x * y
    out[1, 0] = a * z + b * x * y
    out[0, 2] = a * y + b * x * z
    out[2, 0] = -a * y + b * x * z
    out[1, 2] = -a * x + b * y * z
    out[2, 1] = a * x + b * y * z


@jit_cached
def se3_exp_kernel(xi):
    """4x4 pose of the tangent ``xi = (omega, v)`` (:func:`iloco.geometry.se3_exp`)."""
    w = xi[:3]
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    theta = np.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        a = np.sin(theta) / theta
        s = np.sin(theta / 2.0) / theta
        b = 2.0 * s * s
    if theta < _SERIES_ANGLE:
        jb = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
        jc = 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0
    else:
        s = np.sin(theta / 2.0) / theta
        jb = 2.0 * s * s
        jc = (theta - np.sin(theta)) / (theta2 * theta)
    T = np.eye(4)
    R = np.empty((3, 3))
    _skew_square_terms(w, a, b, R)
    J = np.empty((3, 3))
    _skew_square_terms(w, jb, jc, J)
    for i in range(3):
        for j in range(3):
            T[i, j] = R[i, j]
        T[i, 3] = J[i, 0] * xi[3] + J[i, 1] * xi[4] + J[i, 2] * xi[5]
    return T


@jit_cached
def so3_log_kernel(R):
    """Rotation vector of the 3x3 rotation ``R`` (:func:`iloco.geometry.so3_log`)."""
    cos_theta = min(1.0, max(-1.0, (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0))
    vx, vy, vz = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    theta = np.arctan2(np.sqrt(vx * vx + vy * vy + vz * vz) / 2.0, cos_theta)
    out = np.empty(3)
    if theta < _SMALL_ANGLE:
        f = 0.5 * (1.0 + theta * theta / 6.0)
        out[0], out[1], out[2] = vx * f, vy * f, vz * f
    elif cos_theta < -0.99:
        # theta -> pi: the axis from the symmetric part's largest diagonal column,
        # (R + R^T)/2 - cos(theta) I = (1 - cos(theta)) a a^T; its sign from ``vee``.
        k = 0
        for i in range(1, 3):
            if R[i, i] > R[k, k]:
                k = i
        for i in range(3):
            out[i] = (R[i, k] + R[k, i]) / 2.0
        out[k] -= cos_theta
        norm = np.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
        sign = 1.0 if out[0] * vx + out[1] * vy + out[2] * vz >= 0.0 else -1.0
        for i in range(3):
            out[i] *= sign * theta / norm
    else:
        f = theta / (2.0 * np.sin(theta))
        out[0], out[1], out[2] = vx * f, vy * f, vz * f
    return out


@jit_cached
def se3_log_kernel(T):
    """Tangent ``(omega, v)`` of the 4x4 pose ``T`` (:func:`iloco.geometry.se3_log`)."""
    # Element loops, not slices: a slice assignment alone cost ~4 s of numba compile.
    R = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            R[i, j] = T[i, j]
    w = so3_log_kernel(R)
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    theta = np.sqrt(theta2)
    if theta < _SERIES_ANGLE:
        d = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
    else:
        half = theta / 2.0
        d = (1.0 - half * np.cos(half) / np.sin(half)) / theta2
    Jinv = np.empty((3, 3))
    _skew_square_terms(w, -0.5, d, Jinv)
    out = np.empty(6)
    for i in range(3):
        out[i] = w[i]
        out[3 + i] = Jinv[i, 0] * T[0, 3] + Jinv[i, 1] * T[1, 3] + Jinv[i, 2] * T[2, 3]
    return out


@jit_cached
def compose_kernel(A, B):
    """``A @ B`` of two 4x4 poses, written out (no BLAS call to compile or dispatch)."""
    out = np.zeros((4, 4))
    for i in range(3):
        for j in range(4):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
        out[i, 3] += A[i, 3]
    out[3, 3] = 1.0
    return out


@jit_cached
def solve_small_kernel(A, r, x):
    """``x = A^-1 r`` (n x n, small) by Gaussian elimination with partial pivoting, on copies;
    False (``x`` undefined) when a pivot is zero or not finite. A loop compiles in a fraction
    of the time ``np.linalg.solve`` takes."""
    n = r.shape[0]
    M = A.copy()
    for i in range(n):
        x[i] = r[i]
    for c in range(n):
        p = c
        for i in range(c + 1, n):
            if abs(M[i, c]) > abs(M[p, c]):
                p = i
        if M[p, c] == 0.0 or not np.isfinite(M[p, c]):
            return False
        if p != c:
            for j in range(c, n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            x[c], x[p] = x[p], x[c]
        for i in range(c + 1, n):
            f = M[i, c] / M[c, c]
            for j in range(c + 1, n):
                M[i, j] -= f * M[c, j]
            x[i] -= f * x[c]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for j in range(i + 1, n):
            acc -= M[i, j] * x[j]
        x[i] = acc / M[i, i]
    return True
