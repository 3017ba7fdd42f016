"""RGB-D visual odometry: ORB features with LiDAR depth, tracked against a keyframe.

Each colour frame is matched against the current keyframe's map points (its features with
valid depth, 3D in the keyframe's camera frame) and its pose solved and refined
(:mod:`iloco.odometry.rgbd_tracking`), which also gives the covariance the back end needs.
Tracking against a keyframe rather than the previous frame means that while the camera stays
near a keyframe, errors do not add up frame by frame; a new keyframe is also tracked against
the keyframe before the previous one and its pose fused from both tracks
(:func:`iloco.odometry.local_map.fuse_poses`), so errors do not add up keyframe by keyframe
either. A constant-velocity prediction (:mod:`iloco.odometry.motion_model`; a caller with a
gyro may pass the rotation since the previous frame, ``process(frame, rotation_hint=R)``,
:func:`gyro_rotation`) narrows matching to windows around where the map points should
appear.

When vision fails or is doubtful (:mod:`iloco.odometry.rgbd_recovery`): a frame that cannot
be tracked against its keyframe is re-tracked against the previous frame and the last few
keyframes, then detected again with more features (the dense retry); when one of them tracks
it well, it becomes the keyframe. A visual pose from few inliers is checked against depth
ICP and replaced by ICP's when the two disagree beyond their covariances, and one from fewer
than ``joint_inliers`` is solved again with the depth (:mod:`iloco.odometry.rgbd_depth`):
a few texture patches leave rotation and translation along a wall entangled, which the
planes in view fix. Frames without colour, with too little texture, or whose visual pose is
implausibly fast, go to the fallback (depth ICP against the keyframe's depth, holding to the
prediction as a soft prior); when there is none, or it fails too, the frame is reported
``LOST`` with the reason, the pose is the prediction, and the next frames try the last
keyframe again (``RECOVERED`` when they succeed). When a new keyframe is due:
:func:`iloco.odometry.rgbd_keyframe.needs_keyframe`. Sources whose frame times are invented
turn the speed checks off (:func:`iloco.odometry.settings.config_for_source`).

:class:`RgbdOdometry` is the coordinator: it owns the state (keyframe, anchors, motion
model, references for re-tracking) and makes the decisions; the modules above do the work.
Every estimate that makes a new keyframe carries its
:class:`~iloco.estimates.KeyframeSnapshot` (copies), for whatever keeps keyframes.

World frame: the first keyframe's camera frame (or ``initial_pose`` when given): vision alone
cannot know gravity.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from iloco.estimates import MapMeasurement
from iloco.geometry import invert_pose
from iloco.odometry.base import (
    KeyframeSnapshot,
    Measurement,
    Odometry,
    PoseEstimate,
    TrackingState,
)
from iloco.odometry.features import OrbExtractor
from iloco.odometry.motion_model import MotionModel, gyro_rotation
from iloco.odometry.pose_solvers import fuse_poses
from iloco.odometry.rgbd_depth import (
    FrameAligner,
    IcpAligner,
    align_depth,
    icp_fallback,
    track_joint,
)
from iloco.odometry.rgbd_keyframe import (
    Keyframe,
    PreparedFrame,
    StageClock,
    Track,
    depth_at,
    keyframe_snapshot,
    needs_keyframe,
    prepare_frame,
    reference_keyframe,
    to_colour_pixels,
    view_overlap,
)
from iloco.odometry.rgbd_mapping import Correction, LocalMapping
from iloco.odometry.rgbd_recovery import DENSE_RETRY, DenseRetry, Retracker, check_weak_vision
from iloco.odometry.rgbd_tracking import Registration, register_frame, track_visual
from iloco.odometry.settings import RgbdVoConfig
from iloco.pipeline.prefetch import PreparedFrames
from iloco.types import Event, RgbdFrame, Trajectory

FloatArray = NDArray[np.float64]

#: What other code imports from here (the parts live in the modules named above).
__all__ = [
    "FrameAligner",
    "IcpAligner",
    "Registration",
    "RgbdOdometry",
    "RgbdVoConfig",
    "depth_at",
    "gyro_rotation",
    "icp_fallback",
    "register_frame",
    "view_overlap",
]


@dataclass
class _Attempt:
    """One frame's tracking so far: the reference and the prediction in it, the track, how a
    second chance found it, and why the tries before failed."""

    kf: Keyframe
    T_kf_from_pred: FloatArray
    track: Track | None = None
    #: Which second chance found the track (``rgbd_recovery``'s names; "" for none): such a
    #: frame becomes the keyframe.
    retracked: str = ""
    #: The track is the fallback's (or depth overruled vision): its motion is checked.
    checked_fallback: bool = False
    reasons: list[str] = field(default_factory=list)


class RgbdOdometry:
    """The RGB-D visual odometry front end (``mode = "vo"``).

    ``fallback``: what to do with frames vision cannot track — a :data:`FrameAligner`
    (e.g. depth ICP), another :class:`~iloco.odometry.base.Odometry` (fed every frame; its
    frame-to-frame motion bridges the gap), ``"auto"`` (ICP when
    :mod:`iloco.odometry.icp` is installed) or None.
    """

    mode = "vo"

    def __init__(
        self,
        config: RgbdVoConfig | None = None,
        fallback: FrameAligner | Odometry | str | None = "auto",
        initial_pose: FloatArray | None = None,
        local_map_worker: dict | None = None,
    ) -> None:
        self.config = config or RgbdVoConfig()
        self._extractor = OrbExtractor(self.config.orb)
        self._local = threading.local()  # the preparing threads' own extractors
        if isinstance(fallback, str):
            if fallback != "auto":
                raise ValueError("fallback must be a callable, an Odometry, 'auto' or None")
            fallback = icp_fallback()
        self._fallback_odometry: Odometry | None = None
        self._fallback: FrameAligner | None = None
        if fallback is not None and hasattr(fallback, "process"):
            self._fallback_odometry = fallback  # type: ignore[assignment]
        elif fallback is not None:
            self._fallback = fallback  # type: ignore[assignment]
        self._T0 = np.eye(4) if initial_pose is None else np.asarray(initial_pose, float)
        self._kf: Keyframe | None = None
        self._anchors: list[Keyframe] = []  # the keyframes before the current one
        self._times: list[float] = []
        self._poses: list[FloatArray] = []
        self._motion = MotionModel(self.config)
        self._lost_since: float | None = None
        self._fallback_prev: tuple[float, FloatArray] | None = None
        self._fallback_now: tuple[float, FloatArray] | None = None
        #: Second chances: re-tracking against the previous frame and recent keyframes, and
        #: the dense retry.
        self._retracker = Retracker(self.config)
        self._dense_retry = DenseRetry(self.config)
        self._gate_px = self.config.gate_px  # this frame's guided window
        #: Per-stage seconds of the last frame (for benchmarks).
        self.timings: dict[str, float] = {}
        self.keyframes: list[float] = []
        #: The last frame's inlier keypoints (N, 2) in colour pixels, or None (a frame not
        #: tracked by vision): for a live viewer. Only the last frame's: memory stays flat.
        self.last_inlier_pixels: FloatArray | None = None
        #: Frames made ready ahead by :meth:`prepare` (a worker thread), with their timings.
        self._prepared: PreparedFrames[tuple[PreparedFrame, dict[str, float]]] = PreparedFrames()
        #: Local mapping (``local_ba``) on its worker; ``local_map_worker``: its
        #: :class:`~iloco.workers.BackEndWorker` settings (default: on this thread, results
        #: two keyframes late, as a process worker applies them offline).
        self.local_mapping: LocalMapping | None = None
        if self.config.local_ba:
            worker = {"executor": "inline", **(local_map_worker or {})}
            self.local_mapping = LocalMapping(self.config.local_map, **worker)
        self._map_measurements: list[MapMeasurement] = []
        self._refined_points = np.zeros((0, 3))  # the latest refinement's, for a viewer

    # -- the Odometry protocol ------------------------------------------------------------

    def process(self, event: Event, rotation_hint: FloatArray | None = None) -> PoseEstimate | None:
        """Track one frame; IMU samples are ignored (this front end is vision only).

        ``rotation_hint``: optional ``R_prev_from_cur`` (3x3), the rotation of this frame's
        camera in the camera of the previous frame given to :meth:`process`, e.g. the gyro
        integrated between the two frames (bias-corrected, in camera axes). The prediction
        then takes its rotation from it (translation still from constant velocity) and
        guided matching searches a smaller window (``hint_gate_px``): a fast turn that
        constant velocity mispredicts by tens of pixels is predicted to a few. Hints of
        frames that were lost are chained until a frame is placed again.
        """
        if not isinstance(event, RgbdFrame):
            return None
        self._motion.take_hint(rotation_hint)
        self.timings = {}
        self.last_inlier_pixels = None
        frame = event
        self._feed_fallback_odometry(frame)
        ahead = self._prepared.take(frame)
        if ahead is None:
            prep = self._prepare(frame)
        else:
            prep, prep_timings = ahead
            self.timings.update(prep_timings)
        if self._kf is None:
            return self._initialise(prep)
        estimate = self._track(prep)
        if estimate is not None:
            self._times.append(estimate.t)
            self._poses.append(estimate.T_world_from_cam)
        return estimate

    def map_points_world(self) -> FloatArray:
        """The local map's refined landmarks of the latest refined keyframe (``local_ba``),
        else the current keyframe's map points (M, 3) in the world frame (empty without a
        visual keyframe): what a live viewer draws as the local map."""
        if len(self._refined_points):
            return self._refined_points.copy()
        kf = self._kf
        if kf is None or not kf.visual:
            return np.zeros((0, 3))
        R, t = kf.T_world_from_kf[:3, :3], kf.T_world_from_kf[:3, 3]
        return kf.points @ R.T + t

    def trajectory(self) -> Trajectory:
        """Every estimate so far (lost frames included, at their predicted poses)."""
        poses = np.array(self._poses).reshape(-1, 4, 4)
        return Trajectory(np.array(self._times), poses, {"mode": self.mode, "source": "rgbd-vo"})

    @property
    def has_fallback(self) -> bool:
        """Whether frames vision cannot track have somewhere to go (ICP or another aligner)."""
        return self._fallback is not None or self._fallback_odometry is not None

    # -- preparation ----------------------------------------------------------------------
    #: :meth:`prepare` may run on several threads at once.
    parallel_prepare = True

    def prepare(self, frame: RgbdFrame) -> None:
        """HOOK (prefetch, :func:`iloco.pipeline.prefetched`): make ``frame`` ready for
        :meth:`process` ahead, on a worker thread while the frame before is tracked.

        The preparation (ORB, depth at the features) depends on the frame and the
        configuration only, so the estimates are the same with or without it. Several
        threads may call it at once: each has an ORB extractor of its own (OpenCV's
        detectors and CLAHE keep buffers).
        """
        extractor = getattr(self._local, "extractor", None)
        if extractor is None:
            extractor = self._local.extractor = OrbExtractor(self.config.orb)
        timings: dict[str, float] = {}
        self._prepared.put(frame, (self._prepare(frame, timings, extractor), timings))

    def _prepare(
        self,
        frame: RgbdFrame,
        timings: dict[str, float] | None = None,
        extractor: OrbExtractor | None = None,
    ) -> PreparedFrame:
        timings = self.timings if timings is None else timings
        return prepare_frame(frame, self.config, extractor or self._extractor, timings)

    # -- keyframes ------------------------------------------------------------------------

    def _initialise(self, prep: PreparedFrame) -> PoseEstimate | None:
        if not prep.can_be_reference(self.config) and (
            prep.frame.depth is None or not self.has_fallback
        ):
            return None  # nothing to anchor a map on yet
        snapshot = self._new_keyframe(prep, self._T0)
        assert self._kf is not None
        self._motion.place(self._T0, prep.frame.t)
        self._times.append(prep.frame.t)
        self._poses.append(self._T0.copy())
        return PoseEstimate(
            prep.frame.t,
            self._T0.copy(),
            TrackingState.INITIALISING,
            keyframe=True,
            inliers=prep.depth_count,
            info={"method": "init", "visual_keyframe": self._kf.visual},
            snapshot=snapshot,
        )

    def _new_keyframe(
        self,
        prep: PreparedFrame,
        T_world: FloatArray,
        track: Track | None = None,
        ref: Keyframe | None = None,
    ) -> KeyframeSnapshot:
        """Make ``prep`` the keyframe (a visual one when it has the features with depth, its
        pose anchored on the keyframes before: :meth:`_anchor_keyframe`) and hand out its
        snapshot."""
        has = np.isfinite(prep.depth)
        visual = prep.frame.colour is not None and int(has.sum()) >= self.config.min_inliers
        old = self._kf
        if self._kf is None or self._lost_since is not None:
            self._anchors = []  # a new map: nothing before it to anchor to
        if visual:
            T_world, anchors = self._anchor_keyframe(prep, T_world, track)
            kf = reference_keyframe(prep, T_world, self.config)
            kf.anchors = anchors
        else:
            kf = Keyframe.depth_only(prep.frame, T_world)
        n_anchors = self.config.keyframe_anchors
        if n_anchors > 0 and old is not None and old.visual and self._lost_since is None:
            self._anchors = [*self._anchors, old][-n_anchors:]
        self._retracker.keyframe_replaced(old)
        self.keyframes.append(prep.frame.t)
        self._kf = kf
        if visual and self.local_mapping is not None:
            self._map_keyframe(prep, kf, ref, track)
        return keyframe_snapshot(prep, kf.T_world_from_kf)

    # -- local mapping --------------------------------------------------------------------

    def _map_keyframe(
        self, prep: PreparedFrame, kf: Keyframe, ref: Keyframe | None, track: Track | None
    ) -> None:
        """The new keyframe to the local map with the tracker's measurements of it (``track``
        against ``ref``: the keyframe, or what re-tracking found), and the corrections due
        now applied (this keyframe's pose included)."""
        mapping = self.local_mapping
        assert mapping is not None
        corrections = []
        measurements: tuple[Measurement, ...] = ()
        if self._lost_since is not None or ref is None:
            corrections = mapping.lost()  # a new map: the old one's poses mean nothing here
            self._refined_points = np.zeros((0, 3))
        elif track is not None and track.covariance is not None:
            scale = self.config.covariance_scale
            tracked = Measurement(ref.t, track.T_kf_from_cur.copy(), track.covariance * scale)
            measurements = (tracked, *kf.anchors)
        feats = prep.features
        t0 = time.perf_counter()
        corrections += mapping.keyframe(
            kf.t,
            kf.T_world_from_kf,
            prep.K,
            feats.uv,
            feats.descriptors,
            feats.octave,
            prep.depth,
            measurements,
        )
        self.timings["local_map_wait"] = time.perf_counter() - t0
        for corr in corrections:
            self._apply_correction(corr)

    def _apply_correction(self, corr: Correction) -> None:
        """The local map refined the keyframe at ``corr.t``: every keyframe tracked against
        goes where it says, and the motion model with the newest."""
        seen: set[int] = set()
        refs = [self._kf, *self._anchors, *self._retracker.recent]
        for ref in refs:
            for r in (ref, None if ref is None else ref.dense):
                if r is None or id(r) in seen:
                    continue
                seen.add(id(r))
                r.T_world_from_kf = corr.pose(r.t, r.T_world_from_kf)
        self._retracker.moved(corr.pose)
        m = self._motion
        if m.last_T is not None and m.last_t is not None:
            m.last_T = corr.pose(m.last_t, m.last_T)
        if corr.measurement is not None:
            self._map_measurements.append(corr.measurement)
        self._refined_points = corr.points

    def finish(self) -> None:
        """The stream ended: the local map's last refinements taken (nothing comes after them
        to correct) and its worker stopped."""
        if self.local_mapping is not None:
            for corr in self.local_mapping.finish():
                if corr.measurement is not None:
                    self._map_measurements.append(corr.measurement)

    def take_map_measurements(self) -> tuple[MapMeasurement, ...]:
        """The local map's measurements applied since the last call (for a back end)."""
        out, self._map_measurements = tuple(self._map_measurements), []
        return out

    def report(self) -> dict:
        """What ``run.json`` says of this front end: its local map (cost, window and map
        sizes, its worker), when it has one."""
        return {} if self.local_mapping is None else {"local_map": self.local_mapping.stats()}

    def close(self) -> None:
        if self.local_mapping is not None:
            self.local_mapping.close()

    def _anchor_keyframe(
        self, prep: PreparedFrame, T_world: FloatArray, track: Track | None
    ) -> tuple[FloatArray, tuple[Measurement, ...]]:
        """The new keyframe's pose, fused from its track against the current keyframe and
        new tracks against the keyframes before it (``keyframe_anchors``), and the anchor
        measurements that were fused (a back end needs them as much as this pose did).

        Tracked against the previous keyframe alone, each keyframe inherits that keyframe's
        error plus one step's: a random walk (on the simulated room loop ~3 mm per keyframe,
        mostly lateral translation traded for rotation, which sparse depth barely tells
        apart). Measured against the keyframes before as well, the errors of the keyframes
        it hangs from average. Only visual tracks are anchored (a fallback pose stays).
        """
        cfg = self.config
        old = self._kf
        if (
            cfg.keyframe_anchors <= 0
            or track is None
            or track.method != "vo"
            or track.covariance is None
            or old is None
            or self._lost_since is not None
        ):
            return T_world, ()
        saved = dict(self.timings)
        spent: dict[str, float] = {}
        clock = StageClock(spent)
        candidates = [(T_world, track.covariance)]
        measurements = []
        for kf in self._anchors[-cfg.keyframe_anchors :]:
            T_kf_from_pred = invert_pose(kf.T_world_from_kf) @ T_world
            vision, _ = self._track_visual(prep, kf, T_kf_from_pred, True)
            if vision is None:
                continue
            measured = vision
            if cfg.anchor_joint and vision.inliers < cfg.joint_inliers:
                measured = self._track_joint(prep, kf, vision) or vision
            if measured.covariance is not None:
                T_anchored = kf.T_world_from_kf @ measured.T_kf_from_cur
                candidates.append((T_anchored, measured.covariance))
                scaled = measured.covariance * cfg.covariance_scale
                measurements.append(Measurement(kf.t, measured.T_kf_from_cur.copy(), scaled))
        T_new, used = fuse_poses(T_world, candidates, cfg.anchor_chi2)
        fused = tuple(m for m, u in zip(measurements, used[1:], strict=True) if u)
        clock("anchor")
        # The anchors' stages are counted apart, not as tracking's.
        self.timings.clear()
        self.timings.update(saved, anchor=spent["anchor"])
        self._motion.refined(T_new, prep.frame.t)  # the motion model goes on from it
        return T_new, fused

    # -- tracking -------------------------------------------------------------------------

    def _track(self, prep: PreparedFrame) -> PoseEstimate | None:
        cfg = self.config
        assert self._kf is not None
        t = prep.frame.t
        prediction = self._motion.predict(t, self._lost_since)
        T_pred, hint = prediction.T_world, prediction.hint
        trusted = self._lost_since is None
        # While lost, the prediction still guides matching when the gyro measured the turn
        # (the translation is then constant velocity's, decayed: the wider window).
        guide = trusted or hint is not None
        # The gyro's rotation leaves only the translation to predict: a smaller window.
        self._gate_px = cfg.hint_gate_px if hint is not None and trusted else cfg.gate_px

        attempt = _Attempt(self._kf, invert_pose(self._kf.T_world_from_kf) @ T_pred)
        self._track_vision(prep, attempt, T_pred, guide, trusted)
        # Lost longer than re-initialising waits, the prediction is seconds old: depth ICP
        # from it settles on whatever wall is near (a kidnapped phone "recovered" 2.6 m and
        # 95 deg off), so only vision may bring tracking back then.
        stale = self._lost_since is not None and t - self._lost_since > cfg.reinit_after
        if (
            attempt.track is None
            and self.has_fallback
            and prep.frame.depth is not None
            and not stale
        ):
            attempt.track, why = self._track_fallback(prep, attempt.kf, attempt.T_kf_from_pred)
            attempt.checked_fallback = attempt.track is not None
            if attempt.track is None:
                attempt.reasons.append(why)
        elif attempt.track is None and stale:
            attempt.reasons.append("fallback: the prediction is stale")
        kf, track = attempt.kf, attempt.track
        if (
            cfg.degenerate_mean_at_once
            and track is not None
            and track.method == "fallback"
            and track.info.get("degenerate")
            and not self._motion.last_degenerate
            and hint is None
            and trusted
        ):
            track.T_kf_from_cur = self._motion.free_at_mean_velocity(
                track.T_kf_from_cur, track.covariance, kf.T_world_from_kf, prediction.dt
            )
        if attempt.checked_fallback and track is not None:
            implausible = self._implausible(kf.T_world_from_kf @ track.T_kf_from_cur, t)
            if implausible:
                attempt.reasons.append(f"fallback: {implausible}")
                track = None
        clock = StageClock(self.timings)
        if track is None:
            return self._lost(prep, T_pred, "; ".join(attempt.reasons))
        estimate = self._accept(prep, kf, track, attempt, hint)
        clock("keyframe")
        return estimate

    def _track_vision(
        self, prep: PreparedFrame, attempt: _Attempt, T_pred: FloatArray, guide: bool, trusted: bool
    ) -> None:
        """Vision's part of tracking ``prep`` (predicted at ``T_pred``), into ``attempt``:
        against the keyframe, else a second chance; a plausible pose, unless a weak one is
        overruled by depth (then ICP's) or, from few inliers, solved again with depth."""
        cfg = self.config
        kf = attempt.kf
        reasons = attempt.reasons
        if prep.frame.colour is None:
            reasons.append("no colour")
            return
        if len(prep.features) < cfg.min_features:
            reasons.append(f"too little texture ({len(prep.features)} features)")
            return
        if not kf.visual:
            reasons.append("keyframe has no visual map")
            return
        track, why = self._track_visual(prep, kf, attempt.T_kf_from_pred, guide)
        if track is not None:
            self._retracker.vision_tracked()
        else:
            reasons.append(why)
            found = self._retracker.retrack(
                prep, kf, T_pred, guide, self._gate_px, self.timings, self._implausible
            )
            if found is None:
                found = self._retry_dense(prep, kf, attempt.T_kf_from_pred, guide, reasons)
            if found is not None:
                attempt.kf, track, attempt.retracked = found
                attempt.T_kf_from_pred = invert_pose(attempt.kf.T_world_from_kf) @ T_pred
        if track is None:
            return
        kf = attempt.kf
        # Wrong matches on weak texture can give a confident but absurd pose: then the
        # fallback gets its chance before the frame is declared lost.
        implausible = self._implausible(kf.T_world_from_kf @ track.T_kf_from_cur, prep.frame.t)
        if implausible:
            reasons.append(f"vision: {implausible}")
            return
        if track.inliers < cfg.weak_inliers and trusted:
            prior = self._motion.prior_information(prep.frame.t)
            checked = check_weak_vision(
                prep, kf, attempt.T_kf_from_pred, track, self._fallback, prior, cfg, self.timings
            )
            if checked is not None:
                reasons.append(checked[1])
                dense = None
                if cfg.retry_weak and not attempt.retracked:
                    # Depth overruled weak vision: more features may make it strong.
                    dense = self._retry_dense(prep, kf, attempt.T_kf_from_pred, guide, reasons)
                if dense is not None and dense[1].inliers >= cfg.weak_inliers:
                    attempt.kf, track, attempt.retracked = dense
                else:
                    track = checked[0]
                    attempt.checked_fallback = True
        if track.method == "vo" and track.inliers < cfg.joint_inliers:
            track = self._track_joint(prep, attempt.kf, track) or track
        attempt.track = track

    def _accept(
        self,
        prep: PreparedFrame,
        kf: Keyframe,
        track: Track,
        attempt: _Attempt,
        hint: FloatArray | None,
    ) -> PoseEstimate:
        """The estimate of a tracked frame; the motion model goes on from it, and it becomes
        the keyframe when one is due."""
        cfg = self.config
        t = prep.frame.t
        if track.inlier_uv is not None:
            self.last_inlier_pixels = to_colour_pixels(track.inlier_uv, prep.K, prep.frame)
        state = TrackingState.OK if self._lost_since is None else TrackingState.RECOVERED
        info = dict(track.info)
        info["method"] = track.method
        if attempt.reasons:
            info["vision_failed"] = "; ".join(attempt.reasons)
        found_by = attempt.retracked if track.method == "vo" else ""
        if found_by == DENSE_RETRY:
            info["dense_retry"] = True
        elif found_by:
            info["retracked"] = found_by
        if hint is not None:
            info["rotation_hint"] = True
        if state is TrackingState.RECOVERED:
            info["lost_for_s"] = t - self._lost_since
        self._lost_since = None
        T_world = kf.T_world_from_kf @ track.T_kf_from_cur
        degenerate = bool(track.info.get("degenerate", False))
        self._motion.update(T_world, t, degenerate, track.covariance)
        covariance = None if track.covariance is None else track.covariance * cfg.covariance_scale
        estimate = PoseEstimate(
            t,
            T_world,
            state,
            ref_t=kf.t,
            T_ref_from_cam=track.T_kf_from_cur,
            covariance=covariance,
            inliers=track.inliers,
            info=info,
        )
        # A frame a second chance found becomes the keyframe: the old one no longer tracks,
        # so later frames match this newest view.
        if found_by or needs_keyframe(prep, kf, track, t, cfg):
            snapshot = self._new_keyframe(prep, T_world, track, kf)
            assert self._kf is not None
            # The keyframe's pose may have been refined from the keyframes before it.
            estimate = replace(
                estimate,
                keyframe=True,
                T_world_from_cam=self._kf.T_world_from_kf.copy(),
                anchors=self._kf.anchors,
                snapshot=snapshot,
                map_measurements=self.take_map_measurements(),
            )
        self._retracker.remember_previous(prep, estimate.T_world_from_cam)
        return estimate

    def _track_visual(
        self, prep: PreparedFrame, kf: Keyframe, T_kf_from_pred: FloatArray, guide: bool
    ) -> tuple[Track | None, str]:
        guess = T_kf_from_pred if guide else None
        return track_visual(prep, kf, self.config, guess, self._gate_px, self.timings)

    def _track_joint(self, prep: PreparedFrame, kf: Keyframe, vision: Track) -> Track | None:
        return track_joint(prep, kf, vision, self._fallback, self.config, self.timings)

    def _retry_dense(
        self,
        prep: PreparedFrame,
        kf: Keyframe,
        T_kf_from_pred: FloatArray,
        guide: bool,
        reasons: list[str],
    ) -> tuple[Keyframe, Track, str] | None:
        return self._dense_retry(
            prep, kf, T_kf_from_pred, guide, self._gate_px, reasons, self.timings, self._implausible
        )

    def _implausible(self, T_new: FloatArray, t: float) -> str:
        return self._motion.implausible(T_new, t, self._lost_since)

    # -- the fallback ---------------------------------------------------------------------

    def _track_fallback(
        self, prep: PreparedFrame, kf: Keyframe, T_kf_from_pred: FloatArray
    ) -> tuple[Track | None, str]:
        if self._fallback is not None:
            prior = None
            if isinstance(self._fallback, IcpAligner):
                prior = self._motion.prior_information(prep.frame.t)
            return align_depth(self._fallback, prep, kf, T_kf_from_pred, prior, self.timings)
        # An Odometry fallback: bridge with its motion from the last frame we placed.
        last_T = self._motion.last_T
        if self._fallback_prev is None or self._fallback_now is None or last_T is None:
            return None, "fallback odometry has no motion yet"
        (t0, A), (t1, B) = self._fallback_prev, self._fallback_now
        if abs(t1 - prep.frame.t) > 1e-6:
            return None, "fallback odometry gave no estimate for this frame"
        T_world = last_T @ invert_pose(A) @ B
        T = invert_pose(kf.T_world_from_kf) @ T_world
        return Track(T, None, 0, "fallback-odometry", {"fallback_dt": t1 - t0}), ""

    def _feed_fallback_odometry(self, frame: RgbdFrame) -> None:
        if self._fallback_odometry is None:
            return
        estimate = self._fallback_odometry.process(frame)
        last_t = self._motion.last_t
        if estimate is not None and estimate.state in (TrackingState.OK, TrackingState.RECOVERED):
            # The fallback's previous pose is kept only when it was taken at our last frame.
            if (
                self._fallback_now is not None
                and last_t is not None
                and abs(self._fallback_now[0] - last_t) < 1e-6
            ):
                self._fallback_prev = self._fallback_now
            else:
                self._fallback_prev = None
            self._fallback_now = (estimate.t, estimate.T_world_from_cam)
        else:
            self._fallback_prev = self._fallback_now = None

    # -- losing track ---------------------------------------------------------------------

    def _lost(self, prep: PreparedFrame, T_pred: FloatArray, reason: str) -> PoseEstimate:
        cfg = self.config
        t = prep.frame.t
        if self._lost_since is None:
            last_t = self._motion.last_t
            self._lost_since = last_t if last_t is not None else t
        info: dict = {"reason": reason or "tracking failed", "lost_since": self._lost_since}
        snapshot = None
        # Keep predicting from the last good pose (the prediction is not a measurement).
        if t - self._lost_since > cfg.reinit_after and (
            prep.frame.colour is not None and prep.depth_count >= cfg.min_inliers
        ):
            # Give up on the old keyframe: a new map starts here, at the predicted pose.
            snapshot = self._new_keyframe(prep, T_pred)
            self._motion.restart(T_pred, t)
            self._lost_since = t
            info["reinitialised"] = True
        return PoseEstimate(
            t,
            T_pred,
            TrackingState.LOST,
            keyframe=snapshot is not None,
            info=info,
            snapshot=snapshot,
        )
