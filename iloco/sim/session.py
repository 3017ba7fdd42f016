"""A whole simulated phone session, written as the recording a real one would be.

Scenario -> scene + walk -> IMU at 100 Hz and frames at 30 Hz, stamped at capture time or as
the iLoco app stamps them (send time) -> one MCAP session file with colour through real
H.264, LiDAR depth, IMU and the ground truth. Everything is deterministic in the seed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from iloco.geometry import rotation_angle
from iloco.recording import SessionWriter
from iloco.sim.imu import COREMOTION_RESIDUAL, app_stamps, frame_times, synthesize_imu
from iloco.sim.motion import Motion, make_motion
from iloco.sim.render import default_intrinsics, render_colour, render_depth
from iloco.sim.scene import Scene, build_scene
from iloco.types import Intrinsics
from iloco.video import H264Encoder

#: scenario -> (scene builder name, motion scenario, lap time) — see docs/simulator.md.
SCENARIOS: dict[str, tuple[str, str, float | None]] = {
    "room-loop": ("room", "room-loop", 60.0),
    "textureless": ("textureless", "path", None),
    "fast-turns": ("room", "fast-turns", 60.0),
    "two-rooms": ("two_rooms", "path", None),
    "corridor": ("corridor", "path", None),
    "long-walk": ("long_walk", "path", None),
}
TIMINGS = ("capture", "app")


@dataclass(frozen=True)
class SimOptions:
    """Everything that decides a simulated session; equal options give equal files."""

    scenario: str = "room-loop"
    duration: float = 60.0
    seed: int = 0
    fps: float = 30.0
    colour_size: tuple[int, int] = (640, 360)
    depth_size: tuple[int, int] = (320, 180)
    timing: str = "capture"
    blackouts: tuple[tuple[float, float], ...] = ()
    #: (start, seconds): the camera covered and the IMU off while the phone is carried at
    #: least :data:`KIDNAP_MOVE_M` away and turned :data:`KIDNAP_TURN_DEG`, back to a place
    #: it walked through before (:func:`plan_carries`), so that only a global
    #: relocalisation finds it again.
    kidnaps: tuple[tuple[float, float], ...] = ()
    start_variant: int = 0
    stationary: float = 1.5
    imu_rate: float = 100.0
    exposure: float = 1.0 / 60.0
    #: Most sub-exposure renders a blurred picture averages; fewer when it barely moves.
    blur_samples: int = 4
    #: Session clock at the walk's t = 0, as a phone's seconds-since-boot would be.
    clock_origin: float = 100.0
    #: CoreMotion's rotationRate keeps the residual of its bias measured on a real phone
    #: (:data:`iloco.sim.imu.COREMOTION_RESIDUAL`), as a real phone's does; False: an exact
    #: correction (kinder than any phone: the corrected gyro alone then holds heading).
    gyro_residual: bool = True
    #: Seconds a lap of a closed walk takes (the room scenarios pause and pan to make 60):
    #: -1 the scenario's own, 0 no pauses (a lap of the room loop then takes ~23 s: quick
    #: revisits for short loop-closure sessions).
    lap_time: float = -1.0

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(
                f"unknown scenario {self.scenario!r}; choose one of {', '.join(SCENARIOS)}"
            )
        if self.timing not in TIMINGS:
            raise ValueError(f"timing must be capture or app, not {self.timing!r}")
        if self.duration <= 0 or self.fps <= 0:
            raise ValueError("duration and fps must be positive")
        for what, spans in (("blackout", self.blackouts), ("kidnap", self.kidnaps)):
            for start, length in spans:
                if length <= 0 or start < 0:
                    raise ValueError(f"{what} {start}:{length} must start >= 0 and last > 0 s")


#: How far a kidnap carries the phone at least: beyond what re-tracking against recent frames
#: or the IMU could bridge.
KIDNAP_MOVE_M = 2.0
KIDNAP_TURN_DEG = 90.0
#: The walk is searched back for the place a kidnap ends in steps of this (s).
_KIDNAP_STEP_S = 0.5


#: What a session's metadata says of its rotationRate (``gyro_model``), by ``gyro_residual``.
GYRO_MODELS = {True: "coremotion-residual", False: "exact-correction"}


@dataclass
class SimSession:
    """The pieces of a session before they are rendered."""

    options: SimOptions
    scene: Scene
    motion: Motion
    colour_intrinsics: Intrinsics
    depth_intrinsics: Intrinsics
    frame_t: np.ndarray  # capture times (walk clock)
    metadata: dict = field(default_factory=dict)


def _waypoints_for_variant(scene: Scene, variant: int) -> np.ndarray:
    """Another start in the same scene: a later corner of a loop, or an open path reversed."""
    wp = np.asarray(scene.waypoints, dtype=float)
    if variant == 0:
        return wp
    if scene.closed:
        return np.roll(wp, -variant, axis=0)
    return wp[::-1].copy() if variant % 2 else wp


def _lap_time(option: float, scenario_default: float | None) -> float | None:
    if option < 0:
        return scenario_default
    return None if option == 0 else float(option)


def plan_carries(
    motion: Motion, kidnaps: tuple[tuple[float, float], ...]
) -> list[dict[str, float]]:
    """Sets ``motion.carries`` so that each kidnap ends at the latest place *earlier* along
    the walk (in :data:`_KIDNAP_STEP_S` steps) at least :data:`KIDNAP_MOVE_M` from where it
    began and turned :data:`KIDNAP_TURN_DEG` from it: the phone is carried back to somewhere
    it has seen, and walks on from there, so that a relocalisation has a map to find itself
    in. Returns what each kidnap did, for the session's metadata."""
    carries: list[tuple[float, float, float]] = []
    done = []
    for start, seconds in sorted(kidnaps):
        w_end = float(motion.walk_time(start + seconds))
        for back in np.arange(_KIDNAP_STEP_S, w_end + 1e-9, _KIDNAP_STEP_S):
            motion.carries = (*carries, (start, seconds, -float(back)))
            T0, T1 = motion.pose_cam(np.array([start, start + seconds]))
            moved = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
            turned = float(np.degrees(rotation_angle(T0[:3, :3].T @ T1[:3, :3])))
            if moved >= KIDNAP_MOVE_M and turned >= KIDNAP_TURN_DEG:
                break
        else:
            motion.carries = tuple(carries)
            raise ValueError(
                f"kidnap {start}:{seconds}: no place earlier along the walk is "
                f"{KIDNAP_MOVE_M} m away and {KIDNAP_TURN_DEG} deg round from there"
            )
        carries.append((start, seconds, -float(back)))
        done.append(
            {"start_s": start, "seconds": seconds, "carried_back_s": float(back),
             "moved_m": moved, "turned_deg": turned}
        )  # fmt: skip
    motion.carries = tuple(carries)
    return done


def plan_session(options: SimOptions) -> SimSession:
    scene_name, motion_scenario, lap_time = SCENARIOS[options.scenario]
    scene = build_scene(scene_name, seed=options.seed, texture_set="test")
    waypoints = _waypoints_for_variant(scene, options.start_variant)
    motion = make_motion(
        motion_scenario,
        duration=options.duration,
        seed=options.seed,
        waypoints=waypoints,
        closed=scene.closed,
        stationary=options.stationary,
        lap_time=_lap_time(options.lap_time, lap_time) if scene.closed else None,
    )
    colour_k = default_intrinsics(*options.colour_size)
    depth_k = colour_k.scaled(*options.depth_size)
    metadata = {
        "source": "simulator",
        "device": "simulated LiDAR iPhone",
        "protocol": "iphone-stream-v1" if options.timing == "app" else "capture",
        "timing": "send" if options.timing == "app" else "capture",
        "image_streams": ["colour", "depth", "confidence"],
        "gravity_removed": options.timing == "app",
        "world_frame": "gravity z-up",
        "scenario": options.scenario,
        "simulator": {k: v for k, v in asdict(options).items()},
        "camera": "rear wide camera, OpenCV axes; R_cam_from_dev as in the iPhone spec",
        "lever_arm_m": float(motion.lever_arm),
    }
    if options.kidnaps:
        metadata["kidnaps"] = plan_carries(motion, options.kidnaps)
    return SimSession(
        options,
        scene,
        motion,
        colour_k,
        depth_k,
        frame_times(0.0, options.duration, options.fps),
        metadata,
    )


def _in_blackout(t: float, blackouts: tuple[tuple[float, float], ...]) -> bool:
    return any(start <= t < start + length for start, length in blackouts)


def _imu_off(t: np.ndarray, kidnaps: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Which IMU samples a kidnap silences (the phone in a pocket, its motion app paused)."""
    off = np.zeros(len(t), dtype=bool)
    for start, length in kidnaps:
        off |= (t >= start) & (t < start + length)
    return off


#: Sub-exposure renders are spaced so that the picture moves at most this far between them.
BLUR_PIXELS_PER_SAMPLE = 2.0
#: Distance (m) at which the blur of a translation is judged: a room's typical depth.
_TYPICAL_DEPTH = 2.0


def _blur_pixels(plan: SimSession, truth) -> np.ndarray:
    """How far (px) the picture moves during each frame's exposure, from the true motion."""
    omega = np.linalg.norm(truth.omega_dev, axis=1)
    speed = np.linalg.norm(truth.v_world_cam, axis=1)
    f = plan.colour_intrinsics.fx
    return plan.options.exposure * f * (omega + speed / _TYPICAL_DEPTH)


@dataclass(frozen=True)
class RenderedFrame:
    index: int
    t: float  # capture time, walk clock
    T_world_from_cam: np.ndarray
    colour: np.ndarray
    depth: np.ndarray  # float16 metres, NaN for none: what the app sends
    confidence: np.ndarray


def render_frames(plan: SimSession) -> Iterator[RenderedFrame]:
    """Every frame of the session in capture order, deterministic in the seed."""
    o = plan.options
    truth = plan.motion.ground_truth(plan.frame_t)
    blur_px = _blur_pixels(plan, truth)
    rng = np.random.default_rng([o.seed, 0x46524D])
    w, h = o.colour_size
    for i, tc in enumerate(plan.frame_t):
        T = truth.T_world_from_cam[i]
        if _in_blackout(float(tc), o.blackouts + o.kidnaps):
            colour = np.clip(rng.normal(2.0, 2.0, (h, w, 3)), 0, 255).astype(np.uint8)
            depth = np.full((o.depth_size[1], o.depth_size[0]), np.nan, np.float32)
            confidence = np.zeros(depth.shape, np.uint8)
        else:
            k = int(np.clip(np.ceil(blur_px[i] / BLUR_PIXELS_PER_SAMPLE), 1, o.blur_samples))
            # The exposure is centred on the capture time; its poses blur the picture.
            poses = plan.motion.pose_cam(tc + ((np.arange(k) + 0.5) / k - 0.5) * o.exposure)
            colour = render_colour(plan.scene, plan.colour_intrinsics, poses, rng)
            depth, confidence = render_depth(plan.scene, plan.depth_intrinsics, T, rng)
        yield RenderedFrame(i, float(tc), T, colour, depth.astype(np.float16), confidence)


def write_session(
    options: SimOptions,
    out: str | Path,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Simulate and record one session; returns its metadata (as written into the file)."""
    plan = plan_session(options)
    o = options
    noise = COREMOTION_RESIDUAL if o.gyro_residual else None
    imu = synthesize_imu(
        plan.motion, 0.0, o.duration, rate=o.imu_rate, seed=o.seed, noise_model=noise
    )
    plan.metadata["gyro_model"] = GYRO_MODELS[o.gyro_residual]
    if o.gyro_residual:
        plan.metadata["coremotion_rate_residual"] = {
            "offset_rad_s": noise.corrected_rate_offset,
            "sigma_rad_s": noise.corrected_rate_sigma,
            "tau_s": noise.corrected_rate_tau,
        }
    frame_t = plan.frame_t
    origin = o.clock_origin
    if o.timing == "app":
        stamps = app_stamps(frame_t, imu.t, seed=o.seed)
        video_stamp = stamps.video_send_t
        # The server drops the timer's repeats of a sample; the recording holds what it keeps.
        keep = np.concatenate([[True], np.diff(stamps.imu_index) != 0])
        keep &= ~_imu_off(imu.t[stamps.imu_index], o.kidnaps)
        imu_stamp, imu_index = stamps.imu_send_t[keep], stamps.imu_index[keep]
        plan.metadata["video_time_offset_s"] = float(np.mean(video_stamp - frame_t))
        plan.metadata["imu_time_offset_s"] = float(np.mean(imu_stamp - imu.t[imu_index]))
        plan.metadata["camera_imu_offset_s"] = stamps.mean_offset
    else:
        video_stamp = frame_t
        on = ~_imu_off(imu.t, o.kidnaps)
        imu_stamp, imu_index = imu.t[on], np.arange(len(imu))[on]
        plan.metadata.update(
            video_time_offset_s=0.0, imu_time_offset_s=0.0, camera_imu_offset_s=0.0
        )
    # crf 15 keeps the H.264 round trip above 35 dB PSNR, sensor noise and all (crf 16 gave
    # 35.2 dB at worst over a 60 s room-loop: too close).
    encoder = H264Encoder(*o.colour_size, fps=o.fps, keyframe_interval=30, crf=15)
    # Interleave by stamp: the file is written in time order, as a live server would see it.
    queue = [(float(s), 1, i) for i, s in enumerate(video_stamp)]
    queue += [(float(s), 0, int(k)) for s, k in zip(imu_stamp, imu_index, strict=True)]
    queue.sort()
    frames = render_frames(plan)
    with SessionWriter(out, plan.metadata) as w:
        w.write_calibration(origin, plan.colour_intrinsics)
        w.write_calibration(origin, plan.depth_intrinsics, depth=True)
        for stamp, kind, i in queue:
            t = origin + stamp
            if kind == 0:
                if o.timing == "capture":
                    w.write_imu(t, imu.raw_gyro[i], imu.specific_force[i])
                w.write_device_motion(
                    t, imu.rotation_rate[i], imu.user_accel_g[i], imu.gravity_g[i]
                )
                continue
            f = next(frames)
            assert f.index == i, "send stamps keep the capture order"
            w.write_video(t, encoder.encode(f.colour))
            w.write_depth(t, f.depth, f.confidence)
            w.write_reference_pose(origin + f.t, f.T_world_from_cam)
            if progress is not None:
                progress(f.index + 1, len(frame_t))
        for k in range(len(imu.knots)):
            j = min(k, len(imu) - 1)
            w.write_imu_state(
                origin + float(imu.knots[k]),
                imu.R_world_from_dev[k],
                imu.p_world_dev[k],
                imu.v_world_dev[k],
                imu.gyro_bias[j],
                imu.accel_bias[j],
            )
    return plan.metadata


def options_from_metadata(metadata: dict) -> SimOptions | None:
    """The options a simulated session was rendered with, from its metadata (None when the
    metadata is not a simulator's): what a check against the true scene rebuilds it from."""
    given = metadata.get("simulator") if metadata.get("source") == "simulator" else None
    if not isinstance(given, dict):
        return None

    def tuples(value):
        return tuple(tuples(v) for v in value) if isinstance(value, list | tuple) else value

    known = {f.name for f in fields(SimOptions)}
    return SimOptions(**{k: tuples(v) for k, v in given.items() if k in known})
