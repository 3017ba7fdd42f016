"""The live SLAM as a Foxglove WebSocket server (foxglove-sdk): open Foxglove, connect, watch.

Topics (Foxglove's own schemas, protobuf-encoded, so the app's 3D and image panels show them
without configuration):

============================  ====================  ==========================================
topic                         schema                when
============================  ====================  ==========================================
``/iloco/pose``               ``PoseInFrame``       every pose, frame ``world``
``/iloco/tf``                 ``FrameTransform``    every pose: ``world`` -> ``camera``
``/iloco/map_from_odom``      ``FrameTransform``    when a loop moves the map: ``world`` ->
                                                    ``odom`` (the correction in the poses)
``/iloco/trajectory``         ``PosesInFrame``      the poses so far, every ``trajectory_period_s``
``/iloco/image``              ``CompressedImage``   JPEG, every ``image_period_s``, frame camera
``/iloco/camera_info``        ``CameraCalibration`` with each image (its downscaled intrinsics)
``/iloco/map``                ``PointCloud``        map points, at keyframes
============================  ====================  ==========================================

The server binds 127.0.0.1 unless asked otherwise. Pictures are JPEG-encoded on a background
thread that keeps only the latest one when it falls behind. A message is built only when some client
subscribes to its topic (``Channel.has_sinks``): with no one watching the sink costs microseconds.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from iloco.geometry import quat_from_rotation
from iloco.optional import require
from iloco.publish.common import (
    CorrectionWatch,
    LatestWorker,
    Throttle,
    decimate,
    estimate_phase,
    jpeg,
    map_points,
    pose_fields,
)
from iloco.sinks import Finished, Update
from iloco.types import RgbdFrame

log = logging.getLogger("iloco")

DEFAULT_PORT = 8765


def _require_foxglove():
    return require("publish", "--publish foxglove")


class FoxgloveSink:
    """The :class:`~iloco.sinks.Sink` that serves the run to Foxglove (see the module)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        image_period_s: float = 0.2,
        image_width: int = 640,
        jpeg_quality: int = 70,
        trajectory_period_s: float = 1.0,
        max_trajectory_poses: int = 2000,
        map_period_s: float = 1.0,
        imu_rate: bool = False,
        background: bool = True,
        linger_s: float = 0.3,
        name: str = "iloco",
    ) -> None:
        fg = _require_foxglove()
        import foxglove.messages  # noqa: F401  (the message types, as fg.messages)
        from foxglove import channels

        self._fg = fg
        self.context = fg.Context()
        self.server = _start_server(fg, name, host, port, self.context)
        self.host, self.port = host, int(self.server.port)
        ctx = self.context
        self.pose_channel = channels.PoseInFrameChannel("/iloco/pose", context=ctx)
        self.tf_channel = channels.FrameTransformChannel("/iloco/tf", context=ctx)
        self.correction_channel = channels.FrameTransformChannel(
            "/iloco/map_from_odom", context=ctx
        )
        self._correction = CorrectionWatch()
        self.trajectory_channel = channels.PosesInFrameChannel("/iloco/trajectory", context=ctx)
        self.image_channel = channels.CompressedImageChannel("/iloco/image", context=ctx)
        self.calibration_channel = channels.CameraCalibrationChannel(
            "/iloco/camera_info", context=ctx
        )
        self.map_channel = channels.PointCloudChannel("/iloco/map", context=ctx)
        self.image_width, self.jpeg_quality = int(image_width), int(jpeg_quality)
        self.max_trajectory_poses = int(max_trajectory_poses)
        self.imu_rate = imu_rate
        self.linger_s = float(linger_s)
        #: JPEG encoding runs here, off the hot loop (None: inline).
        self.worker = LatestWorker("iloco-foxglove") if background else None
        self._image_throttle = Throttle(image_period_s)
        self._trajectory_throttle = Throttle(trajectory_period_s)
        self._map_throttle = Throttle(map_period_s)
        self._times: list[float] = []
        self._poses: list[np.ndarray] = []  # converted only when someone subscribes
        self.errors = 0
        self.counts = {"pose": 0, "image": 0, "trajectory": 0, "map": 0, "map_from_odom": 0}
        log.info("Foxglove WebSocket server on ws://%s:%d", self.host, self.port)

    # --- message builders ----------------------------------------------------------------
    def _stamp(self, t: float):
        return self._fg.messages.Timestamp.from_epoch_secs(max(0.0, float(t)))

    def _pose(self, position, quat):
        m = self._fg.messages
        return m.Pose(
            position=m.Vector3(x=position[0], y=position[1], z=position[2]),
            orientation=m.Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
        )

    def update(self, update: Update) -> None:
        try:
            self._update(update)
        except Exception as err:  # the server's trouble must not reach the SLAM loop
            self.errors += 1
            if self.errors == 1 or self.errors % 1000 == 0:
                log.warning("Foxglove server: %s (%d errors so far)", err, self.errors)

    def _update(self, update: Update) -> None:
        est = update.estimate
        m = self._fg.messages
        if est is not None and (self.imu_rate or estimate_phase(est) != "imu"):
            self._times.append(float(est.t))
            self._poses.append(est.T_world_from_cam)
            T_fix = self._correction.changed(est)
            if T_fix is not None:
                self._publish_correction(est.t, T_fix)
            want_pose, want_tf = self.pose_channel.has_sinks(), self.tf_channel.has_sinks()
            if want_pose or want_tf:
                position, quat = pose_fields(est.T_world_from_cam)
                stamp = self._stamp(est.t)
            if want_pose:
                pose = self._pose(position, quat)
                self.pose_channel.log(m.PoseInFrame(timestamp=stamp, frame_id="world", pose=pose))
                self.counts["pose"] += 1
            if want_tf:
                self.tf_channel.log(
                    m.FrameTransform(
                        timestamp=stamp,
                        parent_frame_id="world",
                        child_frame_id="camera",
                        translation=m.Vector3(x=position[0], y=position[1], z=position[2]),
                        rotation=m.Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
                    )
                )
            if self._trajectory_throttle.ready(est.t):
                self._publish_trajectory(est.t)
            if est.keyframe and self._map_throttle.ready(est.t):
                self._publish_map(est, update)
        frame = update.event
        if isinstance(frame, RgbdFrame) and frame.colour is not None:
            if self._image_throttle.ready(frame.t) and (
                self.image_channel.has_sinks() or self.calibration_channel.has_sinks()
            ):
                if self.worker is None:
                    self._publish_image(frame)
                else:
                    self.worker.submit("image", lambda: self._publish_image(frame))

    def _publish_correction(self, t: float, T: np.ndarray) -> None:
        """A loop moved the map: ``T_map_from_odom`` as the ``world`` -> ``odom`` transform."""
        m = self._fg.messages
        position, quat = pose_fields(T)
        self.correction_channel.log(
            m.FrameTransform(
                timestamp=self._stamp(t),
                parent_frame_id="world",
                child_frame_id="odom",
                translation=m.Vector3(x=position[0], y=position[1], z=position[2]),
                rotation=m.Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
            )
        )
        self.counts["map_from_odom"] += 1

    def _publish_trajectory(self, t: float, poses: np.ndarray | None = None) -> None:
        """The poses so far (or ``poses``, (N, 4, 4)), at most ``max_trajectory_poses``."""
        if not self.trajectory_channel.has_sinks():
            return
        if poses is None:
            poses = np.array(self._poses).reshape(-1, 4, 4)
        idx = decimate(len(poses), self.max_trajectory_poses)
        positions = poses[idx, :3, 3].tolist()
        quats = quat_from_rotation(poses[idx, :3, :3]).reshape(-1, 4).tolist()
        poses = [self._pose(p, q) for p, q in zip(positions, quats, strict=True)]
        self.trajectory_channel.log(
            self._fg.messages.PosesInFrame(timestamp=self._stamp(t), frame_id="world", poses=poses)
        )
        self.counts["trajectory"] += 1

    def _publish_image(self, frame: RgbdFrame) -> None:
        want_image = self.image_channel.has_sinks()
        want_calibration = self.calibration_channel.has_sinks()
        if not (want_image or want_calibration):
            return
        m = self._fg.messages
        data, scale = jpeg(frame.colour, self.image_width, self.jpeg_quality)
        stamp = self._stamp(frame.t)
        if want_image:
            self.image_channel.log(
                m.CompressedImage(timestamp=stamp, frame_id="camera", data=data, format="jpeg")
            )
            self.counts["image"] += 1
        if want_calibration:
            h, w = frame.colour.shape[:2]
            k = frame.intrinsics.scaled(round(w * scale), round(h * scale))
            K = [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]
            P = [k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
            self.calibration_channel.log(
                m.CameraCalibration(
                    timestamp=stamp,
                    frame_id="camera",
                    width=k.width,
                    height=k.height,
                    distortion_model="plumb_bob",
                    D=[0.0] * 5,
                    K=K,
                    R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                    P=P,
                )
            )

    def _publish_map(self, est, update: Update) -> None:
        if not self.map_channel.has_sinks():
            return
        pts = map_points(update.view)
        if pts is None:
            return
        self.map_channel.log(point_cloud(self._fg, pts, self._stamp(est.t)))
        self.counts["map"] += 1

    def finish(self, finished: Finished) -> None:
        try:
            if self.worker is not None:
                self.worker.close()
            final = finished.final
            if len(final):
                self._publish_trajectory(float(final.timestamps[-1]), final.poses)
            if self.trajectory_channel.has_sinks():
                time.sleep(self.linger_s)  # let the last messages leave before the server stops
        except Exception as err:
            log.warning("Foxglove server at the end: %s", err)
        finally:
            self.server.stop()

    def close(self) -> None:
        """Stop without a run's end (a run that never started)."""
        if self.worker is not None:
            self.worker.close()
        self.server.stop()


def _start_server(fg, name: str, host: str, port: int, context, wait_s: float = 2.0):
    """Start the WebSocket server; while the port is still held by a server being stopped
    (the previous session's: foxglove-sdk releases it asynchronously), wait for it a moment.
    A port that stays taken raises as before."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return fg.start_server(name=name, host=host, port=port, context=context)
        except RuntimeError as err:
            if port == 0 or "in use" not in str(err) or time.monotonic() >= deadline:
                raise
            time.sleep(0.05)


def point_cloud(fg, points: np.ndarray, stamp):
    """A Foxglove ``PointCloud`` of (M, 3) world points: packed float32 x, y, z."""
    m = fg.messages
    f32 = m.PackedElementFieldNumericType.Float32
    fields = [m.PackedElementField(name=n, offset=4 * i, type=f32) for i, n in enumerate("xyz")]
    data = np.ascontiguousarray(points, dtype="<f4").tobytes()
    return m.PointCloud(
        timestamp=stamp,
        frame_id="world",
        pose=m.Pose(position=m.Vector3(), orientation=m.Quaternion(w=1.0)),
        point_stride=12,
        fields=fields,
        data=data,
    )
