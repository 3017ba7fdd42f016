"""Writing a session as it arrives, so that a crash loses at most the last second.

Chunks are closed and flushed at least once per second (of wall time, and of recorded
time for recordings made faster than real time). A writer that is killed leaves a file
without a footer; :class:`iloco.recording.SessionReader` reads it up to the last whole chunk.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from types import TracebackType

import numpy as np
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from iloco.geometry import quat_from_rotation
from iloco.recording import schema as s
from iloco.types import Intrinsics


class SessionWriter:
    """An MCAP session file: colour (H.264 access units), depth, IMU, calibration, reference.

    ``metadata`` is the session's description (device, protocol, timing, clock offsets, ...),
    stored as JSON in the file's ``iloco.session`` metadata record.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict | None = None,
        compression: str = "zstd",
        flush_interval: float = 1.0,
    ) -> None:
        compressions = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }
        if compression not in compressions:
            raise ValueError(f"compression must be one of {', '.join(compressions)}")
        self.path = Path(path)
        self._file = open(self.path, "wb")
        # Large chunks compress well; the flush timer, not the size, bounds what a crash loses.
        self._mcap = Writer(
            self._file, chunk_size=8 * 1024 * 1024, compression=compressions[compression]
        )
        self._mcap.start(profile=s.PROFILE, library="iloco")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._flush_interval = flush_interval
        self._last_flush_wall = time.monotonic()
        self._last_flush_log: float | None = None
        self._last_calibration: dict[str, Intrinsics] = {}
        self.counts: dict[str, int] = {}
        self.closed = False
        meta = {"format_version": s.FORMAT_VERSION, **(metadata or {})}
        self._mcap.add_metadata(s.METADATA_NAME, {"json": json.dumps(meta)})
        self.flush()

    # --- channels -------------------------------------------------------------------------

    def _protobuf_channel(self, topic: str, cls) -> int:
        if topic not in self._channels:
            name = cls.DESCRIPTOR.full_name
            if name not in self._schemas:
                fds = build_file_descriptor_set(cls)
                self._schemas[name] = self._mcap.register_schema(
                    name, "protobuf", fds.SerializeToString()
                )
            self._channels[topic] = self._mcap.register_channel(
                topic, "protobuf", self._schemas[name]
            )
        return self._channels[topic]

    def _json_channel(self, topic: str, schema: dict) -> int:
        if topic not in self._channels:
            sid = self._mcap.register_schema(
                schema["title"], "jsonschema", json.dumps(schema).encode()
            )
            self._channels[topic] = self._mcap.register_channel(topic, "json", sid)
        return self._channels[topic]

    def _add(self, channel: int, topic: str, t: float, data: bytes) -> None:
        if self.closed:
            raise ValueError(f"{self.path} is closed")
        ns = s.to_ns(t)
        self._mcap.add_message(channel, log_time=ns, publish_time=ns, data=data)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self._last_flush_log is None:
            self._last_flush_log = t
        now = time.monotonic()
        if (
            now - self._last_flush_wall >= self._flush_interval
            or t - self._last_flush_log >= self._flush_interval
        ):
            self.flush()
            self._last_flush_log = t

    # --- messages -------------------------------------------------------------------------

    def write_calibration(self, t: float, intrinsics: Intrinsics, depth: bool = False) -> None:
        """Camera (or depth map) intrinsics; repeated values are written once."""
        topic = s.TOPIC_DEPTH_CALIBRATION if depth else s.TOPIC_CAMERA_CALIBRATION
        if self._last_calibration.get(topic) == intrinsics:
            return
        self._last_calibration[topic] = intrinsics
        channel = self._protobuf_channel(topic, s.CameraCalibration)
        self._add(channel, topic, t, s.encode_calibration(t, intrinsics))

    def write_video(self, t: float, access_unit: bytes) -> None:
        """One picture: all of its H.264 NAL units (Annex B), byte for byte as received."""
        channel = self._protobuf_channel(s.TOPIC_VIDEO, s.CompressedVideo)
        self._add(channel, s.TOPIC_VIDEO, t, s.encode_video(t, bytes(access_unit)))

    def write_depth(
        self, t: float, depth: np.ndarray, confidence: np.ndarray | None = None
    ) -> None:
        """Depth as the source gave it (float16/float32 metres, or uint16 mm), losslessly."""
        channel = self._protobuf_channel(s.TOPIC_DEPTH, s.RawImage)
        self._add(channel, s.TOPIC_DEPTH, t, s.encode_image(t, depth))
        if confidence is not None:
            if confidence.shape != depth.shape:
                raise ValueError("confidence must have the depth map's shape")
            channel = self._protobuf_channel(s.TOPIC_CONFIDENCE, s.RawImage)
            self._add(
                channel, s.TOPIC_CONFIDENCE, t, s.encode_image(t, confidence.astype(np.uint8))
            )

    def write_imu(self, t: float, angular_velocity, specific_force) -> None:
        """A raw IMU sample: rad/s and m/s^2 (specific force, gravity included)."""
        channel = self._json_channel(s.TOPIC_IMU_RAW, s.IMU_RAW_SCHEMA)
        payload = {
            "t": float(t),
            "specific_force": [float(v) for v in specific_force],
            "angular_velocity": [float(v) for v in angular_velocity],
        }
        self._add(channel, s.TOPIC_IMU_RAW, t, s.encode_json(payload))

    def write_device_motion(
        self, t: float, rotation_rate, user_acceleration_g, gravity_g=None
    ) -> None:
        """CoreMotion's fused sample in its own units (what the iLoco app sends)."""
        channel = self._json_channel(s.TOPIC_DEVICE_MOTION, s.DEVICE_MOTION_SCHEMA)
        payload = {
            "t": float(t),
            "user_acceleration": [float(v) for v in user_acceleration_g],
            "rotation_rate": [float(v) for v in rotation_rate],
        }
        if gravity_g is not None:
            payload["gravity"] = [float(v) for v in gravity_g]
        self._add(channel, s.TOPIC_DEVICE_MOTION, t, s.encode_json(payload))

    def write_reference_pose(self, t: float, T_world_from_cam: np.ndarray) -> None:
        """A reference (ground-truth) camera pose at capture time ``t``."""
        channel = self._protobuf_channel(s.TOPIC_REFERENCE, s.PoseInFrame)
        self._add(
            channel, s.TOPIC_REFERENCE, t, s.encode_pose(t, np.asarray(T_world_from_cam, float))
        )

    def write_imu_state(
        self, t: float, R_world_from_dev, p_world_dev, v_world_dev, gyro_bias, accel_bias
    ) -> None:
        """The reference IMU state (pose, velocity, biases), e.g. the simulator's truth."""
        channel = self._json_channel(s.TOPIC_REFERENCE_IMU, s.IMU_STATE_SCHEMA)
        payload = {
            "t": float(t),
            "position": [float(v) for v in p_world_dev],
            "orientation": [float(v) for v in quat_from_rotation(np.asarray(R_world_from_dev))],
            "velocity": [float(v) for v in v_world_dev],
            "gyro_bias": [float(v) for v in gyro_bias],
            "accel_bias": [float(v) for v in accel_bias],
        }
        self._add(channel, s.TOPIC_REFERENCE_IMU, t, s.encode_json(payload))

    # --- lifetime -------------------------------------------------------------------------

    def flush(self) -> None:
        """Close the chunk in progress and push it to the OS, so a crash cannot take it."""
        self._mcap.flush()
        self._file.flush()
        self._last_flush_wall = time.monotonic()

    def close(self) -> None:
        if not self.closed:
            self._mcap.finish()
            self._file.close()
            self.closed = True

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
