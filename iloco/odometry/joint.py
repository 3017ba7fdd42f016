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
    ``weights`` (N,), when given, replace the Huber weights (e.g. 0/1 inlier masks)."""
    r_px, r_d, front, P = visual_residuals(T_ref_from_cur, terms)
    e_px = np.where(front, np.hypot(r_px[:, 0], r_px[:, 1]), np.inf)
    e_d = np.abs(r_d)
    has_d = np.isfinite(terms.depths) & front
    if weights is None:
        w_px = _huber_weights(e_px, huber) * front
        w_d = _huber_weights(e_d, huber) * has_d
    else:
        w_px = weights * front
        w_d = weights * has_d
    Ps = np.where(front[:, None], P, [0.0, 0.0, 1.0])
    Ju, Jv, Jd = visual_jacobians(Ps, terms.K)
    s = terms.sigma_px[:, None]
    J = np.concatenate([Ju / s, Jv / s, Jd / terms.depth_sigma[:, None]])
    w = np.concatenate([w_px, w_px, w_d])
    r = np.concatenate([np.where(front, r_px[:, 0], 0.0), np.where(front, r_px[:, 1], 0.0), r_d])
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r, e_px, np.where(has_d, e_d, np.inf)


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
    S = np.diag([1.0 / scale_m] * 3 + [1.0] * 3)
    Hs = S @ H @ S
    lam, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    good = lam > max(float(lam.max()), 1e-300) * 1e-10
    if not good.any():
        return np.zeros(6)
    Vg = V[:, good]
    step = -S @ (Vg @ ((Vg.T @ (S @ b)) / lam[good]))
    return step if np.all(np.isfinite(step)) else np.zeros(6)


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
