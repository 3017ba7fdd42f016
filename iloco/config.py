"""Every setting of a run in one typed tree, with a YAML overlay.

One section per part: ``source`` (what ran, with its own options), ``mode``, the front ends'
``vo``, ``icp`` and ``imu_odometry`` (:mod:`iloco.odometry.settings`), and the fusion's
``time_offset``, ``init``, ``smoother``, ``pose_graph``. Defaults live in the models; a YAML
file overrides any subset (``load_config("my.yaml")``); unknown keys are errors (a typo must
not pass silently). A source adjusts the settings in one visible step, :func:`for_source`,
and every run writes the tree it ran with, adjusted, as ``config.yaml``:
``iloco run SOURCE --config RUN/config.yaml`` runs it again, to the byte.
``iloco config dump`` prints the defaults; ``docs/tuning.md`` says what they were measured on.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field

from iloco.odometry.settings import (
    IcpOdometryConfig,
    ImuOdometryConfig,
    RgbdVoConfig,
    config_for_source,
)

#: What ``iloco run --mode`` takes.
MODES = ("fused", "vo", "icp", "imu", "paper")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class TimeOffsetConfig(_Model):
    """Camera-IMU time offset (frame stamp minus capture time on the IMU clock)."""

    #: "auto": estimate it online (:class:`iloco.time_offset.TimeOffsetTracker`), from the
    #: first seconds of motion on, refined as more motion comes; "fixed": ``fixed_s``.
    mode: Literal["auto", "fixed"] = "auto"
    fixed_s: float = 0.0
    #: Frame stamps put on the camera's steady grid (:class:`iloco.time_offset.FrameClock`)
    #: before the offset: "auto" when the source stamps at send time (the iLoco app).
    dejitter: Literal["auto", "on", "off"] = "auto"
    #: The pipeline runs vision only (and buffers the IMU) for at least this long (s) ...
    window_s: float = Field(4.0, gt=0)
    #: ... and until the estimate's standard error is below this (s): the phone must have
    #: turned enough for the offset to be pinned down. Loose, because it is refined online
    #: (a live session that drops frames has fewer pairs, hence a larger stated error).
    max_sigma_s: float = Field(2.0e-3, gt=0)
    #: ... and the visual rotation rate's std reaches this (rad/s).
    min_rate_std: float = Field(0.05, ge=0)
    #: Stop waiting after this long (s): the best estimate so far, however uncertain, is
    #: used (``fixed_s`` if there is none) and refined as motion comes.
    max_wait_s: float = Field(6.0, gt=0)
    search_min_s: float = -0.1
    search_max_s: float = 0.3
    step_s: float = Field(1e-3, gt=0)
    #: Frames this far apart (s) make a pair: the rotation grows with it, the stamps' jitter
    #: does not.
    baseline_s: float = Field(0.1, gt=0)
    #: While fusing, the estimate is asked again this often (s of stamps) ...
    refine_every_s: float = Field(1.0, gt=0)
    #: ... and applied to the frames from then on when its standard error is below this
    #: (s) and it moved by more than ``refine_threshold_s`` ...
    refine_max_sigma_s: float = Field(2.0e-3, gt=0)
    refine_threshold_s: float = Field(2e-4, ge=0)
    #: ... by at most this much at once (s): frame times must keep their order.
    refine_max_step_s: float = Field(5e-3, gt=0)


class InitConfig(_Model):
    """How the IMU joins the visual front end."""

    #: Seconds at the start over which gravity (and, when still, the gyro bias) is found.
    gravity_window_s: float = Field(1.0, gt=0)
    #: Seconds of visual motion the initial velocity is fitted on.
    velocity_window_s: float = Field(0.5, gt=0)
    #: The start is still when the gyro's std is below this (rad/s).
    still_gyro_std: float = 0.02
    #: A still start's gyro-bias prior: this many standard errors of the window's mean ...
    still_bias_sigma_factor: float = Field(2.0, gt=0)
    #: ... and at least this (rad/s).
    min_sigma_bias_gyro: float = Field(1e-4, gt=0)


class SmootherConfig(_Model):
    lag_s: float = Field(3.0, gt=0)
    #: Gyro-bias prior (rad/s) of a moving start (a still one measures it: see ``init``).
    sigma_bias_gyro: float = Field(0.05, gt=0)
    kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    #: "auto": from the source (simulator, EuRoC, iPhone); or one of the named IMUs.
    imu: Literal["auto", "sim", "euroc", "iphone"] = "auto"
    #: IMU samples further apart than this (s) mean it was off: the gap is not integrated
    #: (:mod:`iloco.backend.smoother`, "IMU gaps"). Phones send at 50-200 Hz.
    max_imu_gap_s: float = Field(0.5, gt=0)
    #: Every front-end keyframe is a smoother keyframe, and so is the first frame this long
    #: (s) after the last one: 10 Hz whatever the camera's rate (30 Hz simulator, 60 Hz Stray).
    keyframe_interval_s: float = Field(0.1, gt=0)
    #: Floors on the front end's relative-pose sigmas (rad, m), added to its covariance: depth
    #: ICP's covariances come from one frame's residuals and do not know the map's own error.
    min_sigma_rotation: float = 0.002
    min_sigma_translation: float = 0.003
    #: The RGB-D VO front end's own longest smoother-keyframe spacing (s): the frames between
    #: two VO keyframes are measured against the same keyframe, and are not independent.
    vo_keyframe_interval_s: float = Field(1.0, gt=0)
    #: A VO keyframe's measurements against the keyframes before its reference (its anchors)
    #: as factors of their own, so that the smoother's keyframes are not a bare chain.
    vo_anchors: bool = True
    #: The VO's local map's refinements (a keyframe against a covisible one) as factors too,
    #: where both keyframes are still in the window (they always go to the pose graph). Off:
    #: on the 120 s room loop (seed 0) they changed nothing measurable (final ATE 0.56 cm
    #: against 0.55, online 2.95 against 2.85): the adjustment's priors are the very
    #: tracking measurements the window already holds, counted twice.
    vo_local_map: bool = False
    #: The VO's floors: tiny, leaving its covariance as it is (consistent with its errors).
    vo_min_sigma_rotation: float = 1e-4
    vo_min_sigma_translation: float = 1e-4
    #: Scale on the front end's covariance.
    covariance_scale: float = Field(1.0, gt=0)


class PoseGraphConfig(_Model):
    #: Odometry from the smoother enters the graph this long (s) after the keyframe: smoothed
    #: by what came after, and still inside the smoother's window (``smoother.lag_s``, 3 s).
    delay_s: float = Field(2.5, ge=0)
    optimise_every: int = Field(10, ge=1)


class WorkersConfig(_Model):
    """The back-end work beside tracking (:mod:`iloco.workers`)."""

    #: Where the global pose graph runs: "process" (beside tracking: GTSAM's calls hold the
    #: GIL, so a thread would only take turns with it), "thread" or "inline" (the serial order).
    pose_graph: Literal["process", "thread", "inline"] = "process"
    #: Where the RGB-D VO's local map (its bundle adjustment) runs: numpy that holds the GIL
    #: between its calls, so a process as well.
    local_map: Literal["process", "thread", "inline"] = "process"
    #: When a worker's result is applied: "deterministic" (``delay_keyframes`` keyframes after
    #: the one it was asked for, waited for there: the same output run after run), "asap" (as
    #: soon as it is in; later than ``deadline_s`` is counted late), "auto": asap for a live
    #: session, deterministic otherwise.
    apply: Literal["auto", "deterministic", "asap"] = "auto"
    delay_keyframes: int = Field(2, ge=0)
    deadline_s: float = Field(1.0, gt=0)


class KeyframeStoreConfig(_Model):
    """What the keyframe store (:mod:`iloco.keyframes`) keeps of each keyframe's pictures."""

    #: Whose pictures go to disk (for loop closure, relocalisation and the dense map): the
    #: front end's keyframes ("front_end": those with features, every 0.15-0.3 m or so),
    #: every pose-graph keyframe ("all": also the smoother's own spacing, 10 Hz behind
    #: depth ICP), or "none".
    pictures: Literal["front_end", "all", "none"] = "front_end"
    #: Where: None for a temporary folder, removed when the run ends.
    pictures_folder: str | None = None
    #: PNG compression of the colour (0-9), on the writer thread.
    png_level: int = Field(1, ge=0, le=9)
    #: Wider colour is kept shrunk to this width (0: as it came), like the VO's working picture.
    max_width: int = Field(640, ge=0)


class LoopClosingConfig(_Model):
    """Loop closing (:mod:`iloco.loop`): place recognition, verification, the gates a loop
    passes before it joins the pose graph, and its removal when the optimisation disagrees."""

    #: Off: no loop is looked for (``iloco run --no-loops``).
    enabled: bool = True
    #: Where the loop closer runs: "thread" (it reads the keyframe store's pictures in place;
    #: its hot loops are numba and OpenCV, which release the GIL) or "inline".
    executor: Literal["thread", "inline"] = "thread"
    #: Nothing is looked for until the map has this many keyframes with pictures.
    min_keyframes: int = Field(20, ge=1)
    #: A candidate is at least this much older (s) than the query (the local map and the
    #: tracker join what is more recent).
    min_age_s: float = Field(10.0, ge=0)
    #: A candidate scores at least this share of what the query scores against its own
    #: latest keyframes (a revisited place looks about as alike as the view a moment ago).
    min_score_ratio: float = Field(0.3, ge=0)
    #: Candidates verified per query (the best groups by accumulated score).
    max_verified: int = Field(3, ge=1)
    #: A loop is accepted once this many detections on nearby query keyframes agree.
    consistent_detections: int = Field(2, ge=1)
    #: Seconds after a detection within which the confirming ones must come: vision asks
    #: at every keyframe; the depth detector at every submap (0.75 m of travel, seconds
    #: apart where the phone pans), so its window is longer.
    consistency_window_s: float = Field(2.0, gt=0)
    consistency_window_depth_s: float = Field(6.0, gt=0)
    #: After a confirmed loop, keyframes this much later (s) are not verified (they enter
    #: the database): the loop and the local map already join them to the old place.
    cooldown_s: float = Field(1.0, ge=0)
    #: Two detections agree when they predict each other's relative pose within this (m, deg).
    consistency_tolerance: tuple[float, float] = (0.05, 2.0)
    #: Verification: matched visual inliers, and ICP inlier share of the query's depth points.
    min_inliers: int = Field(30, ge=6)
    min_icp_overlap: float = Field(0.3, gt=0, le=1)
    #: ICP's point-to-plane RMS (m) above which a verified pose is not trusted.
    max_icp_rmse: float = Field(0.02, gt=0)
    #: A depth-only loop whose ICP pairs less than ``restart_below_overlap`` of the query's
    #: points is tried again from its guess moved by this much (m) along each of the query
    #: camera's axes; a start that pairs 10 points more of it wins (0: off). A density-image
    #: guess 15-25 cm off along a wall slides to a local minimum that pairs less (room loop
    #: seed 0: 62 % paired, 21 cm off, where the truth pairs 87 %).
    depth_restart_m: float = Field(0.15, ge=0)
    restart_below_overlap: float = Field(0.8, gt=0, le=1)
    #: The visual and the ICP pose may differ by at most this (m, deg).
    max_visual_icp_gap: tuple[float, float] = (0.05, 3.0)
    #: Chi-square (6 dof) of the loop against the pose graph's prediction, in their summed
    #: covariance (the odometry chain's between the two keyframes plus the loop's).
    gate_chi2: float = Field(22.5, gt=0)
    #: Drift the chain's covariance is widened by, per metre of path between the keyframes
    #: (m/m, deg/m): the smoother's covariances are its own view of its error. Behind the
    #: visual front end (0.5 %: the corridor's repeated doors gave consistent false loops
    #: 1.2 m off after 40 m, which 1 % and 0.2 deg/m let through), and behind depth ICP,
    #: which drifts more (the room loop measured 3.7 % without loops).
    drift_per_metre: tuple[float, float] = (0.005, 0.02)
    drift_per_metre_depth: tuple[float, float] = (0.02, 0.2)
    #: Where the world is gravity-aligned, a loop may tilt the query by at most this (deg).
    max_tilt_deg: float = Field(3.0, ge=0)
    #: The loop factor's covariance floor (m, deg): what verified loops measured against the
    #: truth (up to 2 cm and 1 deg; ICP's own covariance is far smaller). At 1 cm and 0.5 deg,
    #: true loops in two-rooms and the corridor stayed just above three sigma after the
    #: optimisation (chi2 20.2-21.4) and were removed.
    sigma_floor: tuple[float, float] = (0.02, 1.0)
    #: The Cauchy kernel's scale is this times the loop's correction in its own sigmas (at
    #: least the default 4): the correction a gated loop asks for is not weighed down.
    kernel_margin: float = Field(2.0, ge=0)
    #: After the optimisation a loop whose chi-square (6 dof) stays above this is removed
    #: (20.1: three sigma).
    remove_chi2: float = Field(20.1, gt=0)
    #: Place recognition from depth alone where the frames have no colour ...
    depth_only: bool = True
    #: ... by density images of the depth's submaps (off: by nearby loops alone, below).
    depth_places: bool = True
    #: Depth only (RTAB-Map's proximity detection): each ``cooldown_s`` a keyframe is
    #: registered by ICP against the old keyframe nearest its view, within ``nearby_radius_m``
    #: and ``nearby_angle_deg`` of where the latest loop (before any: the odometry) puts it
    #: (0: off). Within ``track_revisit_m`` of travel after a loop such a loop follows that
    #: revisit and is handed out at once; elsewhere it is a detection to be confirmed.
    nearby_radius_m: float = Field(0.5, ge=0)
    nearby_angle_deg: float = Field(35.0, gt=0, le=180)
    track_revisit_m: float = Field(3.0, ge=0)
    #: A nearby loop's ICP pairs at least this share of its depth points: from a guess a
    #: metre off along a wall, ICP still paired 35-51 % at a millimetre RMS ...
    nearby_min_overlap: float = Field(0.5, gt=0, le=1)
    #: ... and leaves at most this many directions degenerate: where ICP keeps its start, the
    #: loop would only repeat the odometry's guess, drift and all (room loop seed 0: 4 of 21
    #: followed loops 11-27 cm off at up to 2 such directions, none at 0).
    nearby_max_degenerate: int = Field(0, ge=0, le=6)


class RelocalisationConfig(_Model):
    """Losing track for longer than re-tracking bridges, and finding the map again
    (:mod:`iloco.slam.relocalisation`)."""

    #: Off: a long loss is bridged by the IMU's guess alone, and stays in it.
    enabled: bool = True
    #: The front end not tracking for this long (s) is a loss re-tracking did not bridge.
    lost_after_s: float = Field(1.0, gt=0)
    #: The pose graph's odometry across such a loss is this loose (rad, m: standard
    #: deviations): what the IMU (if it was on) carried over it is a guess, and a loop from
    #: the stretch after it to the map moves the whole stretch where the map has it.
    free_sigma: tuple[float, float] = (1.0, 10.0)
    #: Tracking back but not yet relocalised this long (s): stop saying "relocalising" (the
    #: stretch goes on in the IMU's guess; a later loop may still join it to the map).
    give_up_after_s: float = Field(30.0, gt=0)


class DenseMapConfig(_Model):
    """The dense map: TSDF fusion of the keyframes' depth (:mod:`iloco.mapping`, the
    ``dense`` extra; docs/dense-map.md)."""

    #: Voxel edge (m). 2 cm: the room loop's mesh within 1.5 cm of the true surfaces at
    #: 10-20 ms a keyframe on one core (docs/dense-map.md has the measurements).
    voxel_m: float = Field(0.02, gt=0)
    #: The TSDF's truncation, in voxels (the LiDAR's 1-2 cm noise stays inside it).
    truncation_voxels: float = Field(4.0, gt=0)
    #: Depth used (m): the phone's LiDAR is trustworthy to about 4 m.
    min_depth_m: float = Field(0.1, ge=0)
    max_depth_m: float = Field(4.0, gt=0)
    #: The lowest LiDAR confidence fused: 1 keeps the doubtful pixels (the floor seen at a
    #: slant), which the averaging copes with; 2 keeps only the good ones.
    min_confidence: int = Field(1, ge=0, le=2)
    #: Observations (keyframes) a voxel needs to be surface in the mesh: 2 keeps out what
    #: one view alone saw at a grazing angle or through a doorway; a session of one
    #: keyframe then has no mesh (1 keeps everything).
    min_weight: float = Field(2.0, ge=0)
    #: Voxels per block edge (the engine allocates blocks where depth lands).
    block_resolution: int = Field(8, ge=2)
    #: Fuse colour where the frames have it.
    colour: bool = True
    #: A loop moved a fused keyframe (or a point 2 m before it) by more than this many
    #: voxels: the map is fused again from the new poses.
    refuse_above_voxels: float = Field(0.5, ge=0)
    #: The live map (viewer) is brought up to date this often (s), at this voxel size (m),
    #: on this worker: Open3D holds the GIL while it fuses and meshes, so it works in a
    #: process of its own ("thread" and "inline" take turns with tracking); 5 cm keeps the
    #: mesh sent back each second small (a room: about 100 k triangles, 3 MB).
    update_period_s: float = Field(1.0, gt=0)
    live_voxel_m: float = Field(0.05, gt=0)
    live_executor: Literal["process", "thread", "inline"] = "process"


class PaperConfig(_Model):
    """The iLoco paper's own pipeline (``mode: paper``, :mod:`iloco.paper`), a baseline.

    Where the paper names no value, OpenCV's or GTSAM's defaults or the plainest choice;
    each is written down with why in ``docs/benchmarks.md``.
    """

    #: ORB features per frame (OpenCV's default) and Lowe's ratio for the FLANN-LSH matches.
    n_features: int = Field(500, ge=10)
    ratio: float = Field(0.75, gt=0, le=1)
    #: RANSAC + SVD on the matched 3D points: inlier distance (m), minimum inliers.
    ransac_threshold_m: float = Field(0.05, gt=0)
    min_inliers: int = Field(30, ge=3)
    #: A step faster than a hand moves a phone (m/s, rad/s over the frame interval) is refused
    #: as a failed step: not in the paper, but without it a nearly planar view's RANSAC
    #: accepts 180-degree flips (seen on the room loop's seed 2, 38-54 inliers each).
    max_speed_m_s: float = Field(3.0, gt=0)
    max_rate_rad_s: float = Field(6.0, gt=0)
    #: Depth of a keypoint: the depth map's nearest pixel, used between these (m).
    min_depth_m: float = Field(0.1, ge=0)
    max_depth_m: float = Field(10.0, gt=0)
    #: Frames per iSAM2 update (the paper's "mini-batches"), and the extra iSAM2 updates
    #: (Gauss-Newton steps) after the last one, for the final trajectory.
    batch_frames: int = Field(10, ge=1)
    final_iterations: int = Field(5, ge=0)
    #: The VO's between-factor sigmas per frame pair (rad, m): one constant noise model.
    vo_sigma_rotation: float = Field(0.01, gt=0)
    vo_sigma_translation: float = Field(0.01, gt=0)
    #: Seconds of raw IMU at the start whose mean force is taken as gravity (raw sources only:
    #: the paper's app gave gravity-free ``userAcceleration``, integrated with gravity 0).
    gravity_seconds: float = Field(1.0, gt=0)
    #: Bag-of-words loop closure: every ``loop_every`` frames a keyframe joins the database;
    #: a candidate is at least ``loop_min_age_s`` older, has a cosine similarity of at least
    #: ``loop_similarity``, and is accepted with ``loop_min_matches`` ratio-test matches.
    loops: bool = True
    loop_every: int = Field(10, ge=1)
    loop_min_age_s: float = Field(10.0, ge=0)
    loop_similarity: float = Field(0.3, ge=0, le=1)
    loop_min_matches: int = Field(60, ge=3)


class SourceConfig(_Model):
    """What the run read: the source as given (a path, ``KIND:PATH`` or ``sim:SCENARIO``) and
    its own options, complete where the source knows them all (a ``sim:`` source's
    ``duration``, ``seed``, ``timing``, ...). ``iloco run`` applies them when it is given the
    same source again; options on its command line win."""

    spec: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)


class SlamConfig(_Model):
    """The whole tree: every part's settings (:class:`iloco.slam.Slam` and every front end)."""

    #: Which estimator runs (``iloco run --mode``): the fused SLAM or one front end alone.
    mode: Literal["fused", "vo", "icp", "imu", "paper"] = "fused"
    source: SourceConfig = Field(default_factory=SourceConfig)

    #: "auto": RGB-D VO when frames have colour, depth ICP when they do not.
    front_end: Literal["auto", "vo", "icp"] = "auto"
    #: The front end gets the gyro's rotation since the previous frame as a hint (those that
    #: take one: :meth:`iloco.odometry.rgbd.RgbdOdometry.process`). Off: it helps the ATE but
    #: not the room loop's Figure-6 drift (docs/tuning.md).
    gyro_hint: bool = False
    time_offset: TimeOffsetConfig = TimeOffsetConfig()
    init: InitConfig = InitConfig()
    smoother: SmootherConfig = SmootherConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    keyframes: KeyframeStoreConfig = KeyframeStoreConfig()
    loops: LoopClosingConfig = LoopClosingConfig()
    relocalisation: RelocalisationConfig = RelocalisationConfig()
    workers: WorkersConfig = WorkersConfig()
    dense: DenseMapConfig = DenseMapConfig()
    #: The RGB-D visual odometry (``mode: vo``, and the fused mode's front end with colour).
    vo: RgbdVoConfig = Field(default_factory=RgbdVoConfig)
    #: Depth ICP odometry (``mode: icp``, and the fused mode's front end without colour).
    icp: IcpOdometryConfig = Field(default_factory=IcpOdometryConfig)
    #: IMU dead reckoning (``mode: imu``).
    imu_odometry: ImuOdometryConfig = Field(default_factory=ImuOdometryConfig)
    #: The iLoco paper's pipeline, a baseline (``mode: paper``).
    paper: PaperConfig = Field(default_factory=PaperConfig)


def for_source(config: SlamConfig, metadata: dict | None) -> SlamConfig:
    """``config`` as this source needs it: the one place where a source adjusts settings.

    - ``vo``: frame times the source invents (``timing: nominal``) turn the speed checks off
      (:func:`iloco.odometry.settings.config_for_source`);
    - ``smoother.imu`` "auto" becomes the source's IMU (simulator, EuRoC, iPhone);
    - ``imu_odometry.corrected_gyro_bias_sigma`` unset takes that IMU's figure;
    - ``time_offset.dejitter`` "auto" is on where the source stamps frames at send time.

    Idempotent: an adjusted tree (a run's ``config.yaml``) comes out as it went in.
    """
    from iloco.backend.imu_params import imu_name_for, imu_params_for

    metadata = metadata or {}
    vo = config_for_source(metadata, config.vo)
    imu = imu_name_for(config.smoother.imu, metadata)
    imu_odometry = config.imu_odometry
    if imu_odometry.corrected_gyro_bias_sigma is None:
        sigma = imu_params_for(imu, metadata).corrected_gyro_bias_sigma
        imu_odometry = replace(imu_odometry, corrected_gyro_bias_sigma=sigma)
    dejitter = config.time_offset.dejitter
    if dejitter == "auto":
        dejitter = "on" if metadata.get("timing") == "send" else "off"
    return config.model_copy(
        update={
            "vo": vo,
            "imu_odometry": imu_odometry,
            "smoother": config.smoother.model_copy(update={"imu": imu}),
            "time_offset": config.time_offset.model_copy(update={"dejitter": dejitter}),
        }
    )


def switched(
    config: SlamConfig | None, local_ba: bool = True, loops: bool = True
) -> SlamConfig | None:
    """``config`` (None: the defaults) with the VO's local BA and/or loop closing turned off
    (``--no-local-ba``, ``--no-loops``); None when both stay on and none was given."""
    if local_ba and loops:
        return config
    config = config or SlamConfig()
    if not local_ba:
        config = config.model_copy(update={"vo": replace(config.vo, local_ba=False)})
    if not loops:
        config = config.model_copy(
            update={"loops": config.loops.model_copy(update={"enabled": False})}
        )
    return config


def _merge(base: dict, overlay: dict) -> dict:
    out = dict(base)
    for key, value in overlay.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> SlamConfig:
    """The defaults, overlaid by a YAML file and then by ``overrides`` (nested dicts)."""
    data = SlamConfig().model_dump()
    if path is not None:
        loaded = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(loaded, dict):
            raise ValueError(f"{path}: a config file must hold a mapping")
        data = _merge(data, loaded)
    if overrides:
        data = _merge(data, overrides)
    return SlamConfig.model_validate(data)


def dump_config(config: SlamConfig) -> str:
    """The whole configuration as YAML (what ``config.yaml`` holds)."""
    return yaml.safe_dump(config.model_dump(), sort_keys=False)


def write_config(config: SlamConfig, path: str | Path) -> None:
    Path(path).write_text(dump_config(config))
