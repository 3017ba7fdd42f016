"""Cutting pictures out of one-NAL-unit packets, and the bits read to do it."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from phone_helpers import encode_pictures, textured

from iloco.phone.access_units import AccessUnitAssembler
from iloco.phone.bitstream import (
    BitReader,
    BitstreamError,
    first_mb_in_slice,
    nal_unit_type,
    sps_picture_size,
)
from iloco.phone.wire import VideoPacket

K = (1500.0, 1500.0, 960.0, 540.0)


def packet(nal: bytes, tag: int) -> VideoPacket:
    return VideoPacket(float(tag), nal, bytes([tag]) * 4, K)


@pytest.fixture(scope="module")
def two_slice_stream():
    return encode_pictures([textured(i, 320, 192) for i in range(5)], slices=2, keyint=3)


def test_exp_golomb():
    # 1 -> 0, 010 -> 1, 011 -> 2, 00100 -> 3, then se: 00101 -> k=4 -> -2
    r = BitReader(bytes([0b10100110, 0b01000010, 0b10000000]))
    assert [r.ue(), r.ue(), r.ue(), r.ue(), r.se()] == [0, 1, 2, 3, -2]
    with pytest.raises(BitstreamError):
        BitReader(b"\x00\x00\x00\x00\x00").ue()


def test_slices_and_sps(two_slice_stream):
    first = two_slice_stream[0]
    types = [nal_unit_type(n) for n in first]
    assert types[:2] == [7, 8] and types.count(5) == 2
    slices = [n for n in first if nal_unit_type(n) == 5]
    assert first_mb_in_slice(slices[0]) == 0
    assert first_mb_in_slice(slices[1]) > 0
    assert sps_picture_size(first[0]) == (320, 192)


def test_sps_cropped_size():
    nals = encode_pictures([textured(0, 640, 360)])[0]
    assert sps_picture_size(nals[0]) == (640, 360)  # 368 rows coded, 8 cropped
    with pytest.raises(BitstreamError):
        sps_picture_size(nals[1])


def test_bad_nal_units():
    with pytest.raises(BitstreamError):
        nal_unit_type(b"\x01\x02\x03")
    with pytest.raises(BitstreamError):
        nal_unit_type(b"\x00\x00\x00\x01\x85")  # forbidden bit
    a = AccessUnitAssembler()
    out = a.push(packet(b"garbage", 0))
    assert not out.ready and not out.done and a.bad_nal_units == 1


def test_pictures_close_at_the_next_start_and_pair_with_first_slice(two_slice_stream):
    a = AccessUnitAssembler()
    done, ready = [], []
    for i, nals in enumerate(two_slice_stream):
        for n in nals:
            out = a.push(packet(n, i))
            ready += out.ready
            done += out.done
    final = a.flush()
    ready += final.ready
    done += final.done
    assert len(done) == len(ready) == 5
    assert [au.data for au in done] == [b"".join(p) for p in two_slice_stream]
    assert [au.keyframe for au in done] == [True, False, False, True, False]
    assert done[0].sps is not None and done[1].sps is None
    assert [au.first_slice.depth[0] for au in done] == [0, 1, 2, 3, 4]


def test_quiet_time_releases_without_waiting_for_the_next_picture(two_slice_stream):
    a = AccessUnitAssembler()
    for n in two_slice_stream[0]:
        assert not a.push(packet(n, 0)).ready
    assert a.waiting
    out = a.quiet()
    assert len(out.ready) == 1 and not out.done
    assert not a.waiting and not a.quiet().ready  # released once
    # The recording's copy is final only when the next picture starts.
    out = a.push(packet(two_slice_stream[1][0], 1))
    assert out.done and not out.ready
    assert out.done[0].data == b"".join(two_slice_stream[0])


def test_a_slice_after_the_quiet_time_still_reaches_the_recording(two_slice_stream):
    a = AccessUnitAssembler()
    nals = two_slice_stream[1]
    a.push(packet(nals[0], 1))
    assert len(a.quiet().ready) == 1
    a.push(packet(nals[1], 1))  # late second slice
    assert a.late_slices == 1
    out = a.flush()
    assert out.done[0].data == b"".join(nals)


@settings(max_examples=60, deadline=None, database=None)
@given(st.lists(st.binary(max_size=40), max_size=30))
def test_arbitrary_nal_units_never_crash(blobs):
    a = AccessUnitAssembler()
    for i, b in enumerate(blobs):
        a.push(packet(b"\x00\x00\x00\x01" + b, i % 256))
        if i % 3 == 0:
            a.quiet()
    a.flush()
