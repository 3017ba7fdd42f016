"""Pose from correspondences: the pure functions the RGB-D front end is built from.

Everything here is stateless and works on plain arrays, so that each solver can be tested on
small synthetic cases:

* :func:`kabsch` — the least-squares rigid transform between two point sets (SVD).
* :func:`ransac_rigid` — Kabsch inside RANSAC, for 3D-3D matches with outliers.
* :func:`pnp_ransac` — OpenCV's PnP-RANSAC on 3D-2D matches, as ``T_cam_from_points``.
* :func:`fuse_poses` — several measurements of one pose as their information-weighted mean.
* :func:`refine_pose` — Gauss-Newton on reprojection (and optionally depth) residuals with a
  Huber loss; it also returns the pose covariance from the Jacobian.

The per-frame loops (RANSAC's hypotheses, Gauss-Newton's iterations) run in compiled code:
in numpy, each call on a 3x3 or 6x6 matrix cost more than its arithmetic.

Perturbations: :func:`refine_pose` updates ``T_cam_from_ref <- exp(delta) T_cam_from_ref``
(left, ``delta = (omega, v)``). Then ``T_ref_from_cam <- T_ref_from_cam exp(-delta)``: the
covariance of ``delta`` is the covariance of ``T_ref_from_cam`` under GTSAM's right
perturbation, which is what a between factor from the reference to the camera needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import invert_pose, se3_exp, se3_log, so3_log
from iloco.odometry.lie_kernels import compose_kernel, se3_exp_kernel, solve_small_kernel
from iloco.odometry.normals import jit_cached

FloatArray = NDArray[np.float64]


def kabsch(src: ArrayLike, dst: ArrayLike, weights: ArrayLike | None = None) -> FloatArray:
    """``T_dst_from_src`` minimising ``sum w |R src + t - dst|^2`` (needs 3 non-collinear points).

    The determinant fix keeps the result a rotation even for noisy, nearly planar sets.
    """
    P = np.asarray(src, dtype=float)
    Q = np.asarray(dst, dtype=float)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3 or len(P) < 3:
        raise ValueError(f"need two (N>=3, 3) point sets, got {P.shape} and {Q.shape}")
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    p0 = w @ P
    q0 = w @ Q
    H = (P - p0).T @ ((Q - q0) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    V = Vt.T
    # det(V U^T) is +-1: its sign from the written-out determinant, and the fix as a column
    # scale (the same numbers as multiplying by diag(1, 1, d)).
    M = V @ U.T
    det = (
        M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
        - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
        + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0])
    )
    if det < 0:
        V = V * np.array([1.0, 1.0, -1.0])
        R = V @ U.T
    else:
        R = M
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = q0 - R @ p0
    return T


@jit_cached
def _horn_rotation(S, R):
    """The rotation ``R`` (3x3, written into) maximising ``trace(R^T S^T)`` for the cross-
    covariance ``S = sum p q^T`` of centred points: Horn's unit quaternion, the eigenvector of
    the largest eigenvalue of a symmetric 4x4 matrix, found by cyclic Jacobi rotations (a
    small loop: no LAPACK call to compile). The same rotation as :func:`kabsch`'s SVD with its
    determinant fix, to rounding."""
    N = np.empty((4, 4))
    N[0, 0] = S[0, 0] + S[1, 1] + S[2, 2]
    N[1, 1] = S[0, 0] - S[1, 1] - S[2, 2]
    N[2, 2] = -S[0, 0] + S[1, 1] - S[2, 2]
    N[3, 3] = -S[0, 0] - S[1, 1] + S[2, 2]
    N[0, 1] = N[1, 0] = S[1, 2] - S[2, 1]
    N[0, 2] = N[2, 0] = S[2, 0] - S[0, 2]
    N[0, 3] = N[3, 0] = S[0, 1] - S[1, 0]
    N[1, 2] = N[2, 1] = S[0, 1] + S[1, 0]
    N[1, 3] = N[3, 1] = S[2, 0] + S[0, 2]
    N[2, 3] = N[3, 2] = S[1, 2] + S[2, 1]
    V = np.eye(4)
    scale = 0.0
    for i in range(4):
        for j in range(4):
            scale += N[i, j] * N[i, j]
    for _ in range(30):
        off = 0.0
        for i in range(4):
            for j in range(i + 1, 4):
                off += N[i, j] * N[i, j]
        if off <= 1e-30 * scale or off == 0.0:
            break
        for p in range(4):
            for q in range(p + 1, 4):
                apq = N[p, q]
                if apq == 0.0:
                    continue
                tau = (N[q, q] - N[p, p]) / (2.0 * apq)
                sg = 1.0 if tau >= 0.0 else -1.0
                t = sg / (abs(tau) + np.sqrt(1.0 + tau * tau))
                c = 1.0 / np.sqrt(1.0 + t * t)
                s = t * c
                for k in range(4):  # columns p, q
                    akp, akq = N[k, p], N[k, q]
                    N[k, p] = c * akp - s * akq
                    N[k, q] = s * akp + c * akq
                for k in range(4):  # rows p, q
                    apk, aqk = N[p, k], N[q, k]
                    N[p, k] = c * apk - s * aqk
                    N[q, k] = s * apk + c * aqk
                for k in range(4):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    best = 0
    for i in range(1, 4):
        if N[i, i] > N[best, best]:
            best = i
    w, x, y, z = V[0, best], V[1, best], V[2, best], V[3, best]
    nq = w * w + x * x + y * y + z * z
    w, x, y, z = w / np.sqrt(nq), x / np.sqrt(nq), y / np.sqrt(nq), z / np.sqrt(nq)
    R[0, 0] = w * w + x * x - y * y - z * z
    R[1, 1] = w * w - x * x + y * y - z * z
    R[2, 2] = w * w - x * x - y * y + z * z
    R[0, 1] = 2.0 * (x * y - w * z)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 1] = 2.0 * (y * z + w * x)


@jit_cached
def _score_hypotheses(P, Q, thr2, idx, inl, counts):
    """For each 3-point sample ``idx[k]``: its least-squares rigid fit (:func:`_horn_rotation`)
    and which of all matches it explains within ``thr2`` (``inl[k]``, ``counts[k]``)."""
    S = np.empty((3, 3))
    R = np.empty((3, 3))
    for k in range(idx.shape[0]):
        i0, i1, i2 = idx[k, 0], idx[k, 1], idx[k, 2]
        p0 = np.empty(3)
        q0 = np.empty(3)
        for a in range(3):
            p0[a] = (P[i0, a] + P[i1, a] + P[i2, a]) / 3.0
            q0[a] = (Q[i0, a] + Q[i1, a] + Q[i2, a]) / 3.0
        for a in range(3):
            for b in range(3):
                S[a, b] = (
                    (P[i0, a] - p0[a]) * (Q[i0, b] - q0[b])
                    + (P[i1, a] - p0[a]) * (Q[i1, b] - q0[b])
                    + (P[i2, a] - p0[a]) * (Q[i2, b] - q0[b])
                )
        _horn_rotation(S, R)
        t0 = q0[0] - (R[0, 0] * p0[0] + R[0, 1] * p0[1] + R[0, 2] * p0[2])
        t1 = q0[1] - (R[1, 0] * p0[0] + R[1, 1] * p0[1] + R[1, 2] * p0[2])
        t2 = q0[2] - (R[2, 0] * p0[0] + R[2, 1] * p0[1] + R[2, 2] * p0[2])
        c = 0
        for i in range(P.shape[0]):
            rx = R[0, 0] * P[i, 0] + R[0, 1] * P[i, 1] + R[0, 2] * P[i, 2] + t0 - Q[i, 0]
            ry = R[1, 0] * P[i, 0] + R[1, 1] * P[i, 1] + R[1, 2] * P[i, 2] + t1 - Q[i, 1]
            rz = R[2, 0] * P[i, 0] + R[2, 1] * P[i, 1] + R[2, 2] * P[i, 2] + t2 - Q[i, 2]
            ok = rx * rx + ry * ry + rz * rz < thr2[i]
            inl[k, i] = ok
            c += ok
        counts[k] = c


@dataclass(frozen=True)
class RansacResult:
    """A robust fit: the transform, which inputs agree with it, and how hard it was."""

    T: FloatArray
    inliers: NDArray[np.bool_]
    iterations: int
    #: :func:`pnp_ransac`: every input's reprojection error (px) at ``T``, which its inliers
    #: were judged by (so that a caller scoring hypotheses need not project them again).
    errors: FloatArray | None = None

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def ransac_rigid(
    src: ArrayLike,
    dst: ArrayLike,
    threshold: float | ArrayLike = 0.05,
    max_iterations: int = 200,
    confidence: float = 0.999,
    rng: np.random.Generator | None = None,
) -> RansacResult | None:
    """``T_dst_from_src`` of 3D-3D matches with outliers (RANSAC on 3-point Kabsch).

    ``threshold`` (m) may be one value or one per match (e.g. growing with depth, as depth
    noise does). Hypotheses are drawn in batches and fitted and scored in compiled code
    (:func:`_score_hypotheses`); the winner is refitted on its inliers (:func:`kabsch`).
    None when fewer than 3 matches or no hypothesis gets 3 inliers.
    """
    P = np.ascontiguousarray(src, dtype=float)
    Q = np.ascontiguousarray(dst, dtype=float)
    n = len(P)
    if n < 3:
        return None
    rng = np.random.default_rng(0) if rng is None else rng
    thr2 = np.ascontiguousarray(np.broadcast_to(np.asarray(threshold, dtype=float) ** 2, (n,)))
    best_inl = np.zeros(n, dtype=bool)
    best_count = 0
    done = 0
    needed = max_iterations
    # A small first batch: with mostly good matches (tracking), a dozen hypotheses already
    # reach ``confidence``; larger batches follow when they do not.
    batch = 16
    while done < min(needed, max_iterations):
        m = min(batch, max_iterations - done)
        batch = 64
        # Three distinct indices per hypothesis.
        idx = (
            np.argsort(rng.random((m, n)), axis=1)[:, :3] if n < 64 else rng.integers(0, n, (m, 3))
        )
        ok = (idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])
        idx = idx[ok]
        done += m
        if len(idx) == 0:
            continue
        inl = np.empty((len(idx), n), dtype=np.bool_)
        counts = np.empty(len(idx), dtype=np.int64)
        _score_hypotheses(P, Q, thr2, np.ascontiguousarray(idx, dtype=np.int64), inl, counts)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count = int(counts[k])
            best_inl = inl[k]
            ratio = best_count / n
            # Hypotheses needed for `confidence` of one all-inlier sample.
            p_good = max(ratio**3, 1e-12)
            needed = int(np.ceil(np.log(1 - confidence) / np.log(1 - p_good))) if p_good < 1 else 1
    if best_count < 3:
        return None
    # Refit on the inliers, then take the inliers of the refit (twice: it settles quickly).
    T = kabsch(P[best_inl], Q[best_inl])
    for _ in range(2):
        res = P @ T[:3, :3].T + T[:3, 3] - Q
        inl = np.sum(res * res, axis=1) < thr2
        if inl.sum() < 3 or np.array_equal(inl, best_inl):
            break  # (the same inliers would give the same refit again)
        best_inl = inl
        T = kabsch(P[best_inl], Q[best_inl])
    return RansacResult(T, best_inl, done)


def pnp_ransac(
    points: ArrayLike,
    pixels: ArrayLike,
    K: ArrayLike,
    threshold_px: float = 3.0,
    max_iterations: int = 100,
    confidence: float = 0.999,
    T_guess: ArrayLike | None = None,
) -> RansacResult | None:
    """``T_cam_from_points`` of 3D points and their pixels (OpenCV's solvePnPRansac, AP3P).

    Pixels must be undistorted (pinhole ``K``). ``T_guess`` is not used by the minimal solver;
    it only breaks ties: when OpenCV fails, None is returned and the caller keeps its
    prediction. The inlier mask is recomputed here with ``threshold_px`` so that it means
    the same as in the rest of the front end.
    """
    import cv2

    X = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    x = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 2))
    if len(X) < 6:
        return None
    Km = np.asarray(K, dtype=np.float64)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X,
            x,
            Km,
            None,
            iterationsCount=int(max_iterations),
            reprojectionError=float(threshold_px),
            confidence=float(confidence),
            flags=cv2.SOLVEPNP_AP3P,
        )
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < 4:
        return None
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = tvec.ravel()
    err = reprojection_errors(T, X, x, Km)
    mask = err < threshold_px
    del T_guess  # documented: a hint only; AP3P has no use for it
    return RansacResult(T, mask, int(max_iterations), err)


def reprojection_errors(
    T_cam_from_points: ArrayLike, points: ArrayLike, pixels: ArrayLike, K: ArrayLike
) -> FloatArray:
    """Pixel distance between each point's projection and its pixel (inf behind the camera)."""
    T = np.asarray(T_cam_from_points, dtype=float)
    Km = np.asarray(K, dtype=float)
    Pc = np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]
    z = Pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = Km[0, 0] * Pc[:, 0] / z + Km[0, 2]
        v = Km[1, 1] * Pc[:, 1] / z + Km[1, 2]
    x = np.asarray(pixels, dtype=float)
    err = np.hypot(u - x[:, 0], v - x[:, 1])
    err[~(z > 1e-6)] = np.inf
    return np.where(np.isfinite(err), err, np.inf)


@dataclass(frozen=True)
class Refinement:
    """The result of :func:`refine_pose`.

    ``covariance`` is 6x6 in ``(omega, v)`` for the left perturbation of ``T_cam_from_ref``
    (equivalently GTSAM's right perturbation of ``T_ref_from_cam``), scaled by the a
    posteriori variance factor when the residuals are larger than their stated sigmas.
    """

    T_cam_from_ref: FloatArray
    covariance: FloatArray
    inliers: NDArray[np.bool_]
    iterations: int
    initial_rms_px: float
    final_rms_px: float
    info: dict = field(default_factory=dict)


def _jacobians(Pc: FloatArray, fx: float, fy: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Jacobians w.r.t. a left perturbation ``(omega, v)``: of u (N, 6), v (N, 6), depth (N, 6).

    Written out by hand: for ``p' = exp(delta) p``, ``dp'/d(omega, v) = [-[p']x, I]``.
    """
    x, y, z = Pc[:, 0], Pc[:, 1], Pc[:, 2]
    iz = 1.0 / z
    xz, yz = x * iz, y * iz
    n = len(Pc)
    Ju = np.empty((n, 6))
    Jv = np.empty((n, 6))
    Ju[:, 0] = -fx * xz * yz
    Ju[:, 1] = fx * (1.0 + xz * xz)
    Ju[:, 2] = -fx * yz
    Ju[:, 3] = fx * iz
    Ju[:, 4] = 0.0
    Ju[:, 5] = -fx * xz * iz
    Jv[:, 0] = -fy * (1.0 + yz * yz)
    Jv[:, 1] = fy * xz * yz
    Jv[:, 2] = fy * xz
    Jv[:, 3] = 0.0
    Jv[:, 4] = fy * iz
    Jv[:, 5] = -fy * yz * iz
    Jd = np.zeros((n, 6))
    Jd[:, 0] = y
    Jd[:, 1] = -x
    Jd[:, 5] = 1.0
    return Ju, Jv, Jd


def _rms_px(e_px: FloatArray, psig: FloatArray, front: NDArray[np.bool_]) -> float:
    """RMS pixel error (unwhitened) of the points in front of the camera."""
    if not front.any():
        return float("inf")
    return float(np.sqrt(np.mean((e_px * psig)[front] ** 2)))


@jit_cached
def _refine_terms(
    R, t, X, x, d0, has_d, psig, dsig, fx, fy, cx, cy, huber, mode, chi, e_px, r_d, front, H, g
):
    """One pass over the points for :func:`refine_pose`: whitened pixel errors ``e_px``,
    depth residuals ``r_d``, ``front``; the normal equations ``H``, ``g`` (Jacobians as in
    :func:`_jacobians`) with Huber weights (mode 0) or 0/1 inlier weights within ``chi``
    (mode 1); returns the robust cost (a point behind the camera costs as an error of 1e3)."""
    H[:] = 0.0
    g[:] = 0.0
    cost = 0.0
    ju = np.empty(6)
    jv = np.empty(6)
    for i in range(X.shape[0]):
        px = R[0, 0] * X[i, 0] + R[0, 1] * X[i, 1] + R[0, 2] * X[i, 2] + t[0]
        py = R[1, 0] * X[i, 0] + R[1, 1] * X[i, 1] + R[1, 2] * X[i, 2] + t[1]
        pz = R[2, 0] * X[i, 0] + R[2, 1] * X[i, 1] + R[2, 2] * X[i, 2] + t[2]
        ok = pz > 1e-6
        front[i] = ok
        z = pz if ok else 1.0
        ru = (fx * px / z + cx - x[i, 0]) / psig[i]
        rv = (fy * py / z + cy - x[i, 1]) / psig[i]
        e = np.sqrt(ru * ru + rv * rv)
        e_px[i] = e
        rd = (pz - d0[i]) / dsig[i] if has_d[i] else 0.0
        r_d[i] = rd
        ep = e if ok else 1e3
        cost += 0.5 * ep * ep if ep <= huber else huber * (ep - 0.5 * huber)
        ad = abs(rd)
        if has_d[i] and ok:
            cost += 0.5 * ad * ad if ad <= huber else huber * (ad - 0.5 * huber)
        if not ok:
            continue
        if mode == 0:
            w = 1.0 if e <= huber else huber / max(e, 1e-12)
            wd = (1.0 if ad <= huber else huber / max(ad, 1e-12)) if has_d[i] else 0.0
        else:
            w = 1.0 if e < chi else 0.0
            wd = 1.0 if (w > 0.0 and has_d[i] and ad < chi) else 0.0
        iz = 1.0 / pz
        xz = px * iz
        yz = py * iz
        s = 1.0 / psig[i]
        ju[0] = -fx * xz * yz * s
        ju[1] = fx * (1.0 + xz * xz) * s
        ju[2] = -fx * yz * s
        ju[3] = fx * iz * s
        ju[4] = 0.0
        ju[5] = -fx * xz * iz * s
        jv[0] = -fy * (1.0 + yz * yz) * s
        jv[1] = fy * xz * yz * s
        jv[2] = fy * xz * s
        jv[3] = 0.0
        jv[4] = fy * iz * s
        jv[5] = -fy * yz * iz * s
        for a in range(6):
            g[a] += w * (ju[a] * ru + jv[a] * rv)
            for b in range(a, 6):
                H[a, b] += w * (ju[a] * ju[b] + jv[a] * jv[b])
        if wd > 0.0:
            sd = 1.0 / dsig[i]
            jd0 = py * sd
            jd1 = -px * sd
            jd5 = sd
            g[0] += wd * jd0 * rd
            g[1] += wd * jd1 * rd
            g[5] += wd * jd5 * rd
            H[0, 0] += wd * jd0 * jd0
            H[0, 1] += wd * jd0 * jd1
            H[0, 5] += wd * jd0 * jd5
            H[1, 1] += wd * jd1 * jd1
            H[1, 5] += wd * jd1 * jd5
            H[5, 5] += wd * jd5 * jd5
    for a in range(6):
        for b in range(a):
            H[a, b] = H[b, a]
    return cost


@jit_cached
def _solve_damped(H, lam, g, step):
    """``step = -(H + lam diag(diag(H) + 1e-9))^-1 g`` (6x6); False in the singular case."""
    A = H.copy()
    for i in range(6):
        A[i, i] = H[i, i] + lam * (H[i, i] + 1e-9)
    return solve_small_kernel(A, -g, step)


@jit_cached
def _refine_loop(
    T, X, x, d0, has_d, psig, dsig, fx, fy, cx, cy, huber, max_iterations, e_px, r_d, front, H, g
):
    """:func:`refine_pose`'s damped Gauss-Newton loop in compiled code (one Python call per
    refinement, not several numpy calls per iteration). Left in ``e_px``/``front``: the
    start's residuals, in ``H``/``g`` the normal equations at the solution; returns the pose
    and the iterations run. (One call site of :func:`_refine_terms`: each would be compiled
    in again.)"""
    n = X.shape[0]
    e_try = np.empty(n)
    r_try = np.empty(n)
    f_try = np.empty(n, np.bool_)
    H_try = np.empty((6, 6))
    g_try = np.empty(6)
    R = np.empty((3, 3))
    t = np.empty(3)
    step = np.zeros(6)
    T_try = T
    current = np.inf
    iterations = 0
    lam = 1e-6
    for it in range(max_iterations + 1):
        for a in range(3):
            for b in range(3):
                R[a, b] = T_try[a, b]
            t[a] = T_try[a, 3]
        start = it == 0
        new = _refine_terms(
            R, t, X, x, d0, has_d, psig, dsig, fx, fy, cx, cy, huber, 0, 0.0,
            e_px if start else e_try, r_d if start else r_try, front if start else f_try,
            H_try, g_try,
        )  # fmt: skip
        if start or new <= current:
            T, current = T_try, new
            for a in range(6):
                g[a] = g_try[a]
                for b in range(6):
                    H[a, b] = H_try[a, b]
            lam = max(lam / 10.0, 1e-9) if not start else lam
            big = 0.0
            for a in range(6):
                big = max(big, abs(step[a]))
            if not start and big < 1e-7:
                break
        else:
            lam *= 10.0
            if lam > 1e4:
                break
        if it == max_iterations:
            break
        iterations = it + 1
        # Levenberg-style damping keeps a step from a poor start from overshooting.
        if not _solve_damped(H, lam, g, step):
            break
        T_try = compose_kernel(se3_exp_kernel(step), T)
    return T, iterations


def refine_pose(
    T_cam_from_ref: ArrayLike,
    points: ArrayLike,
    pixels: ArrayLike,
    K: ArrayLike,
    depths: ArrayLike | None = None,
    sigma_px: ArrayLike | float = 1.0,
    depth_sigma: ArrayLike | float = 0.02,
    huber: float = 1.345,
    max_iterations: int = 10,
    inlier_chi: float = 3.0,
) -> Refinement:
    """Gauss-Newton on robust (Huber) reprojection residuals, plus depth ones where measured.

    ``points`` are 3D in the reference frame, ``pixels`` their observations in this camera;
    ``depths`` (NaN where unknown) are this camera's measured depths, which pin the scale of
    small translations that pixels alone resolve poorly. Residuals are whitened by
    ``sigma_px`` and ``depth_sigma`` (one value, or one per point: e.g. growing with the
    pyramid level a keypoint was found at); ``huber`` is the Huber threshold in sigmas, so that
    outliers left by RANSAC pull with constant, not growing, force. Inliers: points whose
    whitened pixel error is under ``inlier_chi``.
    """
    T = np.array(T_cam_from_ref, dtype=float)
    X = np.asarray(points, dtype=float).reshape(-1, 3)
    x = np.asarray(pixels, dtype=float).reshape(-1, 2)
    Km = np.asarray(K, dtype=float)
    fx, fy, cx, cy = Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]
    n = len(X)
    if n < 3:
        raise ValueError(f"refinement needs at least 3 points, got {n}")
    d = np.full(n, np.nan) if depths is None else np.asarray(depths, dtype=float).reshape(-1)
    has_d = np.isfinite(d)
    d0 = np.where(has_d, d, 0.0)
    dsig = np.broadcast_to(np.asarray(depth_sigma, dtype=float), (n,))
    psig = np.broadcast_to(np.asarray(sigma_px, dtype=float), (n,))

    x0 = np.ascontiguousarray(x)
    X0 = np.ascontiguousarray(X)
    psig_c = np.ascontiguousarray(psig, dtype=float)
    dsig_c = np.ascontiguousarray(dsig, dtype=float)
    e_px = np.empty(n)
    r_d = np.empty(n)
    front = np.empty(n, np.bool_)
    H = np.empty((6, 6))
    g = np.empty(6)

    def evaluate(Tc: FloatArray, mode: int, chi: float) -> float:
        """Residuals of ``Tc`` into e_px/r_d/front, the cost, and H/g: with Huber weights
        (mode 0) or with weight 1 on the inliers within ``chi`` (mode 1)."""
        return _refine_terms(
            np.ascontiguousarray(Tc[:3, :3]), np.ascontiguousarray(Tc[:3, 3]), X0, x0, d0,
            has_d, psig_c, dsig_c, fx, fy, cx, cy, huber, mode, chi, e_px, r_d, front, H, g,
        )  # fmt: skip

    T, iterations = _refine_loop(
        T, X0, x0, d0, has_d, psig_c, dsig_c, fx, fy, cx, cy, huber, int(max_iterations),
        e_px, r_d, front, H, g,
    )  # fmt: skip
    initial_rms = _rms_px(e_px, psig_c, front)
    # Covariance at the solution from the inliers' Jacobian (the Gauss-Newton Hessian).
    evaluate(T, 1, inlier_chi)
    inliers = front & (e_px < inlier_chi)
    depth_in = inliers & has_d & (np.abs(r_d) < inlier_chi)
    m = 2 * int(inliers.sum()) + int(depth_in.sum())
    chi2 = float(np.sum(e_px[inliers] ** 2) + np.sum(r_d[depth_in] ** 2))
    factor = max(chi2 / max(m - 6, 1), 1.0)
    covariance = pose_covariance(H, factor)
    final_rms = _rms_px(e_px, psig_c, front)
    return Refinement(
        T,
        covariance,
        inliers,
        iterations,
        initial_rms,
        final_rms,
        {"variance_factor": factor, "depth_residuals": int(depth_in.sum())},
    )


def pose_covariance(information: ArrayLike, variance_factor: float = 1.0) -> FloatArray:
    """Covariance (6x6, symmetric PSD) from a Gauss-Newton information matrix ``J^T W J``.

    A rank-deficient information matrix (e.g. all points in a line) gets a pseudo-inverse with
    a large variance in the unobservable directions, never a negative or infinite one.
    """
    H = np.asarray(information, dtype=float)
    H = 0.5 * (H + H.T)
    vals, vecs = np.linalg.eigh(H)
    floor = max(float(vals.max()), 1.0) * 1e-12
    inv = np.where(vals > floor, 1.0 / np.maximum(vals, floor), 1e6)
    cov = (vecs * inv) @ vecs.T * float(variance_factor)
    return 0.5 * (cov + cov.T)


def pose_chi2(
    T_a: ArrayLike, covariance_a: ArrayLike, T_b: ArrayLike, covariance_b: ArrayLike
) -> float:
    """Chi-square (6 dof) of the difference of two estimates of one pose, each with a 6x6
    right-perturbation covariance ``(omega, v)``: large when they disagree by more than
    their covariances allow. A direction one of them cannot see (huge variance there)
    does not count. Inf when the summed covariance is singular."""
    d = se3_log(invert_pose(T_b) @ np.asarray(T_a, dtype=float))
    S = np.asarray(covariance_a, dtype=float) + np.asarray(covariance_b, dtype=float)
    try:
        return float(d @ np.linalg.solve(S, d))
    except np.linalg.LinAlgError:
        return float("inf")


def relative_motion(T_a: ArrayLike, T_b: ArrayLike) -> tuple[float, float]:
    """Translation (m) and rotation angle (rad) of ``T_a^-1 T_b``: how far apart two poses are."""
    D = invert_pose(T_a) @ np.asarray(T_b, dtype=float)
    return float(np.linalg.norm(D[:3, 3])), float(np.linalg.norm(so3_log(D[:3, :3])))


def fuse_poses(
    T_first: FloatArray,
    candidates: list[tuple[FloatArray, FloatArray]],
    gate_chi2: float = 22.5,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """One pose from several measurements of it: the information-weighted mean in the tangent
    space at ``T_first`` (the first candidate's pose).

    ``candidates``: ``(T_world_from_cam, covariance 6x6 on the right tangent)``, the first one
    the reference the others are gated against: one that differs from it by more than
    ``gate_chi2`` (chi-square, 6 dof, in their summed covariance) is left out. Measuring a new
    keyframe against several earlier keyframes and fusing the results means its pose no
    longer carries the previous keyframe's error alone. Returns the pose and which
    candidates were used.
    """
    T0 = np.asarray(T_first, float)
    deltas = [se3_log(invert_pose(T0) @ np.asarray(T, float)) for T, _ in candidates]
    covs = [np.asarray(C, float) for _, C in candidates]
    used = np.zeros(len(candidates), bool)
    H = np.zeros((6, 6))
    b = np.zeros(6)
    for j, (d, C) in enumerate(zip(deltas, covs, strict=True)):
        if not np.isfinite(C).all() or not np.isfinite(d).all():
            continue
        if j > 0 and used[0]:
            e = d - deltas[0]
            try:
                chi2 = float(e @ np.linalg.solve(C + covs[0], e))
            except np.linalg.LinAlgError:
                continue
            if not chi2 <= gate_chi2:
                continue
        try:
            info = np.linalg.inv(C)
        except np.linalg.LinAlgError:
            continue
        H += info
        b += info @ d
        used[j] = True
    if not used.any():
        return T0.copy(), used
    try:
        delta = np.linalg.solve(H, b)
    except np.linalg.LinAlgError:
        return T0.copy(), np.zeros(len(candidates), bool)
    return T0 @ se3_exp(delta), used


__all__ = [
    "RansacResult",
    "Refinement",
    "fuse_poses",
    "kabsch",
    "pnp_ransac",
    "pose_chi2",
    "pose_covariance",
    "ransac_rigid",
    "refine_pose",
    "relative_motion",
    "reprojection_errors",
]
