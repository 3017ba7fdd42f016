"""Bundle adjustment: keyframe poses and map points refined together (pure maths).

Residuals: each observation's reprojection (pixels) and, where the LiDAR measured it, its
depth (metres) along the camera's axis; each relative-pose prior's SE(3) error (the
tracker's own measurements between keyframes: its dense depth alignment fixes the
rotation/translation trade that sparse points leave loose, and, from the smoother, where the
IMU puts scale and gravity). All robust (Huber on the whitened error). Levenberg-Marquardt
on the Schur complement: the poses' normal equations after eliminating the points, which are
independent 3x3 blocks; the priors only add to the pose blocks.

Poses are ``T_world_from_cam`` perturbed on the right, ``T exp(delta)``, tangent
``(omega, v)``; a prior ``(i, j, T_ij, information)`` measures ``T_i^-1 T_j``.

Why our own and not GTSAM's ``GenericProjectionFactor``: a window of ~10 keyframes and ~2000
observations costs ~5 ms a Gauss-Newton step in vectorised numpy; the same graph in GTSAM's
Python wrapper is ~4000 factor objects built per keyframe (and GTSAM holds the GIL), and the
depth residual would need a custom factor (a Python callback per observation per step).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from iloco.geometry import adjoint, invert_pose, se3_exp, se3_log
from iloco.odometry.bundle_kernels import normal_equations_kernel, schur_kernel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class PosePrior:
    """A measured ``T_i^-1 T_j`` between the poses ``i`` and ``j`` (indices into the
    problem's poses) with its 6x6 ``information`` (inverse covariance, ``(omega, v)``)."""

    i: int
    j: int
    T_ij: FloatArray
    information: FloatArray


@dataclass
class BundleResult:
    """What :func:`bundle_adjust` found."""

    poses: FloatArray  # (K, 4, 4) T_world_from_cam
    points: FloatArray  # (L, 3) world
    #: Per observation: normalised pixel error (pixel error / sigma) and depth error / sigma.
    chi_px: FloatArray
    chi_depth: FloatArray
    initial_cost: float
    final_cost: float
    iterations: int
    #: (K, 6, 6) each pose's marginal covariance given the fixed ones (zeros for those),
    #: on its right tangent; filled when asked (``covariances=True``).
    covariances: FloatArray = field(default_factory=lambda: np.zeros((0, 6, 6)))
    #: Per prior: its whitened error (sqrt chi-square) after the refinement.
    chi_prior: FloatArray = field(default_factory=lambda: np.zeros(0))


def _huber_weight(e: FloatArray, k: float) -> FloatArray:
    with np.errstate(divide="ignore"):
        return np.where(e <= k, 1.0, k / np.maximum(e, 1e-12))


def _huber_cost(e: FloatArray, k: float) -> float:
    return float(np.sum(np.where(e <= k, 0.5 * e * e, k * (e - 0.5 * k))))


def _t(A: FloatArray) -> FloatArray:
    """Each matrix of a stack transposed."""
    return np.swapaxes(A, -1, -2)


def _mv(A: FloatArray, x: FloatArray) -> FloatArray:
    """Each matrix of a stack times its vector (batched ``A @ x``)."""
    return np.matmul(A, x[..., None])[..., 0]


def _sum_by(index: IntArray, values: FloatArray, n: int) -> FloatArray:
    """Rows of ``values`` (M, C) summed per ``index`` into (n, C) (bincount: fast)."""
    values = np.asarray(values, float)
    values = values.reshape(len(index), int(np.prod(values.shape[1:], dtype=np.int64)))
    c = values.shape[1]
    flat = (np.asarray(index, np.int64)[:, None] * c + np.arange(c)).ravel()
    out = np.bincount(flat, weights=values.ravel(), minlength=n * c)
    return out.astype(float, copy=False).reshape(n, c)


def prior_errors(poses: FloatArray, priors: list[PosePrior]) -> FloatArray:
    """(P, 6) each prior's error ``log(T_ij^-1 T_i^-1 T_j)``."""
    out = np.zeros((len(priors), 6))
    for n, p in enumerate(priors):
        out[n] = se3_log(invert_pose(p.T_ij) @ invert_pose(poses[p.i]) @ poses[p.j])
    return out


def bundle_adjust(
    poses: FloatArray,
    fixed: NDArray[np.bool_],
    points: FloatArray,
    obs_kf: IntArray,
    obs_pt: IntArray,
    uv: FloatArray,
    depth: FloatArray,
    sigma_px: FloatArray,
    sigma_depth: FloatArray,
    intrinsics: FloatArray,
    huber: float = 2.0,
    iterations: int = 6,
    priors: list[PosePrior] | None = None,
    prior_huber: float = 3.0,
    covariances: bool = False,
) -> BundleResult:
    """Refine poses and points on reprojection, depth and relative-pose error (robust, LM).

    ``poses`` (K, 4, 4) world-from-camera, ``fixed`` (K,) which of them stay put;
    ``points`` (L, 3) in the world; one row per observation: its keyframe ``obs_kf``, point
    ``obs_pt``, pixel ``uv`` (O, 2), measured depth (NaN: none) and their sigmas;
    ``intrinsics`` (K, 4) ``fx, fy, cx, cy`` per keyframe; ``priors`` between poses (at
    least one end free to matter). Pure: inputs are not changed.
    """
    poses = np.array(poses, dtype=float)
    points = np.array(points, dtype=float).reshape(-1, 3)
    priors = [p for p in (priors or []) if not (fixed[p.i] and fixed[p.j])]
    obs_kf = np.asarray(obs_kf, np.int64)
    obs_pt = np.asarray(obs_pt, np.int64)
    n_kf, n_pt, n_obs = len(poses), len(points), len(obs_kf)
    depth = np.asarray(depth, float)
    has_d = np.isfinite(depth)
    d_obs = np.where(has_d, depth, 0.0)
    w_px0 = 1.0 / np.asarray(sigma_px, float) ** 2
    w_d0 = np.where(has_d, 1.0 / np.asarray(sigma_depth, float) ** 2, 0.0)
    fx, fy, cx, cy = (np.asarray(intrinsics, float).reshape(n_kf, 4)[obs_kf, i] for i in range(4))

    free_index = np.full(n_kf, -1, np.int64)
    free = ~np.asarray(fixed, bool)
    free_index[free] = np.arange(int(free.sum()))
    n_free = int(free.sum())
    f_obs = free_index[obs_kf]
    fo = np.flatnonzero(f_obs >= 0)
    # Pairs of observations of one point, both from free keyframes: the Schur complement's
    # off-diagonal blocks (the structure is fixed across iterations).
    order = fo[np.argsort(obs_pt[fo], kind="stable")]
    pts_sorted = obs_pt[order]
    counts = np.bincount(pts_sorted, minlength=n_pt)
    by_point = np.ascontiguousarray(order)
    point_start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    prior_info = [np.asarray(p.information, float) for p in priors]

    def residuals(T: FloatArray, X: FloatArray):
        """Whitened errors: per observation pixels and depth, per prior its SE(3) error and
        its norm."""
        R = T[:, :3, :3][obs_kf]
        Pc = _mv(_t(R), X[obs_pt] - T[:, :3, 3][obs_kf])
        z = Pc[:, 2]
        zi = 1.0 / np.where(np.abs(z) > 1e-9, z, 1e-9)
        r_uv = np.stack([fx * Pc[:, 0] * zi + cx, fy * Pc[:, 1] * zi + cy], 1) - uv
        r_d = np.where(has_d, z - d_obs, 0.0)
        e_px = np.sqrt(np.sum(r_uv**2, 1) * w_px0)
        e_d = np.abs(r_d) * np.sqrt(w_d0)
        e_px = np.where(z <= 1e-6, 1e3, e_px)
        r_pr = prior_errors(T, priors)
        e_pr = np.sqrt(np.maximum([r @ I @ r for r, I in zip(r_pr, prior_info, strict=True)], 0.0))
        return e_px, e_d, r_pr, np.asarray(e_pr, float).reshape(-1)

    def cost(res) -> float:
        e_px, e_d, _, e_pr = res
        px, d, pr = _huber_cost(e_px, huber), _huber_cost(e_d, huber), 0.0
        if len(e_pr):
            pr = _huber_cost(e_pr, prior_huber)
        return px + d + pr

    K_arr = np.ascontiguousarray(np.asarray(intrinsics, float).reshape(n_kf, 4))
    uv_c = np.ascontiguousarray(uv, dtype=float).reshape(n_obs, 2)
    f_obs_c = np.ascontiguousarray(f_obs)

    def linearise(T: FloatArray, X: FloatArray, res):
        e_px, e_d, r_pr, e_pr = res
        w_px = w_px0 * _huber_weight(e_px, huber)
        w_d = w_d0 * _huber_weight(e_d, huber)
        R, t = np.ascontiguousarray(T[:, :3, :3]), np.ascontiguousarray(T[:, :3, 3])
        Hpp, bp, diag, bc, Hcp = normal_equations_kernel(
            R, t, np.ascontiguousarray(X), obs_kf, obs_pt, uv_c, d_obs, has_d, w_px, w_d, K_arr,
            f_obs_c,
        )  # fmt: skip
        Hcc = np.zeros((n_free, n_free, 6, 6))
        Hcc[np.arange(n_free), np.arange(n_free)] = diag[:n_free] if len(diag) else 0.0
        if len(bc) < n_free:  # free poses with no observation
            bc = np.concatenate([bc, np.zeros((n_free - len(bc), 6))])
        # Priors: r(delta) ~ r + delta_j - Ad(T_ij^-1) delta_i.
        for p, info, rp, ep in zip(priors, prior_info, r_pr, e_pr, strict=True):
            wI = info * float(_huber_weight(np.array([ep]), prior_huber)[0])
            Js = ((p.i, -adjoint(invert_pose(p.T_ij))), (p.j, np.eye(6)))
            for a, Ja in Js:
                fa = free_index[a]
                if fa < 0:
                    continue
                bc[fa] += Ja.T @ wI @ rp
                for b, Jb in Js:
                    fb = free_index[b]
                    if fb >= 0:
                        Hcc[fa, fb] += Ja.T @ wI @ Jb
        return Hpp, bp, Hcc, bc, Hcp

    def solve(lin, lam: float):
        Hpp, bp, Hcc, bc, Hcp = lin
        eye3 = np.eye(3)
        Hinv = np.linalg.inv(Hpp + lam * (Hpp * eye3) + 1e-9 * eye3)
        S = Hcc.copy()
        idx = np.arange(n_free)
        S[idx, idx] += lam * (S[idx, idx] * np.eye(6))
        bS = bc.copy()
        if n_free and n_obs:
            S_obs, b_obs = schur_kernel(
                Hinv, bp, Hcp, obs_pt, f_obs_c, by_point, point_start, n_free
            )
            S -= S_obs
            bS -= b_obs
        S = S.transpose(0, 2, 1, 3).reshape(6 * n_free, 6 * n_free)
        delta_c = (
            np.linalg.solve(S, -bS.reshape(-1)).reshape(n_free, 6) if n_free else np.zeros((0, 6))
        )
        rhs = bp.copy()
        if n_free and n_obs:
            rhs += _sum_by(obs_pt[fo], _mv(_t(Hcp[fo]), delta_c[f_obs[fo]]), n_pt)
        delta_p = -_mv(Hinv, rhs)
        return delta_c, delta_p, S

    res = residuals(poses, points)
    lin = None  # the last linearisation: the covariance is read from it
    current = initial = cost(res)
    lam = 1e-3
    done = 0
    for _ in range(iterations):
        done += 1
        lin = linearise(poses, points, res)
        step_small = stuck = False
        while True:
            try:
                delta_c, delta_p, _ = solve(lin, lam)
            except np.linalg.LinAlgError:
                stuck = True
                break
            T_new = poses.copy()
            for k in np.flatnonzero(free):
                T_new[k] = poses[k] @ se3_exp(delta_c[free_index[k]])
            X_new = points + delta_p
            out = residuals(T_new, X_new)
            new_cost = cost(out)
            if new_cost < current:
                poses, points, res = T_new, X_new, out
                step_small = current - new_cost < 1e-6 * current
                current = new_cost
                lam = max(lam / 3.0, 1e-7)
                break
            lam *= 8.0
            if lam > 1e4:  # no step lowers the cost: at the minimum (or stuck)
                stuck = True
                break
        if step_small or stuck:
            break
    result = _result(poses, points, res, initial, current, done)
    if covariances:
        cov = np.zeros((n_kf, 6, 6))
        try:
            # The last step's linearisation (one step before the end, where the cost had
            # nearly stopped falling), undamped: no further linearisation for it.
            S = solve(lin if lin is not None else linearise(poses, points, res), 0.0)[2]
            Sinv = np.linalg.inv(S)
            for k in np.flatnonzero(free):
                f = free_index[k]
                cov[k] = Sinv[6 * f : 6 * f + 6, 6 * f : 6 * f + 6]
        except np.linalg.LinAlgError:
            cov[:] = np.nan
        result.covariances = cov
    return result


def _result(poses, points, res, initial, final, iterations) -> BundleResult:
    e_px, e_d, _, e_pr = res
    return BundleResult(
        poses, points, e_px, e_d, float(initial), float(final), iterations, chi_prior=e_pr
    )


__all__ = ["BundleResult", "PosePrior", "bundle_adjust", "prior_errors"]
