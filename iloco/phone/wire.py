"""The iLoco app's byte format (docs: shared spec ``iphone-stream-v1``): packets and framing.

The app writes packets into two TCP streams and never reads, so the framing must survive
any read boundary, garbage and lies in the length fields. :class:`Framer` is a pure,
incremental function of the bytes it is fed: it finds packets by their marker, resyncs on the
marker after garbage, and raises :class:`FramingError` when a length field exceeds its cap, so
that the server can drop the connection instead of buffering gigabytes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

VIDEO_MARKER = b"\xab\xcd\xef\x01"
IMU_MARKER = b"\xab\xcd\xef\x02"

#: marker, timestamp, video_len, depth_len, intrinsics_len
VIDEO_HEADER = struct.Struct("<4sdIII")
#: marker, timestamp, userAcceleration xyz (g), rotationRate xyz (rad/s)
IMU_PACKET = struct.Struct("<4sd3d3d")
INTRINSICS = struct.Struct("<4f")

MAX_NAL_BYTES = 8 * 1024 * 1024
MAX_DEPTH_BYTES = 4 * 1024 * 1024
INTRINSICS_BYTES = INTRINSICS.size  # always 16


class FramingError(ValueError):
    """A packet header that no honest sender writes (a length over its cap)."""


@dataclass(frozen=True)
class VideoPacket:
    """One packet of port 25005: one H.264 NAL unit with the depth and intrinsics of the moment.

    ``intrinsics`` are (fx, fy, cx, cy) as the app sends them (relative to the calibration's
    reference size, usually 1920x1080); ``depth`` is raw float16 bytes of unknown shape.
    """

    t: float
    nal: bytes
    depth: bytes
    intrinsics: tuple[float, float, float, float]


@dataclass(frozen=True)
class ImuPacket:
    """One packet of port 13005: CoreMotion's device motion in its own units.

    ``payload`` holds the 48 value bytes, so that the app's repeated samples (its timer
    resends what ``deviceMotion`` holds) are recognised exactly.
    """

    t: float
    user_acceleration_g: tuple[float, float, float]
    rotation_rate: tuple[float, float, float]
    payload: bytes


def encode_video_packet(
    t: float, nal: bytes, depth: bytes, intrinsics: tuple[float, float, float, float]
) -> bytes:
    """The bytes the app sends for one NAL unit (used by the emulator)."""
    header = VIDEO_HEADER.pack(VIDEO_MARKER, t, len(nal), len(depth), INTRINSICS_BYTES)
    return header + bytes(nal) + bytes(depth) + INTRINSICS.pack(*intrinsics)


def encode_imu_packet(
    t: float,
    user_acceleration_g: tuple[float, float, float],
    rotation_rate: tuple[float, float, float],
) -> bytes:
    """The 60 bytes the app sends for one device-motion sample (used by the emulator)."""
    return IMU_PACKET.pack(IMU_MARKER, t, *user_acceleration_g, *rotation_rate)


def _parse_video_header(header: bytes) -> tuple[float, int, int, int]:
    _, t, video_len, depth_len, intr_len = VIDEO_HEADER.unpack(header)
    if video_len > MAX_NAL_BYTES:
        raise FramingError(f"NAL unit of {video_len} bytes exceeds the cap of {MAX_NAL_BYTES}")
    if depth_len > MAX_DEPTH_BYTES:
        raise FramingError(f"depth of {depth_len} bytes exceeds the cap of {MAX_DEPTH_BYTES}")
    if intr_len != INTRINSICS_BYTES:
        raise FramingError(f"intrinsics_len is {intr_len}, must be {INTRINSICS_BYTES}")
    return t, video_len, depth_len, intr_len


class Framer:
    """Bytes in (any split), whole packets out, for one stream kind ("video" or "imu").

    ``skipped`` counts garbage bytes dropped while looking for a marker and ``resyncs`` the
    times that happened. After a :class:`FramingError` the framer is unusable: the stream
    cannot be trusted any more and the connection should be dropped.
    """

    def __init__(self, kind: str) -> None:
        if kind not in ("video", "imu"):
            raise ValueError(f"kind must be 'video' or 'imu', not {kind!r}")
        self.kind = kind
        self._marker = VIDEO_MARKER if kind == "video" else IMU_MARKER
        self._buf = bytearray()
        self.skipped = 0
        self.resyncs = 0
        self.packets = 0
        self.bytes = 0
        self.failed: str | None = None

    @property
    def pending(self) -> int:
        """Bytes held for a packet not yet complete (bounded by the caps)."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[VideoPacket] | list[ImuPacket]:
        """The packets completed by ``data``, in order."""
        if self.failed is not None:
            raise FramingError(f"stream already rejected: {self.failed}")
        self.bytes += len(data)
        self._buf += data
        out: list = []
        while True:
            if not self._sync():
                break
            packet = self._take_video() if self.kind == "video" else self._take_imu()
            if packet is None:
                break
            out.append(packet)
            self.packets += 1
        return out

    def _sync(self) -> bool:
        """Drop bytes before the next marker; True when the buffer starts with a marker."""
        buf = self._buf
        if buf[:4] == self._marker:
            return True
        i = buf.find(self._marker)
        if i < 0:
            # Keep a tail that may be the start of a marker cut by the read boundary.
            keep = 0
            for n in (3, 2, 1):
                if len(buf) >= n and buf[-n:] == self._marker[:n]:
                    keep = n
                    break
            drop = len(buf) - keep
        else:
            drop = i
        if drop:
            self.skipped += drop
            self.resyncs += 1
            del buf[:drop]
        return i >= 0

    def _take_video(self) -> VideoPacket | None:
        buf = self._buf
        if len(buf) < VIDEO_HEADER.size:
            return None
        try:
            t, video_len, depth_len, intr_len = _parse_video_header(bytes(buf[: VIDEO_HEADER.size]))
        except FramingError as err:
            self.failed = str(err)
            raise
        end = VIDEO_HEADER.size + video_len + depth_len + intr_len
        if len(buf) < end:
            return None
        a = VIDEO_HEADER.size
        b = a + video_len
        c = b + depth_len
        packet = VideoPacket(
            t=t,
            nal=bytes(buf[a:b]),
            depth=bytes(buf[b:c]),
            intrinsics=INTRINSICS.unpack(bytes(buf[c:end])),
        )
        del buf[:end]
        return packet

    def _take_imu(self) -> ImuPacket | None:
        buf = self._buf
        if len(buf) < IMU_PACKET.size:
            return None
        raw = bytes(buf[: IMU_PACKET.size])
        del buf[: IMU_PACKET.size]
        values = IMU_PACKET.unpack(raw)
        return ImuPacket(
            t=values[1],
            user_acceleration_g=tuple(values[2:5]),
            rotation_rate=tuple(values[5:8]),
            payload=raw[12:],
        )
