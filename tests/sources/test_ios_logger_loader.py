"""ios_logger folders: the real 44 s ARKit recording and a tiny generated one with video."""

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from iloco.sources import SourceError
from iloco.sources.dataset_io import DeviceMotionSample
from iloco.sources.ios_logger import IosLoggerSource
from iloco.types import ImuSample, RgbdFrame


def test_real_folder_counts_and_time_issues(shared_data):
    src = IosLoggerSource(shared_data("iphone-arkit-imu-44s"))
    meta = src.metadata
    assert meta["imu"] == "raw" and meta["gravity_removed"] is False
    assert meta["image_streams"] == []
    assert meta["time_issues"]["Gyro.txt"]["backwards"] == 2
    assert meta["time_issues"]["MotARH.txt"]["backwards"] == 2
    warnings = " | ".join(meta["warnings"])
    assert "Gyro.txt: 2 gyro time stamps go backwards; sorted" in warnings
    assert "MotARH.txt: 2 device motion time stamps go backwards; sorted" in warnings
    assert "no Frames.m4v" in warnings
    assert meta["intrinsics"]["fx"] == pytest.approx(1461.888184)
    times = src.stream_times()
    assert times["IMU raw"].size == 4199  # 4200 gyro rows, one before the first accel row
    assert times["IMU device motion"].size == 4199
    assert times["reference poses"].size == 2617
    assert times["frame intrinsics (no images)"].size == 1309
    assert np.all(np.diff(times["IMU raw"]) > 0)
    ref = src.reference()
    assert ref.duration == pytest.approx(43.7, abs=0.05)
    events = list(src.events())
    assert len(events) == 4199 and all(isinstance(e, ImuSample) for e in events)
    assert all(a.t < b.t for a, b in zip(events, events[1:], strict=False))


def test_fused_samples_keep_coremotion_values(shared_data):
    src = IosLoggerSource(shared_data("iphone-arkit-imu-44s"), imu="fused")
    first = next(src.events())
    assert isinstance(first, DeviceMotionSample) and first.gravity_removed
    # First MotARH row: rotation rate, gravity (g), userAcceleration (g).
    assert first.gyro == pytest.approx([0.069634, 0.038047, -0.033638])
    assert first.gravity_g == pytest.approx([-0.927232, -0.027788, -0.373456])
    assert first.accel == pytest.approx(-9.80665 * np.array([-0.027663, 0.028764, -0.018008]))


def test_bad_imu_choice(shared_data):
    with pytest.raises(SourceError, match="imu must be one of"):
        IosLoggerSource(shared_data("iphone-arkit-imu-44s"), imu="magic")


def _write_tiny_ios_logger(folder: Path, n: int = 6) -> None:
    folder.mkdir(exist_ok=True)
    t0 = 1.6e9
    acc = [f"{t0 + 0.01 * i:.6f},0.0,-1.0,0.0" for i in range(100)]
    gyr = [f"{t0 + 0.01 * i + 0.001:.6f},0.1,0.2,0.3" for i in range(100)]
    gyr[10], gyr[11] = gyr[11], gyr[10]  # one stamp that goes backwards
    (folder / "Accel.txt").write_text("\n".join(acc) + "\n")
    (folder / "Gyro.txt").write_text("\n".join(gyr) + "\n")
    frames = [f"{t0 + 0.1 * i:.6f},{i},1500.0,1500.0,960.0,720.0" for i in range(n)]
    (folder / "Frames.txt").write_text("\n".join(frames) + "\n")
    with av.open(str(folder / "Frames.m4v"), "w", format="mp4") as out:
        stream = out.add_stream("libx264", rate=Fraction(10))
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for _ in range(n):
            frame = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 90, np.uint8), format="rgb24")
            out.mux(stream.encode(frame))
        out.mux(stream.encode(None))


def test_generated_folder_with_video(tmp_path):
    _write_tiny_ios_logger(tmp_path)
    src = IosLoggerSource(tmp_path)
    meta = src.metadata
    assert meta["image_streams"] == ["colour"]
    assert meta["time_issues"]["Gyro.txt"]["backwards"] == 1
    events = list(src.events())
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    imu = [e for e in events if isinstance(e, ImuSample)]
    assert len(frames) == 6 and len(imu) == 99
    assert frames[0].colour.shape == (48, 64, 3) and frames[0].depth is None
    k = frames[0].intrinsics
    assert (k.width, k.height) == (64, 48) and k.fx == pytest.approx(1500 * 64 / 1920)
    assert imu[0].accel == pytest.approx([0.0, 9.80665, 0.0])
    assert all(a.t <= b.t for a, b in zip(events, events[1:], strict=False))
    assert src.reference() is None
