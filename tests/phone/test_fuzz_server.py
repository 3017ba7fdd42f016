"""The real TCP server under hostile input: it keeps serving, and its recordings stay readable."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from phone_helpers import (
    connect,
    encode_pictures,
    spec_imu_packet,
    spec_video_packet,
    textured,
)

from iloco.phone.server import ServerConfig, ServerThread
from iloco.recording import SessionReader
from iloco.types import ImuSample, RgbdFrame

K = (1500.0, 1500.0, 959.5, 539.5)
NALS = [n for p in encode_pictures([textured(i, 160, 90) for i in range(4)], keyint=2) for n in p]
DEPTHS = {
    "ok": np.full((180, 320), 1.5, dtype="<f2").tobytes(),
    "nan": np.full((180, 320), np.nan, dtype="<f2").tobytes(),
    "inf": np.full((180, 320), np.inf, dtype="<f2").tobytes(),
    "odd size": b"\x00" * 1001,
    "no shape": b"\x00" * 1000,
    "none": b"",
}


BAD_TIMES = [0.5, float("nan"), float("inf"), -3.0, 1e300]  # backwards, NaN, Inf, < 0, huge


def _packet(port: str, t: float, i: int, depth: str, v: float) -> bytes:
    if port == "video":
        return spec_video_packet(t, NALS[i % len(NALS)], DEPTHS[depth], K)
    return spec_imu_packet(t, (v, 0.0, 0.0), (0.0, v, 0.0))


@st.composite
def stream(draw, port: str) -> list[bytes]:
    """Mostly well-formed packets with faults in between and maybe a disconnect mid-packet."""
    chunks = []
    for i in range(draw(st.integers(0, 10))):
        t = draw(st.sampled_from([1.0 + i / 30] * 4 + BAD_TIMES))
        depth = draw(st.sampled_from(["ok"] * 4 + sorted(DEPTHS)))
        v = draw(st.sampled_from([0.1 * i, 0.1 * i, 0.0, float("nan")]))  # repeats, NaN
        chunks.append(_packet(port, t, i, depth, v))
    other = "imu" if port == "video" else "video"
    for _ in range(draw(st.integers(0, 2))):
        fault = draw(st.sampled_from(["garbage", "wrong marker", "oversized"]))
        if fault == "garbage":
            bad = draw(st.binary(min_size=1, max_size=300))
        elif fault == "wrong marker":
            bad = _packet(other, 1.0, 0, "ok", 0.0)
        else:
            bad = struct.pack(
                "<4sdIII",
                b"\xab\xcd\xef\x01",
                1.0,
                draw(st.sampled_from([2**31, 100])),
                draw(st.sampled_from([2**31, 100])),
                draw(st.sampled_from([16, 17, 0])),
            )
        chunks.insert(draw(st.integers(0, len(chunks))), bad)
    if draw(st.booleans()):  # disconnect mid-packet
        whole = _packet(port, 2.0, 0, "ok", 1.0)
        chunks.append(whole[: draw(st.integers(1, len(whole) - 1))])
    return chunks


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    cfg = ServerConfig(
        host="127.0.0.1",
        video_port=0,
        imu_port=0,
        out=tmp_path_factory.mktemp("fuzz"),
        idle_timeout=0.5,
        status_interval=60.0,
        live=True,
        min_free_bytes=0,
    )
    events: list[list] = []

    def collect(live):
        import threading

        got: list = []
        events.append(got)
        threading.Thread(target=lambda: got.extend(live.events()), daemon=True).start()

    st_ = ServerThread(cfg, collect).start()
    yield st_, events
    st_.stop()


def good_session(server) -> None:
    """A well-formed session after the abuse: it decodes, records and reads back."""
    st_, events = server
    before = len(st_.server.finished)
    pictures = encode_pictures([textured(i, 160, 90) for i in range(3)])
    with connect(st_.server.video_port) as v, connect(st_.server.imu_port) as m:
        for i, nals in enumerate(pictures):
            for n in nals:
                v.sendall(spec_video_packet(5.0 + i / 30, n, DEPTHS["ok"], K))
            m.sendall(spec_imu_packet(5.0 + i / 30, (i, 0, 0), (0, 0, i)))
    record = st_.wait_finished(before + 1, timeout=10)[-1]
    assert record.stats["decoded"] == 3
    frames = [e for e in SessionReader(record.path).events() if isinstance(e, RgbdFrame)]
    assert len(frames) == 3
    assert all(np.all(f.depth == 1.5) for f in frames)


@settings(
    max_examples=25,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    video=st.none() | stream("video"),
    imu=st.none() | stream("imu"),
)
def test_hostile_streams_then_a_good_session(server, video, imu):
    st_, _ = server
    if video is None and imu is None:
        video = []
    before = len(st_.server.finished)
    socks = []
    if video is not None:
        socks.append((connect(st_.server.video_port), video))
    if imu is not None:
        socks.append((connect(st_.server.imu_port), imu))
    for sock, chunks in socks:
        try:
            for c in chunks:
                sock.sendall(c)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server dropped a stream that broke the format
    for sock, _ in socks:
        sock.close()
    record = st_.wait_finished(before + 1, timeout=10)[-1]
    assert "internal error" not in record.stats["drops"]
    for _ in SessionReader(record.path).events():  # readable, whatever was sent
        pass
    good_session(server)


def test_and_after_all_that_the_server_still_serves(server):
    good_session(server)
    st_, events = server
    # Every recording the server wrote is readable.
    for record in st_.server.finished:
        reader = SessionReader(record.path)
        kinds = {type(e) for e in reader.events()}
        assert kinds <= {RgbdFrame, ImuSample}
        assert not reader.stats.truncated
    # Live sources ended, each in time order.
    for got in events:
        times = [e.t for e in got]
        assert times == sorted(times)
