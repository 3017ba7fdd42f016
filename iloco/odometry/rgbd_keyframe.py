"""What the RGB-D front end tracks with: prepared frames, keyframes, tracks, and when a new
keyframe is due.

A frame is made ready once (:func:`prepare_frame`: ORB on the working picture, LiDAR depth
at each feature) and then tracked against a :class:`Keyframe`: the features of a view that
have depth, 3D in its camera frame, indexed for matching. One type serves every reference
the front end tracks against (its keyframe, the previous frame, recent keyframes, the dense
retry's view): tracking does not care which one it is. These types and the small geometry
on them live apart from the tracking and from :class:`~iloco.odometry.rgbd.RgbdOdometry`,
so that loop closure and relocalisation can build a reference from a
:class:`~iloco.estimates.KeyframeSnapshot` (:func:`reference_from_snapshot`) without a
front end.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from iloco.estimates import KeyframeSnapshot, Measurement
from iloco.odometry.features import Features, LshIndex, OrbExtractor
from iloco.odometry.joint import VisualTerms
from iloco.odometry.normals import jit_cached
from iloco.odometry.pose_solvers import relative_motion
from iloco.odometry.settings import RgbdVoConfig
from iloco.types import Intrinsics, RgbdFrame

FloatArray = NDArray[np.float64]


@dataclass
class PreparedFrame:
    """A frame made ready for tracking: its features and their depth."""

    frame: RgbdFrame
    K: Intrinsics  # of the working picture (features' pixel frame)
    features: Features
    points: FloatArray  # (N, 3) camera-frame points, NaN where no depth
    depth: FloatArray  # (N,) depth at each feature, NaN where none

    @property
    def depth_count(self) -> int:
        """How many features have depth."""
        return int(np.isfinite(self.depth).sum())

    def can_be_reference(self, config: RgbdVoConfig) -> bool:
        """Whether vision could track against this frame: colour, and enough features
        with depth to make ``min_inliers`` (at least one)."""
        return self.frame.colour is not None and self.depth_count >= max(config.min_inliers, 1)


@dataclass
class Keyframe:
    """A view frames are tracked against: a keyframe, or any frame made a reference.

    ``features`` and ``points`` hold only the features with depth (``points`` (M, 3) in
    its camera frame); without them (``index`` None) it is a depth-only keyframe, which
    only the fallback (depth ICP) tracks against.
    """

    t: float
    T_world_from_kf: FloatArray
    frame: RgbdFrame
    K: Intrinsics | None
    features: Features | None  # only those with depth
    points: FloatArray  # (M, 3) in the keyframe camera frame
    index: LshIndex | None
    #: Inliers of the first frame tracked against this keyframe (the overlap's 100 %).
    first_inliers: int | None = None
    #: The same view detected with more features (the dense retry), built when first needed.
    dense: Keyframe | None = None
    #: Dense retries against this keyframe that failed.
    retry_failures: int = 0
    #: Its measurements against the keyframes before its reference that its pose was fused
    #: from (``keyframe_anchors``), for the back end.
    anchors: tuple[Measurement, ...] = ()

    @property
    def visual(self) -> bool:
        return self.index is not None and len(self.points) > 0

    @classmethod
    def depth_only(cls, frame: RgbdFrame, T_world: FloatArray) -> Keyframe:
        """A keyframe without a visual map (no colour, or too little depth at features)."""
        return cls(frame.t, T_world.copy(), frame, None, None, np.zeros((0, 3)), None)


@dataclass
class Track:
    """What one tracking attempt found: the pose against its reference and how."""

    T_kf_from_cur: FloatArray
    covariance: FloatArray | None
    inliers: int
    method: str
    info: dict
    #: Inlier keypoints (N, 2) in the working picture's pixels (visual tracks only).
    inlier_uv: FloatArray | None = None
    #: The matches the visual pose was refined on (visual tracks only), for a joint solve.
    visual: VisualTerms | None = None


# -- preparation ------------------------------------------------------------------------------


def prepare_frame(
    frame: RgbdFrame,
    config: RgbdVoConfig,
    extractor: OrbExtractor,
    timings: dict[str, float],
) -> PreparedFrame:
    """``frame`` made ready for tracking: its colour shrunk to ``max_width`` (the working
    picture), ORB features on it and the depth at each. Depends on the frame and the
    configuration only, so it may run ahead on another thread. Stage seconds go to
    ``timings``."""
    clock = StageClock(timings)
    if frame.colour is None:
        K = frame.intrinsics
        empty = extractor.detect(np.zeros((8, 8), np.uint8))
        return PreparedFrame(frame, K, empty, np.zeros((0, 3)), np.zeros(0))
    gray = cv2.cvtColor(frame.colour, cv2.COLOR_RGB2GRAY)
    K = frame.intrinsics
    if gray.shape[1] > config.max_width:
        w = config.max_width
        h = int(round(gray.shape[0] * w / gray.shape[1]))
        gray = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
        K = K.scaled(w, h)
    clock("grey")
    features = extractor.detect(gray)
    clock("orb")
    z = depth_at(features.uv, K, frame, config)
    points = np.stack(
        [(features.uv[:, 0] - K.cx) / K.fx * z, (features.uv[:, 1] - K.cy) / K.fy * z, z], 1
    )
    clock("depth")
    return PreparedFrame(frame, K, features, points, z)


def depth_at(
    uv: FloatArray,
    K: Intrinsics,
    frame: RgbdFrame,
    config: RgbdVoConfig,
) -> FloatArray:
    """Depth (m) at pixels ``uv`` of a picture with intrinsics ``K``; NaN where unusable.

    Colour and depth differ in size: pixels map through the intrinsics (same camera, another
    resolution), not by a fixed factor. Depth is interpolated bilinearly between the four
    nearest depth pixels (on a slanted wall the nearest pixel alone is millimetres off), and
    dropped where any of the 3x3 pixels around it lacks depth, has low LiDAR confidence or
    differs by more than ``depth_edge`` (relative): there colour and depth disagree.
    """
    n = len(uv)
    if frame.depth is None or n == 0:
        return np.full(n, np.nan)
    D = frame.depth_intrinsics
    ud = (uv[:, 0] - K.cx) / K.fx * D.fx + D.cx
    vd = (uv[:, 1] - K.cy) / K.fy * D.fy + D.cy
    depth = np.ascontiguousarray(frame.depth, dtype=np.float32)
    if frame.confidence is not None and config.min_confidence > 0:
        conf = np.ascontiguousarray(frame.confidence, dtype=np.uint8)
        min_conf = int(config.min_confidence)
    else:
        conf = np.zeros((1, 1), np.uint8)
        min_conf = 0
    return _depth_at_kernel(
        ud, vd, depth, conf, min_conf, config.min_depth, config.max_depth, config.depth_edge
    )


@jit_cached
def _depth_at_kernel(ud, vd, depth, conf, min_conf, min_depth, max_depth, edge):
    h, w = depth.shape
    out = np.full(ud.shape[0], np.nan)
    for k in range(ud.shape[0]):
        if not (np.isfinite(ud[k]) and np.isfinite(vd[k])):
            continue
        iu = int(np.rint(ud[k]))
        iv = int(np.rint(vd[k]))
        if iu < 1 or iu >= w - 1 or iv < 1 or iv >= h - 1:
            continue
        lo, hi = np.inf, -np.inf
        good = True
        for dv in range(-1, 2):
            for du in range(-1, 2):
                z = depth[iv + dv, iu + du]
                if not np.isfinite(z) or (min_conf > 0 and conf[iv + dv, iu + du] < min_conf):
                    good = False
                lo = min(lo, z)
                hi = max(hi, z)
        z_mid = depth[iv, iu]
        if not good or z_mid < min_depth or z_mid > max_depth or hi - lo > edge * z_mid:
            continue
        # Bilinear between the four depth pixels around (ud, vd), all inside the 3x3 patch.
        u0 = int(np.floor(ud[k]))
        v0 = int(np.floor(vd[k]))
        au = ud[k] - u0
        av = vd[k] - v0
        out[k] = (1 - av) * ((1 - au) * depth[v0, u0] + au * depth[v0, u0 + 1]) + av * (
            (1 - au) * depth[v0 + 1, u0] + au * depth[v0 + 1, u0 + 1]
        )
    return out


# -- references and snapshots -----------------------------------------------------------------


def reference_keyframe(prep: PreparedFrame, T_world: FloatArray, config: RgbdVoConfig) -> Keyframe:
    """A prepared frame as a tracking reference: its features with depth, indexed."""
    has = np.isfinite(prep.depth)
    feats = prep.features.subset(np.flatnonzero(has))
    return Keyframe(
        prep.frame.t,
        T_world.copy(),
        prep.frame,
        prep.K,
        feats,
        prep.points[has],
        LshIndex(feats.descriptors, config.match),
    )


def keyframe_snapshot(prep: PreparedFrame, T_world: FloatArray) -> KeyframeSnapshot:
    """A new keyframe as the front end hands it out: its stamp and pose, the frame, and
    copies of every feature (those without depth too, NaN points), never the arrays the
    front end goes on tracking with."""
    return KeyframeSnapshot(
        t=prep.frame.t,
        T_world_from_cam=np.array(T_world, dtype=float, copy=True),
        frame=prep.frame,
        K=prep.K,
        keypoints=np.array(prep.features.uv, dtype=np.float32, copy=True).reshape(-1, 2),
        descriptors=np.array(prep.features.descriptors, dtype=np.uint8, copy=True).reshape(-1, 32),
        points_cam=np.array(prep.points, dtype=float, copy=True).reshape(-1, 3),
    )


def prepared_from_features(
    frame: RgbdFrame, K: Intrinsics, keypoints, descriptors, points_cam
) -> PreparedFrame:
    """Features handed out earlier (a snapshot's, a stored keyframe's) made ready for
    tracking again. They keep no pyramid levels or scores: those are zero, which tracking
    reads only of the *frame* it tracks (it weighs the frame's keypoints by their level)."""
    uv = np.asarray(keypoints, dtype=float).reshape(-1, 2)
    n = len(uv)
    features = Features(
        uv,
        np.ascontiguousarray(descriptors, dtype=np.uint8).reshape(n, 32),
        np.zeros(n, np.int32),
        np.zeros(n, np.float32),
    )
    points = np.asarray(points_cam, dtype=float).reshape(n, 3)
    depth = np.where(np.isfinite(points).all(axis=1), points[:, 2], np.nan)
    return PreparedFrame(frame, K, features, points, depth)


def reference_from_snapshot(snapshot: KeyframeSnapshot, config: RgbdVoConfig) -> Keyframe | None:
    """A keyframe snapshot as a tracking reference (:func:`reference_keyframe` on the
    snapshot's features, :func:`prepared_from_features`); None when it has no
    working-picture intrinsics."""
    if snapshot.K is None:
        return None
    prep = prepared_from_features(
        snapshot.frame, snapshot.K, snapshot.keypoints, snapshot.descriptors, snapshot.points_cam
    )
    return reference_keyframe(prep, np.asarray(snapshot.T_world_from_cam, float), config)


# -- keyframe decisions -----------------------------------------------------------------------


def needs_keyframe(
    prep: PreparedFrame, kf: Keyframe, track: Track, t: float, config: RgbdVoConfig
) -> bool:
    """Whether the frame just tracked (``track`` against ``kf``) should become the keyframe.

    A visual keyframe is replaced when the frame sees much less of it than the first frame
    tracked against it did (whose inliers this records on ``kf``), or the camera moved,
    turned or waited too far from it; weak texture needs the overlap to fall further. While
    only the fallback tracks, the keyframe (its depth) is kept until the camera has moved
    on: a new one per frame would add each frame's error up.
    """
    cfg = config
    has_depth = prep.depth_count
    can_be = prep.frame.colour is not None and has_depth >= cfg.min_inliers
    if not can_be:
        # Depth-only frames become (ICP) keyframes only when the visual map is far behind.
        if track.method == "vo" or prep.frame.depth is None:
            return False
        dist, angle = relative_motion(np.eye(4), track.T_kf_from_cur)
        return (
            dist > cfg.keyframe_translation or np.degrees(angle) > cfg.keyframe_rotation_deg
        ) and not kf.visual
    if not kf.visual:
        return True  # a picture with texture after depth-only keyframes: map it
    if track.method != "vo":
        # Vision failed against this keyframe but the fallback tracks: keep the keyframe
        # (its depth) until the camera has moved on, then map afresh here.
        dist, angle = relative_motion(np.eye(4), track.T_kf_from_cur)
        return (
            dist > cfg.fallback_keyframe_translation
            or np.degrees(angle) > cfg.fallback_keyframe_rotation_deg
            or t - kf.t > cfg.fallback_keyframe_interval
        )
    if kf.first_inliers is None:
        kf.first_inliers = track.inliers
    dist, angle = relative_motion(np.eye(4), track.T_kf_from_cur)
    too_few = track.inliers < cfg.keyframe_min_inliers
    if too_few and cfg.keyframe_weak_overlap is not None:
        too_few = track.inliers < cfg.keyframe_weak_overlap * (kf.first_inliers or 0)
    return (
        too_few
        or track.inliers < cfg.keyframe_overlap * (kf.first_inliers or track.inliers)
        or dist > cfg.keyframe_translation
        or np.degrees(angle) > cfg.keyframe_rotation_deg
        or t - kf.t > cfg.keyframe_interval
    )


# -- geometry on a reference's points ---------------------------------------------------------


def project(T_cam_from_ref: FloatArray, points: FloatArray, K: FloatArray) -> FloatArray:
    """Pixels (M, 2) of a reference's points (M, 3) seen by a camera at ``T_cam_from_ref``
    with camera matrix ``K`` (3x3); NaN for points behind it."""
    Pc = points @ T_cam_from_ref[:3, :3].T + T_cam_from_ref[:3, 3]
    z = Pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zi = np.where(z > 1e-6, 1.0 / z, np.nan)
    return np.stack([K[0, 0] * Pc[:, 0] * zi + K[0, 2], K[1, 1] * Pc[:, 1] * zi + K[1, 2]], 1)


def view_overlap(T_cam_from_ref: FloatArray, points: FloatArray, K: Intrinsics) -> float:
    """The fraction of a reference's points (M, 3, in its camera frame) that a camera at
    ``T_cam_from_ref`` sees in front of it and inside its picture (0 without points): how
    much of the reference's view is still in this one."""
    if len(points) == 0:
        return 0.0
    uv = project(T_cam_from_ref, points, K.matrix)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
    return float(np.mean(inside))


def to_colour_pixels(uv: FloatArray, K: Intrinsics, frame: RgbdFrame) -> FloatArray:
    """Pixels of the working picture (intrinsics ``K``) in the frame's colour picture."""
    C = frame.intrinsics
    return np.stack(
        [(uv[:, 0] - K.cx) / K.fx * C.fx + C.cx, (uv[:, 1] - K.cy) / K.fy * C.fy + C.cy], axis=1
    )


class StageClock:
    """Adds the seconds since the last call to a named stage (per-stage benchmark times)."""

    def __init__(self, into: dict[str, float]) -> None:
        self._now = time.perf_counter
        self._into = into
        self._t = self._now()

    def __call__(self, stage: str) -> None:
        t = self._now()
        self._into[stage] = self._into.get(stage, 0.0) + t - self._t
        self._t = t
