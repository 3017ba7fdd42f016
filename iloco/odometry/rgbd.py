"""RGB-D visual odometry: ORB features with LiDAR depth, tracked against a keyframe.

Each colour frame is matched against the current keyframe's map points (its features with
valid depth, 3D in the keyframe's camera frame). Two robust solvers propose a pose — RANSAC
Kabsch on 3D-3D matches and PnP-RANSAC on 3D-2D matches — and the one more matches agree
with is refined by robust Gauss-Newton on reprojection and depth residuals, which also gives
the covariance the back end needs. Tracking against a keyframe rather than the previous
frame means that while the camera stays near a keyframe, errors do not add up frame by
frame; a new keyframe is also tracked against the keyframe before the previous one and its
pose fused from both tracks (:func:`iloco.odometry.local_map.fuse_poses`), so errors do not
add up keyframe by keyframe either. A constant-velocity prediction narrows matching to
windows around where the map points should appear.

Frames without colour, or with too little texture, go to a fallback aligner (depth ICP)
against the keyframe's depth; when there is none, or it fails too, the frame is reported
``LOST`` with the reason, the pose is the prediction, and the next frames try the last
keyframe again (``RECOVERED`` when they succeed). A visual pose that is implausibly fast goes
to the fallback too; one from few inliers is checked against depth ICP and replaced by ICP's
when the two disagree beyond their covariances (chi-square). A visual pose from fewer than
``joint_inliers`` inliers is then solved again with the depth (:mod:`iloco.odometry.joint`:
reprojection and point-to-plane residuals in one robust Gauss-Newton): a few texture patches
leave rotation and translation along the wall entangled, which the planes in view fix. Depth
ICP holds to the constant-velocity prediction as a soft prior (a plain wall leaves directions
it cannot see), keeps its keyframe until the camera has moved on, and after a degenerate
alignment the prediction's velocity fades in the directions ICP could not see (toward the
mean velocity of the frames that measured them: a walk goes on): those were predicted, not
measured; the step from a degenerate pose is not velocity in the directions it left free
(it is the correction of the prediction). Weak frames make a new keyframe only once they
also see much less of it.

A frame that vision cannot track against its keyframe is tried against the previous frame
and the last few keyframes (relocalisation) before the fallback or a loss; when one of them
tracks it well, it becomes the keyframe. When none does (or depth overrules a weak pose),
the frame and its keyframe are detected again with more features (``retry_features_factor``;
the keyframe's once) and tracked once more: a wide step leaves a small overlap, whose share
of a capped detection can be too few; the retry's pose stands only when the keyframe's view
has mostly left the picture (otherwise the texture is weak, not the overlap small). Sources
whose frame times are invented turn the speed checks off (:func:`config_for_source`).
A weak visual pose that ICP from the prediction
contradicts is checked by ICP from the visual pose too: ICP converges only near its start.
A caller with a gyro may pass the rotation since the previous frame
(``process(frame, rotation_hint=R)``, :func:`gyro_rotation`): the prediction takes it.

World frame: the first keyframe's camera frame (or ``initial_pose`` when given): vision alone
cannot know gravity.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from iloco.geometry import invert_pose, se3_exp, se3_log, so3_exp
from iloco.odometry.base import Measurement, Odometry, PoseEstimate, TrackingState
from iloco.odometry.features import (
    Features,
    LshIndex,
    OrbExtractor,
    guided_match,
    match,
)
from iloco.odometry.joint import VisualTerms, icp_depth_stages, joint_refine
from iloco.odometry.local_map import fuse_poses
from iloco.odometry.normals import jit_cached
from iloco.odometry.pose_solvers import (
    pnp_ransac,
    pose_chi2,
    ransac_rigid,
    refine_pose,
    relative_motion,
    reprojection_errors,
)
from iloco.odometry.settings import RgbdVoConfig
from iloco.pipeline.prefetch import PreparedFrames
from iloco.types import Event, Intrinsics, RgbdFrame, Trajectory

FloatArray = NDArray[np.float64]

#: What a fallback aligner is called with: the keyframe's frame, this frame, and the
#: predicted ``T_ref_from_cur``; it returns ``(T_ref_from_cur, covariance or None, info)``
#: or None when it cannot align them.
FrameAligner = Callable[
    [RgbdFrame, RgbdFrame, FloatArray], "tuple[FloatArray, FloatArray | None, dict] | None"
]


@dataclass
class _FramePrep:
    """A frame made ready for tracking: features and their depth."""

    frame: RgbdFrame
    K: Intrinsics  # of the working picture (features' pixel frame)
    features: Features
    points: FloatArray  # (N, 3) camera-frame points, NaN where no depth
    depth: FloatArray  # (N,) depth at each feature, NaN where none


@dataclass
class _Keyframe:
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
    dense: _Keyframe | None = None
    #: Dense retries against this keyframe that failed.
    retry_failures: int = 0
    #: Its measurements against the keyframes before its reference that its pose was fused
    #: from (``keyframe_anchors``), for the back end.
    anchors: tuple[Measurement, ...] = ()

    @property
    def visual(self) -> bool:
        return self.index is not None and len(self.points) > 0


@dataclass
class _Track:
    """What one tracking attempt found."""

    T_kf_from_cur: FloatArray
    covariance: FloatArray | None
    inliers: int
    method: str
    info: dict
    #: Inlier keypoints (N, 2) in the working picture's pixels (visual tracks only).
    inlier_uv: FloatArray | None = None
    #: The matches the visual pose was refined on (visual tracks only), for a joint solve.
    visual: VisualTerms | None = None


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


def _predict(
    T_prev: FloatArray, xi: FloatArray, dt: float, R_prev_from_cur: FloatArray | None = None
) -> FloatArray:
    """Constant-velocity prediction: ``T_prev exp(xi dt)`` with body-frame velocity ``xi``;
    with a measured rotation ``R_prev_from_cur`` (the gyro's) it replaces the predicted
    rotation, and the translation stays constant velocity's."""
    step = se3_exp(xi * dt)
    if R_prev_from_cur is not None:
        step[:3, :3] = R_prev_from_cur
    return T_prev @ step


def gyro_rotation(
    times: FloatArray,
    rates: FloatArray,
    t0: float,
    t1: float,
    bias: FloatArray | None = None,
    R_cam_from_dev: FloatArray | None = None,
) -> FloatArray:
    """The camera's rotation ``R_cam(t0)_from_cam(t1)`` from gyro samples: a rotation hint
    for :meth:`RgbdOdometry.process`.

    ``times`` (N,) and ``rates`` (N, 3) rad/s in the device frame, on the frames' clock; each
    rate, less ``bias``, holds from its sample until the next (the last one until ``t1``;
    the one before ``t0`` from ``t0``). ``R_cam_from_dev`` turns the device rotation into
    camera axes (``R_cam R_dev R_cam^T``; identity when None).
    """
    times = np.asarray(times, dtype=float)
    rates = np.asarray(rates, dtype=float).reshape(-1, 3)
    b = np.zeros(3) if bias is None else np.asarray(bias, dtype=float)
    R = np.eye(3)
    ends = np.append(times[1:], np.inf)
    for k in range(len(times)):
        start, end = max(times[k], t0), min(ends[k], t1)
        if end > start:
            R = R @ so3_exp((rates[k] - b) * (end - start))
    if R_cam_from_dev is None:
        return R
    C = np.asarray(R_cam_from_dev, dtype=float)
    return C @ R @ C.T


def _reference_keyframe(prep: _FramePrep, T_world: FloatArray, config: RgbdVoConfig) -> _Keyframe:
    """A frame as a tracking reference (its features with depth, indexed), not a keyframe."""
    has = np.isfinite(prep.depth)
    feats = prep.features.subset(np.flatnonzero(has))
    return _Keyframe(
        prep.frame.t,
        T_world.copy(),
        prep.frame,
        prep.K,
        feats,
        prep.points[has],
        LshIndex(feats.descriptors, config.match),
    )


class IcpAligner:
    """Depth ICP (:mod:`iloco.odometry.icp`) as a :data:`FrameAligner`.

    The keyframe's depth pyramid is built once and reused for every frame tracked against
    it. ``min_inliers``/``ok`` and degeneracy come from ICP's own result: a degenerate
    alignment is accepted (ICP keeps the prediction in the free directions) but flagged.
    """

    def __init__(self, config=None) -> None:
        from iloco.odometry import icp  # optional module, imported when used

        self._icp = icp
        self.config = config or icp.IcpConfig()
        #: The last few reference frames' pyramids (a new keyframe is also aligned to the
        #: keyframes before it: ``keyframe_anchors``), frames held: an id could be reused.
        self._refs: list[tuple[RgbdFrame, object]] = []
        self._cur_frame: RgbdFrame | None = None
        self._cur_pyramid = None

    def pyramids(self, ref: RgbdFrame, cur: RgbdFrame):
        """The depth pyramids of ``ref`` and ``cur``, each built once (a frame checked by ICP
        and then solved jointly is not prepared twice)."""
        icp, cfg = self._icp, self.config
        ref_pyramid = next((p for f, p in self._refs if f is ref), None)
        if ref_pyramid is None and ref is self._cur_frame:
            ref_pyramid = self._cur_pyramid  # a new keyframe: its pyramid was just built
        if ref_pyramid is None:
            ref_pyramid = icp.prepare(ref.depth, ref.depth_intrinsics, ref.confidence, cfg)
        self._refs = [(f, p) for f, p in self._refs if f is not ref][-3:] + [(ref, ref_pyramid)]
        if self._cur_frame is not cur:
            self._cur_pyramid = icp.prepare(cur.depth, cur.depth_intrinsics, cur.confidence, cfg)
            self._cur_frame = cur
        return ref_pyramid, self._cur_pyramid

    def __call__(
        self,
        ref: RgbdFrame,
        cur: RgbdFrame,
        T_init: FloatArray,
        prior_information: FloatArray | None = None,
    ):
        """Align ``cur`` to ``ref`` from ``T_init``; ``prior_information`` (6x6, right tangent
        at ``T_init``) makes the prediction a soft prior, so that weakly observed directions
        lean on the motion model instead of following depth noise."""
        if ref.depth is None or cur.depth is None:
            return None
        icp, cfg = self._icp, self.config
        ref_pyr, cur_pyr = self.pyramids(ref, cur)
        result = icp.icp_align_pyramids(ref_pyr, cur_pyr, T_init, cfg, prior_information)
        if not result.ok:
            return None
        info = {
            "inliers": int(result.inliers),
            "icp_rmse": float(result.rmse),
            "degenerate": bool(result.degenerate),
            "icp_valid_points": int(result.info.get("valid_points", 0)),
        }
        return np.asarray(result.T_ref_from_cur, float), np.asarray(result.covariance), info


def icp_fallback() -> FrameAligner | None:
    """HOOK: the depth-ICP aligner when :mod:`iloco.odometry.icp` is there, else None."""
    try:
        return IcpAligner()
    except (ImportError, AttributeError):
        return None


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
    ) -> None:
        self.config = config or RgbdVoConfig()
        self._extractor = OrbExtractor(self.config.orb)
        self._dense_extractor: OrbExtractor | None = None  # the dense retry's, when needed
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
        self._kf: _Keyframe | None = None
        self._anchors: list[_Keyframe] = []  # the keyframes before the current one
        self._times: list[float] = []
        self._poses: list[FloatArray] = []
        self._last_t: float | None = None
        self._last_T: FloatArray | None = None
        self._velocity = np.zeros(6)  # body-frame twist (omega, v) per second
        self._mean_velocity = np.zeros(6)  # its slow mean over measured frames
        self._lost_since: float | None = None
        self._last_degenerate = False
        self._free_projector: FloatArray | None = None  # see _free_directions
        self._fallback_prev: tuple[float, FloatArray] | None = None
        self._fallback_now: tuple[float, FloatArray] | None = None
        #: Relocalisation references: keyframes before the current one (newest last), and
        #: the last tracked frame (made a reference only when needed).
        self._recent: list[_Keyframe] = []
        self._prev: tuple[_FramePrep, FloatArray] | None = None
        self._prev_ref: _Keyframe | None = None
        #: The rotation hints' product since the last placed frame (camera at ``_last_t``
        #: from this camera); None when a frame in between came without one.
        self._hint_R: FloatArray | None = None
        self._gate_px = self.config.gate_px  # this frame's guided window
        #: Per-stage seconds of the last frame (for benchmarks).
        self.timings: dict[str, float] = {}
        self.keyframes: list[float] = []
        #: The last frame's inlier keypoints (N, 2) in colour pixels, or None (a frame not
        #: tracked by vision): for a live viewer. Only the last frame's: memory stays flat.
        self.last_inlier_pixels: FloatArray | None = None
        #: Frames made ready ahead by :meth:`prepare` (a worker thread), with their timings.
        self._prepared: PreparedFrames[tuple[_FramePrep, dict[str, float]]] = PreparedFrames()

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
        self._take_hint(rotation_hint)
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
        """The current keyframe's map points (M, 3) in the world frame (empty without a
        visual keyframe): what a live viewer draws as the local map."""
        kf = self._kf
        if kf is None or not kf.visual:
            return np.zeros((0, 3))
        R, t = kf.T_world_from_kf[:3, :3], kf.T_world_from_kf[:3, 3]
        return kf.points @ R.T + t

    def trajectory(self) -> Trajectory:
        """Every estimate so far (lost frames included, at their predicted poses)."""
        poses = np.array(self._poses).reshape(-1, 4, 4)
        return Trajectory(np.array(self._times), poses, {"mode": self.mode, "source": "rgbd-vo"})

    # -- preparation ----------------------------------------------------------------------

    def prepare(self, frame: RgbdFrame) -> None:
        """HOOK (prefetch, :func:`iloco.pipeline.prefetched`): make ``frame`` ready for
        :meth:`process` ahead, on a worker thread while the frame before is tracked.

        The preparation (ORB, depth at the features) depends on the frame and the
        configuration only, so the estimates are the same with or without it. One thread
        at a time may call it.
        """
        timings: dict[str, float] = {}
        self._prepared.put(frame, (self._prepare(frame, timings), timings))

    def _prepare(
        self,
        frame: RgbdFrame,
        timings: dict[str, float] | None = None,
        extractor: OrbExtractor | None = None,
    ) -> _FramePrep:
        clock = _Clock(self.timings if timings is None else timings)
        extractor = extractor or self._extractor
        if frame.colour is None:
            K = frame.intrinsics
            empty = extractor.detect(np.zeros((8, 8), np.uint8))
            return _FramePrep(frame, K, empty, np.zeros((0, 3)), np.zeros(0))
        gray = cv2.cvtColor(frame.colour, cv2.COLOR_RGB2GRAY)
        K = frame.intrinsics
        if gray.shape[1] > self.config.max_width:
            w = self.config.max_width
            h = int(round(gray.shape[0] * w / gray.shape[1]))
            gray = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
            K = K.scaled(w, h)
        clock("grey")
        features = extractor.detect(gray)
        clock("orb")
        z = depth_at(features.uv, K, frame, self.config)
        points = np.stack(
            [(features.uv[:, 0] - K.cx) / K.fx * z, (features.uv[:, 1] - K.cy) / K.fy * z, z], 1
        )
        clock("depth")
        return _FramePrep(frame, K, features, points, z)

    def _anchor_keyframe(
        self, prep: _FramePrep, T_world: FloatArray, track: _Track | None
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
        clock = _Clock(spent)
        candidates = [(T_world, track.covariance)]
        measurements = []
        for kf in self._anchors[-cfg.keyframe_anchors :]:
            T_kf_from_pred = invert_pose(kf.T_world_from_kf) @ T_world
            vision, _ = self._track_visual(prep, kf, T_kf_from_pred, True)
            if vision is None:
                continue
            measured = vision
            if cfg.anchor_joint and vision.inliers < cfg.joint_inliers:
                measured = self._track_joint(prep, kf, T_kf_from_pred, vision) or vision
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
        if self._last_t == prep.frame.t and self._last_T is not None:
            self._last_T = T_new.copy()  # the motion model goes on from the fused pose
        return T_new, fused

    def _make_keyframe(
        self, prep: _FramePrep, T_world: FloatArray, track: _Track | None = None
    ) -> _Keyframe:
        has = np.isfinite(prep.depth)
        visual = prep.frame.colour is not None and int(has.sum()) >= self.config.min_inliers
        old = self._kf
        if self._kf is None or self._lost_since is not None:
            self._anchors = []  # a new map: nothing before it to anchor to
        if visual:
            T_world, anchors = self._anchor_keyframe(prep, T_world, track)
            kf = _reference_keyframe(prep, T_world, self.config)
            kf.anchors = anchors
        else:
            kf = _Keyframe(
                prep.frame.t, T_world.copy(), prep.frame, None, None, np.zeros((0, 3)), None
            )
        n_anchors = self.config.keyframe_anchors
        if n_anchors > 0 and old is not None and old.visual and self._lost_since is None:
            self._anchors = [*self._anchors, old][-n_anchors:]
        n_recent = self.config.relocalise_keyframes if self.config.relocalise else 0
        if n_recent > 0 and old is not None and old.visual:
            self._recent = [*self._recent, old][-n_recent:]
        self.keyframes.append(prep.frame.t)
        return kf

    def _initialise(self, prep: _FramePrep) -> PoseEstimate | None:
        can_see = prep.frame.colour is not None and np.isfinite(prep.depth).sum() >= max(
            self.config.min_inliers, 1
        )
        if not can_see and (prep.frame.depth is None or not self.has_fallback):
            return None  # nothing to anchor a map on yet
        self._kf = self._make_keyframe(prep, self._T0)
        self._last_t, self._last_T = prep.frame.t, self._T0.copy()
        self._placed()
        self._times.append(prep.frame.t)
        self._poses.append(self._T0.copy())
        return PoseEstimate(
            prep.frame.t,
            self._T0.copy(),
            TrackingState.INITIALISING,
            keyframe=True,
            inliers=int(np.isfinite(prep.depth).sum()),
            info={"method": "init", "visual_keyframe": self._kf.visual},
        )

    @property
    def has_fallback(self) -> bool:
        """Whether frames vision cannot track have somewhere to go (ICP or another aligner)."""
        return self._fallback is not None or self._fallback_odometry is not None

    # -- rotation hints -------------------------------------------------------------------

    def _take_hint(self, rotation_hint: FloatArray | None) -> None:
        """Chain this frame's hint onto those since the last placed frame (or break it)."""
        if rotation_hint is None or self._hint_R is None:
            self._hint_R = None
            return
        R = np.asarray(rotation_hint, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"rotation_hint must be a finite 3x3 rotation, got {R.shape}")
        self._hint_R = self._hint_R @ R

    def _placed(self) -> None:
        """A pose was placed at ``_last_t``: hints start again from it."""
        self._hint_R = np.eye(3)

    # -- tracking -------------------------------------------------------------------------

    def _track(self, prep: _FramePrep) -> PoseEstimate | None:
        cfg = self.config
        kf = self._kf
        assert kf is not None and self._last_T is not None and self._last_t is not None
        t = prep.frame.t
        dt = t - self._last_t
        velocity = self._velocity
        if self._lost_since is not None:
            velocity = velocity * np.exp(-(t - self._lost_since) / cfg.lost_velocity_decay)
        elif self._last_degenerate and cfg.degenerate_velocity_decay > 0:
            # The last pose came from a degenerate alignment, which kept the prediction in
            # the directions it could not see: that velocity was never measured, so it
            # fades, instead of carrying one bad step on through a whole plain wall.
            fade = 1.0 - np.exp(-dt / cfg.degenerate_velocity_decay)
            P = self._free_projector
            if cfg.degenerate_decay_free_only and P is not None:
                # Only in the directions the alignment could not see: the others were
                # measured (e.g. the walk toward a wall).
                velocity = _fade_toward(velocity, self._velocity_target(), P, fade)
            else:
                velocity = velocity * (1.0 - fade)
        hint = self._hint_R
        T_pred = _predict(self._last_T, velocity, dt, hint)
        T_kf_from_pred = invert_pose(kf.T_world_from_kf) @ T_pred
        trusted = self._lost_since is None
        # While lost, the prediction still guides matching when the gyro measured the turn
        # (the translation is then constant velocity's, decayed: the wider window).
        guide = trusted or hint is not None
        # The gyro's rotation leaves only the translation to predict: a smaller window.
        self._gate_px = cfg.hint_gate_px if hint is not None and trusted else cfg.gate_px
        relocalised = ""

        reasons: list[str] = []
        track: _Track | None = None
        checked_fallback = False
        if prep.frame.colour is None:
            reasons.append("no colour")
        elif len(prep.features) < cfg.min_features:
            reasons.append(f"too little texture ({len(prep.features)} features)")
        elif not kf.visual:
            reasons.append("keyframe has no visual map")
        else:
            track, why = self._track_visual(prep, kf, T_kf_from_pred, guide)
            if track is None:
                reasons.append(why)
                found = self._relocalise(prep, T_pred, guide)
                if found is None:
                    found = self._retry_dense(prep, kf, T_kf_from_pred, guide, reasons)
                if found is not None:
                    kf, track, relocalised = found
                    T_kf_from_pred = invert_pose(kf.T_world_from_kf) @ T_pred
            if track is not None:
                # Wrong matches on weak texture can give a confident but absurd pose: then
                # the fallback gets its chance before the frame is declared lost.
                implausible = self._implausible(kf.T_world_from_kf @ track.T_kf_from_cur, t)
                if implausible:
                    reasons.append(f"vision: {implausible}")
                    track = None
                elif track.inliers < cfg.weak_inliers and trusted:
                    checked = self._check_weak_vision(prep, kf, T_kf_from_pred, track)
                    if checked is not None:
                        reasons.append(checked[1])
                        dense = None
                        if cfg.retry_weak and not relocalised:
                            # Depth overruled weak vision: more features may make it strong.
                            dense = self._retry_dense(prep, kf, T_kf_from_pred, guide, reasons)
                        if dense is not None and dense[1].inliers >= cfg.weak_inliers:
                            kf, track, relocalised = dense
                        else:
                            track = checked[0]
                            checked_fallback = True
                if track is not None and track.method == "vo" and track.inliers < cfg.joint_inliers:
                    track = self._track_joint(prep, kf, T_kf_from_pred, track) or track
        if track is None and self.has_fallback and prep.frame.depth is not None:
            track, why = self._track_fallback(prep, kf, T_kf_from_pred)
            checked_fallback = track is not None
            if track is None:
                reasons.append(why)
        if (
            cfg.degenerate_mean_at_once
            and track is not None
            and track.method == "fallback"
            and track.info.get("degenerate")
            and not self._last_degenerate
            and hint is None
            and trusted
        ):
            track.T_kf_from_cur = self._free_at_mean_velocity(track, kf, dt)
        if checked_fallback and track is not None:
            implausible = self._implausible(kf.T_world_from_kf @ track.T_kf_from_cur, t)
            if implausible:
                reasons.append(f"fallback: {implausible}")
                track = None
        clock = _Clock(self.timings)

        if track is None:
            return self._lost(prep, T_pred, "; ".join(reasons))
        if track.inlier_uv is not None:
            self.last_inlier_pixels = _to_colour_pixels(track.inlier_uv, prep.K, prep.frame)

        state = TrackingState.OK if self._lost_since is None else TrackingState.RECOVERED
        info = dict(track.info)
        info["method"] = track.method
        if reasons:
            info["vision_failed"] = "; ".join(reasons)
        if relocalised == _DENSE_RETRY and track.method == "vo":
            info["dense_retry"] = True
        elif relocalised and track.method == "vo":
            info["relocalised"] = relocalised
        if hint is not None:
            info["rotation_hint"] = True
        if state is TrackingState.RECOVERED:
            info["lost_for_s"] = t - self._lost_since
        self._lost_since = None
        # The directions the last pose was predicted in, not measured (None: it measured all).
        was_free = self._free_projector if self._last_degenerate else None
        self._last_degenerate = bool(track.info.get("degenerate", False))
        free = _free_directions(track.covariance) if self._last_degenerate else None
        self._free_projector = free
        T_world = kf.T_world_from_kf @ track.T_kf_from_cur
        self._update_motion(T_world, t, was_free)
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
        # A frame relocalised against another reference becomes the keyframe: the old one
        # no longer tracks, so later frames match this newest view.
        if (relocalised and track.method == "vo") or self._needs_keyframe(prep, kf, track, t):
            self._kf = self._make_keyframe(prep, T_world, track)
            # The keyframe's pose may have been refined from the keyframes before it.
            estimate = replace(
                estimate,
                keyframe=True,
                T_world_from_cam=self._kf.T_world_from_kf.copy(),
                anchors=self._kf.anchors,
            )
        self._remember_previous(prep, estimate.T_world_from_cam)
        clock("keyframe")
        return estimate

    # -- relocalisation -------------------------------------------------------------------

    def _remember_previous(self, prep: _FramePrep, T_world: FloatArray) -> None:
        """Keep the frame just tracked as a relocalisation reference for the next one."""
        if not self.config.relocalise:
            return
        can_see = prep.frame.colour is not None and np.isfinite(prep.depth).sum() >= max(
            self.config.min_inliers, 1
        )
        self._prev = (prep, T_world.copy()) if can_see else None
        self._prev_ref = None

    def _relocalisation_references(self) -> list[tuple[str, _Keyframe]]:
        """Where a frame that failed against the keyframe is tried next: the previous tracked
        frame (nearest in time), then recent keyframes, newest first."""
        cfg = self.config
        kf = self._kf
        refs: list[tuple[str, _Keyframe]] = []
        if self._prev is not None and kf is not None and self._prev[0].frame.t != kf.t:
            if self._prev_ref is None:
                prep, T = self._prev
                self._prev_ref = _reference_keyframe(prep, T, cfg)
            refs.append(("previous frame", self._prev_ref))
        seen = {kf.t} if kf is not None else set()
        for old in reversed(self._recent):  # at most relocalise_keyframes (_make_keyframe)
            if old.visual and old.t not in seen and old.t not in {r.t for _, r in refs}:
                refs.append(("keyframe", old))
        return refs

    def _relocalise(
        self, prep: _FramePrep, T_pred: FloatArray, guide: bool
    ) -> tuple[_Keyframe, _Track, str] | None:
        """Vision failed against the keyframe: track against the other references
        (:meth:`_relocalisation_references`); the first plausible track wins, with its
        reference and which one it was. (Frames without texture never get here.)"""
        if not self.config.relocalise:
            return None
        for name, ref in self._relocalisation_references():
            T_ref_from_pred = invert_pose(ref.T_world_from_kf) @ T_pred
            track, _ = self._track_visual(prep, ref, T_ref_from_pred, guide)
            if track is None or track.inliers < self.config.relocalise_min_inliers:
                continue
            if self._implausible(ref.T_world_from_kf @ track.T_kf_from_cur, prep.frame.t):
                continue
            return ref, track, name
        return None

    def _retry_dense(
        self,
        prep: _FramePrep,
        kf: _Keyframe,
        T_kf_from_pred: FloatArray,
        guide: bool,
        reasons: list[str],
    ) -> tuple[_Keyframe, _Track, str] | None:
        """Vision failed against the keyframe and in relocalisation: detect this frame and the
        keyframe again with ``retry_features_factor`` times the features and track once more.

        A capped detection spreads its features over the whole picture; when the views
        overlap little (a wide baseline), the overlap's share of them can be too small to
        track although the pictures have the corners. Returns the keyframe's dense reference
        (same frame and pose, more points), the track and :data:`_DENSE_RETRY`; None when
        the retry is off, not worth it (``retry_min_fill``, ``retry_max_failures``) or fails
        (why: appended to ``reasons``).
        """
        cfg = self.config
        if (
            cfg.retry_features_factor <= 1.0
            or len(prep.features) < cfg.retry_min_fill * cfg.orb.n_features
            or kf.retry_failures >= cfg.retry_max_failures
            or kf.frame.colour is None
        ):
            return None
        clock = _Clock(self.timings)
        if self._dense_extractor is None:
            n_dense = int(round(cfg.orb.n_features * cfg.retry_features_factor))
            self._dense_extractor = OrbExtractor(replace(cfg.orb, n_features=n_dense))
        spent: dict[str, float] = {}
        if kf.dense is None:
            kf_prep = self._prepare(kf.frame, spent, self._dense_extractor)
            kf.dense = _reference_keyframe(kf_prep, kf.T_world_from_kf, cfg)
        dense_prep = self._prepare(prep.frame, spent, self._dense_extractor)
        clock("retry_prepare")
        track, why = None, "keyframe has no dense map"
        # Guided matching first, then over the whole picture: around a wrong prediction
        # (the step this frame failed on may be one) the denser features still fill the
        # windows, with wrong matches (Kinect, 3500 features: 5 inliers of 43).
        for guided in (True, False) if guide else (False,):
            if track is None and kf.dense.visual:
                track, why = self._track_visual(dense_prep, kf.dense, T_kf_from_pred, guided)
        overlap = 1.0
        if track is not None:
            why = self._implausible(kf.T_world_from_kf @ track.T_kf_from_cur, prep.frame.t)
            overlap = view_overlap(invert_pose(track.T_kf_from_cur), kf.points, prep.K)
            if not why and overlap > cfg.retry_max_overlap:
                why = f"the keyframe's view is still in the picture ({overlap:.0%}): weak texture"
        if track is None or why:
            kf.retry_failures += 1
            reasons.append(f"dense retry: {why}")
            return None
        track.info.update(dense_features=len(dense_prep.features), overlap=overlap)
        return kf.dense, track, _DENSE_RETRY

    def _track_visual(
        self, prep: _FramePrep, kf: _Keyframe, T_kf_from_pred: FloatArray, guide: bool
    ) -> tuple[_Track | None, str]:
        cfg = self.config
        clock = _Clock(self.timings)
        assert kf.features is not None and kf.index is not None and kf.K is not None
        # The working pictures of keyframe and frame may differ (focus changes intrinsics):
        # all pixel maths happens in this frame's picture, with its K.
        K = prep.K.matrix
        feats = prep.features
        pairs = np.zeros((0, 2), np.int64)
        guided = False
        if cfg.guided and guide:
            T_pred_from_kf = invert_pose(T_kf_from_pred)
            uv_pred = _project(T_pred_from_kf, kf.points, K)
            pairs = self._guided_pairs(feats, kf, uv_pred, self._gate_px)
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
            _Track(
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

    def _guided_pairs(
        self, feats: Features, kf: _Keyframe, uv_pred: FloatArray, gate_px: float
    ) -> NDArray:
        """Matches within ``gate_px`` of each map point's predicted pixel (exact distances)."""
        cfg = self.config
        assert kf.features is not None
        if np.isfinite(uv_pred).all(axis=1).sum() < cfg.min_inliers:
            return np.zeros((0, 2), np.int64)
        return guided_match(
            feats.uv, feats.descriptors, uv_pred, kf.features.descriptors, gate_px, cfg.match
        )

    def _check_weak_vision(
        self, prep: _FramePrep, kf: _Keyframe, T_kf_from_pred: FloatArray, vision: _Track
    ) -> tuple[_Track, str] | None:
        """A visual pose from few inliers, checked against depth ICP.

        Few inliers on weak texture may be chance agreement among wrong matches, which the
        solver reports with a confident covariance. ICP, run from the prediction, measures
        the directions the depth sees (its covariance is huge in the others). When the two
        differ by more than their covariances allow (chi-square in the tangent space of the
        pose from the keyframe), vision is not trusted and ICP's pose is returned with the
        reason; when they agree, or nothing can be checked, None: vision stands.
        """
        cfg = self.config
        if not isinstance(self._fallback, IcpAligner) or prep.frame.depth is None:
            return None
        if vision.covariance is None:
            return None
        icp_track, _ = self._track_fallback(prep, kf, T_kf_from_pred)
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
            from_vision = self._fallback(kf.frame, prep.frame, vision.T_kf_from_cur, None)
            if from_vision is not None:
                T_v, cov_v, info_v = from_vision
                # More of the depth matched within the gates, at a like residual: the
                # better alignment (a pinned one matches little, at a small residual).
                better = info_v.get("inliers", 0) >= icp_track.info.get(
                    "inliers", 0
                ) and info_v.get("icp_rmse", np.inf) <= 1.5 * icp_track.info.get("icp_rmse", 0.0)
                if better and cov_v is not None:
                    chi2_v = pose_chi2(
                        vision.T_kf_from_cur, vision.covariance * cfg.covariance_scale, T_v, cov_v
                    )
                    if np.isfinite(chi2_v) and chi2_v <= cfg.weak_chi2:
                        vision.info.update(weak_chi2=chi2_v, weak_chi2_from_prediction=chi2)
                        return None
                    icp_track = _Track(
                        T_v, cov_v, int(info_v.get("inliers", 0)), "fallback", info_v
                    )
                    chi2 = chi2_v
        icp_track.info["weak_chi2"] = chi2
        why = (
            f"vision: weak ({vision.inliers} inliers) and inconsistent with depth (chi2 {chi2:.0f})"
        )
        return icp_track, why

    def _track_joint(
        self, prep: _FramePrep, kf: _Keyframe, T_kf_from_pred: FloatArray, vision: _Track
    ) -> _Track | None:
        """A visual pose from few inliers solved again with the depth (one Gauss-Newton on
        the matches' reprojection and depth ICP's point-to-plane residuals, from the visual
        pose): a few texture patches on a wall leave rotation and translation along it
        entangled, which the wall's depth (and any other plane in view) resolves, while the
        matches fix the directions the planes leave free. None when there is no depth to
        add (vision then stands)."""
        cfg = self.config
        aligner = self._fallback
        if (
            not isinstance(aligner, IcpAligner)
            or vision.visual is None
            or len(vision.visual) < 3
            or prep.frame.depth is None
            or kf.frame.depth is None
        ):
            return None
        clock = _Clock(self.timings)
        ref_pyr, cur_pyr = aligner.pyramids(kf.frame, prep.frame)
        z = vision.visual.depths[np.isfinite(vision.visual.depths)]
        result = joint_refine(
            vision.T_kf_from_cur,
            vision.visual,
            icp_depth_stages(ref_pyr, cur_pyr, aligner.config, cfg.joint_depth_weight)[
                -max(cfg.joint_levels, 1) :
            ],
            None,
            huber=cfg.huber,
            inlier_chi=cfg.pnp_threshold_px / cfg.sigma_px,
            scale_m=float(np.median(z)) if len(z) else 2.0,
        )
        clock("joint")
        inliers = int(result.inliers.sum())
        if result.pairs < aligner.config.min_inliers or inliers < cfg.min_inliers:
            return None
        shift, turn = relative_motion(vision.T_kf_from_cur, result.T_ref_from_cur)
        info = dict(vision.info)
        info.update(
            joint=True,
            icp_pairs=result.pairs,
            degenerate=result.degenerate,
            joint_shift_m=shift,
            joint_turn_deg=float(np.degrees(turn)),
        )
        return _Track(
            result.T_ref_from_cur,
            result.covariance,
            inliers,
            vision.method,
            info,
            vision.visual.pixels[result.inliers],
            vision.visual,
        )

    def _velocity_target(self) -> FloatArray:
        """What unmeasured directions of the velocity move at: its slow mean (a walk goes
        on), or rest when ``degenerate_velocity_mean_tau`` turns the mean off."""
        if self.config.degenerate_velocity_mean_tau > 0:
            return self._mean_velocity
        return np.zeros(6)

    def _free_at_mean_velocity(self, track: _Track, kf: _Keyframe, dt: float) -> FloatArray:
        """``track``'s pose (the first degenerate one after measured frames) moved, in the
        directions its alignment left free, to where the mean velocity would have put it:
        ICP kept the prediction there, which carried the last frame's velocity on, and one
        frame's velocity is noisy (a joint frame 0.5 deg off in roll is 15 deg/s)."""
        P = _free_directions(track.covariance)
        if P is None or self._last_T is None:
            return track.T_kf_from_cur
        velocity = _fade_toward(self._velocity, self._velocity_target(), P, 1.0)
        T_mean = invert_pose(kf.T_world_from_kf) @ _predict(self._last_T, velocity, dt)
        delta = se3_log(invert_pose(track.T_kf_from_cur) @ T_mean)
        D = np.diag([_ROTATION_SCALE_M] * 3 + [1.0] * 3)
        return track.T_kf_from_cur @ se3_exp(np.linalg.solve(D, P @ (D @ delta)))

    def _fallback_prior(self, t: float) -> FloatArray | None:
        """Information (6x6) of the constant-velocity prediction of the pose at ``t``: the
        velocity may change by ``fallback_speed_sigma``/``fallback_rate_sigma`` per frame."""
        cfg = self.config
        if cfg.fallback_speed_sigma <= 0 or cfg.fallback_rate_sigma <= 0:
            return None
        assert self._last_t is not None
        dt = max(t - self._last_t, 1e-3)
        rot = (cfg.fallback_rate_sigma * dt) ** -2
        trans = (cfg.fallback_speed_sigma * dt) ** -2
        return np.diag([rot] * 3 + [trans] * 3)

    def _track_fallback(
        self, prep: _FramePrep, kf: _Keyframe, T_kf_from_pred: FloatArray
    ) -> tuple[_Track | None, str]:
        clock = _Clock(self.timings)
        if self._fallback is not None:
            if isinstance(self._fallback, IcpAligner):
                prior = self._fallback_prior(prep.frame.t)
                result = self._fallback(kf.frame, prep.frame, T_kf_from_pred, prior)
            else:
                result = self._fallback(kf.frame, prep.frame, T_kf_from_pred)
            clock("fallback")
            if result is None:
                return None, "fallback failed"
            T, cov, info = result
            return _Track(T, cov, int(info.get("inliers", 0)), "fallback", info), ""
        # An Odometry fallback: bridge with its motion from the last frame we placed.
        if self._fallback_prev is None or self._fallback_now is None or self._last_T is None:
            return None, "fallback odometry has no motion yet"
        (t0, A), (t1, B) = self._fallback_prev, self._fallback_now
        if abs(t1 - prep.frame.t) > 1e-6:
            return None, "fallback odometry gave no estimate for this frame"
        T_world = self._last_T @ invert_pose(A) @ B
        T = invert_pose(kf.T_world_from_kf) @ T_world
        return _Track(T, None, 0, "fallback-odometry", {"fallback_dt": t1 - t0}), ""

    def _feed_fallback_odometry(self, frame: RgbdFrame) -> None:
        if self._fallback_odometry is None:
            return
        estimate = self._fallback_odometry.process(frame)
        if estimate is not None and estimate.state in (TrackingState.OK, TrackingState.RECOVERED):
            # The fallback's previous pose is kept only when it was taken at our last frame.
            if (
                self._fallback_now is not None
                and self._last_t is not None
                and abs(self._fallback_now[0] - self._last_t) < 1e-6
            ):
                self._fallback_prev = self._fallback_now
            else:
                self._fallback_prev = None
            self._fallback_now = (estimate.t, estimate.T_world_from_cam)
        else:
            self._fallback_prev = self._fallback_now = None

    def _implausible(self, T_new: FloatArray, t: float) -> str:
        cfg = self.config
        assert self._last_T is not None and self._last_t is not None
        dt = max(t - self._last_t, 1.0 / 60.0)
        if self._lost_since is not None:
            dt = max(dt, t - self._lost_since)
        dist, angle = relative_motion(self._last_T, T_new)
        if cfg.max_speed is not None and dist / dt > cfg.max_speed:
            return f"implausible motion ({dist / dt:.1f} m/s)"
        if cfg.max_angular_rate is not None and angle / dt > cfg.max_angular_rate:
            return f"implausible motion ({angle / dt:.1f} rad/s)"
        return ""

    def _update_motion(
        self, T_world: FloatArray, t: float, was_free: FloatArray | None = None
    ) -> None:
        """The velocity of the step to ``T_world``; ``was_free``: the projector onto the
        directions the last pose was only predicted in (:func:`_free_directions`)."""
        assert self._last_T is not None and self._last_t is not None
        cfg = self.config
        dt = t - self._last_t
        if dt > 1e-6:
            xi = _step_velocity(
                self._last_T,
                T_world,
                dt,
                was_free if cfg.correction_not_velocity else None,
                self._velocity_target(),
            )
            self._velocity = xi
            tau = cfg.degenerate_velocity_mean_tau
            if tau > 0 and not self._last_degenerate:
                self._mean_velocity += (1.0 - np.exp(-dt / tau)) * (xi - self._mean_velocity)
        self._last_T, self._last_t = T_world.copy(), t
        self._placed()

    def _lost(self, prep: _FramePrep, T_pred: FloatArray, reason: str) -> PoseEstimate:
        cfg = self.config
        t = prep.frame.t
        if self._lost_since is None:
            self._lost_since = self._last_t if self._last_t is not None else t
        info: dict = {"reason": reason or "tracking failed", "lost_since": self._lost_since}
        keyframe = False
        # Keep predicting from the last good pose (the prediction is not a measurement).
        if t - self._lost_since > cfg.reinit_after and (
            prep.frame.colour is not None and np.isfinite(prep.depth).sum() >= cfg.min_inliers
        ):
            # Give up on the old keyframe: a new map starts here, at the predicted pose.
            self._kf = self._make_keyframe(prep, T_pred)
            self._last_T, self._last_t = T_pred.copy(), t
            self._placed()
            self._velocity = np.zeros(6)
            self._mean_velocity = np.zeros(6)
            self._lost_since = t
            info["reinitialised"] = True
            keyframe = True
        return PoseEstimate(t, T_pred, TrackingState.LOST, keyframe=keyframe, info=info)

    def _needs_keyframe(self, prep: _FramePrep, kf: _Keyframe, track: _Track, t: float) -> bool:
        cfg = self.config
        has_depth = int(np.isfinite(prep.depth).sum())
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


#: What :meth:`RgbdOdometry._retry_dense` names its tracks (they become keyframes, as
#: relocalised ones do).
_DENSE_RETRY = "dense retry"

#: Rotations are judged as the motion of points this far away (m) when deciding which
#: directions of a motion an alignment saw.
_ROTATION_SCALE_M = 2.0


def _free_directions(covariance: FloatArray | None, sigma: float = 0.1) -> FloatArray | None:
    """Projector (6x6, on ``(omega * _ROTATION_SCALE_M, v)``) onto the directions an
    alignment left free: those whose standard deviation exceeds ``sigma`` (m). Depth ICP
    reports ``degenerate_sigma`` (1 m) there and millimetres elsewhere, so the split is
    clear. None without a covariance."""
    if covariance is None:
        return None
    D = np.diag([_ROTATION_SCALE_M] * 3 + [1.0] * 3)
    lam, U = np.linalg.eigh(D @ np.asarray(covariance) @ D)
    free = U[:, lam > sigma**2]
    return free @ free.T


def _step_velocity(
    T_last: FloatArray,
    T_new: FloatArray,
    dt: float,
    was_free: FloatArray | None,
    target: FloatArray,
) -> FloatArray:
    """Body-frame velocity (6,) of the step from ``T_last`` to ``T_new`` over ``dt``; in the
    directions of ``was_free`` (:func:`_free_directions`: those ``T_last`` was predicted in,
    not measured) it is ``target`` instead. A measured pose after a predicted one corrects
    the prediction: a degree of roll it missed, over one frame, is 30 deg/s, which the next
    degenerate frames would carry on."""
    xi = se3_log(invert_pose(T_last) @ T_new) / dt
    if was_free is None:
        return xi
    return _fade_toward(xi, target, was_free, 1.0)


def _fade_toward(
    velocity: FloatArray, target: FloatArray, projector: FloatArray, fade: float
) -> FloatArray:
    """``velocity`` (6,) moved the fraction ``fade`` toward ``target`` in the directions of
    ``projector`` (on ``(omega * _ROTATION_SCALE_M, v)``, :func:`_free_directions`) and
    kept in the others: only what an alignment could not see was guessed."""
    D = np.diag([_ROTATION_SCALE_M] * 3 + [1.0] * 3)
    step = np.linalg.solve(D, projector @ (D @ (np.asarray(velocity) - target)))
    return np.asarray(velocity, float) - fade * step


def _to_colour_pixels(uv: FloatArray, K: Intrinsics, frame: RgbdFrame) -> FloatArray:
    """Pixels of the working picture (intrinsics ``K``) in the frame's colour picture."""
    C = frame.intrinsics
    return np.stack(
        [(uv[:, 0] - K.cx) / K.fx * C.fx + C.cx, (uv[:, 1] - K.cy) / K.fy * C.fy + C.cy], axis=1
    )


def view_overlap(T_cam_from_ref: FloatArray, points: FloatArray, K: Intrinsics) -> float:
    """The fraction of a reference's points (M, 3, in its camera frame) that a camera at
    ``T_cam_from_ref`` sees in front of it and inside its picture (0 without points): how
    much of the reference's view is still in this one."""
    if len(points) == 0:
        return 0.0
    uv = _project(T_cam_from_ref, points, K.matrix)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
    return float(np.mean(inside))


def _project(T_cam_from_ref: FloatArray, points: FloatArray, K: FloatArray) -> FloatArray:
    Pc = points @ T_cam_from_ref[:3, :3].T + T_cam_from_ref[:3, 3]
    z = Pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zi = np.where(z > 1e-6, 1.0 / z, np.nan)
    return np.stack([K[0, 0] * Pc[:, 0] * zi + K[0, 2], K[1, 1] * Pc[:, 1] * zi + K[1, 2]], 1)


class _Clock:
    """Adds the seconds since the last call to a named stage (per-stage benchmark times)."""

    def __init__(self, into: dict[str, float]) -> None:
        import time

        self._now = time.perf_counter
        self._into = into
        self._t = self._now()

    def __call__(self, stage: str) -> None:
        t = self._now()
        self._into[stage] = self._into.get(stage, 0.0) + t - self._t
        self._t = t
