"""Reading a session file as a source of time-ordered events, and what it holds.

The file is read as a stream, never through its index, so that a recording whose writer
was killed (no footer, a half-written last chunk) reads up to its last whole chunk.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from iloco.geometry import STANDARD_GRAVITY
from iloco.recording import schema as s
from iloco.types import Event, ImuSample, Intrinsics, RgbdFrame, Trajectory, clean_depth

#: How far (s of recorded time) events may arrive out of order in a file written live.
REORDER_WINDOW = 1.0
#: How long (s of recorded time) a picture waits for its depth map, and vice versa.
PAIRING_WINDOW = 0.2


class RecordingError(ValueError):
    """A file that is not an iloco session, or not readable at all."""


@dataclass
class RawMessage:
    topic: str
    t: float  # log time, s
    message: object  # decoded protobuf message or JSON dict


@dataclass
class _PendingFrame:
    t: float
    colour: np.ndarray | None = None
    depth: np.ndarray | None = None
    confidence: np.ndarray | None = None


@dataclass
class ReadStats:
    """What reading found besides the data: a cut, undecodable pictures, orphans."""

    truncated: bool = False
    truncation_reason: str = ""
    decode_errors: int = 0
    unpaired: int = 0
    skipped_messages: dict[str, int] = field(default_factory=dict)


class SessionReader:
    """An iloco MCAP session: its metadata, its raw messages, and its events in time order."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.name = f"iloco recording {self.path}"
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such file")
        with open(self.path, "rb") as f:
            magic = f.read(8)
        if magic != b"\x89MCAP0\r\n":
            raise RecordingError(f"{self.path}: not an MCAP file")
        self.metadata: dict = {}
        self.stats = ReadStats()
        #: The reference seen by the last complete :meth:`events` pass (None: not read yet),
        #: so that :meth:`reference` after a run does not read the whole file again.
        self._reference: tuple[list[float], list[np.ndarray]] | None = None
        # The metadata record comes first in files we write; read until it is found.
        for record in self._records(stop_at_first_message=True):
            if isinstance(record, Metadata) and record.name == s.METADATA_NAME:
                self.metadata = json.loads(record.metadata.get("json", "{}"))
                break

    # --- raw level ------------------------------------------------------------------------

    def _records(self, stop_at_first_message: bool = False) -> Iterator[object]:
        with open(self.path, "rb") as f:
            reader = StreamReader(f, skip_magic=False)
            try:
                for record in reader.records:
                    yield record
                    if stop_at_first_message and isinstance(record, Message):
                        return
            except (McapError, EOFError, struct.error, ValueError) as err:
                self.stats.truncated = True
                self.stats.truncation_reason = f"{type(err).__name__}: {err}"

    def messages(self) -> Iterator[RawMessage]:
        """Every message in file order, decoded; a cut-off file ends at its last whole chunk."""
        self.stats = ReadStats()
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for record in self._records():
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    continue
                decoded = _decode(channel, schemas.get(channel.schema_id), record.data)
                if decoded is None:
                    counts = self.stats.skipped_messages
                    counts[channel.topic] = counts.get(channel.topic, 0) + 1
                    continue
                yield RawMessage(channel.topic, record.log_time * 1e-9, decoded)

    def reference(self) -> Trajectory | None:
        """The reference camera trajectory recorded with the session, if any."""
        if self._reference is not None:
            t, poses = self._reference
        else:
            t, poses = [], []
            for m in self.messages():
                if m.topic == s.TOPIC_REFERENCE:
                    t.append(s.stamp_seconds(m.message.timestamp))
                    poses.append(s.decode_pose(m.message))
        if not t:
            return None
        order = np.argsort(t, kind="stable")
        return Trajectory(np.array(t)[order], np.array(poses)[order], {"source": str(self.path)})

    def reference_imu_states(self) -> dict[str, np.ndarray] | None:
        """The reference IMU states (t, position, orientation xyzw, velocity, biases), if any."""
        rows = [m.message for m in self.messages() if m.topic == s.TOPIC_REFERENCE_IMU]
        if not rows:
            return None
        rows.sort(key=lambda r: r["t"])
        keys = ("position", "orientation", "velocity", "gyro_bias", "accel_bias")
        out = {"t": np.array([r["t"] for r in rows])}
        out.update({k: np.array([r[k] for r in rows]) for k in keys if k in rows[0]})
        return out

    # --- events ---------------------------------------------------------------------------

    def events(self, imu: str = "auto", decode_video: bool = True) -> Iterator[Event]:
        """``ImuSample`` and ``RgbdFrame`` events in time order.

        ``imu``: "raw" (specific force), "device_motion" (the app's gravity-removed
        userAcceleration), or "auto" (raw when the file has it).
        """
        if imu not in ("auto", "raw", "device_motion"):
            raise ValueError("imu must be auto, raw or device_motion")
        if imu == "auto":
            imu = "raw" if self._has_topic(s.TOPIC_IMU_RAW) else "device_motion"
        streams = set(self.metadata.get("image_streams", []))
        decoder = _VideoDecoder() if decode_video else None
        heap: list[tuple[float, int, Event]] = []
        order = itertools.count()
        pending: dict[int, _PendingFrame] = {}
        # Calibrations by time: a frame takes the one current at its own stamp, not the one
        # current when it is emitted (per-frame intrinsics change with focus).
        colour_k = _Calibrations()
        depth_k = _Calibrations()
        latest = -np.inf
        # Pairing waits on the image topics' own progress: a recording may hold IMU messages
        # well ahead of the pictures of the same time (a busy server records pictures late).
        latest_image = -np.inf
        ref_t: list[float] = []
        ref_poses: list[np.ndarray] = []

        def ready(p: _PendingFrame) -> bool:
            have = {
                "colour": p.colour is not None,
                "depth": p.depth is not None,
                "confidence": p.confidence is not None,
            }
            return bool(streams) and all(have.get(x, True) for x in streams)

        def emit(key: int) -> None:
            p = pending.pop(key)
            frame = self._make_frame(p, colour_k.at(p.t), depth_k.at(p.t))
            if frame is not None:
                heapq.heappush(heap, (frame.t, next(order), frame))

        for m in self.messages():
            latest = max(latest, m.t)
            msg = m.message
            if m.topic == s.TOPIC_CAMERA_CALIBRATION:
                colour_k.add(s.stamp_seconds(msg.timestamp), s.decode_calibration(msg))
            elif m.topic == s.TOPIC_DEPTH_CALIBRATION:
                depth_k.add(s.stamp_seconds(msg.timestamp), s.decode_calibration(msg))
            elif m.topic == s.TOPIC_IMU_RAW and imu == "raw":
                heapq.heappush(
                    heap,
                    (
                        msg["t"],
                        next(order),
                        ImuSample(msg["t"], msg["angular_velocity"], msg["specific_force"], False),
                    ),
                )
            elif m.topic == s.TOPIC_DEVICE_MOTION and imu == "device_motion":
                accel = -STANDARD_GRAVITY * np.asarray(msg["user_acceleration"], dtype=float)
                heapq.heappush(
                    heap,
                    (msg["t"], next(order), ImuSample(msg["t"], msg["rotation_rate"], accel, True)),
                )
            elif m.topic == s.TOPIC_REFERENCE:
                ref_t.append(s.stamp_seconds(msg.timestamp))
                ref_poses.append(s.decode_pose(msg))
            elif m.topic in (s.TOPIC_VIDEO, s.TOPIC_DEPTH, s.TOPIC_CONFIDENCE):
                latest_image = max(latest_image, m.t)
                key = s.to_ns(s.stamp_seconds(msg.timestamp))
                p = pending.setdefault(key, _PendingFrame(key * 1e-9))
                if m.topic == s.TOPIC_VIDEO:
                    if decoder is None:
                        continue
                    for pts, image in decoder.decode(msg.data, key):
                        pending.setdefault(pts, _PendingFrame(pts * 1e-9)).colour = image
                    if p.colour is None and p.depth is None and p.confidence is None:
                        pending.pop(key)  # nothing decoded yet (before the first key frame)
                        continue
                elif m.topic == s.TOPIC_DEPTH:
                    p.depth = s.decode_image(msg)
                else:
                    p.confidence = s.decode_image(msg)
                for k in [k for k, q in pending.items() if ready(q)]:
                    emit(k)
            # (and never later than the reordering below, which keeps the events in order)
            due = max(latest_image - PAIRING_WINDOW, latest - REORDER_WINDOW)
            for k in [k for k, q in pending.items() if q.t < due]:
                emit(k)
            while heap and heap[0][0] < latest - REORDER_WINDOW:
                yield heapq.heappop(heap)[2]
        if decoder is not None:
            for pts, image in decoder.flush():
                pending.setdefault(pts, _PendingFrame(pts * 1e-9)).colour = image
        for k in sorted(pending):
            emit(k)
        self.stats.decode_errors = decoder.errors if decoder else 0
        self._reference = (ref_t, ref_poses)
        while heap:
            yield heapq.heappop(heap)[2]

    def _make_frame(
        self, p: _PendingFrame, colour_k: Intrinsics | None, depth_k: Intrinsics | None
    ) -> RgbdFrame | None:
        depth = None
        if p.depth is not None:
            depth = clean_depth(p.depth / 1000.0 if p.depth.dtype == np.uint16 else p.depth)
        if p.colour is not None and colour_k is not None:
            h, w = p.colour.shape[:2]
            k = colour_k if (colour_k.width, colour_k.height) == (w, h) else colour_k.scaled(w, h)
            return RgbdFrame(p.t, k, p.colour, depth, p.confidence if depth is not None else None)
        if depth is not None:
            h, w = depth.shape
            k = depth_k or (colour_k.scaled(w, h) if colour_k else None)
            if k is not None:
                if (k.width, k.height) != (w, h):
                    k = k.scaled(w, h)
                return RgbdFrame(p.t, k, None, depth, p.confidence)
        self.stats.unpaired += 1
        return None

    def topics(self) -> dict[str, int]:
        """Message count per topic: from the summary of a finished file (no pass over its
        messages), else by reading them all (a file cut off by a crash has no summary)."""
        counts = self._summary_counts()
        if counts is not None:
            return counts
        counts = {}
        for m in self.messages():
            counts[m.topic] = counts.get(m.topic, 0) + 1
        return counts

    def _has_topic(self, topic: str) -> bool:
        counts = self._summary_counts()
        if counts is not None:
            return topic in counts
        return any(m.topic == topic for m in self.messages())

    def _summary_counts(self) -> dict[str, int] | None:
        """Messages per topic from the summary's statistics; None without them."""
        try:
            with open(self.path, "rb") as f:
                summary = make_reader(f).get_summary()
        except (McapError, EOFError, struct.error, ValueError, OSError):
            return None
        if summary is None or summary.statistics is None:
            return None
        counts: dict[str, int] = {}
        for channel_id, n in summary.statistics.channel_message_counts.items():
            channel = summary.channels.get(channel_id)
            if channel is not None and n > 0:
                counts[channel.topic] = counts.get(channel.topic, 0) + n
        return counts


class _Calibrations:
    """Intrinsics over time; the one in force at ``t`` (or the first, before any)."""

    def __init__(self) -> None:
        self._t: list[float] = []
        self._k: list[Intrinsics] = []

    def add(self, t: float, k: Intrinsics) -> None:
        i = bisect.bisect_right(self._t, t)
        self._t.insert(i, t)
        self._k.insert(i, k)

    def at(self, t: float) -> Intrinsics | None:
        if not self._k:
            return None
        i = bisect.bisect_right(self._t, t + 1e-9) - 1
        return self._k[max(i, 0)]


def _decode(channel: Channel, schema: Schema | None, data: bytes) -> object | None:
    try:
        if channel.message_encoding == "json":
            return json.loads(data)
        if channel.message_encoding == "protobuf" and schema is not None:
            cls = s.PROTOBUF_TYPES.get(schema.name)
            if cls is not None:
                return cls.FromString(data)
    except (ValueError, TypeError):
        return None
    except Exception as err:  # protobuf's DecodeError is not a ValueError
        if type(err).__name__ == "DecodeError":
            return None
        raise
    return None


class _VideoDecoder:
    """H.264 access units to RGB pictures (PyAV), keyed by the stamp they were fed with."""

    def __init__(self) -> None:
        import av
        from av.video.reformatter import VideoReformatter

        self._av = av
        self._ctx = av.CodecContext.create("h264", "r")
        self._ctx.thread_type = "NONE"  # frame threading would hold pictures back
        # One converter, on one thread: the conversion's slice threads cost more in waking
        # each other (and the worker's GIL) than a 640x360 picture takes on one thread; the
        # pixels are the same either way.
        self._rgb = VideoReformatter()
        self.errors = 0

    def _to_rgb(self, frame: object) -> np.ndarray:
        try:
            return self._rgb.reformat(frame, format="rgb24", threads=1).to_ndarray()
        except TypeError:  # a PyAV without the ``threads`` argument
            return self._rgb.reformat(frame, format="rgb24").to_ndarray()

    def decode(self, data: bytes, key: int) -> list[tuple[int, np.ndarray]]:
        packet = self._av.Packet(data)
        packet.pts = key
        try:
            frames = self._ctx.decode(packet)
        except self._av.error.FFmpegError:
            self.errors += 1
            return []
        return [(f.pts, self._to_rgb(f)) for f in frames]

    def flush(self) -> list[tuple[int, np.ndarray]]:
        try:
            return [(f.pts, self._to_rgb(f)) for f in self._ctx.decode(None)]
        except self._av.error.FFmpegError:
            self.errors += 1
            return []
