"""Stray Scanner folders: the real recording (depth-only) and a tiny generated one with video."""

from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from iloco.sources import SourceError
from iloco.sources.dataset_io import MmDepthFrame
from iloco.sources.stray import StraySource
from iloco.types import ImuSample, RgbdFrame


def test_real_folder_counts_and_warnings(shared_data):
    src = StraySource(shared_data("iphone-stray-16s"))
    meta = src.metadata
    assert meta["image_streams"] == ["depth", "confidence"]
    assert meta["accel_unit_in_file"] == "m/s^2"
    assert meta["world_frame"] == "arkit y-up"
    warnings = " | ".join(meta["warnings"])
    assert "odometry.csv:855: last line cut short" in warnings
    assert "89 depth frames without an odometry time (000853-000941) dropped" in warnings
    k = meta["depth_intrinsics"]
    assert (k["width"], k["height"]) == (256, 192)
    assert k["fx"] == pytest.approx(1352.0168 * 256 / 1920)
    assert meta["intrinsics"]["cx"] == pytest.approx(962.04865)
    times = src.stream_times()
    assert times["depth"].size == 853 and times["IMU raw"].size == 1565
    assert np.ptp(times["depth"]) == pytest.approx(14.2, abs=0.05)
    assert np.ptp(times["IMU raw"]) == pytest.approx(15.67, abs=0.05)
    ref = src.reference()
    assert len(ref) == 853
    assert np.allclose(ref.timestamps, times["depth"])


def test_real_folder_events_are_lazy_and_ordered(shared_data):
    src = StraySource(shared_data("iphone-stray-16s"))
    events = src.events()
    first = [next(events) for _ in range(40)]
    assert all(a.t <= b.t for a, b in zip(first, first[1:], strict=False))
    frames = [e for e in first if isinstance(e, RgbdFrame)]
    assert frames and isinstance(frames[0], MmDepthFrame)
    f = frames[0]
    assert f.colour is None and f.depth.shape == (192, 256) and f.confidence.shape == (192, 256)
    assert f.intrinsics.width == 256
    assert np.array_equal(np.isnan(f.depth), f.depth_mm == 0)
    assert 0.2 < np.nanmedian(f.depth) < 10.0
    assert any(isinstance(e, ImuSample) for e in first)


def _write_tiny_stray(folder: Path, n: int = 12, unit_g: bool = False, video: bool = True) -> None:
    """A Stray folder: 64x48 video, 16x12 depth, IMU at 100 Hz, poses at 10 Hz."""
    (folder / "depth").mkdir(parents=True)
    (folder / "confidence").mkdir()
    (folder / "camera_matrix.csv").write_text("50.0, 0.0, 32.0\n0.0, 50.0, 24.0\n0.0, 0.0, 1.0\n")
    rows = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    for i in range(n):
        rows.append(f"{100 + 0.1 * i:.6f}, {i:06d}, {0.01 * i}, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0")
        depth = np.full((12, 16), 1000 + i, dtype=np.uint16)
        depth[0, 0] = 0
        cv2.imwrite(str(folder / "depth" / f"{i:06d}.png"), depth)
        cv2.imwrite(str(folder / "confidence" / f"{i:06d}.png"), np.full((12, 16), 2, np.uint8))
    (folder / "odometry.csv").write_text("\n".join(rows) + "\n")
    scale = 1.0 if unit_g else 9.80665
    imu = ["timestamp, a_x, a_y, a_z, alpha_x, alpha_y, alpha_z"]
    for j in range(int(n * 10)):
        imu.append(f"{100 + 0.01 * j:.6f}, {-scale:.6f}, 0.0, 0.0, 0.01, 0.02, 0.03")
    (folder / "imu.csv").write_text("\n".join(imu) + "\n")
    if video:
        with av.open(str(folder / "rgb.mp4"), "w") as out:
            stream = out.add_stream("libx264", rate=Fraction(10))
            stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
            for i in range(n):
                img = np.zeros((48, 64, 3), np.uint8)
                img[:, :, 0] = 20 * i
                frame = av.VideoFrame.from_ndarray(img, format="rgb24")
                out.mux(stream.encode(frame))
            out.mux(stream.encode(None))


def test_generated_folder_with_video(tmp_path):
    _write_tiny_stray(tmp_path)
    src = StraySource(tmp_path)
    assert src.metadata["image_streams"] == ["colour", "depth", "confidence"]
    assert src.metadata["warnings"] == []
    frames = [e for e in src.events() if isinstance(e, RgbdFrame)]
    assert len(frames) == 12
    f = frames[5]
    assert f.colour.shape == (48, 64, 3) and f.intrinsics.width == 64
    assert abs(int(f.colour[:, :, 0].mean()) - 100) < 6  # picture 5 paired with frame 5
    assert f.depth_intrinsics.width == 16
    assert f.depth[1, 1] == pytest.approx(1.005) and np.isnan(f.depth[0, 0])
    imu = [e for e in src.events() if isinstance(e, ImuSample)]
    assert imu[0].accel == pytest.approx([9.80665, 0, 0])  # Apple's sign undone


def test_acceleration_in_g_is_detected(tmp_path):
    _write_tiny_stray(tmp_path, unit_g=True, video=False)
    src = StraySource(tmp_path)
    assert src.metadata["accel_unit_in_file"] == "g"
    assert next(src.imu_samples()).accel == pytest.approx([9.80665, 0.0, 0.0])


def test_bad_line_names_file_and_line(tmp_path):
    _write_tiny_stray(tmp_path, video=False)
    lines = (tmp_path / "imu.csv").read_text().splitlines()
    lines[3] = "100.02, nope, 0, 0, 0, 0, 0"
    (tmp_path / "imu.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(SourceError, match=r"imu\.csv:4: not a number"):
        StraySource(tmp_path)
