"""The front ends' settings: plain frozen dataclasses, light to import.

Each is a section of the one configuration tree (:class:`iloco.config.SlamConfig`: ``vo``,
``icp``, ``imu_odometry``), validated there by pydantic (``__pydantic_config__``: unknown
keys are errors), so that YAML reaches every knob. What each default was measured against
is in ``docs/tuning.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from pydantic import ConfigDict

from iloco.geometry import IMU_SCHEMES

#: Unknown keys in a YAML section are errors: a typo must not pass silently.
_STRICT = ConfigDict(extra="forbid")
ROBUST_KERNELS = ("huber", "tukey", "none")
#: Weights of LiDAR confidence 0, 1, 2 (0 drops the pixel).
DEFAULT_CONFIDENCE_WEIGHTS = (0.0, 0.3, 1.0)


@dataclass(frozen=True)
class OrbConfig:
    """How many ORB features to find and how to spread them."""

    __pydantic_config__ = _STRICT

    #: Target number of features per picture.
    n_features: int = 1000
    #: Grid (columns, rows) over the picture; each cell keeps at most its share of features.
    grid: tuple[int, int] = (8, 6)
    scale_factor: float = 1.2
    n_levels: int = 6
    #: FAST threshold, low enough that one pass finds corners even in quiet cells; the
    #: per-cell cap trims the busy ones.
    fast_threshold: int = 7
    #: A safety bound on the corners ORB returns before the grid trims them, far above what
    #: a picture has, so that ORB's global cut never lets busy cells crowd quiet ones out.
    max_candidates: int = 30000
    edge_threshold: int = 19
    #: Local contrast equalisation (CLAHE clip limit; None: off) before detection, so that
    #: soft, low-contrast textures still give FAST corners. Descriptors are then computed
    #: on the same equalised picture in every frame, so they stay comparable.
    clahe_clip: float | None = 2.0
    clahe_tiles: tuple[int, int] = (8, 8)


@dataclass(frozen=True)
class MatchConfig:
    """Matching knobs: Lowe's ratio, the mutual check, and a hard Hamming cut-off."""

    __pydantic_config__ = _STRICT

    #: Lowe's ratio (best < ratio x second best); 1 or more: no ratio test (the nearest).
    ratio: float = 0.8
    mutual: bool = True
    max_distance: int = 80
    #: LSH index: tables, key bits, multi-probe level; ``checks`` at query time.
    lsh_tables: int = 6
    lsh_key_size: int = 12
    lsh_probe_level: int = 1
    checks: int = 32


@dataclass(frozen=True)
class IcpConfig:
    """Knobs of one alignment. Distances in metres."""

    __pydantic_config__ = _STRICT

    #: Pyramid levels (finest first: 1 = full resolution only).
    levels: int = 3
    #: Gauss-Newton iterations per level, coarsest level first.
    iterations: tuple[int, ...] = (6, 5, 4)
    #: Correspondence gate (m) at the finest level; each coarser level doubles it.
    max_distance: float = 0.05
    #: Largest angle between matched normals.
    max_normal_angle_deg: float = 30.0
    #: "huber", "tukey" or "none", with its scale in metres of point-to-plane residual.
    robust: str = "huber"
    robust_scale: float = 0.01
    #: Use every ``stride``-th pixel (in u and v) of the current frame at the finest level.
    stride: int = 2
    #: Weights of LiDAR confidence 0, 1, 2; 0 drops the pixel.
    confidence_weights: tuple[float, float, float] = DEFAULT_CONFIDENCE_WEIGHTS
    min_depth: float = 0.1
    max_depth: float = 6.0
    #: Edge-preserving smoothing of the depth before points and normals (pixels; 0: none).
    smooth_radius: int = 2
    #: Pixels this close (at the finest level) to a depth edge or hole are not matched.
    edge_radius: int = 0
    #: Tangents of the normals are averaged over this many pixels (finest level; halved per
    #: level): noisy LiDAR normals otherwise invent constraints along flat surfaces.
    normal_radius: int = 2
    #: 2x2-bin the depth map this many times before the finest level (0: full resolution).
    decimate: int = 0
    #: A direction whose unit-free eigenvalue (fraction of the total weight) is below this
    #: is degenerate: not solved for, kept at the initial guess.
    degenerate_eigen: float = 0.002
    #: Standard deviation reported in degenerate directions (m, and m at the median depth
    #: for rotations).
    degenerate_sigma: float = 1.0
    #: Neighbouring pixels are not independent measurements: the covariance is inflated by
    #: this factor (roughly the number of pixels per independent LiDAR sample).
    covariance_inflation: float = 100.0
    #: Fewer inlier pairs than this at the finest level: the alignment failed.
    min_inliers: int = 200
    #: Stop a level when the update is below this (rad, and m).
    converged: float = 1e-5

    def __post_init__(self) -> None:
        if self.robust not in ROBUST_KERNELS:
            raise ValueError(f"robust must be one of {ROBUST_KERNELS}, not {self.robust!r}")
        if self.levels < 1 or len(self.iterations) < self.levels:
            raise ValueError("need one iteration count per pyramid level")


#: ICP for consecutive frames of a dense stream (30-60 Hz): 2x2-binned depth, every binned
#: pixel, lighter smoothing; the full-resolution default suits wide baselines.
ODOMETRY_ICP = IcpConfig(decimate=1, stride=1, smooth_radius=1, normal_radius=1)


@dataclass(frozen=True)
class IcpOdometryConfig:
    """Knobs of :class:`DepthIcpOdometry`."""

    __pydantic_config__ = _STRICT

    icp: IcpConfig = ODOMETRY_ICP
    #: Skip frames closer than this (s) to the last processed one (0: use every frame).
    min_frame_interval: float = 0.0
    #: New keyframe past this distance (m) or angle (deg) from the current one...
    keyframe_distance: float = 0.15
    keyframe_angle_deg: float = 8.0
    #: ... or when fewer than this fraction of the frame's points found a partner.
    keyframe_overlap: float = 0.5
    #: Time (s) over which the constant-velocity model's velocity is measured.
    velocity_window: float = 0.1
    #: The predicted velocity fades with this time constant (s; 0: constant velocity).
    velocity_decay_s: float = 0.5
    #: The motion prior: how far (std) the velocity may change between processed frames
    #: (m/s and rad/s); the prediction then holds to ``sigma * dt``. 0 turns the prior off
    #: (the prediction is then only the starting guess and the value in degenerate
    #: directions).
    prior_speed_sigma: float = 0.3
    prior_rate_sigma: float = 0.5
    #: An ICP correction (vs the prediction) beyond these is implausible: the frame is LOST.
    max_correction_m: float = 0.15
    max_correction_deg: float = 10.0


@dataclass(frozen=True)
class ImuOdometryConfig:
    """Knobs of :class:`ImuOdometry`."""

    __pydantic_config__ = _STRICT

    scheme: str = "rotating"
    #: Seconds at the start used to find the attitude and the gyro bias (raw input), and the
    #: gyro bias (gravity-removed input, whose rates are already bias-corrected: only if still).
    init_seconds: float = 1.0
    #: The start counts as still when the gyro's std is below this (rad/s) and the force's
    #: magnitude varies by less than ``still_accel_std`` (m/s^2).
    still_gyro_std: float = 0.02
    still_accel_std: float = 0.15
    #: An interval longer than this many times the typical one is a gap.
    gap_factor: float = 1.5
    #: Intervals longer than this (s) are not integrated (the sample is dropped, the pose
    #: held); they say that the IMU stream stopped, not that a sample was lost.
    max_interval: float = 0.5
    #: Known biases, subtracted from every sample (rad/s, m/s^2), added to any estimated.
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: For gravity-removed input, whose rate the device has already corrected: the sigma
    #: (rad/s) of what is left of its bias, the prior that a still start's mean is weighed
    #: against (:func:`combine_bias_priors`); None takes the mean as the bias, as for raw
    #: input. Of a corrected rate the mean measures mostly white noise.
    corrected_gyro_bias_sigma: float | None = None

    def __post_init__(self) -> None:
        if self.scheme not in IMU_SCHEMES:
            raise ValueError(f"scheme must be one of {IMU_SCHEMES}, not {self.scheme!r}")


@dataclass(frozen=True)
class LocalMapConfig:
    """The VO's local map (:mod:`iloco.odometry.local_map`): the window's size, association,
    culling and the solver's knobs."""

    __pydantic_config__ = _STRICT

    #: Keyframes that move in one adjustment: the new one and its most covisible ones.
    window: int = 6
    #: Other keyframes seeing the window's landmarks, held fixed (the most covisible first).
    fixed: int = 6
    #: A keyframe is covisible with the new one when they share this many landmarks.
    min_shared: int = 15
    #: Guided association: a landmark matches a feature within this window (px) around where
    #: the new keyframe's pose puts it; matches farther than ``max_association_px`` from it,
    #: or whose depth disagrees by more than ``max_depth_ratio``, are dropped.
    gate_px: float = 10.0
    max_association_px: float = 5.0
    max_depth_ratio: float = 0.1
    #: Landmarks farther than this from the camera are not looked for (m).
    max_range: float = 8.0
    #: Duplicates: an unmatched landmark within ``merge_px`` of a matched feature, within
    #: ``merge_hamming`` bits of its descriptor and ``merge_distance`` (m) of its landmark.
    merge_px: float = 3.0
    merge_hamming: int = 50
    merge_distance: float = 0.05
    #: Pixel noise at pyramid level 0 (px) and the pyramid's scale per level.
    sigma_px: float = 1.0
    scale_factor: float = 1.2
    #: Depth noise (m): sigma = a + b * z.
    depth_sigma: tuple[float, float] = (0.005, 0.01)
    #: Huber thresholds in sigmas (observations, priors); observations beyond
    #: ``outlier_chi`` after the refinement are detached from their landmark.
    huber: float = 2.0
    prior_huber: float = 3.0
    outlier_chi: float = 4.0
    #: The tracker's relative measurements as priors: their covariance times this.
    prior_scale: float = 1.0
    #: Levenberg-Marquardt iterations (from the tracker's poses it converges in two or three).
    iterations: int = 3
    #: A landmark takes part once this many keyframes of the problem see it.
    min_observations: int = 2
    #: Point culling: found / visible below ``cull_ratio`` once visible ``cull_visible`` times.
    cull_ratio: float = 0.25
    cull_visible: int = 5
    #: Keyframe culling: this share of its landmarks seen by ``redundant_observers`` others.
    redundant_share: float = 0.9
    redundant_observers: int = 3


@dataclass(frozen=True)
class RgbdVoConfig:
    """The knobs of the RGB-D front end (defaults suit 640x360 colour + 320x180 depth)."""

    __pydantic_config__ = _STRICT

    orb: OrbConfig = field(default_factory=OrbConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    #: Pictures wider than this are shrunk before ORB (a 1920x1440 JPEG costs 9x more).
    max_width: int = 640
    #: Depth accepted at a keypoint (m), and the LiDAR confidence it needs (0, 1 or 2).
    min_depth: float = 0.1
    max_depth: float = 8.0
    min_confidence: int = 1
    #: A keypoint whose 3x3 depth neighbourhood spreads by more than this fraction of its
    #: depth sits on an edge, where colour and depth disagree: no depth there.
    depth_edge: float = 0.04
    #: Depth noise model for weighting (m): sigma = a + b * z.
    depth_sigma: tuple[float, float] = (0.005, 0.01)
    #: RANSAC 3D-3D inlier distance (m): a + b * z.
    ransac_threshold: tuple[float, float] = (0.02, 0.02)
    ransac_iterations: int = 200
    #: PnP-RANSAC and inlier threshold in pixels of the working picture.
    pnp_threshold_px: float = 3.0
    pnp_iterations: int = 100
    sigma_px: float = 1.0
    #: Huber threshold, in sigmas.
    huber: float = 2.0
    refine_iterations: int = 8
    #: Guided matching: match only within this window (px) around the predicted position.
    guided: bool = True
    gate_px: float = 30.0
    #: Fewer inliers than this (or fewer features) is a tracking failure.
    min_inliers: int = 20
    min_features: int = 60
    #: Motion faster than this between consecutive estimates is implausible (None: no check).
    max_speed: float | None = 4.0
    max_angular_rate: float | None = 8.0
    #: A visual pose from fewer inliers than this is checked against depth ICP and replaced
    #: by ICP's when the two differ by more than ``weak_chi2`` (chi-square, 6 dof): few
    #: inliers on weak texture can be chance agreement among wrong matches.
    weak_inliers: int = 40
    weak_chi2: float = 22.5
    #: When ICP from the prediction disagrees with a weak visual pose, ICP is also run from
    #: the visual pose: ICP converges only near its start, which a wide step may be far from.
    weak_check_from_vision: bool = True
    #: A visual pose from fewer inliers than this is solved again jointly with depth ICP
    #: (:mod:`iloco.odometry.joint`): a wall's depth fixes the directions a few clustered
    #: texture patches leave loose (0: never).
    joint_inliers: int = 150
    #: ICP's finest pyramid levels the joint solve uses (it starts close, from vision's pose).
    joint_levels: int = 3
    #: Weight of the depth residuals in the joint solve, on top of ICP's own.
    joint_depth_weight: float = 1.0
    #: New keyframe when the inliers fall below this fraction of the first frame's against
    #: the keyframe (how much of its view is still in sight): each keyframe adds its error ...
    keyframe_overlap: float = 0.5
    #: ... or fewer inliers than this, or the camera moved/turned/waited this far from it.
    keyframe_min_inliers: int = 60
    #: ... but on weak texture, fewer than ``keyframe_min_inliers`` only once the inliers also
    #: fell below this fraction of the first frame's (None: always): else every weak frame
    #: became a keyframe.
    keyframe_weak_overlap: float | None = 0.9
    keyframe_translation: float = 0.3
    keyframe_rotation_deg: float = 15.0
    keyframe_interval: float = 3.0
    #: Lost this long (s): start a new keyframe at the predicted pose and go on from there.
    reinit_after: float = 1.0
    #: The prediction's velocity decays with this time constant (s) while tracking is lost.
    lost_velocity_decay: float = 0.3
    #: After a degenerate fallback alignment the prediction's velocity fades with this time
    #: constant (s; 0: not at all): the unseen directions were predicted, not measured ...
    degenerate_velocity_decay: float = 0.1
    #: ... only in the directions the alignment left free (its covariance says which) ...
    degenerate_decay_free_only: bool = True
    #: ... toward the mean velocity of measured frames (time constant in s; 0: toward rest):
    #: a walk's forward speed holds through a plain wall, its sway averages out.
    degenerate_velocity_mean_tau: float = 4.0
    #: The step out of a degenerate pose is not velocity in the directions it left free (the
    #: mean velocity is, there): that step is mostly the correction of the prediction.
    correction_not_velocity: bool = True
    #: The first degenerate pose after measured ones is moved, in its free directions, to
    #: where the mean velocity puts it (not where the last, noisy, frame's velocity did).
    degenerate_mean_at_once: bool = True
    #: The fallback (depth ICP) holds to the constant-velocity prediction as a prior: the
    #: velocity may change by this much (m/s, rad/s) between frames. 0: no prior.
    fallback_speed_sigma: float = 0.3
    fallback_rate_sigma: float = 0.5
    #: While the fallback tracks, the keyframe is kept until the camera moved/turned this far
    #: from it (a new keyframe per frame would add each frame's error up).
    fallback_keyframe_translation: float = 0.15
    fallback_keyframe_rotation_deg: float = 8.0
    fallback_keyframe_interval: float = 1.0
    #: Scale on the reported covariance (keyframe tracking is not independent per frame).
    covariance_scale: float = 1.0
    #: A new keyframe is also tracked against this many keyframes before the previous one and
    #: its pose fused from all (one beyond ``anchor_chi2`` left out), so that keyframe errors
    #: do not add up one step at a time. 0: off.
    keyframe_anchors: int = 1
    anchor_chi2: float = 22.5
    #: Local mapping: each keyframe's features associated with the whole map's landmarks and
    #: a window of covisible keyframes bundle-adjusted (:mod:`iloco.odometry.local_map`), its
    #: corrections taken back (``iloco run --no-local-ba`` turns it off).
    local_ba: bool = True
    local_map: LocalMapConfig = field(default_factory=LocalMapConfig)
    #: The anchors' tracks solved jointly with depth ICP as weak tracks are (``joint_inliers``).
    anchor_joint: bool = True
    #: Re-tracking: a frame vision cannot track against the keyframe is tried against the
    #: previous frame, then the last ``retrack_keyframes`` keyframes; the first that tracks
    #: makes it the keyframe. Wide baselines need it: the keyframe falls behind.
    retrack: bool = True
    retrack_keyframes: int = 2
    #: After this many re-tracks in a row found nothing (a stretch of plain wall, where the
    #: frame before is as bare as this one), only every this-many-th frame is re-tracked
    #: until vision tracks again: each failed re-track costs a full matching per reference
    #: (on the simulator's plain wall, 199 re-tracks found 2 frames; 0: always re-track).
    retrack_backoff: int = 3
    #: Guided matching window (px) when the caller gives a rotation hint (the gyro's rotation
    #: since the previous frame): the prediction is then wrong only by the translation.
    hint_gate_px: float = 30.0
    #: A re-tracked frame replaces the keyframe: it needs this many inliers (weak ones
    #: would make every frame on a plain wall a keyframe, each adding its error).
    retrack_min_inliers: int = 60
    #: Dense retry: a frame vision cannot track nor re-track is detected again with this many
    #: times ``orb.n_features``, and so is its keyframe (once), and tracked once more (<= 1:
    #: off): a small overlap's share of a capped detection can be too few. Its track makes
    #: the frame the keyframe ...
    retry_features_factor: float = 3.0
    #: ... only when the frame's detection reached this fraction of ``orb.n_features`` (there
    #: are more corners to find; a plain wall has no more to give) ...
    retry_min_fill: float = 0.9
    #: ... at most this many failed retries per keyframe (one dense detection per stretch of
    #: weak frames, not one per frame) ...
    retry_max_failures: int = 1
    #: ... and its pose counts only when at most this fraction of the keyframe's map points
    #: is still in the picture: with more, vision failed on weak texture, not a small overlap.
    retry_max_overlap: float = 0.7
    #: The dense retry also when depth ICP overrules a weak visual pose (``weak_inliers``);
    #: its pose then stands only when it is not weak itself.
    retry_weak: bool = True


def config_for_source(metadata: dict | None, config: RgbdVoConfig | None = None) -> RgbdVoConfig:
    """``config`` (the defaults when None) as a source's metadata needs it.

    Frame times a source invents (``timing: "nominal"``, e.g. frame i at i / 30 s for a
    folder of numbered images) say nothing of how fast the camera moved between frames:
    the speed and turn-rate checks (``max_speed``, ``max_angular_rate``) are then off,
    or every wide step (Kinect: 0.7 m "in 1/30 s", 21 m/s) would be called implausible.
    """
    config = config or RgbdVoConfig()
    if metadata is not None and str(metadata.get("timing", "")).lower() == "nominal":
        config = replace(config, max_speed=None, max_angular_rate=None)
    return config
