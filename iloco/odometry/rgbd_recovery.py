"""What the RGB-D front end tries when tracking against its keyframe fails or is doubtful.

Three second chances, cheapest first:

* **Re-tracking** (:class:`Retracker`): the frame is tracked against the previous tracked
  frame, then the last few keyframes. A wide step can leave the keyframe behind while the
  frame before still overlaps; the frame then becomes the keyframe, measured from the
  reference that tracked it. (Local: relocalisation against the whole map is another thing.)
* **The dense retry** (:class:`DenseRetry`): frame and keyframe detected again with more
  features. A capped detection spreads its features over the whole picture; a small
  overlap's share of them can be too few, though the pictures have the corners.
* **The weak-vision check** (:func:`check_weak_vision`): a visual pose from few inliers is
  compared with depth ICP's, which replaces it when the two disagree: few inliers on weak
  texture can be chance agreement among wrong matches, reported with a confident covariance.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from iloco.geometry import invert_pose
from iloco.odometry.features import OrbExtractor
from iloco.odometry.pose_solvers import pose_chi2
from iloco.odometry.rgbd_depth import FrameAligner, IcpAligner, align_depth
from iloco.odometry.rgbd_keyframe import (
    Keyframe,
    PreparedFrame,
    StageClock,
    Track,
    prepare_frame,
    reference_keyframe,
    view_overlap,
)
from iloco.odometry.rgbd_tracking import track_visual
from iloco.odometry.settings import RgbdVoConfig

FloatArray = NDArray[np.float64]

#: Why a pose would be too fast to be true (``T_world_from_cam``, its time), or "": the
#: front end's motion check (:meth:`iloco.odometry.motion_model.MotionModel.implausible`).
Implausible = Callable[[FloatArray, float], str]

#: What a found track's reference is called (the estimate's ``info["retracked"]``)...
RETRACK_PREVIOUS = "previous frame"
RETRACK_KEYFRAME = "keyframe"
#: ... and what :class:`DenseRetry` names its tracks (``info["dense_retry"]``). Either way
#: the frame becomes the keyframe: the old one does not track it.
DENSE_RETRY = "dense retry"


class Retracker:
    """The references a frame that failed against its keyframe is tracked against next:
    the previous tracked frame (made a reference only when needed) and the keyframes
    before the current one (at most ``retrack_keyframes``, newest last)."""

    def __init__(self, config: RgbdVoConfig) -> None:
        self.config = config
        self.recent: list[Keyframe] = []
        self._previous: tuple[PreparedFrame, FloatArray] | None = None
        self._previous_ref: Keyframe | None = None
        #: Re-tracks in a row that found nothing, and frames skipped since the last one.
        self._failures = 0
        self._skipped = 0

    def vision_tracked(self) -> None:
        """Vision tracked a frame against its keyframe: the next failure re-tracks at once."""
        self._failures = self._skipped = 0

    def _backing_off(self) -> bool:
        """Whether this failed frame skips re-tracking (``retrack_backoff``)."""
        every = self.config.retrack_backoff
        if every <= 0 or self._failures < every:
            return False
        self._skipped += 1
        if self._skipped < every:
            return True
        self._skipped = 0
        return False

    def keyframe_replaced(self, old: Keyframe | None) -> None:
        """A new keyframe took over from ``old``: keep it among the recent ones."""
        cfg = self.config
        n_recent = cfg.retrack_keyframes if cfg.retrack else 0
        if n_recent > 0 and old is not None and old.visual:
            self.recent = [*self.recent, old][-n_recent:]

    def remember_previous(self, prep: PreparedFrame, T_world: FloatArray) -> None:
        """Keep the frame just tracked as a reference for the next one."""
        if not self.config.retrack:
            return
        self._previous = (prep, T_world.copy()) if prep.can_be_reference(self.config) else None
        self._previous_ref = None

    def moved(self, pose: Callable[[float, FloatArray], FloatArray]) -> None:
        """The local map corrected the world: the previous frame goes where ``pose(t, T)``
        puts it (the recent keyframes are the VO's own, moved with the rest)."""
        if self._previous is not None:
            prep, T = self._previous
            self._previous = (prep, pose(prep.frame.t, T))
            self._previous_ref = None

    def references(self, kf: Keyframe | None) -> list[tuple[str, Keyframe]]:
        """Where a frame that failed against the keyframe ``kf`` is tried next: the previous
        tracked frame (nearest in time), then recent keyframes, newest first."""
        refs: list[tuple[str, Keyframe]] = []
        if self._previous is not None and kf is not None and self._previous[0].frame.t != kf.t:
            if self._previous_ref is None:
                prep, T = self._previous
                self._previous_ref = reference_keyframe(prep, T, self.config)
            refs.append((RETRACK_PREVIOUS, self._previous_ref))
        seen = {kf.t} if kf is not None else set()
        for old in reversed(self.recent):
            if old.visual and old.t not in seen and old.t not in {r.t for _, r in refs}:
                refs.append((RETRACK_KEYFRAME, old))
        return refs

    def retrack(
        self,
        prep: PreparedFrame,
        kf: Keyframe | None,
        T_pred: FloatArray,
        guide: bool,
        gate_px: float,
        timings: dict[str, float],
        implausible: Implausible,
    ) -> tuple[Keyframe, Track, str] | None:
        """Vision failed against ``kf``: track against the other references
        (:meth:`references`) from the predicted pose ``T_pred`` (world; guiding the
        matching when ``guide``); the first plausible track with ``retrack_min_inliers``
        wins, with its reference and which one it was. (Frames without texture never get
        here; after ``retrack_backoff`` failures in a row only every so many do.)"""
        cfg = self.config
        if not cfg.retrack or self._backing_off():
            return None
        self._failures += 1
        for name, ref in self.references(kf):
            T_ref_from_pred = invert_pose(ref.T_world_from_kf) @ T_pred
            guess = T_ref_from_pred if guide else None
            track, _ = track_visual(prep, ref, cfg, guess, gate_px, timings)
            if track is None or track.inliers < cfg.retrack_min_inliers:
                continue
            if implausible(ref.T_world_from_kf @ track.T_kf_from_cur, prep.frame.t):
                continue
            self._failures = 0
            return ref, track, name
        return None


class DenseRetry:
    """Frame and keyframe detected again with ``retry_features_factor`` times the
    features (the keyframe's once, kept on it) and tracked once more."""

    def __init__(self, config: RgbdVoConfig) -> None:
        self.config = config
        self._extractor: OrbExtractor | None = None  # built when first needed

    def __call__(
        self,
        prep: PreparedFrame,
        kf: Keyframe,
        T_kf_from_pred: FloatArray,
        guide: bool,
        gate_px: float,
        reasons: list[str],
        timings: dict[str, float],
        implausible: Implausible,
    ) -> tuple[Keyframe, Track, str] | None:
        """Vision failed against ``kf`` (and in re-tracking, or depth overruled it): the
        keyframe's dense reference (same frame and pose, more points), the track and
        :data:`DENSE_RETRY`; None when the retry is off, not worth it (``retry_min_fill``,
        ``retry_max_failures``) or fails (why: appended to ``reasons``).

        The retry's pose stands only when the keyframe's view has mostly left the picture
        (``retry_max_overlap``): with it still in view vision failed on weak texture, where
        more features are fainter corners, not on a small overlap.
        """
        cfg = self.config
        if (
            cfg.retry_features_factor <= 1.0
            or len(prep.features) < cfg.retry_min_fill * cfg.orb.n_features
            or kf.retry_failures >= cfg.retry_max_failures
            or kf.frame.colour is None
        ):
            return None
        clock = StageClock(timings)
        if self._extractor is None:
            n_dense = int(round(cfg.orb.n_features * cfg.retry_features_factor))
            self._extractor = OrbExtractor(replace(cfg.orb, n_features=n_dense))
        spent: dict[str, float] = {}
        if kf.dense is None:
            kf_prep = prepare_frame(kf.frame, cfg, self._extractor, spent)
            kf.dense = reference_keyframe(kf_prep, kf.T_world_from_kf, cfg)
        dense_prep = prepare_frame(prep.frame, cfg, self._extractor, spent)
        clock("retry_prepare")
        track, why = None, "keyframe has no dense map"
        # Guided matching first, then over the whole picture: around a wrong prediction
        # (the step this frame failed on may be one) the denser features still fill the
        # windows, with wrong matches (Kinect, 3500 features: 5 inliers of 43).
        for guided in (True, False) if guide else (False,):
            if track is None and kf.dense.visual:
                guess = T_kf_from_pred if guided else None
                track, why = track_visual(dense_prep, kf.dense, cfg, guess, gate_px, timings)
        overlap = 1.0
        if track is not None:
            why = implausible(kf.T_world_from_kf @ track.T_kf_from_cur, prep.frame.t)
            overlap = view_overlap(invert_pose(track.T_kf_from_cur), kf.points, prep.K)
            if not why and overlap > cfg.retry_max_overlap:
                why = f"the keyframe's view is still in the picture ({overlap:.0%}): weak texture"
        if track is None or why:
            kf.retry_failures += 1
            reasons.append(f"dense retry: {why}")
            return None
        track.info.update(dense_features=len(dense_prep.features), overlap=overlap)
        return kf.dense, track, DENSE_RETRY


def check_weak_vision(
    prep: PreparedFrame,
    kf: Keyframe,
    T_kf_from_pred: FloatArray,
    vision: Track,
    aligner: FrameAligner | None,
    prior: FloatArray | None,
    config: RgbdVoConfig,
    timings: dict[str, float],
) -> tuple[Track, str] | None:
    """A visual pose from few inliers, checked against depth ICP (``aligner``, when it is
    an :class:`IcpAligner`; from the prediction ``T_kf_from_pred``, held to it with the
    information ``prior``).

    ICP measures the directions the depth sees (its covariance is huge in the others).
    When the two differ by more than their covariances allow (chi-square in the tangent
    space of the pose from the keyframe), vision is not trusted and ICP's pose is returned
    with the reason; when they agree, or nothing can be checked, None: vision stands.
    """
    cfg = config
    if not isinstance(aligner, IcpAligner) or prep.frame.depth is None:
        return None
    if vision.covariance is None:
        return None
    icp_track, _ = align_depth(aligner, prep, kf, T_kf_from_pred, prior, timings)
    if icp_track is None or icp_track.covariance is None:
        return None
    chi2 = pose_chi2(
        vision.T_kf_from_cur,
        vision.covariance * cfg.covariance_scale,
        icp_track.T_kf_from_cur,
        icp_track.covariance,
    )
    if not np.isfinite(chi2) or chi2 <= cfg.weak_chi2:
        vision.info["weak_chi2"] = chi2
        return None
    if cfg.weak_check_from_vision:
        # ICP converges only near its start: a wide step the prediction missed leaves it
        # in another minimum. Started from vision's pose (no prior), the depth either
        # stays there (vision stands) or finds a better fit (which then replaces vision).
        from_vision = aligner(kf.frame, prep.frame, vision.T_kf_from_cur, None)
        if from_vision is not None:
            T_v, cov_v, info_v = from_vision
            # More of the depth matched within the gates, at a like residual: the
            # better alignment (a pinned one matches little, at a small residual).
            better = info_v.get("inliers", 0) >= icp_track.info.get("inliers", 0) and info_v.get(
                "icp_rmse", np.inf
            ) <= 1.5 * icp_track.info.get("icp_rmse", 0.0)
            if better and cov_v is not None:
                chi2_v = pose_chi2(
                    vision.T_kf_from_cur, vision.covariance * cfg.covariance_scale, T_v, cov_v
                )
                if np.isfinite(chi2_v) and chi2_v <= cfg.weak_chi2:
                    vision.info.update(weak_chi2=chi2_v, weak_chi2_from_prediction=chi2)
                    return None
                icp_track = Track(T_v, cov_v, int(info_v.get("inliers", 0)), "fallback", info_v)
                chi2 = chi2_v
    icp_track.info["weak_chi2"] = chi2
    why = f"vision: weak ({vision.inliers} inliers) and inconsistent with depth (chi2 {chi2:.0f})"
    return icp_track, why
