"""The bundle adjustment's per-observation loops, compiled (numba): its normal equations.

In numpy each observation's 3x6 and 3x3 Jacobian blocks and each pair of observations of one
point went through batched small-matrix products: ~100 ms a window of 12 keyframes and 5000
observations, most of it array traffic. Here each observation's blocks are made and summed
into the points' and the poses' blocks in one pass, and the reduced (Schur) system is
summed point by point. The maths is :mod:`iloco.odometry.bundle`'s; a test holds the two to
each other.
"""

from __future__ import annotations

import numpy as np

from iloco.odometry.normals import jit_cached


@jit_cached
def _add_atwb(A, B, w, out):
    """``out += A^T diag(w) B`` (A: 3 x n, B: 3 x m, out: n x m)."""
    for i in range(A.shape[1]):
        for j in range(B.shape[1]):
            s = 0.0
            for m in range(3):
                s += A[m, i] * w[m] * B[m, j]
            out[i, j] += s


@jit_cached
def _add_atwr(A, w, r, out):
    """``out += A^T diag(w) r``."""
    for i in range(A.shape[1]):
        s = 0.0
        for m in range(3):
            s += A[m, i] * w[m] * r[m]
        out[i] += s


@jit_cached
def normal_equations_kernel(R, t, X, obs_kf, obs_pt, uv, d_obs, has_d, w_px, w_d, K, f_obs):
    """``(Hpp, bp, Hcc_diag, bc, Hcp)``: points' 3x3 blocks and gradients, free poses' 6x6
    diagonal blocks and gradients, and each observation's pose-point block (zero for the
    fixed poses'). ``R``/``t`` (K, 3, 3)/(K, 3) world-from-camera; ``w_px``/``w_d`` the
    robust weights (inverse variances); ``K`` (K, 4) ``fx, fy, cx, cy``; ``f_obs`` each
    observation's free pose (-1: fixed)."""
    n_obs = obs_kf.shape[0]
    n_pt = X.shape[0]
    n_free = 0
    for o in range(n_obs):
        n_free = max(n_free, f_obs[o] + 1)
    Hpp = np.zeros((n_pt, 3, 3))
    bp = np.zeros((n_pt, 3))
    Hcc = np.zeros((n_free, 6, 6))
    bc = np.zeros((n_free, 6))
    Hcp = np.zeros((n_obs, 6, 3))
    Jc = np.zeros((3, 6))
    Jp = np.zeros((3, 3))
    r = np.zeros(3)
    w = np.zeros(3)
    for o in range(n_obs):
        k = obs_kf[o]
        p = obs_pt[o]
        dx = X[p, 0] - t[k, 0]
        dy = X[p, 1] - t[k, 1]
        dz = X[p, 2] - t[k, 2]
        x = R[k, 0, 0] * dx + R[k, 1, 0] * dy + R[k, 2, 0] * dz
        y = R[k, 0, 1] * dx + R[k, 1, 1] * dy + R[k, 2, 1] * dz
        z = R[k, 0, 2] * dx + R[k, 1, 2] * dy + R[k, 2, 2] * dz
        zi = 1.0 / z if abs(z) > 1e-9 else 1e9
        fx, fy = K[k, 0], K[k, 1]
        r[0] = fx * x * zi + K[k, 2] - uv[o, 0]
        r[1] = fy * y * zi + K[k, 3] - uv[o, 1]
        r[2] = z - d_obs[o] if has_d[o] else 0.0
        w[0] = w_px[o]
        w[1] = w_px[o]
        w[2] = w_d[o] if has_d[o] else 0.0
        # d(u, v, z)/dPc
        a00, a02 = fx * zi, -fx * x * zi * zi
        a11, a12 = fy * zi, -fy * y * zi * zi
        # dPc/d(omega, v) = [skew(Pc), -I]; dPc/dX = R^T.
        # row 0: a00 * dPc_x + a02 * dPc_z
        # skew(Pc) rows: [0, -z, y], [z, 0, -x], [-y, x, 0]
        Jc[0, 0] = a02 * (-y)
        Jc[0, 1] = a00 * (-z) + a02 * x
        Jc[0, 2] = a00 * y
        Jc[0, 3] = -a00
        Jc[0, 4] = 0.0
        Jc[0, 5] = -a02
        Jc[1, 0] = a11 * z + a12 * (-y)
        Jc[1, 1] = a12 * x
        Jc[1, 2] = a11 * (-x)
        Jc[1, 3] = 0.0
        Jc[1, 4] = -a11
        Jc[1, 5] = -a12
        Jc[2, 0] = -y
        Jc[2, 1] = x
        Jc[2, 2] = 0.0
        Jc[2, 3] = 0.0
        Jc[2, 4] = 0.0
        Jc[2, 5] = -1.0
        for c in range(3):  # dPc/dX = R^T: row i of R^T is column i of R
            Jp[0, c] = a00 * R[k, c, 0] + a02 * R[k, c, 2]
            Jp[1, c] = a11 * R[k, c, 1] + a12 * R[k, c, 2]
            Jp[2, c] = R[k, c, 2]
        _add_atwb(Jp, Jp, w, Hpp[p])
        _add_atwr(Jp, w, r, bp[p])
        f = f_obs[o]
        if f < 0:
            continue
        _add_atwb(Jc, Jc, w, Hcc[f])
        _add_atwr(Jc, w, r, bc[f])
        _add_atwb(Jc, Jp, w, Hcp[o])
    return Hpp, bp, Hcc, bc, Hcp


@jit_cached
def schur_kernel(Hinv, bp, Hcp, obs_pt, f_obs, by_point, point_start, n_free):
    """The points eliminated: ``(S_obs, b_obs)`` to subtract from the poses' system,
    ``S_obs`` (n_free, n_free, 6, 6) and ``b_obs`` (n_free, 6). ``by_point``: the free
    poses' observations grouped by point, ``point_start`` (n_pt + 1) where each starts."""
    S = np.zeros((n_free, n_free, 6, 6))
    b = np.zeros((n_free, 6))
    Y = np.zeros((6, 3))
    n_pt = point_start.shape[0] - 1
    for p in range(n_pt):
        s0, s1 = point_start[p], point_start[p + 1]
        if s1 == s0:
            continue
        for ia in range(s0, s1):
            oa = by_point[ia]
            fa = f_obs[oa]
            for i in range(6):
                for j in range(3):
                    s = 0.0
                    for m in range(3):
                        s += Hcp[oa, i, m] * Hinv[p, m, j]
                    Y[i, j] = s
                for j in range(3):
                    b[fa, i] += Y[i, j] * bp[p, j]
            for ib in range(s0, s1):
                ob = by_point[ib]
                fb = f_obs[ob]
                for i in range(6):
                    for j in range(6):
                        s = 0.0
                        for m in range(3):
                            s += Y[i, m] * Hcp[ob, j, m]
                        S[fa, fb, i, j] += s
    return S, b
