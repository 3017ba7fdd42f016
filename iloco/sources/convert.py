"""Any source to an iloco MCAP session, so that every input replays through one reader.

Colour is encoded to H.264 (libx264 Baseline, CRF :data:`DEFAULT_CRF`: visually lossless,
not bit-exact), because that is what live sessions hold. Everything else is lossless: depth
as the source stored it (uint16 mm as 16UC1 where the source is millimetres, float32 metres
otherwise), raw IMU and CoreMotion device motion with every float kept, reference poses.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from pathlib import Path

import numpy as np

from iloco.geometry import STANDARD_GRAVITY
from iloco.recording import SessionWriter
from iloco.sources.base import Source
from iloco.sources.dataset_io import DeviceMotionSample, MmDepthFrame
from iloco.types import ImuSample, RgbdFrame

#: libx264 constant rate factor of converted colour (0 = lossless, 18 ~ visually lossless).
DEFAULT_CRF = 18
KEYFRAME_INTERVAL = 30


def convert_to_mcap(
    source: Source,
    out: str | Path,
    duration: float | None = None,
    crf: int = DEFAULT_CRF,
    keyframe_interval: int = KEYFRAME_INTERVAL,
    progress: Callable[[float], None] | None = None,
) -> dict:
    """Write ``source`` (its first ``duration`` seconds when given) to the session file ``out``.

    Returns what was written: message counts per topic, and notes (e.g. colour cropped to an
    even size). ``progress`` is called with each event's time.
    """
    from iloco.video import H264Encoder

    meta = dict(source.metadata)
    meta.setdefault("image_streams", [])
    meta["converted_from"] = source.name
    if "colour" in meta["image_streams"]:
        meta["video_codec"] = f"h264 libx264 baseline, crf {crf}, converted"
        meta["video_crf"] = crf
    if duration is not None:
        meta["converted_duration_s"] = float(duration)
    notes: list[str] = []
    reference = source.reference()
    poses = (
        [] if reference is None else list(zip(reference.timestamps, reference.poses, strict=True))
    )

    events = ((e.t, 0, i, e) for i, e in enumerate(source.events()))
    refs = ((float(t), 1, i, T) for i, (t, T) in enumerate(poses))
    encoder = None
    size = None
    t_end = None
    frames = 0
    with SessionWriter(out, meta) as writer:
        for t, what, _, item in heapq.merge(events, refs):
            if t_end is None and duration is not None and what == 0:
                t_end = t + duration  # the window starts at the first event, not pose
            if t_end is not None and t > t_end:
                if what == 0:
                    break
                continue
            if progress is not None:
                progress(t)
            if what == 1:
                writer.write_reference_pose(t, item)
            elif isinstance(item, RgbdFrame):
                frames += 1
                if item.colour is not None:
                    colour = item.colour
                    h, w = colour.shape[0] // 2 * 2, colour.shape[1] // 2 * 2
                    if (w, h) != colour.shape[1::-1]:
                        if not notes:
                            notes.append(f"colour cropped to the even size {w}x{h} for H.264")
                        colour = np.ascontiguousarray(colour[:h, :w])
                    if encoder is None:
                        encoder = H264Encoder(w, h, keyframe_interval=keyframe_interval, crf=crf)
                        size = (w, h)
                    elif (w, h) != size:
                        raise ValueError(f"colour size changed from {size} to {(w, h)} at t={t}")
                    k = item.intrinsics
                    if (k.width, k.height) != (w, h):
                        k = type(k)(k.fx, k.fy, k.cx, k.cy, w, h)
                    writer.write_calibration(t, k)
                    writer.write_video(t, encoder.encode(colour))
                if item.depth is not None:
                    writer.write_calibration(t, item.depth_intrinsics, depth=True)
                    raw = item.depth
                    if isinstance(item, MmDepthFrame) and item.depth_mm is not None:
                        raw = item.depth_mm
                    writer.write_depth(t, raw, item.confidence)
            elif isinstance(item, DeviceMotionSample) and item.user_acceleration_g is not None:
                writer.write_device_motion(t, item.gyro, item.user_acceleration_g, item.gravity_g)
            elif isinstance(item, ImuSample) and item.gravity_removed:
                writer.write_device_motion(t, item.gyro, item.accel / -STANDARD_GRAVITY)
            elif isinstance(item, ImuSample):
                writer.write_imu(t, item.gyro, item.accel)
        if encoder is not None:
            leftover = encoder.close()
            if leftover:
                notes.append(f"the encoder held back {len(leftover)} bytes at the end; dropped")
        counts = dict(writer.counts)
    return {"path": str(out), "frames": frames, "counts": counts, "notes": notes}
