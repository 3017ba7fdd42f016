"""Registering one keyframe against another, as loop closing and relocalisation need it.

A place-recognition candidate is only a guess. It becomes a loop when the two keyframes can
be put into one frame twice, independently, and both ways agree:

1. **vision** (where both have features): ORB matches over the whole picture with the ratio
   test, 3D-3D RANSAC on the LiDAR points and PnP-RANSAC, refinement: the front end's own
   tracking (:func:`~iloco.odometry.rgbd_tracking.track_visual`), with ``min_inliers``;
2. **depth ICP** from that pose (or from the depth-only detector's guess): point-to-plane, first
   with a wide gate that tolerates the guess's error, then the tracker's own gate; it must
   cover ``min_icp_overlap`` of the query's depth points at a small RMS. A depth-only guess
   that ICP cannot pair well is tried again from nearby starts (:func:`restarted_icp`);
3. the two poses may differ by at most ``max_visual_icp_gap``.

What this module cannot judge (whether the loop fits the pose graph, whether consecutive
detections agree) is the loop closer's (:mod:`iloco.loop.closer`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from iloco.config import LoopClosingConfig
from iloco.keyframes import Keyframe
from iloco.odometry.icp import IcpResult, icp_align
from iloco.odometry.pose_solvers import relative_motion
from iloco.odometry.rgbd_keyframe import (
    PreparedFrame,
    prepared_from_features,
    reference_keyframe,
)
from iloco.odometry.rgbd_tracking import track_visual
from iloco.odometry.settings import IcpConfig, RgbdVoConfig
from iloco.types import RgbdFrame

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class VerifiedLoop:
    """Keyframe ``query`` registered in keyframe ``match``.

    ``T_match_from_query``: camera frames (OpenCV axes); ``covariance``: 6x6 ``(omega, v)``
    on the right (the query camera's tangent), floored by the caller's settings;
    ``method``: "visual" (vision, then ICP) or "depth" (ICP from the detector's guess);
    ``inliers``: visual inliers (0 for depth); ``icp_overlap``: the share of the query's
    depth points ICP paired; ``info``: what each step found.
    """

    query: int
    match: int
    T_match_from_query: FloatArray
    covariance: FloatArray
    method: str
    inliers: int
    icp_overlap: float
    icp_rmse: float
    info: dict = field(default_factory=dict)


def prepared_keyframe(kf: Keyframe, frame: RgbdFrame) -> PreparedFrame | None:
    """A stored keyframe's features made ready for tracking (None: it has none)."""
    if not kf.has_features or kf.K is None:
        return None
    return prepared_from_features(frame, kf.K, kf.keypoints, kf.descriptors, kf.points_cam)


def icp_overlap(result: IcpResult, config: IcpConfig) -> float:
    """The share of the query's valid depth points ICP paired (its stride undone)."""
    valid = result.info.get("valid_points", 0)
    if not valid:
        return 0.0
    return min(1.0, result.inliers * config.stride**2 / valid)


def refine_by_icp(
    match_frame: RgbdFrame,
    query_frame: RgbdFrame,
    T_guess: FloatArray,
    icp: IcpConfig,
    wide_gate_m: float = 0.15,
) -> IcpResult | None:
    """Depth ICP of the query onto the match from ``T_guess``: once with a wide gate (the
    guess may be centimetres off), then with the tracker's; None without depth in both."""
    if match_frame.depth is None or query_frame.depth is None:
        return None
    args = (
        match_frame.depth,
        match_frame.depth_intrinsics,
        query_frame.depth,
        query_frame.depth_intrinsics,
    )
    conf = {"ref_confidence": match_frame.confidence, "cur_confidence": query_frame.confidence}
    wide = replace(icp, max_distance=max(icp.max_distance, wide_gate_m / 2 ** (icp.levels - 1)))
    first = icp_align(*args, T_ref_from_cur_init=T_guess, config=wide, **conf)
    return icp_align(*args, T_ref_from_cur_init=first.T_ref_from_cur, config=icp, **conf)


def verify_visual(
    query: Keyframe,
    query_frame: RgbdFrame,
    match: Keyframe,
    match_frame: RgbdFrame,
    config: LoopClosingConfig,
    vo: RgbdVoConfig,
    icp: IcpConfig,
) -> tuple[VerifiedLoop | None, str]:
    """Vision, then ICP, then their agreement (see the module docstring): the loop, or None
    and why not."""
    q = prepared_keyframe(query, query_frame)
    m = prepared_keyframe(match, match_frame)
    if q is None or m is None:
        return None, "no features"
    ref = reference_keyframe(m, np.eye(4), vo)
    track, why = track_visual(q, ref, vo)
    if track is None or track.covariance is None:
        return None, f"vision: {why or 'no pose'}"
    if track.inliers < config.min_inliers:
        return None, f"vision: {track.inliers} inliers"
    result, overlap, why = _checked_icp(match_frame, query_frame, track.T_kf_from_cur, config, icp)
    if result is None:
        return None, why
    dt, dr = relative_motion(track.T_kf_from_cur, result.T_ref_from_cur)
    gap_m, gap_deg = config.max_visual_icp_gap
    if dt > gap_m or np.degrees(dr) > gap_deg:
        return None, f"vision and ICP disagree ({100 * dt:.1f} cm, {np.degrees(dr):.1f} deg)"
    T, cov = _best_of(track.T_kf_from_cur, track.covariance * vo.covariance_scale, result)
    info = {"visual_method": track.method, "visual_icp_gap_m": dt}
    loop = VerifiedLoop(
        query.index, match.index, T, cov, "visual", track.inliers, overlap, result.rmse, info
    )
    return loop, ""


def verify_depth(
    query: Keyframe,
    query_frame: RgbdFrame,
    match: Keyframe,
    match_frame: RgbdFrame,
    T_guess: FloatArray,
    config: LoopClosingConfig,
    icp: IcpConfig,
    max_degenerate: int = 2,
) -> tuple[VerifiedLoop | None, str]:
    """ICP from the depth-only detector's guess ``T_match_from_query``: the loop, or None and
    why not. At most ``max_degenerate`` directions may be degenerate (a wall and the floor
    leave one free): the ICP keeps the guess there and its covariance says it does not know
    them (``IcpConfig.degenerate_sigma``), so the loop constrains only what it saw."""
    result, overlap, why = _checked_icp(
        match_frame, query_frame, T_guess, config, icp, restart_m=config.depth_restart_m
    )
    if result is None:
        return None, why
    if len(result.degenerate_directions) > max_degenerate:
        return None, "ICP degenerate"
    dt, dr = relative_motion(T_guess, result.T_ref_from_cur)
    info = {
        "guess_to_icp_m": dt,
        "guess_to_icp_deg": float(np.degrees(dr)),
        "degenerate": len(result.degenerate_directions),
    }
    loop = VerifiedLoop(
        query.index,
        match.index,
        result.T_ref_from_cur.copy(),
        result.covariance.copy(),
        "depth",
        0,
        overlap,
        result.rmse,
        info,
    )
    return loop, ""


def restarted_icp(
    match_frame: RgbdFrame,
    query_frame: RgbdFrame,
    T_guess: FloatArray,
    icp: IcpConfig,
    restart_m: float,
    below_overlap: float,
    min_gain: float = 0.1,
    rounds: int = 2,
) -> IcpResult | None:
    """:func:`refine_by_icp` from the guess and, where that pairs less than ``below_overlap``,
    from starts ``restart_m`` away along each of the query camera's axes: the result that
    pairs the most, each win by at least ``min_gain`` and with no more degenerate directions
    (there ICP keeps its start, and the start is ours, not a measurement); up to ``rounds``
    rounds, each around the last round's best. ICP descends to the nearest minimum: from a
    guess off along a wall, one that pairs part of the view; the right one pairs more."""
    best = refine_by_icp(match_frame, query_frame, T_guess, icp)
    if best is None or restart_m <= 0:
        return best
    best_overlap = icp_overlap(best, icp) if best.ok else 0.0
    centre = T_guess
    for _ in range(rounds):
        if best_overlap >= below_overlap:
            break
        improved = False
        for axis in range(3):
            for sign in (-1.0, 1.0):
                shift = np.eye(4)
                shift[axis, 3] = sign * restart_m
                result = refine_by_icp(match_frame, query_frame, centre @ shift, icp)
                ok = result is not None and result.ok
                overlap = icp_overlap(result, icp) if ok else 0.0
                free = len(result.degenerate_directions) if ok else 6
                if overlap >= best_overlap + min_gain and free <= len(best.degenerate_directions):
                    best, best_overlap, improved = result, overlap, True
        if not improved:
            break
        centre = best.T_ref_from_cur
    return best


def _checked_icp(
    match_frame: RgbdFrame,
    query_frame: RgbdFrame,
    T_guess: FloatArray,
    config: LoopClosingConfig,
    icp: IcpConfig,
    restart_m: float = 0.0,
) -> tuple[IcpResult | None, float, str]:
    """:func:`restarted_icp` (no restarts at ``restart_m`` 0) and its gates: the result and
    its overlap, or None and why."""
    result = restarted_icp(
        match_frame, query_frame, T_guess, icp, restart_m, config.restart_below_overlap
    )
    if result is None:
        return None, 0.0, "no depth"
    overlap = icp_overlap(result, icp)
    why = _icp_rejection(result, overlap, config)
    return (None, overlap, why) if why else (result, overlap, "")


def _icp_rejection(result: IcpResult, overlap: float, config: LoopClosingConfig) -> str:
    if not result.ok:
        return f"ICP failed ({result.inliers} pairs)"
    if overlap < config.min_icp_overlap:
        return f"ICP overlap {overlap:.2f}"
    if not result.rmse <= config.max_icp_rmse:
        return f"ICP rms {100 * result.rmse:.1f} cm"
    return ""


def _best_of(
    T_visual: FloatArray, cov_visual: FloatArray, icp: IcpResult
) -> tuple[FloatArray, FloatArray]:
    """The ICP pose where it is well conditioned (the denser measurement), else vision's."""
    if icp.degenerate:
        return np.array(T_visual, dtype=float), np.array(cov_visual, dtype=float)
    return icp.T_ref_from_cur.copy(), icp.covariance.copy()
