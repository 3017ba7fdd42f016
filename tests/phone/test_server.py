"""The real TCP server, fed by a client written from the spec (struct, not iloco.phone.wire)."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from phone_helpers import (
    connect,
    encode_pictures,
    spec_imu_packet,
    spec_video_packet,
    textured,
)
from phone_helpers import make_server as _make_server

from iloco.recording import SessionReader
from iloco.recording import schema as s
from iloco.types import ImuSample, RgbdFrame
from iloco.video import psnr

make_server = _make_server  # the fixture (see phone_helpers)

# As the app sends them: relative to 1920x1080.
APP_K = (1500.0, 1510.0, 959.5, 539.5)


def depth_bytes(value: float, w: int = 320, h: int = 180) -> bytes:
    return np.full((h, w), value, dtype="<f2").tobytes()


def send_pictures(sock, pictures_nals, depth_w=320, depth_h=180, t0=100.0, wait=None):
    """Each picture's NAL units back to back; non-first packets carry a different depth.

    Packets before the first slice (SPS/PPS/SEI) carry the previous picture's depth and the
    second slice the next picture's, as a careless pairing would pick them.
    """
    for i, nals in enumerate(pictures_nals):
        seen_slice = False
        for nal in nals:
            is_slice = (nal[4] & 0x1F) in (1, 5)
            if is_slice and not seen_slice:
                value, seen_slice = i + 1.0, True
            else:
                value = i + (2.0 if seen_slice else 0.0)
            sock.sendall(
                spec_video_packet(t0 + i / 30, nal, depth_bytes(value, depth_w, depth_h), APP_K)
            )
        if wait is not None:
            wait(i)


def frames_of(events):
    return [e for e in events if isinstance(e, RgbdFrame)]


@pytest.mark.parametrize(
    ("size", "depth_size", "slices"),
    [((640, 360), (320, 180), 2), ((640, 480), (256, 192), 1)],
    ids=["16:9-two-slices", "4:3"],
)
def test_spec_client_pictures_depth_and_intrinsics(make_server, size, depth_size, slices):
    w, h = size
    pictures = [textured(i, w, h) for i in range(8)]
    nals = encode_pictures(pictures, slices=slices, keyint=4)
    if slices > 1:
        assert all(sum((n[4] & 0x1F) in (1, 5) for n in p) >= 2 for p in nals)
    # Room for every picture in the live queue: this test is about pairing, and with the
    # default back-pressure (one frame waiting) a collector thread that a loaded machine
    # schedules late loses pictures (6 of 8 arrived once, with a demo running beside).
    st, live = make_server(live_max_frames=len(pictures))
    with connect(st.server.video_port) as sock:
        send_pictures(sock, nals, *depth_size)
    [record] = st.wait_finished(1)
    live.join()
    frames = frames_of(live.sessions[0])
    assert len(frames) == len(pictures)
    for i, f in enumerate(frames):
        assert f.t == pytest.approx(100.0 + i / 30)
        assert f.depth.shape == (depth_size[1], depth_size[0])
        assert np.all(f.depth == i + 1.0), f"picture {i} got the depth of another packet"
        assert psnr(f.colour, pictures[i]) > 35
        # 1920 wide reference, picture's aspect, image corners fixed.
        sc = w / 1920
        assert f.intrinsics.width == w and f.intrinsics.height == h
        assert f.intrinsics.fx == pytest.approx(1500.0 * sc)
        assert f.intrinsics.fy == pytest.approx(1510.0 * h / (1920 * h / w))
        assert f.intrinsics.cx == pytest.approx((959.5 + 0.5) * sc - 0.5)
        assert f.intrinsics.cy == pytest.approx((539.5 + 0.5) * h / (1920 * h / w) - 0.5)
    assert record.stats["decode_errors"] == 0
    # The recording: one message per picture, its NAL units byte for byte, same depth.
    reader = SessionReader(record.path)
    videos = [m.message.data for m in reader.messages() if m.topic == s.TOPIC_VIDEO]
    assert videos == [b"".join(p) for p in nals]
    assert reader.metadata["source"] == "iphone-stream-v1"
    assert reader.metadata["timing"] == "send"
    assert reader.metadata["phone_address"] == "127.0.0.1"
    rec_frames = frames_of(reader.events())
    assert len(rec_frames) == len(pictures)
    assert all(np.all(f.depth == i + 1.0) for i, f in enumerate(rec_frames))


def test_picture_delivered_before_next_picture_starts(make_server):
    """No one-frame delay: picture i is out before picture i+1's first NAL unit is sent."""
    nals = encode_pictures([textured(i, 320, 180) for i in range(6)], keyint=3)
    st, live = make_server()
    latencies = []

    def wait(i):
        sent = time.monotonic()
        deadline = sent + 2.0
        while time.monotonic() < deadline:
            with live.lock:
                got = len(frames_of(live.sessions[0])) if live.sessions else 0
            if got > i:
                latencies.append(time.monotonic() - sent)
                return
            time.sleep(0.001)
        raise AssertionError(f"picture {i} was not delivered before the next one started")

    with connect(st.server.video_port) as sock:
        send_pictures(sock, nals, wait=wait)
    st.wait_finished(1)
    assert len(latencies) == 6
    assert max(latencies) < 0.5


def test_imu_conversion_and_repeats(make_server):
    st, live = make_server()
    ua = [(0.01 * k, -0.02, 1.0) for k in range(5)]
    rr = [(0.1, 0.2 * k, -0.3) for k in range(5)]
    with connect(st.server.imu_port) as sock:
        for k in range(5):
            sock.sendall(spec_imu_packet(50.0 + k * 0.01, ua[k], rr[k]))
            if k == 2:  # the app's timer resent the same deviceMotion
                sock.sendall(spec_imu_packet(50.025, ua[k], rr[k]))
    [record] = st.wait_finished(1)
    live.join()
    samples = [e for e in live.sessions[0] if isinstance(e, ImuSample)]
    assert len(samples) == 5
    for k, smp in enumerate(samples):
        assert smp.gravity_removed
        np.testing.assert_allclose(smp.accel, -9.80665 * np.array(ua[k]))
        np.testing.assert_allclose(smp.gyro, rr[k])
    assert record.stats["drops"]["repeated IMU sample"] == 1
    motion = [
        m.message for m in SessionReader(record.path).messages() if m.topic == s.TOPIC_DEVICE_MOTION
    ]
    assert [tuple(m["user_acceleration"]) for m in motion] == ua


def test_second_phone_refused(make_server):
    st, _ = make_server(idle_timeout=2.0)
    with connect(st.server.video_port) as first:
        first.sendall(b"\x00")
        other = socket.create_connection(
            ("127.0.0.1", st.server.imu_port), timeout=5, source_address=("127.0.0.2", 0)
        )
        other.settimeout(5)
        try:
            assert other.recv(1) == b""
        except ConnectionResetError:
            pass
        other.close()
    [record] = st.wait_finished(1)
    assert st.server.refused == 1
    assert record.phone_address == "127.0.0.1"


def test_allow_list(make_server):
    st, _ = make_server(allow=frozenset({"127.0.0.2"}))
    with connect(st.server.video_port) as sock:
        sock.settimeout(5)
        try:
            assert sock.recv(1) == b""
        except ConnectionResetError:
            pass
    assert st.server.refused == 1
    assert st.server.current is None


def test_late_join_refused(make_server):
    st, _ = make_server(join_window=0.2)
    with connect(st.server.video_port) as video:
        video.sendall(b"\x01")
        time.sleep(0.4)
        with connect(st.server.imu_port) as imu:
            imu.settimeout(5)
            try:
                assert imu.recv(1) == b""
            except ConnectionResetError:
                pass
    [record] = st.wait_finished(1)
    assert record.streams == {"video"}
    assert st.server.refused == 1


def test_oversized_length_drops_connection_then_serves_next(make_server):
    st, live = make_server()
    with connect(st.server.video_port) as sock:
        header = b"\xab\xcd\xef\x01" + np.float64(1.0).tobytes()
        sock.sendall(header + np.array([9 * 2**20, 0, 16], dtype="<u4").tobytes())
        sock.settimeout(5)
        try:
            assert sock.recv(1) == b""
        except ConnectionResetError:
            pass
    first = st.wait_finished(1)[0]
    assert "video connection dropped (bad header)" in first.stats["drops"]
    nals = encode_pictures([textured(i) for i in range(3)])
    with connect(st.server.video_port) as sock:
        send_pictures(sock, nals)
    second = st.wait_finished(2)[1]
    assert second.stats["decoded"] == 3
    assert len(frames_of(SessionReader(second.path).events())) == 3
