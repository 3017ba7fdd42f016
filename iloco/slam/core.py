"""The online Slam object: a visual front end and the IMU fused in GTSAM, one event at a time.

**Flow.** Every frame goes to the visual front end (RGB-D VO; depth ICP for depth-only
sources) at once, with the gyro's rotation since the previous frame when it takes one
(:mod:`~iloco.slam.gyro_hint`). The IMU is buffered. For at least ``time_offset.window_s``
seconds the pipeline is *warming up*: it emits the front end's poses while it gathers what
fusion needs, then

1. takes the camera-IMU **time offset** from the online estimator once its standard error is
   below ``time_offset.max_sigma_s``, and from then on moves every frame to its capture time
   on the IMU clock (``t = capture - offset``; ``capture``: the stamp without its jitter).
   The estimate keeps being refined while fusing; the final outputs take the session's
   (:mod:`~iloco.slam.timing`);
2. **initialises** the smoother at the first tracked frame: attitude from the front end's
   rotations and the accelerometer, velocity from the front end's first positions, the gyro
   bias from a still start; gravity-removed input runs with gravity 0 in the first camera's
   frame (:mod:`~iloco.slam.startup`, a pure function of the warm-up);
3. replays the buffered frames and IMU through the smoother and goes on live. The warm-up's
   buffers are dropped then: from here on nothing grows with time but the outputs.

**Fusion.** Smoother keyframes are the front end's keyframes plus one every
``keyframe_interval_s``, measured by the front end's own relative poses
(:mod:`~iloco.slam.keyframe_fusion`). Each new smoother keyframe is a keyframe of the global
:class:`~iloco.backend.pose_graph.PoseGraph` (:meth:`Slam._new_keyframe`, the one place they
are made), whose odometry is the smoother's estimates ``pose_graph.delay_s`` late
(:mod:`~iloco.slam.graph_feed`); :meth:`Slam.add_loop` is where loop closures come in.

**Estimates.** Every frame gives one (``info["phase"]``: "warmup", then "fused"); once fusing,
every IMU sample gives one too (``"imu"``): the latest fused frame carried forward by the
samples since (:class:`~iloco.backend.live.ImuPropagator`), so the live pose moves at IMU
rate. IMU-rate estimates are only emitted, never part of the trajectories.

**Outputs** (camera poses, capture times on the IMU clock, :mod:`~iloco.slam.outputs`):
:meth:`Slam.online_trajectory`, the frames' estimates as emitted (the warm-up's moved once into
the fused world); :meth:`Slam.final_trajectory`: every fused frame, moved with its keyframe by
the pose graph's correction and stamped with the final offset.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from iloco.backend.imu_params import imu_params_for
from iloco.backend.pose_graph import PoseGraphTenant
from iloco.backend.smoother import VisualInertialSmoother
from iloco.config import KeyframeStoreConfig, SlamConfig, WorkersConfig, for_source
from iloco.estimator import front_end_report
from iloco.geometry import R_CAM_FROM_DEV, adjoint, invert_pose, make_pose
from iloco.keyframes import KeyframeImages, KeyframeStore
from iloco.odometry.base import Odometry, PoseEstimate, TrackingState
from iloco.odometry.factory import make_odometry
from iloco.run_files import RunFiles, write_json
from iloco.slam.graph_feed import GraphFeed
from iloco.slam.graph_worker import PoseGraphOnWorker
from iloco.slam.gyro_hint import GyroHint
from iloco.slam.keyframe_fusion import KeyframeFusion
from iloco.slam.loop_closing import LoopClosing
from iloco.slam.outputs import FrameLog, trajectory_meta, world_frame
from iloco.slam.records import TRACKED, FrameRecord
from iloco.slam.relocalisation import LOST, RELOCALISING, Relocalisation
from iloco.slam.startup import start_state
from iloco.slam.stats import Stats
from iloco.slam.timing import FrameTiming
from iloco.slam.view import SlamReadModel
from iloco.trajectory_io import write_tum
from iloco.types import Event, ImuSample, RgbdFrame, Trajectory
from iloco.workers import BackEndWorker

FloatArray = NDArray[np.float64]


def dev_from_cam(metadata: dict) -> FloatArray:
    """``T_dev_from_cam``: the source's stated extrinsics (EuRoC) or the iPhone rotation."""
    T = metadata.get("T_body_from_camera")
    if T is not None:
        return np.asarray(T, dtype=float).reshape(4, 4)
    return make_pose(R_CAM_FROM_DEV.T)


def front_end_kind(config: SlamConfig, frame: RgbdFrame) -> str:
    """The front end for these settings: RGB-D VO, or depth ICP for depth-only frames."""
    if config.front_end != "auto":
        return config.front_end
    return "vo" if frame.colour is not None else "icp"


def _timing(name: str, doc: str) -> property:
    return property(lambda self: getattr(self.timing, name), doc=doc)


class Slam:
    """Visual-inertial SLAM over events (``mode = "fused"``); implements :class:`Odometry`.

    ``metadata``: the source's (extrinsics, which IMU, the world it states); ``front_end``:
    a ready-made front end instead of the configured one.
    """

    mode = "fused"
    time_offset = _timing("start_estimate", "The offset estimate fusion started with.")
    time_offset_refined = _timing("refined", "The latest estimate (the session's, finished).")
    offset_s = _timing("offset_s", "The offset in use (s); the final one after finish.")
    offset_start_s = _timing("offset_start_s", "The offset fusion started with (s).")
    offset_history = _timing("history", "(frame stamp, offset from then) of each refinement.")
    frame_clock = _timing("clock", "Frame stamps put back on the camera's grid, or None.")

    def __init__(
        self,
        config: SlamConfig | None = None,
        metadata: dict | None = None,
        front_end: Odometry | None = None,
    ) -> None:
        self.metadata = dict(metadata or {})
        self.config = cfg = for_source(config or SlamConfig(), self.metadata)
        self._front = front_end
        self._front_lock = threading.Lock()
        self.T_dev_from_cam = dev_from_cam(self.metadata)
        self._T_cam_from_dev = invert_pose(self.T_dev_from_cam)
        self.imu_params = imu_params_for(cfg.smoother.imu, self.metadata)
        self.gravity_removed: bool | None = None
        R_cam_from_dev = self._T_cam_from_dev[:3, :3]
        self.timing = FrameTiming(cfg.time_offset, R_cam_from_dev, cfg.init.gravity_window_s)
        self.hint = GyroHint(cfg.gyro_hint, R_cam_from_dev)
        self.stats = Stats()
        self.log = FrameLog()
        self.init_info: dict = {}
        #: The global pose graph, on a worker beside tracking (:mod:`iloco.slam.graph_worker`).
        self.graph = PoseGraphOnWorker(_pose_graph_worker(cfg, self.metadata))
        #: Every pose-graph keyframe of the session (:mod:`iloco.keyframes`).
        self.keyframes = KeyframeStore(self._keyframe_pose, _pictures(cfg.keyframes))
        #: Loop closing (None when off or no pictures are kept: ``iloco run --no-loops``).
        self.loops: LoopClosing | None = None
        if cfg.loops.enabled and self.keyframes.images is not None:
            self.loops = self._loop_closing()
        #: Long losses and relocalisation (None when off).
        self.reloc: Relocalisation | None = None
        if cfg.relocalisation.enabled:
            self.reloc = Relocalisation(cfg.relocalisation)
        self._loops_seen = 0  # accepted loops the relocalisation has been told of
        #: A saved map to find the session in (:meth:`load_map`), and, once found, what moves
        #: the poses this Slam emits (its fused world; the front end's while warming up)
        #: into the map's frame.
        self.saved_map = None
        self.map_reloc = None
        self._map_lookup = None  # the live map lookup's thread
        self._map_seen = False
        self.T_map_from_session: FloatArray | None = None
        self._found_in_warmup = False
        self._announce_map = False
        #: What sinks may read (:class:`iloco.view.SlamView`).
        self.view = SlamReadModel(self)
        self.fusion = KeyframeFusion(cfg.smoother, self.T_dev_from_cam, self.stats)
        self.feed: GraphFeed | None = None  # once fusing
        # The warm-up's buffers, dropped once fusion starts.
        self._frames: list[FrameRecord] = []
        self._imu_log: list[ImuSample] = []
        self._last_imu_t = -np.inf
        self._T_world_from_fe = np.eye(4)
        self._finished = False

    @property
    def smoother(self) -> VisualInertialSmoother | None:
        return self.fusion.smoother

    @property
    def front_end(self) -> Odometry | None:
        """The visual front end (None before the first frame chose it)."""
        return self._front

    # --- the Odometry protocol ---------------------------------------------------------
    @property
    def fusing(self) -> bool:
        return self.fusion.started

    def process(self, event: Event) -> PoseEstimate | None:
        """Consume one event; a frame gives an estimate, and so does an IMU sample once
        fusing (the live pose at IMU rate, ``info["phase"] == "imu"``)."""
        if isinstance(event, ImuSample):
            return self._process_imu(event)
        if not isinstance(event, RgbdFrame):
            return None
        self.stats.frames += 1
        self.graph.poll()
        if self.loops is not None:
            self.loops.poll()
        clock = {"t": event.t}
        capture = self.timing.capture(event.t)  # once per frame: the clock learns from it
        start, cpu_start = time.perf_counter(), time.thread_time()
        front = self._front_end(event)
        hint = self._rotation_hint(capture) if self.hint.taken_by(front) else None
        est = front.process(event) if hint is None else front.process(event, rotation_hint=hint)
        found_now = self._look_in_map(est)
        t_back, cpu_back = time.perf_counter(), time.thread_time()
        clock["front_end_ms"] = 1e3 * (t_back - start)
        clock["front_end_cpu_ms"] = 1e3 * (cpu_back - cpu_start)
        out = None
        if est is not None:
            self.timing.add_frame(capture, est.T_world_from_cam, est.state in TRACKED)
            if not self.fusing:
                # The warm-up does not hold its images (seconds of colour): its replayed
                # keyframes keep only those of the front end's keyframes (their snapshots).
                out = self._warm_up(FrameRecord(event.t, est, capture), clock)
            else:
                self.timing.refine(event.t)
                said = self._relocalisation_frame(capture - self.timing.offset_s, est)
                out = self._fuse(FrameRecord(event.t, est, capture, event), clock)
                T_odom_cam = invert_pose(self.log.T_map_from_odom) @ out.T_world_from_cam
                self.fusion.restart_live(out.t, T_odom_cam @ self._T_cam_from_dev)
                out = self._relocalisation_state(out, said)
            if found_now:
                self._map_found(est, out)
            out = self._in_map(out)
            fused = out.info.get("phase") == "fused"
            self.view.frame_placed(out.T_world_from_cam, est.T_world_from_cam if fused else None)
            clock["back_end_ms"] = 1e3 * (time.perf_counter() - t_back)
            clock["back_end_cpu_ms"] = 1e3 * (time.thread_time() - cpu_back)
        clock["total_ms"] = 1e3 * (time.perf_counter() - start)
        self.stats.per_frame.append(clock)
        return out

    def prepare(self, frame: RgbdFrame) -> None:
        """HOOK (prefetch, :func:`iloco.pipeline.prefetched`): the front end's ``prepare``
        (the frame made ready ahead, on a worker thread), when it has one."""
        prepare = getattr(self._front_end(frame), "prepare", None)
        if prepare is not None:
            prepare(frame)

    @property
    def parallel_prepare(self) -> bool:
        """Whether :meth:`prepare` may run on several threads at once: the front end's say
        (those the Slam makes itself may)."""
        if self._front is None:
            return True
        return bool(getattr(self._front, "parallel_prepare", False))

    def trajectory(self) -> Trajectory:
        """The final (pose-graph) camera trajectory."""
        return self.final_trajectory()

    def add_loop(
        self, i: int, j: int, T_i_from_j: FloatArray, covariance: FloatArray, **kwargs
    ) -> None:
        """A loop closure between keyframes ``i`` and ``j`` (device frames, ``(omega, v)``
        covariance); it goes to the global pose graph, never to the smoother."""
        self.graph.add_loop(i, j, T_i_from_j, covariance, **kwargs)
        self.graph.optimise()
        if self._finished:  # no keyframe will come to apply it: now
            self.graph.sync()

    def keyframe_times(self) -> list[float]:
        return [k.t for k in self.fusion.keyframes]

    # --- a saved map -----------------------------------------------------------------------
    def load_map(self, saved) -> None:
        """Find this session in ``saved`` (:class:`iloco.maps.SavedMap`) and report its poses
        in the map's frame from then on (:mod:`iloco.loop.map_relocaliser`)."""
        from iloco.loop.map_relocaliser import MapRelocaliser

        cfg = self.config
        self.saved_map = saved
        self.map_reloc = MapRelocaliser(saved, cfg.loops, cfg.vo, cfg.icp.icp)
        if applied(cfg.workers, self.metadata) == "asap":
            # Live: a lookup (0.2-0.3 s) on a thread beside tracking, the latest keyframe only.
            from iloco.publish.common import LatestWorker

            self._map_lookup = LatestWorker("iloco-map-lookup")

    def _look_in_map(self, est: PoseEstimate | None) -> bool:
        """A front-end keyframe looked up in the saved map: whether the session is found now
        (offline at that keyframe, so that a run repeats; live, at the frame after the
        lookup's thread found it: the transform found holds for any frame of the session)."""
        reloc = self.map_reloc
        if reloc is None or self._map_seen or est is None:
            return False
        if self._map_lookup is None:
            found = est.snapshot is not None and reloc.snapshot(est.snapshot)
        else:
            if est.snapshot is not None and not reloc.found:
                self._map_lookup.submit("map", partial(reloc.snapshot, est.snapshot))
            found = reloc.found
        self._map_seen = found
        return found

    def _map_found(self, est: PoseEstimate, out: PoseEstimate) -> None:
        """Found in the map at this frame: what moves the poses emitted now into it."""
        T_map_cam = self.map_reloc.T_map_from_world @ est.T_world_from_cam
        self.T_map_from_session = T_map_cam @ invert_pose(out.T_world_from_cam)
        self._found_in_warmup = not self.fusing
        self._announce_map = True

    def _in_map(self, out: PoseEstimate) -> PoseEstimate:
        if self.T_map_from_session is None:
            return out
        state = out.state
        if self._announce_map:
            self._announce_map, state = False, TrackingState.RELOCALISED
        T = self.T_map_from_session @ out.T_world_from_cam
        return replace(out, T_world_from_cam=T, state=state)

    # --- long losses -----------------------------------------------------------------------
    def _relocalisation_frame(self, t: float, est: PoseEstimate) -> TrackingState | None:
        """The relocalisation's bookkeeping for a frame at ``t`` (IMU clock): the loops
        accepted since (one from the new map to the old relocalises, at once), the loss; the
        state the frame's estimate says (None: the front end's)."""
        reloc, loops = self.reloc, self.loops
        if reloc is None:
            return None
        if loops is not None:
            accepted = loops.accepted_loops
            for loop in accepted[self._loops_seen :]:
                m, q = loop["match"], loop["query"]
                if reloc.crosses(m, q):
                    jump = self._relocalise(m, q, np.asarray(loop["T_match_from_query"]))
                    reloc.relocalised(t, (m, q), jump)
            self._loops_seen = len(accepted)
        return reloc.frame(t, est.state, est.keyframe)

    def _relocalise(self, m: int, q: int, T_m_from_q_cam: FloatArray) -> float:
        """The online correction from a relocalising loop at once: the map's pose of the old
        keyframe ``m``, the loop, the new keyframe ``q``'s odometry pose. Returns how far it
        moved the online pose (m)."""
        T_m_q = self.T_dev_from_cam @ T_m_from_q_cam @ self._T_cam_from_dev
        T_map_q = self.graph.pose(m) @ T_m_q
        T = T_map_q @ invert_pose(self._keyframe_odometry_pose(q))
        before = self.log.T_map_from_odom @ self._keyframe_odometry_pose(q)
        self.loops.T_map_from_odom = T
        self.log.T_map_from_odom = T
        return float(np.linalg.norm(T_map_q[:3, 3] - before[:3, 3]))

    def _relocalisation_state(self, out: PoseEstimate, said: TrackingState | None) -> PoseEstimate:
        if said is None and (self.reloc is None or self.reloc.state != RELOCALISING):
            return out
        info = dict(out.info)
        if self.reloc is not None and self.reloc.state == RELOCALISING:
            info["relocalising"] = True
        return replace(out, state=said or out.state, info=info)

    # --- the warm-up and the start -------------------------------------------------------
    def _front_end(self, frame: RgbdFrame) -> Odometry:
        if self._front is None:
            with self._front_lock:  # preparing threads may ask for it first, and at once
                if self._front is None:
                    kind = front_end_kind(self.config, frame)
                    apply = applied(self.config.workers, self.metadata)
                    self._front = make_odometry(kind, self.config, apply)
        return self._front

    def _warm_up(self, rec: FrameRecord, clock: dict) -> PoseEstimate:
        """A frame before fusion: buffered, and fusion starts when it may (the fused estimate
        of this frame then); else the front end's pose, stamped with the fixed offset."""
        t = rec.capture - self.config.time_offset.fixed_s  # before the start re-grids it
        self._frames.append(rec)
        first = self._frames[0].stamp
        if self._imu_log and len(self._frames) >= 2 and self.timing.ready(rec.stamp, first):
            t0 = time.perf_counter()
            out = self._start_fusion()  # replays the buffered frames, this one too
            clock["start_fusion_ms"] = 1e3 * (time.perf_counter() - t0)
            if out is not None:
                self.log.emitted(out.t, out.T_world_from_cam, "fused")
                return out
        return self.log.warmup(rec, t)

    def _start_fusion(self) -> PoseEstimate | None:
        """Initialise the smoother and replay the warm-up through it; the estimate of the
        last frame (None when no frame can start it yet)."""
        cfg, frames, imu = self.config, self._frames, self._imu_log
        start = start_state(
            frames,
            imu,
            self.timing.start(frames),
            self._T_cam_from_dev,
            bool(self.gravity_removed),
            cfg.init,
            corrected_gyro_bias_sigma=self.imu_params.corrected_gyro_bias_sigma,
            sigma_bias_gyro=cfg.smoother.sigma_bias_gyro,
        )
        if start is None:
            return None
        self._T_world_from_fe, self.init_info = start.T_world_from_fe, start.info
        if self._found_in_warmup:  # found in the front end's world: now emitted in the fused
            self.T_map_from_session = self.T_map_from_session @ invert_pose(start.T_world_from_fe)
            self._found_in_warmup = False
        first, vo = frames[start.first], getattr(self._front, "mode", None) == "vo"
        state = self.fusion.begin(start, first, imu[start.imu_from :], self.imu_params, vo)
        self.feed = GraphFeed(self.graph, self.smoother, self.fusion.keyframes, cfg.pose_graph)
        self._new_keyframe(0, start.t0, first, state.T_world_from_dev)
        T0 = state.T_world_from_dev @ self.T_dev_from_cam
        last = self.log.fused_frame(first, start.t0, T0, 0, "fused", True, replay=True)
        for rec in frames[start.first + 1 :]:
            last = self._fuse(rec, {}, replay=True)
        # The warm-up's buffers are no longer needed: nothing may grow with the session.
        self._frames, self._imu_log = [], []
        self.fusion.restart_live(last.t, last.T_world_from_cam @ self._T_cam_from_dev)
        return last

    # --- fusion --------------------------------------------------------------------------
    def _fuse(self, rec: FrameRecord, clock: dict, replay: bool = False) -> PoseEstimate:
        """A frame through the smoother (a keyframe when it is one): its fused estimate."""
        t = rec.capture - self.timing.offset_s
        t_start = time.perf_counter()
        state = self.fusion.add_frame(rec, t)
        if state is not None:
            self._new_keyframe(state.index, t, rec, state.T_world_from_dev)
        T_world_cam, pose_from = self.fusion.pose(rec, t, state)
        clock["smoother_ms"] = 1e3 * (time.perf_counter() - t_start)
        if state is not None:
            t_graph = time.perf_counter()
            self.feed.keyframe_added(state.index)
            clock["pose_graph_ms"] = 1e3 * (time.perf_counter() - t_graph)
        if rec.estimate.map_measurements:
            self._add_map_measurements(rec.estimate.map_measurements)
        kf = self.fusion.latest.index
        return self.log.fused_frame(rec, t, T_world_cam, kf, pose_from, state is not None, replay)

    def _add_map_measurements(self, measurements) -> None:
        """The local map's refinements of earlier keyframes (the VO's local BA: a keyframe
        against the most covisible one that stayed fixed, often one seen a lap before) as
        pose-graph constraints between the keyframes made from those frames, and as smoother
        factors where both are still in its window."""
        Ad = adjoint(self.T_dev_from_cam)
        T_cd = self._T_cam_from_dev
        for m in measurements:
            ref, kf = self.keyframes.by_stamp(m.ref_t), self.keyframes.by_stamp(m.t)
            if ref is None or kf is None or ref.index == kf.index:
                self.stats.map_unmatched += 1
                continue
            T_dev = self.T_dev_from_cam @ m.T_ref_from_cam @ T_cd
            cov = self.fusion.floored(m.covariance)
            self.feed.add_constraint(ref.index, kf.index, T_dev, Ad @ cov @ Ad.T)
            self.stats.map_constraints += 1
            if self.config.smoother.vo_local_map and self.fusing:
                added = self.smoother.add_between(ref.index, kf.index, m.T_ref_from_cam, cov)
                self.stats.map_smoother += int(added)

    def _new_keyframe(self, index: int, t: float, rec: FrameRecord, T_world_from_dev) -> None:
        """THE place each pose-graph keyframe is made, the start's (0) and every smoother
        keyframe's after it: ``index``, ``t`` (IMU clock), the front end's ``rec.estimate``,
        the images ``rec.frame`` (None for those replayed from the warm-up) and the device
        pose ``T_world_from_dev`` (the smoother's, as the keyframe is new)."""
        self.graph.add_keyframe(index, t, T_world_from_dev)
        self.graph.keyframe_made(index)
        if self.reloc is not None and self.feed is not None and self.reloc.keyframe_is_free(index):
            self.feed.free(index, self.reloc.free_covariance())
        est = rec.estimate
        measured_from = [] if est.ref_t is None else [est.ref_t, *(a.ref_t for a in est.anchors)]
        T_world_cam = T_world_from_dev @ self.T_dev_from_cam
        frame = rec.frame if self.config.keyframes.pictures == "all" else None  # else snapshot's
        self.keyframes.add(index, t, rec.stamp, T_world_cam, frame, est.snapshot, measured_from)
        if self.loops is not None:
            self.loops.gravity_aligned = not self.gravity_removed
            before = self.reloc.relocalise_before if self.reloc is not None else None
            self.loops.keyframe_made(index, before)
            self.log.T_map_from_odom = self.loops.T_map_from_odom

    def _loop_closing(self) -> LoopClosing:
        from iloco.loop.closer import LoopCloser

        cfg = self.config
        closer = LoopCloser(self.keyframes, cfg.loops, cfg.vo, cfg.icp.icp, up=self._up)
        return LoopClosing(
            cfg.loops,
            cfg.workers,
            applied(cfg.workers, self.metadata),
            self.graph,
            self.keyframes,
            self._keyframe_odometry_pose,
            self.T_dev_from_cam,
            closer,
        )

    def _up(self) -> FloatArray | None:
        """The world's up where the IMU gives gravity (None: gravity-removed input, whose
        world is the first camera's: the depth-only detector estimates its own up)."""
        if self.gravity_removed is None or self.gravity_removed or not self.fusing:
            return None
        return np.array([0.0, 0.0, 1.0])

    def _keyframe_odometry_pose(self, index: int) -> FloatArray:
        """Keyframe ``index``'s device pose as the smoother had it when it was new."""
        return self.fusion.keyframes[index].T_world_dev_online

    def _keyframe_pose(self, index: int) -> FloatArray | None:
        """Keyframe ``index``'s optimised camera pose (None before the graph holds it)."""
        if index >= len(self.graph):
            return None
        return self.graph.pose(index) @ self.T_dev_from_cam

    # --- the IMU -------------------------------------------------------------------------
    def _process_imu(self, event: ImuSample) -> PoseEstimate | None:
        start = time.perf_counter()
        self.stats.imu += 1
        if self.gravity_removed is None:
            self.gravity_removed = bool(event.gravity_removed)
        if event.t <= self._last_imu_t:
            return None  # repeated or out of order: the smoother would drop it too
        self._last_imu_t = event.t
        self.timing.add_imu(event.t, event.gyro)
        self.hint.add_imu(event)
        if not self.fusing:
            self._imu_log.append(event)
            return None
        T_wd = self.fusion.add_imu(event)
        if T_wd is None:
            return None
        T_wc = self.log.T_map_from_odom @ T_wd @ self.T_dev_from_cam
        lost = self.reloc is not None and self.reloc.state == LOST
        state = TrackingState.LOST if lost else TrackingState.OK
        if self.T_map_from_session is not None:
            T_wc = self.T_map_from_session @ T_wc
        out = PoseEstimate(event.t, T_wc, state, info={"phase": "imu"})
        self.stats.add_imu_estimate(1e3 * (time.perf_counter() - start))
        return out

    def _rotation_hint(self, capture: float) -> FloatArray | None:
        return self.hint.rotation(capture - self.timing.hint_offset(), self._hint_bias)

    def _hint_bias(self) -> FloatArray:
        if self.fusing:
            return self.smoother.state().bias_gyro
        return self.hint.warmup_bias(self._imu_log, self.gravity_removed, self.config.init)

    # --- outputs -----------------------------------------------------------------------
    @property
    def world_frame(self) -> str:
        return world_frame(bool(self.gravity_removed), self.fusing)

    def _meta(self, kind: str, offset: float | None) -> dict:
        return trajectory_meta(self.mode, kind, self.world_frame, self.gravity_removed, offset)

    def online_trajectory(self) -> Trajectory:
        """What was emitted for the frames, causally (see the module docstring)."""
        start, fixed = self.timing.offset_start_s, self.config.time_offset.fixed_s
        meta = self._meta("online", start)
        online = self.log.online_trajectory(self._T_world_from_fe, start, fixed, meta)
        return self._trajectory_in_map(online)

    def _trajectory_in_map(self, trajectory: Trajectory) -> Trajectory:
        """In the saved map's frame where the session was found in one (all of it)."""
        T = self.T_map_from_session
        if T is None or not len(trajectory):
            return trajectory
        if self._found_in_warmup:  # never fused: the front end's world is the one emitted
            return trajectory.transformed(T @ self._T_world_from_fe)
        return trajectory.transformed(T)

    def finish(self) -> None:
        """End of the stream: start fusion if it never did, take the whole session's time
        offset for the final outputs, flush the pose graph."""
        if self._finished:
            return
        if not self.fusing and self._frames and self._imu_log:
            self._start_fusion()
        self.timing.finish()
        front_finish = getattr(self._front, "finish", None)
        if front_finish is not None:  # the local map's last refinements
            front_finish()
        take = getattr(self._front, "take_map_measurements", None)
        if take is not None and self.fusing:
            self._add_map_measurements(take())
        if self.loops is not None:
            self.loops.finish()
        if self.fusing:
            self.feed.flush(final=True)
            self.graph.optimise()
        self.graph.sync()
        if self.loops is not None:
            self.loops.poll()  # the last solution: loops it removed are marked
        self._finished = True

    def final_trajectory(self) -> Trajectory:
        """Every fused frame, moved with its keyframe by the pose graph's correction, at
        ``stamp - final offset``."""
        self.finish()
        if not self.log.fused:
            return self.online_trajectory()
        meta = self._meta("final (pose graph)", self.offset_s)
        final = self.log.final_trajectory(self.fusion.keyframes, self.graph, self.offset_s, meta)
        return self._trajectory_in_map(final)

    def summary(self) -> dict:
        return {
            **self.timing.summary(),
            "init": self.init_info,
            "imu_params": self.imu_params.name,
            "world_frame": self.world_frame,
            **self.stats.counts(),
            "pose_graph_loops": self.graph.num_loops,
            "loops": self.loops.report() if self.loops is not None else {"enabled": False},
            "relocalisation": (
                self.reloc.report() if self.reloc is not None else {"enabled": False}
            ),
            "imu_gaps": self.smoother.imu_gaps if self.smoother is not None else 0,
            "saved_map": self._map_report(),
            "pose_graph_constraints": self.graph.num_constraints,
            "workers": {"pose_graph": self.graph.worker.stats.as_dict()},
            **front_end_report(self._front),
        }

    def _map_report(self) -> dict:
        if self.map_reloc is None:
            return {"loaded": False}
        T = self.T_map_from_session
        return {
            "loaded": True,
            **self.map_reloc.report(),
            "T_map_from_session": None if T is None else T.round(9).tolist(),
        }

    def timings(self) -> dict:
        """Per-stage statistics (ms) and the per-frame record (:meth:`Stats.timings`)."""
        return self.stats.timings()

    # --- the Estimator interface (iloco.estimator) --------------------------------------
    def is_step(self, event: Event) -> bool:
        """Frames are the steps a run counts (not the IMU-rate estimates between them)."""
        return isinstance(event, RgbdFrame)

    def report(self) -> dict:
        """What ``run.json`` says of the fusion (and the keyframe store's cost)."""
        summary = self.summary()
        if self.keyframes.images is not None:
            self.keyframes.images.flush()
        summary["keyframe_store"] = self.keyframes.cost()
        return {"fused": summary, "world_frame": self.world_frame}

    def write_outputs(self, folder: Path) -> None:
        """The online trajectory and the timings, beside the final trajectory."""
        files = RunFiles(folder)
        online = self.online_trajectory()
        if len(online):
            header = "iloco run --mode fused: online (causal) camera poses"
            write_tum(files.online, online, header=header)
        write_json(files.timings, self.timings(), indent=1)

    def close(self) -> None:
        """Stop the workers; release the keyframe store's writer (and its temporary
        pictures)."""
        self.graph.close()
        if self.loops is not None:
            self.loops.close()
        if self._map_lookup is not None:
            self._map_lookup.close()
        self.keyframes.close()
        front_close = getattr(self._front, "close", None)
        if front_close is not None:
            front_close()

    def __enter__(self) -> Slam:
        return self

    def __exit__(self, *exc: object) -> None:
        """``with Slam(...) as slam:`` closes it however the block ends."""
        self.close()


def applied(config: WorkersConfig, metadata: dict) -> str:
    """When workers' results are applied: as configured, or ("auto") as soon as they are in
    for a live session and at a fixed keyframe otherwise (deterministic)."""
    if config.apply != "auto":
        return config.apply
    return "asap" if metadata.get("live") else "deterministic"


def _pose_graph_worker(config: SlamConfig, metadata: dict) -> BackEndWorker:
    workers = config.workers
    return BackEndWorker(
        "pose-graph",
        partial(PoseGraphTenant, remove_chi2=config.loops.remove_chi2),
        executor=workers.pose_graph,
        apply=applied(workers, metadata),
        delay=workers.delay_keyframes,
        deadline_s=workers.deadline_s,
    )


def _pictures(config: KeyframeStoreConfig) -> KeyframeImages | None:
    """Where the keyframe store puts the pictures (None: they are not kept)."""
    if config.pictures == "none":
        return None
    return KeyframeImages(config.pictures_folder, config.png_level, config.max_width)
