"""One robust Gauss-Newton over visual matches and depth planes together.

A frame that sees a few textured patches on a plain wall gives vision little to work with
(a few clustered points leave rotation and translation along the wall entangled), and the
wall's depth constrains only three directions (its normal, and the tilts). Choosing one of
the two throws the other's information away; solving for the pose with both sets of
residuals lets each fix what the other cannot see:

* **reprojection** residuals of matched map points (3D in the reference frame) against their
  pixels in this camera, and optionally their depth, whitened by per-point sigmas and
  Huber-weighted;
* **point-to-plane** residuals of depth ICP (projective association, re-made at every
  iteration), given as a callable returning their normal equations at a pose, weighted as
  ICP weights them alone (:mod:`iloco.odometry.icp`);
* optionally a **prior** on the pose (the constant-velocity prediction), which decides the
  directions that neither sees.

The unknown is ``T_ref_from_cur`` with the right perturbation ``T <- T Exp(delta)``,
``delta = (omega, v)`` in the current camera's frame: the tangent ICP and GTSAM's ``Pose3``
use, so the covariance goes to the back end as it is.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import invert_pose, project_to_so3, se3_exp, se3_log
from iloco.odometry.normals import jit_cached

FloatArray = NDArray[np.float64]

#: Normal equations of depth residuals at a pose ``T_ref_from_cur``:
#: ``(H 6x6, b 6, pairs, information scale)`` — the step from them alone is
#: ``-(scale H)^-1 (scale b)``; ``scale`` is 1/variance of one residual.
DepthTerms = Callable[[FloatArray], "tuple[FloatArray, FloatArray, int, float]"]


@dataclass(frozen=True)
class VisualTerms:
    """Matched map points: ``points`` (N, 3) in the reference frame, ``pixels`` (N, 2) their
    observations in the current camera (intrinsics ``K``, 3x3), ``depths`` (N,) measured in
    the current camera (NaN where none), and the sigmas that whiten each residual."""

    points: FloatArray
    pixels: FloatArray
    K: FloatArray
    sigma_px: FloatArray
    depths: FloatArray
    depth_sigma: FloatArray

    @staticmethod
    def make(
        points: ArrayLike,
        pixels: ArrayLike,
        K: ArrayLike,
        sigma_px: ArrayLike | float = 1.0,
        depths: ArrayLike | None = None,
        depth_sigma: ArrayLike | float = 0.02,
    ) -> VisualTerms:
        """Arrays checked and broadcast to one value per point."""
        X = np.asarray(points, dtype=float).reshape(-1, 3)
        n = len(X)
        x = np.asarray(pixels, dtype=float).reshape(n, 2)
        d = np.full(n, np.nan) if depths is None else np.asarray(depths, float).reshape(n)
        return VisualTerms(
            X,
            x,
            np.asarray(K, dtype=float).reshape(3, 3),
            np.broadcast_to(np.asarray(sigma_px, dtype=float), (n,)).copy(),
            d,
            np.broadcast_to(np.asarray(depth_sigma, dtype=float), (n,)).copy(),
        )

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True, eq=False)
class JointResult:
    """``T_ref_from_cur`` and the covariance of the data alone (right tangent, 6x6, prior not
    included: the back end fuses its own); ``degenerate`` when some direction is still
    uncertain beyond ``degenerate_sigma`` with both kinds of data; ``inliers`` the visual
    matches whose whitened pixel error is under ``inlier_chi``; ``pairs`` the depth pairs."""

    T_ref_from_cur: FloatArray
    covariance: FloatArray
    inliers: NDArray[np.bool_]
    pairs: int
    degenerate: bool
    iterations: int
    info: dict = field(default_factory=dict)


def visual_residuals(
    T_ref_from_cur: FloatArray, terms: VisualTerms
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], FloatArray]:
    """Whitened residuals at a pose: pixel (N, 2), depth (N,; 0 where unmeasured), which
    points lie in front of the camera, and the points in the current frame (N, 3)."""
    T_cur_from_ref = invert_pose(T_ref_from_cur)
    P = terms.points @ T_cur_from_ref[:3, :3].T + T_cur_from_ref[:3, 3]
    front = P[:, 2] > 1e-6
    z = np.where(front, P[:, 2], 1.0)
    K = terms.K
    u = K[0, 0] * P[:, 0] / z + K[0, 2]
    v = K[1, 1] * P[:, 1] / z + K[1, 2]
    r_px = np.stack([u - terms.pixels[:, 0], v - terms.pixels[:, 1]], 1) / terms.sigma_px[:, None]
    has_d = np.isfinite(terms.depths)
    r_d = np.where(has_d, (P[:, 2] - np.nan_to_num(terms.depths)) / terms.depth_sigma, 0.0)
    return r_px, r_d, front, P


def visual_jacobians(P: FloatArray, K: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Jacobians (N, 6) of u, v and depth of points ``P`` (current frame) with respect to the
    right perturbation of ``T_ref_from_cur``: ``P' = Exp(-delta) P``, so
    ``dP'/d(omega, v) = [[P]x, -I]``."""
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    iz = 1.0 / z
    fx, fy = K[0, 0], K[1, 1]
    n = len(P)
    dP = np.zeros((n, 3, 6))
    # P x omega = [P]x omega, the skew matrix of P.
    dP[:, 0, 1], dP[:, 0, 2] = -z, y
    dP[:, 1, 0], dP[:, 1, 2] = z, -x
    dP[:, 2, 0], dP[:, 2, 1] = -y, x
    dP[:, 0, 3] = dP[:, 1, 4] = dP[:, 2, 5] = -1.0
    du = np.stack([fx * iz, np.zeros(n), -fx * x * iz * iz], 1)
    dv = np.stack([np.zeros(n), fy * iz, -fy * y * iz * iz], 1)
    Ju = np.einsum("nk,nkj->nj", du, dP)
    Jv = np.einsum("nk,nkj->nj", dv, dP)
    return Ju, Jv, dP[:, 2, :]


def visual_normal_equations(
    T_ref_from_cur: FloatArray,
    terms: VisualTerms,
    huber: float,
    weights: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(H, b)`` of the Huber-weighted whitened visual residuals at a pose (step
    ``-H^-1 b``), and the whitened pixel and depth error magnitudes (inf behind the camera).
    ``weights`` (N,), when given, replace the Huber weights (e.g. 0/1 inlier masks).

    One compiled pass (the residuals of :func:`visual_residuals`, the Jacobians of
    :func:`visual_jacobians`): a joint solve calls it at every iteration of every level, and
    as ~25 small array operations it cost more than the depth terms beside it.
    """
    T_cur_from_ref = invert_pose(T_ref_from_cur)
    use = weights is not None
    w = np.ascontiguousarray(weights if use else np.zeros(0), dtype=np.float64)
    return _visual_normal_kernel(
        np.ascontiguousarray(T_cur_from_ref, dtype=np.float64),
        terms.points,
        terms.pixels,
        terms.K,
        terms.sigma_px,
        terms.depths,
        terms.depth_sigma,
        float(huber),
        w,
        use,
    )


@jit_cached
def _visual_normal_kernel(T, X, pix, K, sigma_px, depths, depth_sigma, huber, weights, use):
    n = X.shape[0]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    H = np.zeros((6, 6))
    b = np.zeros(6)
    e_px = np.empty(n)
    e_d = np.empty(n)
    J = np.empty((3, 6))
    r = np.empty(3)
    wr = np.empty(3)
    for i in range(n):
        px = T[0, 0] * X[i, 0] + T[0, 1] * X[i, 1] + T[0, 2] * X[i, 2] + T[0, 3]
        py = T[1, 0] * X[i, 0] + T[1, 1] * X[i, 1] + T[1, 2] * X[i, 2] + T[1, 3]
        pz = T[2, 0] * X[i, 0] + T[2, 1] * X[i, 1] + T[2, 2] * X[i, 2] + T[2, 3]
        front = pz > 1e-6
        has_d = np.isfinite(depths[i])
        s = sigma_px[i]
        if front:
            ru = (fx * px / pz + cx - pix[i, 0]) / s
            rv = (fy * py / pz + cy - pix[i, 1]) / s
            e = np.hypot(ru, rv)
        else:
            ru = 0.0
            rv = 0.0
            e = np.inf
        rd = (pz - depths[i]) / depth_sigma[i] if has_d else 0.0
        ed = abs(rd)
        has_d = has_d and front
        e_px[i] = e
        e_d[i] = ed if has_d else np.inf
        if use:
            w_px = weights[i] if front else 0.0
            w_d = weights[i] if has_d else 0.0
        else:
            w_px = (1.0 if e <= huber else huber / max(e, 1e-12)) if front else 0.0
            w_d = (1.0 if ed <= huber else huber / max(ed, 1e-12)) if has_d else 0.0
        if w_px == 0.0 and w_d == 0.0:
            continue
        if front:
            x, y, z = px, py, pz
        else:
            x, y, z = 0.0, 0.0, 1.0
        iz = 1.0 / z
        # d(P)/d(omega, v) = [[P]x, -I]; u, v by the chain rule through the projection.
        a_u, c_u = fx * iz / s, -fx * x * iz * iz / s
        a_v, c_v = fy * iz / s, -fy * y * iz * iz / s
        # rows of dP: 0 = (0, -z, y, -1, 0, 0), 1 = (z, 0, -x, 0, -1, 0), 2 = (-y, x, 0, 0, 0, -1)
        J[0, 0], J[0, 1], J[0, 2] = -c_u * y, -a_u * z + c_u * x, a_u * y
        J[0, 3], J[0, 4], J[0, 5] = -a_u, 0.0, -c_u
        J[1, 0], J[1, 1], J[1, 2] = a_v * z - c_v * y, c_v * x, -a_v * x
        J[1, 3], J[1, 4], J[1, 5] = 0.0, -a_v, -c_v
        ds = depth_sigma[i]
        J[2, 0], J[2, 1], J[2, 2] = -y / ds, x / ds, 0.0
        J[2, 3], J[2, 4], J[2, 5] = 0.0, 0.0, -1.0 / ds
        r[0], r[1], r[2] = ru, rv, rd
        wr[0], wr[1], wr[2] = w_px, w_px, w_d
        for k in range(3):
            if wr[k] == 0.0:
                continue
            for p in range(6):
                jp = wr[k] * J[k, p]
                b[p] += jp * r[k]
                for q in range(6):
                    H[p, q] += jp * J[k, q]
    return H, b, e_px, e_d


def _huber_weights(e: FloatArray, k: float) -> FloatArray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(e <= k, 1.0, k / np.maximum(e, 1e-12))


def joint_refine(
    T_init: ArrayLike,
    visual: VisualTerms | None,
    depth_stages: Sequence[tuple[DepthTerms, int]] = (),
    prior: tuple[FloatArray, FloatArray] | None = None,
    huber: float = 2.0,
    inlier_chi: float = 3.0,
    scale_m: float = 1.0,
    degenerate_sigma: float = 0.05,
    max_sigma: float = 1.0,
    visual_iterations: int = 6,
    converged: float = 1e-6,
) -> JointResult:
    """The pose ``T_ref_from_cur`` that best explains the visual matches and the depth.

    ``depth_stages``: ``(terms, iterations)`` run in turn (e.g. coarse to fine pyramid
    levels; the last one gives the covariance); with none, ``visual_iterations`` steps on
    the matches alone. ``prior``: ``(T_prior, information)`` on the right tangent at
    ``T_prior``. ``scale_m`` makes rotation and translation comparable (a rotation's sigma is
    judged in metres at that distance) when deciding what is ``degenerate``; variances are
    capped at ``max_sigma``^2 (m, and m at ``scale_m``) where nothing constrains a direction.
    """
    T = _rigid(np.asarray(T_init, dtype=float))
    stages: list[tuple[DepthTerms | None, int]] = list(depth_stages) or [(None, visual_iterations)]
    iterations = 0
    H_d = np.zeros((6, 6))
    s_d = 0.0
    pairs = 0
    for terms, n_iter in stages:
        for _ in range(n_iter):
            H = np.zeros((6, 6))
            b = np.zeros(6)
            if visual is not None and len(visual):
                Hv, bv, _, _ = visual_normal_equations(T, visual, huber)
                H += Hv
                b += bv
            if terms is not None:
                H_d, b_d, pairs, s_d = terms(T)
                H += s_d * H_d
                b += s_d * b_d
            if prior is not None:
                T_prior, L = prior
                e = se3_log(invert_pose(T_prior) @ T)
                H += L
                b += L @ e
            step = _solve(H, b, scale_m)
            T = _rigid(T @ se3_exp(step))
            iterations += 1
            if np.all(np.abs(step) < converged):
                break
    # Covariance of the data at the solution, from inlier visual terms and the last depth
    # stage's pairs (the depth step is one iteration old: it has converged by then).
    H = np.zeros((6, 6))
    inliers = np.zeros(0, bool)
    if visual is not None and len(visual):
        _, _, e_px, _ = visual_normal_equations(T, visual, huber)
        inliers = e_px < inlier_chi
        Hv, _, _, _ = visual_normal_equations(T, visual, huber, inliers.astype(float))
        H += Hv
    if pairs:
        H += s_d * H_d
    covariance, worst = _capped_covariance(H, scale_m, max_sigma)
    info = {"worst_sigma": worst, "depth_scale": s_d}
    return JointResult(
        T, covariance, inliers, int(pairs), bool(worst > degenerate_sigma), iterations, info
    )


def _solve(H: FloatArray, b: FloatArray, scale_m: float) -> FloatArray:
    """``-H^-1 b`` in unit-free coordinates; a direction nothing constrains gets no step."""
    # S H S with S = diag(s), as products with the diagonal: the numbers S @ H @ S gives
    # (each element is one product, the rest adds zeros) in fewer small array operations.
    s = _unit_scale(scale_m)
    Hs = s[:, None] * H * s
    lam, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    good = lam > max(float(lam.max()), 1e-300) * 1e-10
    if not good.any():
        return np.zeros(6)
    Vg = V[:, good]  # a copy even when all are good: its layout decides BLAS's summation order
    step = -s * (Vg @ ((Vg.T @ (s * b)) / lam[good]))
    return step if np.isfinite(step).all() else np.zeros(6)


def _unit_scale(scale_m: float) -> FloatArray:
    """The diagonal of the scaling that makes (omega, v) unit-free: rotation times metres."""
    s = np.ones(6)
    s[:3] = 1.0 / scale_m
    return s


def _capped_covariance(H: FloatArray, scale_m: float, max_sigma: float) -> tuple[FloatArray, float]:
    """``H^-1`` with every variance capped at ``max_sigma``^2 (unit-free), and the largest
    unit-free standard deviation before the cap."""
    S = np.diag([1.0 / scale_m] * 3 + [1.0] * 3)
    Hs = S @ H @ S
    lam, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    var = np.where(lam > 1e-300, 1.0 / np.maximum(lam, 1e-300), np.inf)
    worst = float(np.sqrt(var.max()))
    var = np.minimum(var, max_sigma**2)
    cov = S @ ((V * var) @ V.T) @ S
    return 0.5 * (cov + cov.T), worst


def _rigid(T: FloatArray) -> FloatArray:
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = project_to_so3(out[:3, :3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def icp_depth_stages(ref, cur, config=None, weight: float = 1.0) -> list[tuple[DepthTerms, int]]:
    """Depth ICP's point-to-plane terms of two prepared pyramids (:func:`icp.prepare`), one
    stage per level, coarse to fine, with ICP's gates, kernel and weights: the information
    of a pair is ``1 / (covariance_inflation * sigma^2)``, sigma^2 the weighted mean squared
    residual (as in :func:`icp.icp_align_pyramids`), times ``weight``."""
    from iloco.odometry import icp

    cfg = config or icp.IcpConfig()
    kernel, cos_n = icp.association_settings(cfg)
    levels = min(len(ref.levels), len(cur.levels), cfg.levels)
    stages: list[tuple[DepthTerms, int]] = []
    for li in range(levels - 1, -1, -1):
        rl, cl = ref.levels[li], cur.levels[li]
        k = rl.intrinsics
        stride, max_d, robust_k = icp.level_settings(cfg, li)

        def terms(T, rl=rl, cl=cl, k=k, stride=stride, max_d=max_d, robust_k=robust_k):
            H, b, n, sum_w, sum_wr2, _ = icp._accumulate(
                T, cl.V, cl.N, cl.W, stride, rl.V, rl.N, rl.W,
                k.fx, k.fy, k.cx, k.cy, max_d, cos_n, kernel, robust_k,
            )  # fmt: skip
            if n < 12:
                return np.zeros((6, 6)), np.zeros(6), 0, 0.0
            variance = cfg.covariance_inflation * max(sum_wr2 / max(sum_w, 1e-12), 1e-8)
            return H, b, int(n), weight / variance

        stages.append((terms, cfg.iterations[levels - 1 - li]))
    return stages


def plane_depth_terms(
    points_cur: ArrayLike, normals_ref: ArrayLike, offsets_ref: ArrayLike, sigma: float = 0.005
) -> DepthTerms:
    """Point-to-plane terms for known planes (tests, and checks of the solver): current-frame
    points ``points_cur`` (N, 3), each on the plane ``n . q = d`` of the reference frame
    (``normals_ref`` (N, 3) unit, ``offsets_ref`` (N,)), with residual sigma ``sigma``."""
    P = np.asarray(points_cur, dtype=float).reshape(-1, 3)
    Nr = np.asarray(normals_ref, dtype=float).reshape(-1, 3)
    d = np.asarray(offsets_ref, dtype=float).reshape(-1)

    def terms(T: FloatArray):
        R, t = T[:3, :3], T[:3, 3]
        r = np.einsum("ij,ij->i", Nr, P @ R.T + t) - d
        m = Nr @ R  # reference normals in the current frame
        J = np.concatenate([np.cross(P, m), m], axis=1)
        return J.T @ J, J.T @ r, len(P), 1.0 / sigma**2

    return terms
