"""The phone emulator (``iloco phone replay``): any source with colour, streamed as the app would.

Two TCP connections as the app opens them; H.264 Baseline from libx264 (key frame at least
every 60 pictures, SPS/PPS before each), one NAL unit per packet, each packet with the float16
depth map and the intrinsics of its picture; IMU packets carrying CoreMotion's
``userAcceleration`` (g) and ``rotationRate``. Pictures go out in the app's formats: 16:9 as
1920x1080 with 320x180 depth, 4:3 as 1920x1440 with 256x192 depth (``resolution`` overrides
the video size, e.g. for fast tests); intrinsics are sent relative to 1920x1080 (1920x1440)
as the app sends them. Stamps are the source's times, sent at those times (``speed``
multiplies the pace; 0 sends as fast as possible).

The app sends gravity-removed acceleration only. A source with raw specific force cannot be
turned into it without the attitude, so such a source is refused (:class:`EmulatorError`).
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iloco.geometry import STANDARD_GRAVITY
from iloco.phone.wire import encode_imu_packet, encode_video_packet
from iloco.types import Event, ImuSample, RgbdFrame
from iloco.video import H264Encoder, split_nal_units


class EmulatorError(ValueError):
    """A source the app could not have sent (no colour, raw IMU, odd aspect ratio)."""


@dataclass(frozen=True)
class AppFormat:
    """Video, depth and intrinsics-reference sizes (width, height) of one of the app's formats."""

    video: tuple[int, int]
    depth: tuple[int, int]
    reference: tuple[int, int]


FORMAT_16_9 = AppFormat((1920, 1080), (320, 180), (1920, 1080))
FORMAT_4_3 = AppFormat((1920, 1440), (256, 192), (1920, 1440))


def app_format(width: int, height: int, resolution: tuple[int, int] | None = None) -> AppFormat:
    """The app's format for a source picture of ``width`` x ``height``."""
    aspect = width / height
    if abs(aspect - 16 / 9) < 0.02 * 16 / 9:
        fmt = FORMAT_16_9
    elif abs(aspect - 4 / 3) < 0.02 * 4 / 3:
        fmt = FORMAT_4_3
    else:
        raise EmulatorError(f"a {width}x{height} picture is neither 16:9 nor 4:3 as the app sends")
    if resolution is not None:
        w, h = resolution
        if w % 2 or h % 2 or abs(w / h - fmt.video[0] / fmt.video[1]) > 0.02 * aspect:
            raise EmulatorError(
                f"--resolution {w}x{h} must be even and keep the {width}x{height} aspect ratio"
            )
        fmt = AppFormat((w, h), fmt.depth, fmt.reference)
    return fmt


def resize_bilinear(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """A picture resized with bilinear interpolation, pixel centres aligned (as cv2.resize)."""
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    try:
        import cv2

        return cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)
    except ImportError:
        pass
    ys = np.clip((np.arange(height) + 0.5) * h / height - 0.5, 0, h - 1)
    xs = np.clip((np.arange(width) + 0.5) * w / width - 0.5, 0, w - 1)
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    fy, fx = (ys - y0)[:, None, None], (xs - x0)[None, :, None]
    img = image.astype(np.float32).reshape(h, w, -1)
    top = img[y0][:, x0] * (1 - fx) + img[y0][:, x1] * fx
    bottom = img[y1][:, x0] * (1 - fx) + img[y1][:, x1] * fx
    out = top * (1 - fy) + bottom * fy
    return (
        np.clip(np.rint(out), 0, 255).astype(image.dtype).reshape(height, width, *image.shape[2:])
    )


def resize_nearest(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """A depth map resized by nearest neighbour (no depth invented between surfaces)."""
    h, w = depth.shape
    if (w, h) == (width, height):
        return depth
    ys = np.minimum(((np.arange(height) + 0.5) * h / height).astype(int), h - 1)
    xs = np.minimum(((np.arange(width) + 0.5) * w / width).astype(int), w - 1)
    return depth[ys][:, xs]


def user_acceleration_g(sample: ImuSample) -> tuple[float, float, float]:
    """CoreMotion's ``userAcceleration`` (g, Apple's sign) of a gravity-removed sample."""
    if not sample.gravity_removed:
        raise EmulatorError(
            "the source's IMU is raw specific force; the app streams gravity-removed "
            "userAcceleration, which needs the attitude to compute: use a source with "
            "CoreMotion device motion (e.g. a recording with /imu/device_motion)"
        )
    ua = -np.asarray(sample.accel, dtype=float) / STANDARD_GRAVITY
    return (float(ua[0]), float(ua[1]), float(ua[2]))


@dataclass(frozen=True)
class Packet:
    """What the app writes at ``t``: an IMU packet, or one picture's video packets (one per
    NAL unit, back to back, as one write)."""

    t: float
    stream: str  # "video" or "imu"
    data: bytes
    nal_units: int = 0


@dataclass
class ReplayStats:
    frames: int = 0
    imu: int = 0
    nal_units: int = 0
    bytes: int = 0
    skipped_frames: int = 0


class PhoneEmulator:
    """Sends a source's events to a server on the app's two ports."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        video_port: int = 25005,
        imu_port: int = 13005,
        speed: float = 1.0,
        resolution: tuple[int, int] | None = None,
        keyframe_interval: int = 30,
        fps: float = 30.0,
    ) -> None:
        if speed < 0:
            raise EmulatorError("--speed must be >= 0 (0: as fast as possible)")
        if not 1 <= keyframe_interval <= 60:
            raise EmulatorError("the app sends a key frame at least every 60 pictures")
        self.host = host
        self.video_port = video_port
        self.imu_port = imu_port
        self.speed = speed
        self.resolution = resolution
        self.keyframe_interval = keyframe_interval
        self.fps = fps
        self.stats = ReplayStats()

    def run(self, events: Iterable[Event]) -> ReplayStats:
        """Stream all events, paced, encoding each picture as its time comes (as a phone
        does, but on this machine's cores), then close both connections."""
        return self.send(self.packets(events))

    def encode(self, events: Iterable[Event]) -> list[Packet]:
        """Every event as the app's packets, encoded now: the phone's work done ahead, so
        that streaming them (:meth:`send`) leaves this machine's cores to the server and the
        SLAM, as a real phone does (``iloco demo``; about 4 MB a second of session at
        640x360, most of it depth)."""
        return list(self.packets(events))

    def packets(self, events: Iterable[Event]) -> Iterator[Packet]:
        """The events as the app's packets, encoded one by one as they are taken."""
        encoder: H264Encoder | None = None
        fmt: AppFormat | None = None
        for event in events:
            if isinstance(event, ImuSample):
                gyro = tuple(float(v) for v in event.gyro)
                packet = encode_imu_packet(event.t, user_acceleration_g(event), gyro)
                yield Packet(event.t, "imu", packet)
                continue
            if event.colour is None:
                self.stats.skipped_frames += 1
                continue
            if fmt is None:
                fmt = app_format(event.intrinsics.width, event.intrinsics.height, self.resolution)
                encoder = H264Encoder(*fmt.video, self.fps, self.keyframe_interval)
            assert encoder is not None
            data, units = frame_packets(event, encoder, fmt)
            yield Packet(event.t, "video", data, units)

    def send(self, packets: Iterable[Packet]) -> ReplayStats:
        """Write the packets at their times (``speed`` times the app's pace) on the two
        connections, then close both."""
        video = socket.create_connection((self.host, self.video_port), timeout=10)
        imu = socket.create_connection((self.host, self.imu_port), timeout=10)
        t0: float | None = None
        wall0 = time.monotonic()
        try:
            for packet in packets:
                if t0 is None:
                    t0 = packet.t
                if self.speed > 0:
                    delay = wall0 + (packet.t - t0) / self.speed - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                (imu if packet.stream == "imu" else video).sendall(packet.data)
                self.stats.bytes += len(packet.data)
                if packet.stream == "imu":
                    self.stats.imu += 1
                else:
                    self.stats.frames += 1
                    self.stats.nal_units += packet.nal_units
        finally:
            for s in (video, imu):
                try:
                    s.shutdown(socket.SHUT_WR)
                except OSError:
                    pass
                s.close()
        return self.stats


def frame_packets(frame: RgbdFrame, encoder: H264Encoder, fmt: AppFormat) -> tuple[bytes, int]:
    """One picture as the app sends it: its video packets (one per NAL unit, back to back,
    as one write) and how many NAL units they hold. Also what a benchmark encodes ahead."""
    assert frame.colour is not None
    colour = resize_bilinear(frame.colour, *fmt.video)
    dw, dh = fmt.depth
    if frame.depth is not None:
        depth = resize_nearest(frame.depth, dw, dh).astype("<f2")
    else:
        depth = np.full((dh, dw), np.nan, dtype="<f2")
    k = frame.intrinsics.scaled(*fmt.reference)
    intrinsics = (k.fx, k.fy, k.cx, k.cy)
    depth_bytes = depth.tobytes()
    units = split_nal_units(encoder.encode(colour))
    packets = b"".join(encode_video_packet(frame.t, u, depth_bytes, intrinsics) for u in units)
    return packets, len(units)


def open_source(spec: str, **options):
    """A source by name: a recording (``.mcap`` or a folder holding one), else whatever
    ``iloco.sources``' registry opens (app folders, datasets, ``KIND:PATH``)."""
    from iloco.recording import SessionReader

    path = Path(spec)
    if path.is_dir() and sorted(path.glob("*.mcap")):
        return SessionReader(sorted(path.glob("*.mcap"))[0])
    if path.is_file() and path.suffix == ".mcap":
        return SessionReader(path)
    try:
        from iloco.sources.registry import open_source as open_any
    except ImportError:
        raise EmulatorError(f"{spec}: not a recording (.mcap)") from None
    return open_any(spec, **options)


def source_events(source) -> Iterator[Event]:
    """The events to replay: a recording's device motion (what the app sends) where it has it."""
    from iloco.recording import SessionReader
    from iloco.recording import schema as s

    if isinstance(source, SessionReader) and s.TOPIC_DEVICE_MOTION in source.topics():
        return source.events(imu="device_motion")
    return source.events()


def replay(
    spec: str,
    host: str = "127.0.0.1",
    video_port: int = 25005,
    imu_port: int = 13005,
    speed: float = 1.0,
    resolution: tuple[int, int] | None = None,
    options: dict | None = None,
) -> ReplayStats:
    """``iloco phone replay``: open the source (with loader ``options``) and stream it."""
    source = open_source(spec, **(options or {}))
    emulator = PhoneEmulator(host, video_port, imu_port, speed, resolution)
    return emulator.run(source_events(source))
