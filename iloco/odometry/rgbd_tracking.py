"""One prepared frame tracked against one reference by its ORB features: the visual step of
the RGB-D front end, and the registration loop closure and relocalisation call.

Features are matched to the reference's map points (around where a predicted pose puts
them, or over the whole picture without one); RANSAC Kabsch on the 3D-3D matches and
PnP-RANSAC on the 3D-2D ones each propose a pose, the one more matches agree with is refined
by robust Gauss-Newton on reprojection and depth residuals, which also gives its covariance.
:func:`track_visual` is what :class:`~iloco.odometry.rgbd.RgbdOdometry` runs on every
frame; :func:`register_frame` runs the very same code on a frame and a
:class:`~iloco.estimates.KeyframeSnapshot`, so that a loop-closure or relocalisation
candidate is verified as the front end would have tracked it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from iloco.estimates import KeyframeSnapshot
from iloco.geometry import invert_pose
from iloco.odometry.features import Features, OrbExtractor, guided_match, match
from iloco.odometry.joint import VisualTerms
from iloco.odometry.pose_solvers import (
    pnp_ransac,
    ransac_rigid,
    refine_pose,
    reprojection_errors,
)
from iloco.odometry.rgbd_keyframe import (
    Keyframe,
    PreparedFrame,
    StageClock,
    Track,
    prepare_frame,
    project,
    reference_from_snapshot,
)
from iloco.odometry.settings import RgbdVoConfig
from iloco.types import RgbdFrame

FloatArray = NDArray[np.float64]


def track_visual(
    prep: PreparedFrame,
    kf: Keyframe,
    config: RgbdVoConfig,
    T_kf_from_pred: FloatArray | None = None,
    gate_px: float | None = None,
    timings: dict[str, float] | None = None,
) -> tuple[Track | None, str]:
    """``prep`` tracked against the visual reference ``kf``: the track, or None and why.

    With a predicted pose ``T_kf_from_pred`` (and ``config.guided``) matching looks only
    within ``gate_px`` (default ``config.gate_px``) of where each map point should appear,
    and over the whole picture when that finds fewer than twice ``min_inliers`` pairs;
    without one, over the whole picture. Stage seconds go to ``timings``.
    """
    cfg = config
    clock = StageClock({} if timings is None else timings)
    assert kf.features is not None and kf.index is not None and kf.K is not None
    # The working pictures of keyframe and frame may differ (focus changes intrinsics):
    # all pixel maths happens in this frame's picture, with its K.
    K = prep.K.matrix
    feats = prep.features
    pairs = np.zeros((0, 2), np.int64)
    guided = False
    if cfg.guided and T_kf_from_pred is not None:
        T_pred_from_kf = invert_pose(T_kf_from_pred)
        uv_pred = project(T_pred_from_kf, kf.points, K)
        gate = cfg.gate_px if gate_px is None else gate_px
        pairs = guided_pairs(feats, kf, uv_pred, gate, cfg)
        guided = len(pairs) >= 2 * cfg.min_inliers
    if not guided:
        pairs = match(feats.descriptors, kf.index, config=cfg.match)
    clock("match")
    n_matches = len(pairs)
    if n_matches < cfg.min_inliers:
        return None, f"too few matches ({n_matches})"
    X_kf = kf.points[pairs[:, 1]]
    uv = feats.uv[pairs[:, 0]]
    z_cur = prep.depth[pairs[:, 0]]
    X_cur = prep.points[pairs[:, 0]]

    # Candidate 1: RANSAC Kabsch on the matches with depth in both frames.
    candidates: list[tuple[str, FloatArray, FloatArray | None]] = []
    both = np.isfinite(z_cur)
    if both.sum() >= 6:
        a, b = cfg.ransac_threshold
        rigid = ransac_rigid(
            X_cur[both],
            X_kf[both],
            threshold=a + b * z_cur[both],
            max_iterations=cfg.ransac_iterations,
        )
        if rigid is not None:
            candidates.append(("rigid", invert_pose(rigid.T), None))  # T_cur_from_kf
    clock("ransac3d")
    # Candidate 2: PnP-RANSAC on all matches.
    pnp = pnp_ransac(
        X_kf, uv, K, threshold_px=cfg.pnp_threshold_px, max_iterations=cfg.pnp_iterations
    )
    if pnp is not None:
        candidates.append(("pnp", pnp.T, pnp.errors))
    clock("pnp")
    if not candidates:
        return None, "no pose hypothesis"
    # Keep the hypothesis most matches agree with, judged alike for both.
    scored = []
    for name, T_c, known in candidates:
        # (PnP's errors were computed alike, on the same matches.)
        err = reprojection_errors(T_c, X_kf, uv, K) if known is None else known
        scored.append((int((err < cfg.pnp_threshold_px).sum()), name, T_c, err))
    scored.sort(key=lambda s: -s[0])
    n_best, method, T_c, err = scored[0]
    if n_best < cfg.min_inliers:
        return None, f"too few inliers ({n_best} of {n_matches} matches)"
    sel = err < 2.0 * cfg.pnp_threshold_px
    a, b = cfg.depth_sigma
    # Keypoints found on coarser pyramid levels are located less precisely.
    level_sigma = cfg.sigma_px * cfg.orb.scale_factor ** feats.octave[pairs[:, 0]]
    refined = refine_pose(
        T_c,
        X_kf[sel],
        uv[sel],
        K,
        depths=z_cur[sel],
        sigma_px=level_sigma[sel],
        depth_sigma=a + b * np.nan_to_num(z_cur[sel], nan=1.0),
        huber=cfg.huber,
        max_iterations=cfg.refine_iterations,
        inlier_chi=cfg.pnp_threshold_px / cfg.sigma_px,
    )
    err_final = reprojection_errors(refined.T_cam_from_ref, X_kf, uv, K)
    inliers = int((err_final < cfg.pnp_threshold_px).sum())
    clock("refine")
    if inliers < cfg.min_inliers:
        return None, f"too few inliers after refinement ({inliers})"
    info = {
        "matches": n_matches,
        "guided": guided,
        "hypothesis": method,
        "hypothesis_inliers": {name: n for n, name, _, _ in scored},
        "rms_px": refined.final_rms_px,
        "initial_rms_px": refined.initial_rms_px,
        "features": len(feats),
        "keyframe_points": len(kf.points),
    }
    keep = err_final < 2.0 * cfg.pnp_threshold_px
    visual = VisualTerms.make(
        X_kf[keep],
        uv[keep],
        K,
        sigma_px=level_sigma[keep],
        depths=z_cur[keep],
        depth_sigma=a + b * np.nan_to_num(z_cur[keep], nan=1.0),
    )
    return (
        Track(
            invert_pose(refined.T_cam_from_ref),
            refined.covariance,
            inliers,
            "vo",
            info,
            uv[err_final < cfg.pnp_threshold_px],
            visual,
        ),
        "",
    )


def guided_pairs(
    feats: Features, kf: Keyframe, uv_pred: FloatArray, gate_px: float, config: RgbdVoConfig
) -> NDArray:
    """Matches within ``gate_px`` of each map point's predicted pixel (exact distances)."""
    cfg = config
    assert kf.features is not None
    if np.isfinite(uv_pred).all(axis=1).sum() < cfg.min_inliers:
        return np.zeros((0, 2), np.int64)
    return guided_match(
        feats.uv, feats.descriptors, uv_pred, kf.features.descriptors, gate_px, cfg.match
    )


# -- registration -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Registration:
    """A frame registered against a keyframe.

    ``T_kf_from_frame``: the frame's camera in the keyframe's camera frame (4x4);
    ``covariance``: its 6x6 covariance in GTSAM's tangent order ``(omega, v)``, scaled as
    the front end's estimates are (``covariance_scale``); ``inliers``: matches within
    ``pnp_threshold_px`` after refinement; ``method``: how the pose was found (``"vo"``:
    ORB matching, RANSAC/PnP and refinement, as the front end's tracks); ``info``: the
    tracking diagnostics (matches, whether guided, the winning hypothesis, residuals).
    """

    T_kf_from_frame: FloatArray
    covariance: FloatArray
    inliers: int
    method: str
    info: dict = field(default_factory=dict)


def register_frame(
    frame: RgbdFrame,
    keyframe: KeyframeSnapshot,
    config: RgbdVoConfig,
    T_guess: FloatArray | None = None,
) -> Registration | None:
    """``frame`` registered against ``keyframe`` by :func:`track_visual`, the front end's
    own tracking: the pose of the frame in the keyframe, or None when it cannot be found
    (no colour or too little texture in either, too few matches or inliers).

    ``T_guess``: a guessed ``T_kf_from_frame`` guides matching (``gate_px`` around where it
    puts the keyframe's points); without one, matching runs over the whole picture. Loop
    closure and relocalisation judge the result further (inliers, plausibility): the
    front end's motion checks need a motion that a lone pair of views does not have.
    """
    ref = reference_from_snapshot(keyframe, config)
    if ref is None or not ref.visual or frame.colour is None:
        return None
    prep = prepare_frame(frame, config, OrbExtractor(config.orb), {})
    if len(prep.features) < config.min_features:
        return None
    guess = None if T_guess is None else np.asarray(T_guess, dtype=float)
    track, _ = track_visual(prep, ref, config, guess)
    if track is None or track.covariance is None:
        return None
    return Registration(
        track.T_kf_from_cur.copy(),
        track.covariance * config.covariance_scale,
        track.inliers,
        track.method,
        dict(track.info),
    )
