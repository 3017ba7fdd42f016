"""Emulator -> server -> recording over loopback gives back the source."""

from __future__ import annotations

import numpy as np
import pytest
from phone_helpers import SyntheticSource
from phone_helpers import make_server as _make_server

from iloco.phone.emulator import (
    EmulatorError,
    PhoneEmulator,
    app_format,
    replay,
    resize_nearest,
    source_events,
    user_acceleration_g,
)
from iloco.recording import SessionReader
from iloco.recording import schema as s
from iloco.types import ImuSample, RgbdFrame
from iloco.video import psnr

make_server = _make_server  # the fixture (see phone_helpers)


def downscale2(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    return img.reshape(h // 2, 2, w // 2, 2, 3).astype(float).mean(axis=(1, 3))


def test_emulator_to_recording_equals_source(make_server):
    source = SyntheticSource(seconds=2.0)
    st, _ = make_server(live=False)
    emu = PhoneEmulator(
        "127.0.0.1", st.server.video_port, st.server.imu_port, speed=0, resolution=(640, 360)
    )
    sent = emu.run(source.events())
    [record] = st.wait_finished(1, timeout=30)
    assert sent.frames == len(source.frames) == 60
    assert sent.imu == len(source.imu) == 200
    reader = SessionReader(record.path)
    events = list(reader.events())
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    imu = [e for e in events if isinstance(e, ImuSample)]
    assert len(frames) == 60
    assert len(imu) == 200
    assert reader.stats.decode_errors == 0
    for f, g in zip(frames, source.frames, strict=True):
        assert f.t == pytest.approx(g.t, abs=1e-9)
        assert f.colour.shape == (360, 640, 3)
        assert psnr(downscale2(f.colour), g.colour) >= 35
        np.testing.assert_array_equal(f.depth, g.depth)  # exact, NaN where there was none
        k = f.intrinsics.scaled(320, 180)
        for name in ("fx", "fy", "cx", "cy"):
            assert getattr(k, name) == pytest.approx(getattr(g.intrinsics, name), rel=1e-5)
    for a, b in zip(imu, source.imu, strict=True):
        assert a.t == b.t
        assert a.gravity_removed
        np.testing.assert_allclose(a.accel, b.accel, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(a.gyro, b.gyro, rtol=0, atol=0)
    # And the recording replays as a source itself (its device motion, as the app sends).
    st2, _ = make_server(live=False)
    again = replay(
        str(record.path.parent),
        "127.0.0.1",
        st2.server.video_port,
        st2.server.imu_port,
        speed=0,
        resolution=(640, 360),
    )
    assert (again.frames, again.imu) == (60, 200)
    [record2] = st2.wait_finished(1, timeout=30)
    topics = SessionReader(record2.path).topics()
    assert topics[s.TOPIC_VIDEO] == 60 and topics[s.TOPIC_DEVICE_MOTION] == 200


def test_app_formats():
    assert app_format(320, 180).video == (1920, 1080)
    assert app_format(320, 180).depth == (320, 180)
    assert app_format(256, 192).video == (1920, 1440)
    assert app_format(256, 192).depth == (256, 192)
    assert app_format(1920, 1080, (640, 360)).video == (640, 360)
    with pytest.raises(EmulatorError):
        app_format(500, 500)
    with pytest.raises(EmulatorError):
        app_format(320, 180, (640, 480))


def test_raw_imu_is_refused_with_a_reason():
    raw = ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), gravity_removed=False)
    with pytest.raises(EmulatorError, match="gravity-removed"):
        user_acceleration_g(raw)
    fused = ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, -9.80665]), gravity_removed=True)
    assert user_acceleration_g(fused) == pytest.approx((0.0, 0.0, 1.0))  # free fall face up


def test_depth_nearest_neighbour_keeps_values():
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    up = resize_nearest(d, 8, 6)
    assert set(np.unique(up)) == set(d.ravel())
    np.testing.assert_array_equal(resize_nearest(up, 4, 3), d)


def test_packets_encoded_ahead_are_what_the_live_stream_sends(make_server, simulated, tmp_path):
    """The demo encodes the session ahead (the phone's work) and caches it beside its render:
    the same bytes as encoding live, from the cache the second time, and again from the
    session when the cache file is damaged."""
    from iloco.demo import encoded_stream

    truth = SessionReader(simulated("room-loop", duration=2.0, fps=15.0, colour_size=(320, 180)))
    said: list[str] = []
    emu = PhoneEmulator(resolution=(320, 180), fps=15.0)
    first = encoded_stream(emu, truth, said.append)
    live = list(PhoneEmulator(resolution=(320, 180), fps=15.0).packets(source_events(truth)))
    assert [(p.t, p.stream, p.data) for p in first] == [(p.t, p.stream, p.data) for p in live]
    assert len(said) == 1  # encoded once ...
    assert encoded_stream(emu, truth, said.append) == first and len(said) == 1  # ... cached
    (cache,) = truth.path.parent.glob(f"{truth.path.stem}-app-*.packets")
    cache.write_bytes(cache.read_bytes()[:1000])  # cut off
    assert encoded_stream(emu, truth, said.append) == first and len(said) == 2
    st, _ = make_server(live=False)
    emu.video_port, emu.imu_port, emu.speed = st.server.video_port, st.server.imu_port, 0
    sent = emu.send(first)
    [record] = st.wait_finished(1, timeout=30)
    assert sent.frames == sum(p.stream == "video" for p in first) > 0
    assert SessionReader(record.path).topics()[s.TOPIC_VIDEO] == sent.frames
