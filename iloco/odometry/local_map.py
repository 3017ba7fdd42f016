"""Local mapping: the session's landmarks, refined with the keyframes that see them.

Tracking places each keyframe from a few earlier ones (the previous keyframe and its
anchors), so its error adds to theirs; when the phone comes back to a place it saw a minute
ago, nothing ties the new keyframe to the old ones. The local map does, as ORB-SLAM's local
mapping does beside its tracking:

- **Association across the whole map**: every live landmark that the new keyframe's pose
  puts inside its picture is matched to its features (guided, ratio test, a depth check),
  so a keyframe of the second lap observes the landmarks of the first.
- **Duplicates merged**: a landmark that projects onto a feature that matched another
  landmark, with a similar descriptor and a position within a few centimetres, is the same
  point made twice (e.g. once per lap); its observations move to the one that matched.
- **Bundle adjustment** (:func:`~iloco.odometry.bundle.bundle_adjust`) over a window: the
  new keyframe and its most covisible keyframes move, the other keyframes that see their
  landmarks stay fixed; reprojection and depth residuals (Huber) plus the tracker's own
  relative measurements between keyframes as priors (its dense depth alignment holds the
  rotation/translation trade sparse points leave loose: without them, replayed on the 60 s
  room loop, the window made keyframes worse, 2.8 -> 7.3 mm per step).
- **Culling**: a landmark found in fewer than a quarter of the keyframes that should have
  seen it is dropped (ORB-SLAM's rule); a keyframe whose landmarks are nearly all seen by
  enough others leaves the map (it stays in the trajectory: culling is the map's memory and
  the window's cost, not the path).

Pure numpy over arrays the map owns: it pickles, so it can run in a worker process
(:class:`LocalMapTenant`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.geometry import adjoint, invert_pose
from iloco.odometry.bundle import PosePrior, bundle_adjust
from iloco.odometry.features import MatchConfig, guided_match
from iloco.odometry.settings import LocalMapConfig
from iloco.types import Intrinsics

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class _MapKeyframe:
    t: float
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

    t: float
    #: The refined ``T_world_from_cam`` of every keyframe that moved (the new one included),
    #: by stamp.
    poses: dict[float, FloatArray]
    #: The new keyframe measured against the most covisible keyframe that stayed fixed
    #: (or, without one, the oldest of the window): ``(ref_t, T_ref_from_new, covariance)``;
    #: None when the window had nothing to measure it against.
    measurement: tuple[float, FloatArray, FloatArray] | None
    matched: int = 0
    merged: int = 0
    created: int = 0
    culled_points: int = 0
    culled_keyframes: int = 0
    window: int = 0
    fixed: int = 0
    landmarks: int = 0
    observations: int = 0
    initial_cost: float = 0.0
    final_cost: float = 0.0
    iterations: int = 0

    @property
    def T_world_from_cam(self) -> FloatArray:
        """The new keyframe's refined pose."""
        return self.poses[self.t]


class LocalMap:
    """Every keyframe's landmarks in one map, refined a window at a time.

    :meth:`add_keyframe` associates a new keyframe's features with the map's landmarks,
    merges duplicates, makes landmarks of its unmatched features with depth, adjusts the
    window of covisible keyframes, culls, and returns what moved.
    """

    def __init__(self, config: LocalMapConfig | None = None, match: MatchConfig | None = None):
        self.config = config or LocalMapConfig()
        self.match_config = match or MatchConfig()
        self.reset()

    def __len__(self) -> int:
        return len(self._keyframes)

    @property
    def landmarks(self) -> FloatArray:
        """The live landmarks (L, 3) in the world frame."""
        return self._X[self._alive].copy()

    @property
    def num_landmarks(self) -> int:
        return int(self._alive.sum())

    def landmarks_seen_by(self, t: float) -> FloatArray:
        """The landmarks (M, 3, world) the keyframe at ``t`` observes (refined), for a viewer."""
        kf = self._keyframes.get(t)
        if kf is None:
            return np.zeros((0, 3))
        ids = kf.landmark[kf.landmark >= 0]
        return self._X[ids[self._alive[ids]]].copy()

    def reset(self) -> None:
        """Forget the map (tracking was lost for good: the next keyframe's pose is a guess)."""
        self._keyframes: dict[float, _MapKeyframe] = {}
        self._X = np.zeros((0, 3))
        self._desc = np.zeros((0, 32), np.uint8)
        self._alive = np.zeros(0, bool)
        self._n_obs = np.zeros(0, np.int64)
        self._visible = np.zeros(0, np.int64)
        self._found = np.zeros(0, np.int64)
        self._priors: list[tuple[float, float, FloatArray, FloatArray]] = []

    def keyframe_pose(self, t: float) -> FloatArray | None:
        kf = self._keyframes.get(t)
        return None if kf is None else kf.T_world_from_cam.copy()

    # -- a new keyframe -------------------------------------------------------------------

    def add_keyframe(
        self,
        t: float,
        T_world_from_cam: FloatArray,
        K: Intrinsics,
        uv: FloatArray,
        descriptors: NDArray[np.uint8],
        octave: NDArray,
        depth: FloatArray,
        measurements: tuple[tuple[float, FloatArray, FloatArray], ...] = (),
    ) -> LocalMapUpdate:
        """Add the keyframe at stamp ``t`` (all its features; ``depth`` NaN where none) with
        the tracker's ``measurements`` of it ``(ref_t, T_ref_from_cam, covariance)``, and
        refine its window."""
        T = np.asarray(T_world_from_cam, float).copy()
        uv = np.asarray(uv, float).reshape(-1, 2)
        depth = np.asarray(depth, float).reshape(-1)
        descriptors = np.ascontiguousarray(descriptors, dtype=np.uint8).reshape(-1, 32)
        n = len(uv)
        kf = _MapKeyframe(
            float(t),
            T,
            np.array([K.fx, K.fy, K.cx, K.cy]),
            (K.width, K.height),
            uv,
            np.asarray(octave, np.int32).reshape(-1),
            depth,
            np.full(n, -1, np.int64),
        )
        matched, merged = self._associate(kf, descriptors)
        new = np.flatnonzero((kf.landmark < 0) & np.isfinite(depth))
        if len(new):
            P = self._backproject(kf, new)
            ids = self._new_landmarks(P @ T[:3, :3].T + T[:3, 3], descriptors[new])
            kf.landmark[new] = ids
            self._n_obs[ids] = 1
            self._visible[ids] = 1
            self._found[ids] = 1
        self._keyframes[kf.t] = kf
        for ref_t, T_ref, cov in measurements:
            if ref_t in self._keyframes and ref_t != kf.t:
                self._priors.append((float(ref_t), kf.t, np.asarray(T_ref, float), np.asarray(cov)))
        update = self._refine(kf)
        update.matched, update.merged, update.created = matched, merged, len(new)
        update.culled_points = self._cull_points()
        update.culled_keyframes = self._cull_keyframes(kf.t)
        return update

    @staticmethod
    def _backproject(kf: _MapKeyframe, f: IntArray) -> FloatArray:
        fx, fy, cx, cy = kf.K
        z = kf.depth[f]
        return np.stack([(kf.uv[f, 0] - cx) / fx * z, (kf.uv[f, 1] - cy) / fy * z, z], 1)

    def _new_landmarks(self, X: FloatArray, desc: NDArray[np.uint8]) -> IntArray:
        start = len(self._X)
        m = len(X)
        self._X = np.concatenate([self._X, X])
        self._desc = np.concatenate([self._desc, desc])
        self._alive = np.concatenate([self._alive, np.ones(m, bool)])
        for name in ("_n_obs", "_visible", "_found"):
            setattr(self, name, np.concatenate([getattr(self, name), np.zeros(m, np.int64)]))
        return start + np.arange(m)

    # -- association ----------------------------------------------------------------------

    def _project(self, kf: _MapKeyframe) -> tuple[IntArray, FloatArray, FloatArray]:
        """The live landmarks inside ``kf``'s picture: ids, predicted pixels, depths."""
        ids = np.flatnonzero(self._alive)
        T = kf.T_world_from_cam
        Pc = (self._X[ids] - T[:3, 3]) @ T[:3, :3]
        z = Pc[:, 2]
        fx, fy, cx, cy = kf.K
        ok = (z > 0.05) & (z < self.config.max_range)
        ids, Pc, z = ids[ok], Pc[ok], z[ok]
        pred = np.stack([fx * Pc[:, 0] / z + cx, fy * Pc[:, 1] / z + cy], 1)
        w, h = kf.size
        inside = (pred[:, 0] >= 0) & (pred[:, 0] < w) & (pred[:, 1] >= 0) & (pred[:, 1] < h)
        return ids[inside], pred[inside], z[inside]

    def _associate(self, kf: _MapKeyframe, descriptors: NDArray[np.uint8]) -> tuple[int, int]:
        if not self._alive.any() or len(kf.uv) == 0:
            return 0, 0
        ids, pred, z = self._project(kf)
        self._visible[ids] += 1
        i, j = self._match(kf, descriptors, pred, z, ids, self.match_config)
        # A point made twice (once per visit) has two landmarks that look alike, and the
        # ratio test turns both down: the features left are matched once more without it
        # (nearest within the tight window, mutual), and the copy is merged below.
        left = np.setdiff1d(np.arange(len(kf.uv)), i)
        free = np.setdiff1d(np.arange(len(ids)), j)
        if len(left) and len(free):
            loose = MatchConfig(ratio=1.0, max_distance=self.match_config.max_distance)
            i2, j2 = self._match(kf, descriptors, pred, z, ids, loose, left, free)
            i, j = np.concatenate([i, i2]), np.concatenate([j, j2])
        if len(i) == 0:
            return 0, 0
        kf.landmark[i] = ids[j]
        self._n_obs[ids[j]] += 1
        self._found[ids[j]] += 1
        self._desc[ids[j]] = descriptors[i]  # the latest look of each landmark
        merged = self._merge(kf, descriptors, i, ids, pred, j)
        return int(len(i)), merged

    def _match(self, kf, descriptors, pred, z, ids, match, feats=None, lms=None):
        """Guided matches ``(feature, projected landmark)`` within ``gate_px``, kept within
        ``max_association_px`` of the prediction and with agreeing depth; ``feats``/``lms``:
        the subsets to match (indices), all by default."""
        cfg = self.config
        feats = np.arange(len(kf.uv)) if feats is None else feats
        lms = np.arange(len(ids)) if lms is None else lms
        pairs = guided_match(
            kf.uv[feats], descriptors[feats], pred[lms], self._desc[ids[lms]], cfg.gate_px, match
        )
        if len(pairs) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        i, j = feats[pairs[:, 0]], lms[pairs[:, 1]]
        err = np.linalg.norm(kf.uv[i] - pred[j], axis=1)
        dz = kf.depth[i] - z[j]
        depth_ok = ~np.isfinite(dz) | (np.abs(dz) <= cfg.max_depth_ratio * z[j])
        keep = (err <= cfg.max_association_px) & depth_ok
        return i[keep], j[keep]

    def _merge(self, kf, descriptors, feat, ids, pred, used) -> int:
        """Landmarks that are the matched features' landmarks made twice, merged into them."""
        cfg = self.config
        free = np.ones(len(ids), bool)
        free[used] = False
        cand = np.flatnonzero(free)
        if len(cand) == 0 or len(feat) == 0:
            return 0
        pairs = guided_match(
            kf.uv[feat],
            descriptors[feat],
            pred[cand],
            self._desc[ids[cand]],
            cfg.merge_px,
            MatchConfig(ratio=1.0, max_distance=cfg.merge_hamming, mutual=True),
        )
        if len(pairs) == 0:
            return 0
        keep_ids = kf.landmark[feat[pairs[:, 0]]]
        drop_ids = ids[cand[pairs[:, 1]]]
        close = np.linalg.norm(self._X[keep_ids] - self._X[drop_ids], axis=1) <= cfg.merge_distance
        keep_ids, drop_ids = keep_ids[close], drop_ids[close]
        if len(drop_ids) == 0:
            return 0
        remap = np.arange(len(self._X))
        remap[drop_ids] = keep_ids
        for other in self._keyframes.values():
            has = np.flatnonzero(other.landmark >= 0)
            lm = other.landmark[has]
            target = remap[lm]
            hit = target != lm
            if not hit.any():
                continue
            # A keyframe that sees both keeps one observation of the merged landmark.
            seen = np.isin(target[hit], lm[~hit])
            idx = has[hit]
            other.landmark[idx[seen]] = -1
            other.landmark[idx[~seen]] = target[hit][~seen]
            np.add.at(self._n_obs, target[hit][~seen], 1)
        self._visible[keep_ids] += self._visible[drop_ids]
        self._found[keep_ids] += self._found[drop_ids]
        self._alive[drop_ids] = False
        self._n_obs[drop_ids] = 0
        return int(len(drop_ids))

    # -- refinement -----------------------------------------------------------------------

    def _landmark_mask(self, kfs) -> NDArray[np.bool_]:
        """Which landmarks the keyframes ``kfs`` observe."""
        mask = np.zeros(len(self._X), bool)
        for kf in kfs:
            mask[kf.landmark[kf.landmark >= 0]] = True
        return mask

    def _sharing(self, mask: NDArray[np.bool_], exclude) -> list[tuple[int, float]]:
        """``(count, stamp)`` of the keyframes (but ``exclude``) observing landmarks of
        ``mask``, most first (newest first among equals)."""
        shared = []
        for t, other in self._keyframes.items():
            if t in exclude:
                continue
            count = int(mask[other.landmark[other.landmark >= 0]].sum())
            if count:
                shared.append((count, t))
        shared.sort(key=lambda c: (-c[0], -c[1]))
        return shared

    def _refine(self, newest: _MapKeyframe) -> LocalMapUpdate:
        cfg = self.config
        update = LocalMapUpdate(newest.t, {newest.t: newest.T_world_from_cam.copy()}, None)
        covisible = self._sharing(self._landmark_mask([newest]), {newest.t})
        window_t = [newest.t]
        previous = max((t for t in self._keyframes if t < newest.t), default=None)
        if previous is not None:
            window_t.append(previous)
        for count, t in covisible:
            if len(window_t) >= cfg.window:
                break
            if count >= cfg.min_shared and t not in window_t:
                window_t.append(t)
        lm_window = self._landmark_mask(self._keyframes[t] for t in window_t) & self._alive
        # Fixed: the other keyframes seeing the window's landmarks, most of them first.
        seeing = [c for c in self._sharing(lm_window, set(window_t)) if c[0] >= cfg.min_shared]
        fixed_t = [t for _, t in seeing[: cfg.fixed]]
        problem_t = window_t + fixed_t
        fixed = np.zeros(len(problem_t), bool)
        fixed[len(window_t) :] = True
        if not fixed.any():
            if len(problem_t) < 2:
                return update
            fixed[int(np.argmin(problem_t))] = True  # the gauge: the oldest stays
        kfs = [self._keyframes[t] for t in problem_t]
        seen = np.zeros(len(self._X), np.int64)
        for kf in kfs:
            lm = kf.landmark[kf.landmark >= 0]
            seen[lm[lm_window[lm]]] += 1
        active = lm_window & (seen >= cfg.min_observations)
        if not active.any():
            return update
        remap = np.full(len(self._X), -1, np.int64)
        remap[active] = np.arange(int(active.sum()))
        obs_kf, obs_pt, feats = [], [], []
        for k, kf in enumerate(kfs):
            f = np.flatnonzero(kf.landmark >= 0)
            f = f[active[kf.landmark[f]]]
            obs_kf.append(np.full(len(f), k))
            obs_pt.append(remap[kf.landmark[f]])
            feats.append(f)
        o_kf, o_pt = np.concatenate(obs_kf), np.concatenate(obs_pt)
        o_uv = np.concatenate([kf.uv[f] for kf, f in zip(kfs, feats, strict=True)])
        o_depth = np.concatenate([kf.depth[f] for kf, f in zip(kfs, feats, strict=True)])
        o_oct = np.concatenate([kf.octave[f] for kf, f in zip(kfs, feats, strict=True)])
        index = {t: k for k, t in enumerate(problem_t)}
        priors = []
        for ref_t, t, T_ref, cov in self._priors:
            if ref_t in index and t in index:
                info = np.linalg.inv(cfg.prior_scale * cov)
                priors.append(PosePrior(index[ref_t], index[t], T_ref, info))
        a, b = cfg.depth_sigma
        result = bundle_adjust(
            np.array([kf.T_world_from_cam for kf in kfs]),
            fixed,
            self._X[active],
            o_kf,
            o_pt,
            o_uv,
            o_depth,
            cfg.sigma_px * cfg.scale_factor**o_oct,
            a + b * np.nan_to_num(o_depth, nan=1.0),
            np.array([kf.K for kf in kfs]),
            huber=cfg.huber,
            iterations=cfg.iterations,
            priors=priors,
            prior_huber=cfg.prior_huber,
            covariances=True,
        )
        for k, kf in enumerate(kfs):
            if not fixed[k]:
                kf.T_world_from_cam = result.poses[k]
                update.poses[kf.t] = result.poses[k].copy()
        self._X[active] = result.points
        # Observations the refined window disagrees with leave their landmark.
        bad = (result.chi_px > cfg.outlier_chi) | (result.chi_depth > cfg.outlier_chi)
        start = 0
        for kf, f in zip(kfs, feats, strict=True):
            m = len(f)
            gone = f[bad[start : start + m]]
            self._n_obs[kf.landmark[gone]] -= 1
            kf.landmark[gone] = -1
            start += m
        update.measurement = self._measurement(problem_t, fixed, result, seeing)
        update.window, update.fixed = len(window_t), int(fixed.sum())
        update.landmarks, update.observations = int(active.sum()), len(o_kf)
        update.initial_cost, update.final_cost = result.initial_cost, result.final_cost
        update.iterations = result.iterations
        return update

    def _measurement(self, problem_t, fixed, result, seeing):
        """The new keyframe (index 0) against its most covisible fixed keyframe."""
        refs = [k for k in range(len(problem_t)) if fixed[k]]
        if not refs:
            return None
        order = {t: n for n, (_, t) in enumerate(seeing)}
        ref = min(refs, key=lambda k: order.get(problem_t[k], -1))
        cov = result.covariances[0]
        if not np.isfinite(cov).all():
            return None
        T_ref_new = invert_pose(result.poses[ref]) @ result.poses[0]
        return problem_t[ref], T_ref_new, 0.5 * (cov + cov.T)

    # -- culling --------------------------------------------------------------------------

    def _cull_points(self) -> int:
        cfg = self.config
        visible = np.maximum(self._visible, 1)
        bad = self._alive & (
            ((self._visible >= cfg.cull_visible) & (self._found < cfg.cull_ratio * visible))
            | (self._n_obs <= 0)
        )
        if not bad.any():
            return 0
        self._alive[bad] = False
        for kf in self._keyframes.values():
            has = kf.landmark >= 0
            gone = np.flatnonzero(has)[bad[kf.landmark[has]]]
            kf.landmark[gone] = -1
        self._n_obs[bad] = 0
        return int(bad.sum())

    def _cull_keyframes(self, newest: float) -> int:
        """Keyframes (not the two newest) whose landmarks others see nearly all."""
        cfg = self.config
        stamps = sorted(self._keyframes)
        culled = 0
        for t in stamps[1:-2]:
            kf = self._keyframes[t]
            lm = kf.landmark[kf.landmark >= 0]
            if len(lm) == 0:
                continue
            redundant = float(np.mean(self._n_obs[lm] - 1 >= cfg.redundant_observers))
            if redundant < cfg.redundant_share:
                continue
            self._n_obs[lm] -= 1
            del self._keyframes[t]
            # Its priors bridge it: ref -> t and t -> next become ref -> next.
            self._priors = _bridge(self._priors, t)
            culled += 1
        return culled


def _bridge(priors, t):
    """The relative priors with the keyframe at ``t`` removed: each pair through it composed
    (covariances added through the adjoint), the rest kept.

    Between two keyframes only the most certain prior stays (the smallest covariance
    determinant): a keyframe measured from two anchors gives two paths through every culled
    keyframe, so keeping them all doubled the priors with each cull in a row (a 10-minute
    walk's local map reached 11 GB), and the paths share measurements: fusing them would
    count those twice.
    """
    into = [p for p in priors if p[1] == t]
    out = [p for p in priors if p[0] == t]
    kept = [p for p in priors if p[0] != t and p[1] != t]
    for a_t, _, T_a, C_a in into:
        for _, b_t, T_b, C_b in out:
            A = adjoint(invert_pose(T_b))
            kept.append((a_t, b_t, T_a @ T_b, A @ C_a @ A.T + C_b))
    best: dict[tuple[float, float], tuple] = {}
    for prior in kept:
        pair = (prior[0], prior[1])
        if pair not in best or _log_det(prior[3]) < _log_det(best[pair][3]):
            best[pair] = prior
    return list(best.values())


def _log_det(covariance: FloatArray) -> float:
    sign, value = np.linalg.slogdet(covariance)
    return float(value) if sign > 0 else np.inf


__all__ = ["LocalMap", "LocalMapConfig", "LocalMapUpdate"]
