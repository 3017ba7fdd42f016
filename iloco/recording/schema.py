"""Topics, schemas and message encoding of iloco's session files (see docs/formats.md).

Foxglove's well-known protobuf schemas are used where one fits, so that Foxglove opens the
file; IMU samples use small JSON schemas of our own, one for the raw sensors and one for
CoreMotion's fused device motion, so that raw and gravity-removed data never mix.
"""

from __future__ import annotations

import json

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp

from iloco.geometry import quat_from_rotation, rotation_from_quat
from iloco.types import Intrinsics

FORMAT_VERSION = "1"
PROFILE = "iloco"
METADATA_NAME = "iloco.session"

TOPIC_VIDEO = "/camera/h264"
TOPIC_CAMERA_CALIBRATION = "/camera/calibration"
TOPIC_DEPTH = "/depth/image"
TOPIC_CONFIDENCE = "/depth/confidence"
TOPIC_DEPTH_CALIBRATION = "/depth/calibration"
TOPIC_IMU_RAW = "/imu/raw"
TOPIC_DEVICE_MOTION = "/imu/device_motion"
TOPIC_REFERENCE = "/reference/camera"
TOPIC_REFERENCE_IMU = "/reference/imu_state"

FRAME_CAMERA = "camera"
FRAME_WORLD = "world"

PROTOBUF_TYPES = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (CompressedVideo, RawImage, CameraCalibration, PoseInFrame)
}

IMU_RAW_SCHEMA = {
    "title": "iloco.ImuRaw",
    "description": "Raw IMU sample in the device frame: specific force (m/s^2, +9.81 up at "
    "rest, gravity included) and angular rate (rad/s, biased). t: seconds.",
    "type": "object",
    "properties": {
        "t": {"type": "number"},
        "specific_force": {"type": "array", "items": {"type": "number"}, "minItems": 3},
        "angular_velocity": {"type": "array", "items": {"type": "number"}, "minItems": 3},
    },
    "required": ["t", "specific_force", "angular_velocity"],
}

DEVICE_MOTION_SCHEMA = {
    "title": "iloco.DeviceMotion",
    "description": "CoreMotion CMDeviceMotion as the iLoco app streams it, in its own units: "
    "user_acceleration (g, gravity removed, Apple's sign: kinematic acceleration is "
    "-9.80665 * user_acceleration), rotation_rate (rad/s, bias-corrected), optional gravity (g). "
    "t: seconds.",
    "type": "object",
    "properties": {
        "t": {"type": "number"},
        "user_acceleration": {"type": "array", "items": {"type": "number"}, "minItems": 3},
        "rotation_rate": {"type": "array", "items": {"type": "number"}, "minItems": 3},
        "gravity": {"type": "array", "items": {"type": "number"}, "minItems": 3},
    },
    "required": ["t", "user_acceleration", "rotation_rate"],
}


IMU_STATE_SCHEMA = {
    "title": "iloco.ImuState",
    "description": "Reference state of the IMU (device frame) in the world: position (m), "
    "orientation quaternion x, y, z, w (world from device), velocity (m/s, world), gyro bias "
    "(rad/s) and accelerometer bias (m/s^2, on the specific force). t: seconds.",
    "type": "object",
    "properties": {
        "t": {"type": "number"},
        "position": {"type": "array", "items": {"type": "number"}},
        "orientation": {"type": "array", "items": {"type": "number"}},
        "velocity": {"type": "array", "items": {"type": "number"}},
        "gyro_bias": {"type": "array", "items": {"type": "number"}},
        "accel_bias": {"type": "array", "items": {"type": "number"}},
    },
    "required": ["t", "position", "orientation"],
}


def to_ns(t: float) -> int:
    """Seconds to MCAP's unsigned nanoseconds."""
    if not np.isfinite(t) or t < 0:
        raise ValueError(f"timestamp {t!r} cannot be recorded (must be finite and >= 0)")
    return int(round(t * 1e9))


def _stamp(t: float) -> Timestamp:
    ns = to_ns(t)
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def stamp_seconds(ts: Timestamp) -> float:
    return ts.seconds + ts.nanos * 1e-9


def encode_calibration(t: float, k: Intrinsics) -> bytes:
    return CameraCalibration(
        timestamp=_stamp(t),
        frame_id=FRAME_CAMERA,
        width=k.width,
        height=k.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=k.matrix.reshape(-1).tolist(),
        R=np.eye(3).reshape(-1).tolist(),
        P=np.hstack([k.matrix, np.zeros((3, 1))]).reshape(-1).tolist(),
    ).SerializeToString()


def decode_calibration(msg: CameraCalibration) -> Intrinsics:
    K = msg.K
    return Intrinsics(K[0], K[4], K[2], K[5], msg.width, msg.height)


def encode_video(t: float, access_unit: bytes) -> bytes:
    return CompressedVideo(
        timestamp=_stamp(t), frame_id=FRAME_CAMERA, data=access_unit, format="h264"
    ).SerializeToString()


def encode_image(t: float, image: np.ndarray) -> bytes:
    """Depth (float32 metres -> 32FC1, uint16 mm -> 16UC1) or a uint8 map (mono8), lossless."""
    if image.ndim != 2:
        raise ValueError(f"expected a 2-D image, got shape {image.shape}")
    if image.dtype == np.float16:
        image = image.astype(np.float32)  # every float16 is exactly a float32
    encodings = {
        np.dtype(np.float32): "32FC1",
        np.dtype(np.uint16): "16UC1",
        np.dtype(np.uint8): "mono8",
    }
    if image.dtype not in encodings:
        raise ValueError(f"cannot record an image of dtype {image.dtype}")
    data = np.ascontiguousarray(image, dtype=image.dtype.newbyteorder("<"))
    return RawImage(
        timestamp=_stamp(t),
        frame_id=FRAME_CAMERA,
        width=image.shape[1],
        height=image.shape[0],
        encoding=encodings[image.dtype],
        step=image.shape[1] * image.itemsize,
        data=data.tobytes(),
    ).SerializeToString()


_ENCODING_DTYPES = {"32FC1": "<f4", "16UC1": "<u2", "mono8": "u1", "8UC1": "u1"}


def decode_image(msg: RawImage) -> np.ndarray:
    if msg.encoding not in _ENCODING_DTYPES:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}")
    dtype = np.dtype(_ENCODING_DTYPES[msg.encoding])
    expected = msg.height * msg.step
    if len(msg.data) < expected or msg.step < msg.width * dtype.itemsize:
        raise ValueError(
            f"image of {len(msg.data)} bytes is too small for {msg.width}x{msg.height}"
        )
    rows = np.frombuffer(msg.data, dtype=np.uint8, count=expected).reshape(msg.height, msg.step)
    return rows[:, : msg.width * dtype.itemsize].copy().view(dtype).astype(dtype.newbyteorder("="))


def encode_pose(t: float, T_world_from_cam: np.ndarray) -> bytes:
    q = quat_from_rotation(T_world_from_cam[:3, :3])
    msg = PoseInFrame(timestamp=_stamp(t), frame_id=FRAME_WORLD)
    p = T_world_from_cam[:3, 3]
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in p)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    return msg.SerializeToString()


def decode_pose(msg: PoseInFrame) -> np.ndarray:
    p, o = msg.pose.position, msg.pose.orientation
    T = np.eye(4)
    T[:3, :3] = rotation_from_quat([o.x, o.y, o.z, o.w])
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def encode_json(payload: dict) -> bytes:
    # Python's float repr is the shortest string that reads back to the same double.
    return json.dumps(payload, separators=(",", ":")).encode()
