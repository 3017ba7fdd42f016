"""Helpers of the phone tests: a test client written from the spec, pictures, a server.

The client packs packets with ``struct`` straight from shared/spec/iphone-stream-v1.md, not
with ``iloco.phone.wire``, so that the server is checked against the spec, not against itself.
This is not a conftest.py: other test folders import the root conftest by name, which a
second conftest would shadow.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from fractions import Fraction

import numpy as np
import pytest

from iloco.phone.server import ServerConfig, ServerThread
from iloco.types import ImuSample, Intrinsics, RgbdFrame

VIDEO_HEADER = "<4sdIII"
VIDEO_MARKER = bytes([0xAB, 0xCD, 0xEF, 0x01])
IMU_MARKER = bytes([0xAB, 0xCD, 0xEF, 0x02])


def spec_video_packet(t: float, nal: bytes, depth: bytes, intrinsics) -> bytes:
    header = struct.pack(VIDEO_HEADER, VIDEO_MARKER, t, len(nal), len(depth), 16)
    return header + nal + depth + struct.pack("<4f", *intrinsics)


def spec_imu_packet(t: float, user_acceleration_g, rotation_rate) -> bytes:
    return struct.pack("<4sd6d", IMU_MARKER, t, *user_acceleration_g, *rotation_rate)


def split_annex_b(stream: bytes) -> list[bytes]:
    """NAL units of an Annex-B stream, each with a 4-byte start code (the test's own split)."""
    starts = []
    i = stream.find(b"\x00\x00\x01")
    while i >= 0:
        starts.append(i)
        i = stream.find(b"\x00\x00\x01", i + 3)
    units = []
    for n, s in enumerate(starts):
        end = starts[n + 1] if n + 1 < len(starts) else len(stream)
        while end > s + 3 and stream[end - 1] == 0 and n + 1 < len(starts):
            end -= 1
        units.append(b"\x00\x00\x00\x01" + stream[s + 3 : end])
    return units


def textured(i: int, width: int = 320, height: int = 180) -> np.ndarray:
    """A smooth, moving picture (what a camera sees, not noise)."""
    v, u = np.mgrid[0:height, 0:width].astype(float)
    x = u * 320 / width + 2.0 * i
    y = v * 320 / width
    img = np.stack(
        [
            128 + 100 * np.sin(x / 9.0),
            128 + 90 * np.cos(y / 7.0 + x / 23.0),
            128 + 80 * np.sin((x + y) / 13.0),
        ],
        axis=-1,
    )
    return np.clip(img, 0, 255).astype(np.uint8)


def encode_pictures(
    pictures: list[np.ndarray], slices: int = 1, keyint: int = 30
) -> list[list[bytes]]:
    """libx264 Baseline via PyAV, SPS/PPS before each IDR: the NAL units of each picture."""
    import av

    h, w = pictures[0].shape[:2]
    ctx = av.CodecContext.create("libx264", "w")
    ctx.width, ctx.height, ctx.pix_fmt = w, h, "yuv420p"
    ctx.time_base = Fraction(1, 30)
    ctx.options = {
        "profile": "baseline",
        "preset": "ultrafast",
        "tune": "zerolatency",
        "x264-params": f"keyint={keyint}:min-keyint={keyint}:scenecut=0:repeat-headers=1"
        f":threads=1:slices={slices}",
    }
    out = []
    for n, p in enumerate(pictures):
        frame = av.VideoFrame.from_ndarray(p, format="rgb24")
        frame.pts = n
        data = b"".join(bytes(pkt) for pkt in ctx.encode(frame))
        out.append(split_annex_b(data))
    assert not list(ctx.encode(None))
    return out


class SyntheticSource:
    """2 s of smooth textured pictures at 30 fps, distinct depth maps, 100 Hz fused IMU."""

    name = "synthetic test source"

    def __init__(
        self, seconds: float = 2.0, fps: float = 30.0, width: int = 320, height: int = 180
    ):
        rng = np.random.default_rng(7)
        self.k = Intrinsics(280.0, 281.0, 159.2, 90.1, width, height)
        self.frames = []
        for i in range(int(seconds * fps)):
            depth = (0.5 + 4 * rng.random((180, 320))).astype(np.float16).astype(np.float32)
            depth[rng.random((180, 320)) < 0.03] = np.nan
            t = 10.0 + i / fps
            self.frames.append(RgbdFrame(t, self.k, textured(i, width, height), depth))
        self.imu = [
            ImuSample(10.0 + j / 100.0, rng.normal(0, 0.3, 3), rng.normal(0, 1.0, 3), True)
            for j in range(int(seconds * 100))
        ]

    @property
    def metadata(self) -> dict:
        return {"source": "test", "timing": "capture", "gravity_removed": True}

    def events(self):
        merged = [(f.t, 1, f) for f in self.frames] + [(s.t, 0, s) for s in self.imu]
        return [e for _, _, e in sorted(merged, key=lambda x: (x[0], x[1]))]

    def reference(self):
        return None


class LiveCollector:
    """Collects every live session's events on threads of their own."""

    def __init__(self) -> None:
        self.sessions: list[list] = []
        self.arrivals: list[list[float]] = []
        self._threads: list[threading.Thread] = []
        self.lock = threading.Lock()

    def __call__(self, live) -> None:
        events: list = []
        arrivals: list[float] = []
        self.sessions.append(events)
        self.arrivals.append(arrivals)

        def run() -> None:
            for e in live.events():
                with self.lock:
                    events.append(e)
                    arrivals.append(time.monotonic())

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        self._threads.append(thread)

    def join(self, timeout: float = 10.0) -> None:
        for t in self._threads:
            t.join(timeout)


@pytest.fixture
def make_server(tmp_path):  # test modules take it in with ``make_server = make_server``
    """A function starting a loopback server (ports picked by the OS); all stopped at the end."""
    started = []

    def make(live: bool = True, **overrides):
        collector = LiveCollector()
        cfg = ServerConfig(
            host="127.0.0.1",
            video_port=0,
            imu_port=0,
            out=tmp_path / "sessions",
            idle_timeout=1.0,
            status_interval=60.0,
            live=live,
            min_free_bytes=0,
        )
        for k, v in overrides.items():
            setattr(cfg, k, v)
        st = ServerThread(cfg, collector).start()
        started.append(st)
        return st, collector

    yield make
    for st in started:
        st.stop()


def connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s
