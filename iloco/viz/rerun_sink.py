"""The live viewer: the running SLAM streamed to rerun (web viewer, native viewer or ``.rrd``).

Entities, all on the timeline ``capture_time`` (the event's capture time, seconds):

=====================================  ===============================================
``world``                              view coordinates (z up once fused, else OpenCV)
``world/camera``                       the camera pose (``Transform3D``), every pose
``world/camera/image``                 pinhole of the (downscaled) colour image
``world/camera/image/rgb``             colour, JPEG, every ``image_period_s``
``world/camera/image/features``        the front end's tracked features (``Points2D``)
``world/camera/depth``                 pinhole of the depth map; ``.../depth/image``: depth (mm)
``world/trajectory/online/NNNN``       the online path, in segments (each logged while it grows)
``world/trajectory/optimised``         the pose graph's keyframes, every ``optimised_period_s``
``world/trajectory/final``             the final trajectory, at the end
``world/map``                          the front end's map points, at keyframes
``world/mesh``                         the dense map (``mesh``): static, the latest one, updated
                                       by its worker process every ``dense.update_period_s``
                                       (1 s) at ``dense.live_voxel_m`` (5 cm), and at the end
``imu/gyro``, ``imu/accel``            IMU plots (x, y, z), sent in columns every ``imu_batch_s``
``status/tracking``, ``events``        tracking state changes; loop closures and the end
``status/inliers``, ``status/latency_ms``  per frame
=====================================  ===============================================

Pictures are JPEG-encoded (and depth converted) on a background thread that keeps only the
latest picture when it falls behind: the hot loop pays for a pose and a few scalars only.
The segmented online path keeps the cost of a log bounded: a single growing line strip would
be sent whole each time, O(N) per log and O(N^2) in the viewer's memory.

Targets: ``"web"`` (rerun's relay, a gRPC server, plus its web viewer page on
``http://localhost:9090``, both bound to 127.0.0.1 unless ``host`` says otherwise),
``"native"`` (spawns the ``rerun`` viewer and streams to it), ``"rrd:PATH"`` (a file, readable
with ``rerun PATH``); several at once, as a list.
"""

from __future__ import annotations

import logging
import socket
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from iloco.optional import require
from iloco.publish.common import (
    LatestWorker,
    Throttle,
    decimate,
    estimate_phase,
    inlier_pixels,
    jpeg,
    loop_count,
    loop_events,
    map_points,
    optimised_keyframes,
    world_frame,
)
from iloco.sinks import Finished, Update
from iloco.types import ImuSample, RgbdFrame
from iloco.view import SlamView

log = logging.getLogger("iloco")

TIMELINE = "capture_time"
ONLINE_COLOUR = (40, 200, 90)
OPTIMISED_COLOUR = (255, 140, 20)
FINAL_COLOUR = (60, 140, 255)


def _require_rerun():
    return require("viewer", "--viewer")


def parse_targets(targets: str | list[str]) -> list[str]:
    """``"web"``, ``"native"``, ``"rrd:PATH"`` (or ``PATH.rrd``), several comma-separated or in
    a list."""
    items = targets.split(",") if isinstance(targets, str) else list(targets)
    out = [t.strip() for t in items if t.strip()]
    out = [f"rrd:{t}" if t.endswith(".rrd") and not t.startswith("rrd:") else t for t in out]
    for t in out:
        if t not in ("web", "native") and not (t.startswith("rrd:") and len(t) > 4):
            raise ValueError(f"unknown viewer {t!r}: use web, native or rrd:PATH")
    if not out:
        raise ValueError("no viewer given")
    return out


def blueprint(rr):
    """The default layout: 3D world and camera image, IMU and status plots, the event log."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="world"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="world/camera/image", name="camera"),
                rrb.Spatial2DView(origin="world/camera/depth", name="depth"),
                rrb.TimeSeriesView(origin="imu", name="IMU"),
                rrb.TimeSeriesView(origin="status", name="status"),
                rrb.TextLogView(origin="/", name="events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


#: The process's web viewer: (host, gRPC port) -> (hub recording, its URL, the viewer's page).
#: One per process,
#: so that every run (``iloco serve`` makes one per phone session) shows in the same viewer.
_HUBS: dict[tuple[str, int], tuple[object, str, str]] = {}


def web_hub(
    rr, host: str, grpc_port: int, web_port: int, open_browser: bool, memory: str
) -> tuple[str, str]:
    """The URL of this process's rerun relay (started, with the web viewer, once), and the
    viewer's page.

    The server belongs to a recording that logs nothing (rerun ties a server to a recording);
    each run's own recording streams to it as a client, so a run that ends leaves its data in
    the server for the viewer and the next run joins the same viewer as a new recording.
    """
    grpc_port, web_port = _free_port(host, grpc_port), _free_port(host, web_port)
    key = (host, int(grpc_port))
    if key not in _HUBS:
        hub = rr.RecordingStream("iloco-viewer-hub", send_properties=False)
        server = rr.RelayServerSink(bind_ip=host, port=grpc_port, server_memory_limit=memory)
        hub.set_sinks(server)
        url = server.uri
        rr.serve_web_viewer(
            bind_ip=host, web_port=web_port, open_browser=open_browser, connect_to=url
        )
        page = viewer_page(host, web_port, url)
        log.info("rerun web viewer: %s", page)
        _HUBS[key] = (hub, url, page)
    return _HUBS[key][1], _HUBS[key][2]


def viewer_page(host: str, web_port: int, url: str) -> str:
    """The address to open in a browser: the web viewer's page, told where its data are.

    A server bound to every interface (0.0.0.0) is shown at this computer's first LAN address,
    which another machine can open; the relay URL in the page is rewritten to match.
    """
    shown = host
    if host in ("127.0.0.1", "localhost"):
        shown = "localhost"
    elif host in ("0.0.0.0", ""):
        from iloco.phone.lan import lan_addresses

        shown = (lan_addresses() or ["localhost"])[0]
        url = url.replace("0.0.0.0", shown)
    return f"http://{shown}:{web_port}/?url={url}"


def web_viewer_pages() -> list[str]:
    """The pages of the web viewers this process serves."""
    return [page for _, _, page in _HUBS.values()]


def _free_port(host: str, port: int) -> int:
    """``port``, or a free one for 0 (rerun's server URL would say 0, not the port it got)."""
    if int(port) != 0:
        return int(port)
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class RerunSink:
    """The :class:`~iloco.sinks.Sink` that streams the run to rerun (see the module)."""

    def __init__(
        self,
        targets: str | list[str] = "web",
        *,
        host: str = "127.0.0.1",
        grpc_port: int = 9876,
        web_port: int = 9090,
        open_browser: bool = False,
        server_memory_limit: str = "1GiB",
        image_width: int = 640,
        jpeg_quality: int = 75,
        image_period_s: float = 0.1,
        depth_period_s: float = 0.2,
        trajectory_period_s: float = 0.25,
        segment_length: int = 300,
        optimised_period_s: float = 1.0,
        map_period_s: float = 1.0,
        max_map_points: int = 30_000,
        imu_every: int = 1,
        imu_batch_s: float = 0.25,
        imu_rate_poses: bool = False,
        background: bool = True,
        application_id: str = "iloco",
        recording_id: str | None = None,
        mesh: bool = False,
    ) -> None:
        rr = _require_rerun()
        self._rr = rr
        self.targets = parse_targets(targets)
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        self.url: str | None = None
        #: The web viewer's page to open in a browser (None without the ``web`` target).
        self.page: str | None = None
        self._connect(host, grpc_port, web_port, open_browser, server_memory_limit)
        self.image_width, self.jpeg_quality = int(image_width), int(jpeg_quality)
        self.segment_length = max(2, int(segment_length))
        self.max_map_points = int(max_map_points)
        self.imu_every = max(1, int(imu_every))
        self.imu_rate_poses = imu_rate_poses
        self._imu_batch = Throttle(imu_batch_s)
        self._imu_rows: list[tuple[float, NDArray, NDArray]] = []
        self._image = Throttle(image_period_s)
        self._depth = Throttle(depth_period_s)
        self._trajectory = Throttle(trajectory_period_s)
        self._optimised = Throttle(optimised_period_s)
        self._map = Throttle(map_period_s)
        self._segment: list[list[float]] = []
        self._segment_index = 0
        self._segment_dirty = False
        self._pinholes: dict[str, tuple] = {}
        self._world: str | None = None
        self._state: str | None = None
        self._loops = 0
        self._imu_seen = 0
        self._t = 0.0
        self.counts = {
            "poses": 0,
            "images": 0,
            "depth": 0,
            "features": 0,
            "imu": 0,
            "segments": 0,
            "optimised": 0,
            "map": 0,
            "loops": 0,
        }
        self.errors = 0
        #: JPEG encoding and depth conversion run here, off the hot loop (None: inline).
        self.worker = LatestWorker("iloco-rerun") if background else None
        #: The live dense map (``mesh``): a :class:`iloco.mapping.keyframe_map.DenseFollower`
        #: on the session's keyframe store, started at the first fused estimate.
        self.mesh = mesh
        self._follower = None
        self.counts["mesh"] = 0
        self._log_static()

    # --- set-up ----------------------------------------------------------------------------
    def _connect(self, host, grpc_port, web_port, open_browser, memory_limit) -> None:
        rr = self._rr
        sinks = []
        for target in self.targets:
            if target.startswith("rrd:"):
                path = Path(target[4:])
                path.parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(path)))
            elif target == "web":
                self.url, self.page = web_hub(
                    rr, host, grpc_port, web_port, open_browser, memory_limit
                )
                sinks.append(rr.GrpcSink(self.url))
            elif target == "native":
                rr.spawn(port=grpc_port, connect=False, server_memory_limit=memory_limit)
                sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port}/relay"))
        self.rec.set_sinks(*sinks, default_blueprint=blueprint(rr))

    def _log_static(self) -> None:
        rr, rec = self._rr, self.rec
        rec.log("imu/gyro", rr.SeriesLines(names=["x", "y", "z"]), static=True)
        rec.log("imu/accel", rr.SeriesLines(names=["x", "y", "z"]), static=True)
        rec.log("status/inliers", rr.SeriesLines(names=["inliers"]), static=True)
        rec.log("status/latency_ms", rr.SeriesLines(names=["latency (ms)"]), static=True)

    # --- the hot loop ------------------------------------------------------------------------
    def update(self, update: Update) -> None:
        try:
            self._update(update)
        except Exception as err:  # rerun's trouble (a viewer gone) must not reach the loop
            self.errors += 1
            if self.errors == 1 or self.errors % 1000 == 0:
                log.warning("rerun viewer: %s (%d errors so far)", err, self.errors)

    def _update(self, update: Update) -> None:
        rec = self.rec
        event = update.event
        self._t = float(event.t)
        rec.set_time(TIMELINE, duration=self._t)
        if isinstance(event, ImuSample):
            self._imu_seen += 1
            if (self._imu_seen - 1) % self.imu_every == 0:
                self._imu_rows.append((self._t, event.gyro, event.accel))
            if self._imu_batch.ready(self._t):
                self._flush_imu()
        est = update.estimate
        if est is not None and (self.imu_rate_poses or estimate_phase(est) != "imu"):
            self._log_pose(update)
        if isinstance(event, RgbdFrame):
            self._log_frame(update, event)
        if est is not None and estimate_phase(est) != "imu":
            self._log_slam_state(update)

    def _flush_imu(self) -> None:
        """The IMU rows gathered so far, as columns: one call instead of two logs a sample."""
        if not self._imu_rows:
            return
        rr = self._rr
        t = np.array([r[0] for r in self._imu_rows])
        index = [rr.TimeColumn(TIMELINE, duration=t)]
        for path, k in (("imu/gyro", 1), ("imu/accel", 2)):
            values = np.array([r[k] for r in self._imu_rows])
            self.rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))
        self.counts["imu"] += len(self._imu_rows)
        self._imu_rows = []

    def _log_pose(self, update: Update) -> None:
        rr, rec = self._rr, self.rec
        est = update.estimate
        world = world_frame(update.view)
        if world != self._world:
            self._world = world
            coords = (
                rr.ViewCoordinates.RIGHT_HAND_Z_UP if "z-up" in world else rr.ViewCoordinates.RDF
            )
            rec.log("world", coords)
            rec.log("events", rr.TextLog(f"world frame: {world}", level="INFO"))
            if self._segment:  # no line across the jump from one world to the other
                self._flush_segment()
                self._segment = []
                self._segment_index += 1
        T = est.T_world_from_cam
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self.counts["poses"] += 1
        if estimate_phase(est) == "imu":
            return
        self._segment.append(T[:3, 3].tolist())
        self._segment_dirty = True
        if len(self._segment) >= self.segment_length:
            self._flush_segment()
            self._segment = [self._segment[-1]]
            self._segment_index += 1
        elif self._trajectory.ready(est.t):
            self._flush_segment()
        state = est.state.value
        if state != self._state:
            level = "WARN" if state == "lost" else "INFO"
            rec.log("status/tracking", rr.TextLog(f"tracking {state}", level=level))
            self._state = state
        if update.latency_s is not None:
            rec.log("status/latency_ms", rr.Scalars(1e3 * float(update.latency_s)))

    def _flush_segment(self) -> None:
        if not self._segment_dirty or len(self._segment) < 2:
            return
        path = f"world/trajectory/online/{self._segment_index:04d}"
        strip = self._rr.LineStrips3D([self._segment], colors=[ONLINE_COLOUR], radii=[0.005])
        self.rec.log(path, strip)
        self._segment_dirty = False
        self.counts["segments"] += 1

    def _log_frame(self, update: Update, frame: RgbdFrame) -> None:
        t = float(frame.t)
        if frame.colour is not None and self._image.ready(t):
            px = inlier_pixels(update.view) if update.estimate is not None else None
            px = None if px is None else px.copy()  # the front end may reuse its array
            self._run("image", lambda: self._log_image(t, frame, px))
        if frame.depth is not None and self._depth.ready(t):
            self._run("depth", lambda: self._log_depth(t, frame))
        est = update.estimate
        if est is not None:
            self.rec.log("status/inliers", self._rr.Scalars(float(est.inliers)))

    def _run(self, slot: str, job) -> None:
        if self.worker is None:
            job()
        else:
            self.worker.submit(slot, job)

    def _log_image(self, t: float, frame: RgbdFrame, px) -> None:
        rr, rec = self._rr, self.rec
        data, scale = jpeg(frame.colour, self.image_width, self.jpeg_quality)
        h, w = frame.colour.shape[:2]
        k = frame.intrinsics.scaled(round(w * scale), round(h * scale))
        rec.set_time(TIMELINE, duration=t)  # time is per thread in rerun
        self._pinhole("world/camera/image", k, 0.25)
        rec.log("world/camera/image/rgb", rr.EncodedImage(contents=data, media_type="image/jpeg"))
        self.counts["images"] += 1
        if px is not None:
            uv = (px + 0.5) * scale - 0.5  # pixel centres at integers, corners fixed
            rec.log(
                "world/camera/image/features",
                rr.Points2D(uv, colors=[(255, 230, 0)], radii=[1.5]),
            )
            self.counts["features"] += 1

    def _log_depth(self, t: float, frame: RgbdFrame) -> None:
        rr, rec = self._rr, self.rec
        mm = np.nan_to_num(frame.depth * 1000.0, nan=0.0)
        mm = np.clip(mm, 0, 65535).astype(np.uint16)
        rec.set_time(TIMELINE, duration=t)
        self._pinhole("world/camera/depth", frame.depth_intrinsics, 0.15)
        rec.log("world/camera/depth/image", rr.DepthImage(mm, meter=1000.0))
        self.counts["depth"] += 1

    def _pinhole(self, path: str, k, plane: float) -> None:
        key = (k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        if self._pinholes.get(path) == key:
            return
        rr = self._rr
        self.rec.log(
            path,
            rr.Pinhole(
                image_from_camera=k.matrix,
                resolution=[k.width, k.height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=plane,
            ),
        )
        self._pinholes[path] = key

    def _log_slam_state(self, update: Update) -> None:
        rr, rec = self._rr, self.rec
        est, view = update.estimate, update.view
        loops = loop_count(view)
        new_loop = loops > self._loops
        if new_loop:
            pairs = ", ".join(
                f"keyframes {e.i} ({e.t_i:.2f} s) and {e.j} ({e.t_j:.2f} s)"
                for e in loop_events(view, self._loops)
            )
            text = f"loop closure ({loops} in the graph){': ' + pairs if pairs else ''}"
            rec.log("events", rr.TextLog(text, level="INFO"))
            self.counts["loops"] += loops - self._loops
            self._loops = loops
        if "loop" in update.info:
            rec.log("events", rr.TextLog(f"loop: {update.info['loop']}", level="INFO"))
        if new_loop or self._optimised.ready(est.t):
            self._log_optimised(view)
        if self.mesh and self._follower is None:
            self._start_mesh(view)
        if est.keyframe and self._map.ready(est.t):
            pts = map_points(view, self.max_map_points)
            if pts is not None and len(pts):
                rec.log("world/map", rr.Points3D(pts, colors=[(200, 200, 200)], radii=[0.01]))
                self.counts["map"] += 1

    def _start_mesh(self, view) -> None:
        follow = getattr(view, "follow_dense_map", None)
        if follow is None:  # a front end alone keeps no keyframes
            self.mesh = False
            return
        # The estimator's read model starts it (this sink imports no estimator part).
        self._follower = follow(self._log_mesh)

    def _log_mesh(self, mesh, cost=None) -> None:
        """The dense map as it is now (from the follower's thread; rerun's stream takes logs
        from any thread). Static: only the latest mesh is kept, so the viewer's memory does
        not grow with each update of a map of a few hundred thousand triangles."""
        if not len(mesh):
            return
        try:
            self.rec.log(
                "world/mesh",
                self._rr.Mesh3D(
                    vertex_positions=mesh.vertices.astype(np.float32),
                    triangle_indices=mesh.triangles.astype(np.uint32),
                    vertex_colors=mesh.colours,
                    vertex_normals=None
                    if mesh.normals is None
                    else mesh.normals.astype(np.float32),
                ),
                static=True,
            )
            self.counts["mesh"] += 1
        except Exception as err:  # a viewer gone must not stop the map
            self.errors += 1
            log.warning("rerun viewer (mesh): %s", err)

    def _log_optimised(self, view: SlamView) -> None:
        traj = optimised_keyframes(view)
        if traj is None or len(traj) < 2:
            return
        strip = self._rr.LineStrips3D([traj.positions], colors=[OPTIMISED_COLOUR], radii=[0.008])
        self.rec.log("world/trajectory/optimised", strip)
        self.counts["optimised"] += 1

    # --- the end -----------------------------------------------------------------------------
    def finish(self, finished: Finished) -> None:
        rr, rec = self._rr, self.rec
        try:
            if self.worker is not None:
                self.worker.close()
            if self._follower is not None:  # the map at the final poses, then stop it
                try:
                    final = self._follower.final()
                finally:
                    self._follower.close()
                self._log_mesh(final)
            rec.set_time(TIMELINE, duration=self._t)
            self._flush_imu()
            self._flush_segment()
            final = finished.final
            if len(final) >= 2:
                idx = decimate(len(final), 20_000)
                rec.log(
                    "world/trajectory/final",
                    rr.LineStrips3D([final.positions[idx]], colors=[FINAL_COLOUR], radii=[0.008]),
                )
            dropped = self.worker.dropped if self.worker is not None else 0
            text = f"finished: {len(final)} final poses ({dropped} pictures skipped)"
            rec.log("events", rr.TextLog(text, level="INFO"))
            rec.flush()
        except Exception as err:
            log.warning("rerun viewer at the end: %s", err)
        finally:
            try:
                rec.disconnect()  # closes the file; the web hub keeps the data for its viewer
            except Exception as err:
                log.warning("rerun viewer: %s", err)

    def close(self) -> None:
        """Stop without a run's end (a run that never started)."""
        if self.worker is not None:
            self.worker.close()
        if self._follower is not None:
            self._follower.close()
        self.rec.disconnect()
