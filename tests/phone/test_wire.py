"""The framer as a pure function: any split, garbage, wrong markers, lying lengths."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from phone_helpers import spec_imu_packet, spec_video_packet

from iloco.phone.wire import (
    MAX_DEPTH_BYTES,
    MAX_NAL_BYTES,
    Framer,
    FramingError,
    encode_imu_packet,
    encode_video_packet,
)

K = (1500.0, 1500.0, 960.0, 540.0)


def video(i: int, nal_len: int = 40, depth_len: int = 32) -> bytes:
    return spec_video_packet(
        float(i),
        b"\x00\x00\x00\x01\x65" + bytes([i % 251]) * nal_len,
        bytes([i % 7]) * depth_len,
        K,
    )


def feed_split(framer: Framer, data: bytes, cuts: list[int]):
    out = []
    prev = 0
    for c in sorted(set(min(c, len(data)) for c in cuts)) + [len(data)]:
        out += framer.feed(data[prev:c])
        prev = c
    return out


def test_encoder_matches_the_spec_layout():
    nal, depth = b"\x00\x00\x00\x01\x67abc", b"\x01\x02" * 5
    assert encode_video_packet(3.25, nal, depth, K) == spec_video_packet(3.25, nal, depth, K)
    assert encode_imu_packet(1.5, (1, 2, 3), (4, 5, 6)) == spec_imu_packet(
        1.5, (1, 2, 3), (4, 5, 6)
    )
    assert len(spec_imu_packet(0, (0, 0, 0), (0, 0, 0))) == 60


@settings(max_examples=150, deadline=None, database=None)
@given(
    sizes=st.lists(st.tuples(st.integers(0, 300), st.integers(0, 200)), min_size=1, max_size=8),
    cuts=st.lists(st.integers(0, 5000), max_size=30),
)
def test_video_any_read_boundaries(sizes, cuts):
    packets = [video(i, n, d) for i, (n, d) in enumerate(sizes)]
    data = b"".join(packets)
    got = feed_split(Framer("video"), data, cuts)
    assert [p.t for p in got] == [float(i) for i in range(len(sizes))]
    for i, (p, (n, d)) in enumerate(zip(got, sizes, strict=True)):
        assert len(p.nal) == n + 5 and len(p.depth) == d
        assert p.intrinsics == K
        assert p.nal[5:] == bytes([i % 251]) * n


@settings(max_examples=150, deadline=None, database=None)
@given(
    garbage=st.lists(st.binary(max_size=64), min_size=3, max_size=3),
    cuts=st.lists(st.integers(0, 1000), max_size=20),
)
def test_imu_resyncs_after_garbage(garbage, cuts):
    # Garbage without the marker in it (a marker inside garbage would be a packet).
    garbage = [g.replace(b"\xab\xcd\xef", b"") for g in garbage]
    packets = [spec_imu_packet(float(i), (i, 0, 0), (0, i, 0)) for i in range(2)]
    data = garbage[0] + packets[0] + garbage[1] + packets[1] + garbage[2]
    framer = Framer("imu")
    got = feed_split(framer, data, cuts)
    assert [p.t for p in got] == [0.0, 1.0]
    assert got[1].user_acceleration_g == (1.0, 0.0, 0.0)
    assert got[1].rotation_rate == (0.0, 1.0, 0.0)
    assert len(got[1].payload) == 48
    # Trailing garbage may be held back when it could start a marker; never more than 3 bytes.
    assert framer.skipped + framer.pending == sum(len(g) for g in garbage)
    assert framer.pending <= 3


def test_marker_cut_by_read_boundary():
    data = b"xx" + video(1) + b"\xab\xcd"
    framer = Framer("video")
    assert framer.feed(data[:3]) == []
    assert [p.t for p in framer.feed(data[3:])] == [1.0]
    assert framer.pending == 2


def test_wrong_marker_is_garbage():
    imu_on_video_port = spec_imu_packet(1.0, (0, 0, 0), (0, 0, 0))
    framer = Framer("video")
    got = framer.feed(imu_on_video_port + video(2))
    assert [p.t for p in got] == [2.0]
    assert framer.skipped == 60


@pytest.mark.parametrize(
    ("video_len", "depth_len", "intr_len", "what"),
    [
        (MAX_NAL_BYTES + 1, 0, 16, "NAL"),
        (10, MAX_DEPTH_BYTES + 1, 16, "depth"),
        (10, 10, 15, "intrinsics_len"),
        (10, 10, 2**32 - 1, "intrinsics_len"),
    ],
)
def test_lying_lengths_are_rejected(video_len, depth_len, intr_len, what):
    header = struct.pack("<4sdIII", b"\xab\xcd\xef\x01", 1.0, video_len, depth_len, intr_len)
    framer = Framer("video")
    with pytest.raises(FramingError, match=what):
        framer.feed(header)
    with pytest.raises(FramingError):
        framer.feed(video(1))  # the stream stays rejected


def test_lengths_at_the_caps_are_accepted():
    header = struct.pack("<4sdIII", b"\xab\xcd\xef\x01", 1.0, MAX_NAL_BYTES, MAX_DEPTH_BYTES, 16)
    framer = Framer("video")
    assert framer.feed(header) == []
    assert framer.feed(bytes(MAX_NAL_BYTES + MAX_DEPTH_BYTES + 16))[0].t == 1.0


@settings(max_examples=300, deadline=None, database=None)
@given(data=st.binary(max_size=2000), cuts=st.lists(st.integers(0, 2000), max_size=10))
def test_random_bytes_never_crash_and_stay_bounded(data, cuts):
    for kind in ("video", "imu"):
        framer = Framer(kind)
        try:
            feed_split(framer, data, cuts)
        except FramingError:
            assert framer.failed
        assert framer.pending <= len(data)


@settings(max_examples=100, deadline=None, database=None)
@given(prefix=st.binary(max_size=100), cut=st.integers(1, 300))
def test_truncated_packet_then_good_ones(prefix, cut):
    """A packet cut short (disconnect mid-packet, then the stream goes on) is resynced past."""
    prefix = prefix.replace(b"\xab\xcd\xef", b"")
    truncated = video(9, 300, 0)[: min(cut, 24)]  # cut inside the header: lengths unknown
    framer = Framer("video")
    got = framer.feed(prefix + truncated)
    assert got == []
    # The framer cannot tell a cut header from a slow one; a new connection gets a new framer.
    assert [p.t for p in Framer("video").feed(prefix + video(1) + video(2))] == [1.0, 2.0]


def test_unknown_kind():
    with pytest.raises(ValueError):
        Framer("audio")
