"""Keyframes placed from more than the previous keyframe: pose fusion and local bundle adjustment.

Tracking places each new keyframe from one frame matched against the previous keyframe
alone, so every keyframe adds that one step's error to the chain: a random walk (on the
simulated room loop ~3-5 mm per keyframe step, nearly all of it lateral translation traded
for rotation, which sparse feature depth barely tells apart).

:func:`fuse_poses` is what the RGB-D VO uses (``RgbdVoConfig.keyframe_anchors``): the new
keyframe is tracked against the keyframes before the previous one as well, and its pose is
the information-weighted mean of all those measurements, so the errors of the keyframes it
hangs from average instead of adding up.

:func:`bundle_adjust` and :class:`LocalMap` refine a sliding window of keyframes and their
landmarks (reprojection error plus each observation's depth, Huber loss; Levenberg-Marquardt
on the Schur complement: the poses' normal equations after eliminating the landmarks, which
are independent 3x3 blocks). Not wired into the VO: replayed on the 60 s room loop's
keyframes it made them worse (keyframe step error 2.8 -> 7.3 mm, drift of the keyframe poses
1.11 -> 1.79 %/m), since the tracked poses it replaces come from a solve with dense depth
(ICP), which fixes the translation/rotation trade that sparse depth leaves loose; with the
tracked relative poses added as priors it may yet help.
Poses are ``T_world_from_cam`` perturbed on the right, ``T exp(delta)``, tangent
``(omega, v)``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.geometry import invert_pose, se3_exp, se3_log
from iloco.odometry.features import MatchConfig, guided_match
from iloco.types import Intrinsics

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class LocalMapConfig:
    """The window's size and the solver's knobs."""

    #: Keyframes kept in the window (the new one included).
    window: int = 6
    #: The oldest keyframes of a window held fixed: they anchor the gauge (position and
    #: heading), the rest of the window moves.
    fixed: int = 1
    #: Guided association: a landmark matches a feature within this window (px) around where
    #: the new keyframe's pose puts it; matches farther than ``max_association_px`` from it,
    #: or whose depth disagrees by more than ``max_depth_ratio``, are dropped.
    gate_px: float = 10.0
    max_association_px: float = 5.0
    max_depth_ratio: float = 0.1
    #: Pixel noise at pyramid level 0 (px) and the pyramid's scale per level.
    sigma_px: float = 1.0
    scale_factor: float = 1.2
    #: Depth noise (m): sigma = a + b * z.
    depth_sigma: tuple[float, float] = (0.005, 0.01)
    #: Huber threshold, in sigmas; observations beyond ``outlier_chi`` after the refinement
    #: are detached from their landmark.
    huber: float = 2.0
    outlier_chi: float = 4.0
    iterations: int = 6
    #: A landmark takes part once this many keyframes of the window see it.
    min_observations: int = 2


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


def _huber_weight(e: FloatArray, k: float) -> FloatArray:
    with np.errstate(divide="ignore"):
        return np.where(e <= k, 1.0, k / np.maximum(e, 1e-12))


def _huber_cost(e: FloatArray, k: float) -> float:
    return float(np.sum(np.where(e <= k, 0.5 * e * e, k * (e - 0.5 * k))))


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
) -> BundleResult:
    """Refine poses and points on reprojection and depth error (robust, Levenberg-Marquardt).

    ``poses`` (K, 4, 4) world-from-camera, ``fixed`` (K,) which of them stay put;
    ``points`` (L, 3) in the world; one row per observation: its keyframe ``obs_kf``, point
    ``obs_pt``, pixel ``uv`` (O, 2), measured depth (NaN: none) and their sigmas;
    ``intrinsics`` (K, 4) ``fx, fy, cx, cy`` per keyframe. Pure: inputs are not changed.
    """
    poses = np.array(poses, dtype=float)
    points = np.array(points, dtype=float)
    obs_kf = np.asarray(obs_kf, np.int64)
    obs_pt = np.asarray(obs_pt, np.int64)
    n_kf, n_pt, n_obs = len(poses), len(points), len(obs_kf)
    has_d = np.isfinite(depth)
    d_obs = np.where(has_d, depth, 0.0)
    w_px0 = 1.0 / np.asarray(sigma_px, float) ** 2
    w_d0 = np.where(has_d, 1.0 / np.asarray(sigma_depth, float) ** 2, 0.0)
    fx, fy, cx, cy = (np.asarray(intrinsics, float)[obs_kf, i] for i in range(4))

    free_index = np.full(n_kf, -1, np.int64)
    free = ~np.asarray(fixed, bool)
    free_index[free] = np.arange(int(free.sum()))
    n_free = int(free.sum())
    f_obs = free_index[obs_kf]
    on_free = f_obs >= 0
    # Pairs of observations of one point, both from free keyframes: the Schur complement's
    # off-diagonal blocks (the structure is fixed across iterations).
    fo = np.flatnonzero(on_free)
    order = fo[np.argsort(obs_pt[fo], kind="stable")]
    pts_sorted = obs_pt[order]
    counts = np.bincount(pts_sorted, minlength=n_pt)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    reps = counts[pts_sorted]
    pair_a = np.repeat(order, reps)
    offs = np.arange(len(pair_a)) - np.repeat(np.cumsum(reps) - reps, reps)
    pair_b = order[starts[np.repeat(pts_sorted, reps)] + offs]

    def residuals(T: FloatArray, X: FloatArray):
        R = T[:, :3, :3][obs_kf]
        Pc = np.einsum("oji,oj->oi", R, X[obs_pt] - T[:, :3, 3][obs_kf])
        z = Pc[:, 2]
        zi = 1.0 / np.where(np.abs(z) > 1e-9, z, 1e-9)
        r_uv = np.stack([fx * Pc[:, 0] * zi + cx, fy * Pc[:, 1] * zi + cy], 1) - uv
        r_d = np.where(has_d, z - d_obs, 0.0)
        e_px = np.sqrt(np.sum(r_uv**2, 1) * w_px0)
        e_d = np.abs(r_d) * np.sqrt(w_d0)
        bad = z <= 1e-6
        e_px = np.where(bad, 1e3, e_px)
        return R, Pc, zi, r_uv, r_d, e_px, e_d

    def cost(e_px, e_d) -> float:
        return _huber_cost(e_px, huber) + _huber_cost(e_d, huber)

    R, Pc, zi, r_uv, r_d, e_px, e_d = residuals(poses, points)
    current = initial = cost(e_px, e_d)
    lam = 1e-3
    done = 0
    eye3 = np.eye(3)
    for _ in range(iterations):
        done += 1
        w_px = w_px0 * _huber_weight(e_px, huber)
        w_d = w_d0 * _huber_weight(e_d, huber)
        W = np.stack([w_px, w_px, w_d], 1)  # (O, 3)
        r = np.concatenate([r_uv, r_d[:, None]], 1)  # (O, 3)
        x, y = Pc[:, 0], Pc[:, 1]
        Jproj = np.zeros((n_obs, 3, 3))
        Jproj[:, 0, 0] = fx * zi
        Jproj[:, 0, 2] = -fx * x * zi * zi
        Jproj[:, 1, 1] = fy * zi
        Jproj[:, 1, 2] = -fy * y * zi * zi
        Jproj[:, 2, 2] = 1.0
        # dPc/d(omega, v) = [skew(Pc), -I] (right perturbation); dPc/dX = R^T.
        dP = np.concatenate([skew_batch(Pc), -np.broadcast_to(eye3, (n_obs, 3, 3))], 2)
        Jc = Jproj @ dP  # (O, 3, 6)
        Jp = Jproj @ np.transpose(R, (0, 2, 1))  # (O, 3, 3)
        WJp = W[:, :, None] * Jp
        Hpp_o = np.einsum("oki,okj->oij", Jp, WJp)
        bp_o = np.einsum("oki,ok->oi", WJp, r)
        Hpp = _sum_by(obs_pt, Hpp_o.reshape(n_obs, 9), n_pt).reshape(n_pt, 3, 3)
        bp = _sum_by(obs_pt, bp_o, n_pt)
        Jc_f, W_f, r_f = Jc[fo], W[fo], r[fo]
        WJc = W_f[:, :, None] * Jc_f
        Hcc = _sum_by(f_obs[fo], np.einsum("oki,okj->oij", Jc_f, WJc).reshape(-1, 36), n_free)
        bc = _sum_by(f_obs[fo], np.einsum("oki,ok->oi", WJc, r_f), n_free)
        Hcp = np.zeros((n_obs, 6, 3))
        Hcp[fo] = np.einsum("oki,okj->oij", WJc, Jp[fo])
        step_small = False
        while True:
            Hpp_d = Hpp + lam * (Hpp * eye3) + 1e-9 * eye3
            Hinv = np.linalg.inv(Hpp_d)
            delta_c = np.zeros((n_free, 6))
            if n_free:
                Y = np.einsum("oij,ojk->oik", Hcp, Hinv[obs_pt])  # (O, 6, 3)
                blocks = np.einsum("pij,pkj->pik", Y[pair_a], Hcp[pair_b]).reshape(-1, 36)
                S = -_sum_by(f_obs[pair_a] * n_free + f_obs[pair_b], blocks, n_free * n_free)
                S = S.reshape(n_free, n_free, 6, 6)
                for k in range(n_free):
                    Hk = Hcc[k].reshape(6, 6)
                    S[k, k] += Hk + lam * np.diag(np.diag(Hk))
                bS = bc - _sum_by(f_obs[fo], np.einsum("oij,oj->oi", Y[fo], bp[obs_pt[fo]]), n_free)
                S = S.transpose(0, 2, 1, 3).reshape(6 * n_free, 6 * n_free)
                try:
                    delta_c = np.linalg.solve(S, -bS.reshape(-1)).reshape(n_free, 6)
                except np.linalg.LinAlgError:
                    return _result(poses, points, e_px, e_d, initial, current, done)
            # Back-substitution: each point's step given the poses'.
            rhs = bp.copy()
            if n_free:
                rhs += _sum_by(
                    obs_pt[fo],
                    np.einsum("oij,oi->oj", Hcp[fo], delta_c[f_obs[fo]]),
                    n_pt,
                )
            delta_p = -np.einsum("lij,lj->li", Hinv, rhs)
            T_new = poses.copy()
            for k in np.flatnonzero(free):
                T_new[k] = poses[k] @ se3_exp(delta_c[free_index[k]])
            X_new = points + delta_p
            out = residuals(T_new, X_new)
            new_cost = cost(out[5], out[6])
            if new_cost < current:
                poses, points = T_new, X_new
                R, Pc, zi, r_uv, r_d, e_px, e_d = out
                step_small = current - new_cost < 1e-6 * current
                current = new_cost
                lam = max(lam / 3.0, 1e-7)
                break
            lam *= 8.0
            if lam > 1e4:
                return _result(poses, points, e_px, e_d, initial, current, done)
        if step_small:
            break
    return _result(poses, points, e_px, e_d, initial, current, done)


def _result(poses, points, e_px, e_d, initial, final, iterations) -> BundleResult:
    return BundleResult(poses, points, e_px, e_d, float(initial), float(final), iterations)


def skew_batch(v: FloatArray) -> FloatArray:
    """Cross-product matrices (N, 3, 3) of vectors (N, 3): ``skew(a) @ b = a x b``."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -v[:, 2], v[:, 1]
    S[:, 1, 0], S[:, 1, 2] = v[:, 2], -v[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -v[:, 1], v[:, 0]
    return S


def _sum_by(index: IntArray, values: FloatArray, n: int) -> FloatArray:
    """Rows of ``values`` (M, C) summed per ``index`` into (n, C) (bincount: fast)."""
    values = np.asarray(values, float).reshape(len(index), -1)
    c = values.shape[1]
    flat = (np.asarray(index, np.int64)[:, None] * c + np.arange(c)).ravel()
    return np.bincount(flat, weights=values.ravel(), minlength=n * c).reshape(n, c)


@dataclass
class _WindowKeyframe:
    T_world_from_cam: FloatArray
    K: FloatArray  # fx, fy, cx, cy
    size: tuple[int, int]  # width, height
    uv: FloatArray  # (N, 2)
    octave: NDArray[np.int32]
    depth: FloatArray  # (N,) NaN where none
    landmark: IntArray  # (N,) landmark of each feature, -1 none


@dataclass
class LocalMapUpdate:
    """What one new keyframe's refinement gave."""

    #: The new keyframe's refined pose.
    T_world_from_cam: FloatArray
    #: Refined camera-frame points of the keyframe's features (N, 3); NaN rows where a
    #: feature has no landmark that several keyframes saw (keep the keyframe's own).
    points_cam: FloatArray
    matched: int
    landmarks: int
    observations: int
    initial_cost: float
    final_cost: float
    iterations: int


class LocalMap:
    """The window of the last keyframes and their landmarks (world points with descriptors).

    :meth:`add_keyframe` associates a new keyframe's features with the window's landmarks,
    makes landmarks of its unmatched features with depth, refines the window, and returns the
    new keyframe's refined pose. Memory stays bounded: landmarks no keyframe of the window
    sees are dropped.
    """

    def __init__(self, config: LocalMapConfig | None = None, match: MatchConfig | None = None):
        self.config = config or LocalMapConfig()
        self.match_config = match or MatchConfig()
        self._window: deque[_WindowKeyframe] = deque()
        self._X = np.zeros((0, 3))
        self._desc = np.zeros((0, 32), np.uint8)

    def __len__(self) -> int:
        return len(self._window)

    @property
    def landmarks(self) -> FloatArray:
        """The window's landmarks (L, 3) in the world frame."""
        return self._X.copy()

    def reset(self) -> None:
        """Forget the window (tracking was lost: the next keyframe's pose is a guess)."""
        self._window.clear()
        self._X = np.zeros((0, 3))
        self._desc = np.zeros((0, 32), np.uint8)

    def add_keyframe(
        self,
        T_world_from_cam: FloatArray,
        K: Intrinsics,
        uv: FloatArray,
        descriptors: NDArray[np.uint8],
        octave: NDArray,
        depth: FloatArray,
    ) -> LocalMapUpdate:
        """Add a keyframe (all its features; ``depth`` NaN where none) and refine the window."""
        cfg = self.config
        T = np.asarray(T_world_from_cam, float).copy()
        uv = np.asarray(uv, float).reshape(-1, 2)
        depth = np.asarray(depth, float).reshape(-1)
        n = len(uv)
        kf = _WindowKeyframe(
            T,
            np.array([K.fx, K.fy, K.cx, K.cy]),
            (K.width, K.height),
            uv,
            np.asarray(octave, np.int32).reshape(-1),
            depth,
            np.full(n, -1, np.int64),
        )
        matched = self._associate(kf, descriptors)
        # Unmatched features with depth start landmarks of their own.
        new = np.flatnonzero((kf.landmark < 0) & np.isfinite(depth))
        if len(new):
            z = depth[new]
            P = np.stack([(uv[new, 0] - K.cx) / K.fx * z, (uv[new, 1] - K.cy) / K.fy * z, z], 1)
            X = P @ T[:3, :3].T + T[:3, 3]
            kf.landmark[new] = len(self._X) + np.arange(len(new))
            self._X = np.concatenate([self._X, X])
            self._desc = np.concatenate([self._desc, np.asarray(descriptors)[new]])
        self._window.append(kf)
        while len(self._window) > cfg.window:
            self._window.popleft()
        self._prune()
        return self._refine(matched)

    # -- association ----------------------------------------------------------------------

    def _associate(self, kf: _WindowKeyframe, descriptors: NDArray[np.uint8]) -> int:
        cfg = self.config
        if len(self._X) == 0 or len(kf.uv) == 0:
            return 0
        T = kf.T_world_from_cam
        Pc = (self._X - T[:3, 3]) @ T[:3, :3]
        fx, fy, cx, cy = kf.K
        z = Pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pred = np.stack([fx * Pc[:, 0] / z + cx, fy * Pc[:, 1] / z + cy], 1)
        w, h = kf.size
        inside = (z > 1e-3) & (pred[:, 0] > -1) & (pred[:, 0] < w) & (pred[:, 1] > -1)
        inside &= pred[:, 1] < h
        pred[~inside] = np.nan
        pairs = guided_match(kf.uv, descriptors, pred, self._desc, cfg.gate_px, self.match_config)
        if len(pairs) == 0:
            return 0
        i, j = pairs[:, 0], pairs[:, 1]
        err = np.linalg.norm(kf.uv[i] - pred[j], axis=1)
        dz = kf.depth[i] - z[j]
        depth_ok = ~np.isfinite(dz) | (np.abs(dz) <= cfg.max_depth_ratio * z[j])
        keep = (err <= cfg.max_association_px) & depth_ok
        i, j = i[keep], j[keep]
        kf.landmark[i] = j
        self._desc[j] = np.asarray(descriptors)[i]  # the latest look of each landmark
        return int(len(i))

    def _prune(self) -> None:
        """Drop landmarks no keyframe of the window sees, renumbering the rest."""
        used = np.zeros(len(self._X), bool)
        for kf in self._window:
            used[kf.landmark[kf.landmark >= 0]] = True
        if used.all():
            return
        remap = np.full(len(self._X), -1, np.int64)
        remap[used] = np.arange(int(used.sum()))
        for kf in self._window:
            ok = kf.landmark >= 0
            kf.landmark[ok] = remap[kf.landmark[ok]]
        self._X = self._X[used]
        self._desc = self._desc[used]

    # -- refinement -----------------------------------------------------------------------

    def _refine(self, matched: int) -> LocalMapUpdate:
        cfg = self.config
        window = list(self._window)
        newest = window[-1]
        nothing = LocalMapUpdate(
            newest.T_world_from_cam.copy(),
            np.full((len(newest.uv), 3), np.nan),
            matched,
            0,
            0,
            0.0,
            0.0,
            0,
        )
        if len(window) < 2:
            return nothing
        seen = np.zeros(len(self._X), np.int64)
        for kf in window:
            seen[kf.landmark[kf.landmark >= 0]] += 1
        active = seen >= cfg.min_observations
        if not active.any():
            return nothing
        remap = np.full(len(self._X), -1, np.int64)
        remap[active] = np.arange(int(active.sum()))
        obs_kf, obs_pt, uv, depth, octave, feat = [], [], [], [], [], []
        for k, kf in enumerate(window):
            f = np.flatnonzero(kf.landmark >= 0)
            f = f[active[kf.landmark[f]]]
            obs_kf.append(np.full(len(f), k))
            obs_pt.append(remap[kf.landmark[f]])
            uv.append(kf.uv[f])
            depth.append(kf.depth[f])
            octave.append(kf.octave[f])
            feat.append(f)
        o_kf, o_pt = np.concatenate(obs_kf), np.concatenate(obs_pt)
        o_depth, o_oct = np.concatenate(depth), np.concatenate(octave)
        a, b = cfg.depth_sigma
        fixed = np.zeros(len(window), bool)
        fixed[: max(1, min(cfg.fixed, len(window) - 1))] = True
        result = bundle_adjust(
            np.array([kf.T_world_from_cam for kf in window]),
            fixed,
            self._X[active],
            o_kf,
            o_pt,
            np.concatenate(uv),
            o_depth,
            cfg.sigma_px * cfg.scale_factor**o_oct,
            a + b * np.nan_to_num(o_depth, nan=1.0),
            np.array([kf.K for kf in window]),
            huber=cfg.huber,
            iterations=cfg.iterations,
        )
        for k, kf in enumerate(window):
            kf.T_world_from_cam = result.poses[k]
        self._X[active] = result.points
        # Observations the refined window disagrees with leave their landmark.
        bad = (result.chi_px > cfg.outlier_chi) | (result.chi_depth > cfg.outlier_chi)
        start = 0
        for k, kf in enumerate(window):
            m = len(feat[k])
            kf.landmark[feat[k][bad[start : start + m]]] = -1
            start += m
        T = newest.T_world_from_cam
        points_cam = np.full((len(newest.uv), 3), np.nan)
        f_new = np.flatnonzero(newest.landmark >= 0)
        f_new = f_new[active[newest.landmark[f_new]]]
        points_cam[f_new] = (self._X[newest.landmark[f_new]] - T[:3, 3]) @ T[:3, :3]
        return LocalMapUpdate(
            T.copy(),
            points_cam,
            matched,
            int(active.sum()),
            len(o_kf),
            result.initial_cost,
            result.final_cost,
            result.iterations,
        )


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
    "BundleResult",
    "LocalMap",
    "LocalMapConfig",
    "LocalMapUpdate",
    "bundle_adjust",
    "fuse_poses",
    "skew_batch",
]
