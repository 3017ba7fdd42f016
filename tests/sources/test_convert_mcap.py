"""Converting sources to an MCAP session and reading it back with SessionReader."""

import numpy as np
import pytest

from iloco.recording import SessionReader
from iloco.recording import schema as s
from iloco.sources.convert import DEFAULT_CRF, convert_to_mcap
from iloco.sources.ios_logger import IosLoggerSource
from iloco.sources.registry import open_source
from iloco.types import ImuSample, RgbdFrame


def _window(source, duration):
    events = list(source.events())
    t0 = events[0].t
    return [e for e in events if e.t <= t0 + duration]


def _split(events):
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    imu = [e for e in events if isinstance(e, ImuSample)]
    return frames, imu


def _same_depth(a, b):
    assert a.shape == b.shape
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.array_equal(a[np.isfinite(a)], b[np.isfinite(b)])


def test_stray_round_trip(shared_data, tmp_path):
    src = open_source(shared_data("iphone-stray-16s"))
    out = tmp_path / "stray.mcap"
    result = convert_to_mcap(src, out, duration=2.0)
    frames, imu = _split(_window(src, 2.0))
    reader = SessionReader(out)
    back_frames, back_imu = _split(list(reader.events()))
    assert result["frames"] == len(frames) == len(back_frames) > 100
    assert len(back_imu) == len(imu) > 150
    assert reader.metadata["image_streams"] == ["depth", "confidence"]
    assert reader.metadata["source"] == "stray_scanner"
    for a, b in zip(frames, back_frames, strict=True):
        assert a.t == pytest.approx(b.t, abs=1e-9)
        _same_depth(a.depth, b.depth)
        assert np.array_equal(a.confidence, b.confidence)
        assert b.intrinsics == a.intrinsics
    for a, b in zip(imu, back_imu, strict=True):
        assert np.array_equal(a.gyro, b.gyro) and np.array_equal(a.accel, b.accel)
    assert result["counts"][s.TOPIC_DEPTH] == len(frames)
    ref = reader.reference()
    assert ref is not None and 100 < len(ref) <= len(src.reference())
    assert np.allclose(ref.poses, src.reference().poses[: len(ref)], atol=1e-9)


def test_ios_logger_both_imus_round_trip(shared_data, tmp_path):
    src = IosLoggerSource(shared_data("iphone-arkit-imu-44s"), imu="both")
    out = tmp_path / "ios.mcap"
    convert_to_mcap(src, out, duration=2.0)
    events = _window(src, 2.0)
    reader = SessionReader(out)
    for kind, flag in (("raw", False), ("device_motion", True)):
        mine = [e for e in events if e.gravity_removed == flag]
        back = list(reader.events(imu=kind))
        assert len(back) == len(mine) > 150
        for a, b in zip(mine, back, strict=True):
            assert a.t == b.t and b.gravity_removed == flag
            assert np.array_equal(a.gyro, b.gyro) and np.array_equal(a.accel, b.accel)


def test_scanner3d_colour_round_trip(shared_data, tmp_path):
    src = open_source(shared_data("iphone-3dscanner-head"))
    out = tmp_path / "scan.mcap"
    convert_to_mcap(src, out, duration=1.2)
    frames, _ = _split(_window(src, 1.2))
    reader = SessionReader(out)
    assert reader.metadata["video_crf"] == DEFAULT_CRF
    back, _ = _split(list(reader.events()))
    assert len(back) == len(frames)
    assert sum(f.colour is not None for f in back) == sum(f.colour is not None for f in frames) > 1
    for a, b in zip(frames, back, strict=True):
        _same_depth(a.depth, b.depth)
        # Per-frame intrinsics (they change with focus): each frame gets its own back.
        assert b.depth_intrinsics.fx == pytest.approx(a.depth_intrinsics.fx, rel=1e-9)
        if a.colour is not None:
            assert b.intrinsics == a.intrinsics
            err = np.abs(a.colour.astype(int) - b.colour.astype(int)).mean()
            assert err < 4.0  # H.264 at crf 18


def test_float_depth_source_round_trip(tmp_path):
    """A source with float depth (the iLoco .npy) keeps it bit-exact as 32FC1."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "npy_helpers", Path(__file__).with_name("test_iloco_npy_loader.py")
    )
    helpers = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(helpers)
    helpers._write(tmp_path)
    src = open_source(tmp_path / "video_data_7.npy")
    out = tmp_path / "npy.mcap"
    convert_to_mcap(src, out)
    frames, imu = _split(list(src.events()))
    back_frames, back_imu = _split(list(SessionReader(out).events()))
    assert len(back_frames) == 3 and len(back_imu) == 5
    for a, b in zip(frames, back_frames, strict=True):
        _same_depth(a.depth, b.depth)
        assert b.colour.shape == (180, 320, 3)
    for a, b in zip(imu, back_imu, strict=True):
        assert b.gravity_removed and np.array_equal(a.accel, b.accel)
