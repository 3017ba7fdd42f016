"""The iLoco server's .npy recordings, on a generated pair of files."""

import numpy as np
import pytest

from iloco.sources.dataset_io import DeviceMotionSample
from iloco.sources.iloco_npy import IlocoNpySource
from iloco.sources.registry import open_source
from iloco.types import RgbdFrame

VIDEO = np.dtype(
    [("timestamp", "f8"), ("fx", "f4"), ("fy", "f4"), ("cx", "f4"), ("cy", "f4"),
     ("bgr", "u1", (180, 320, 3)), ("depth", "f2", (180, 320))]
)  # fmt: skip
IMU = np.dtype([("timestamp", "f8"), ("acc", "f8", (3,)), ("gyro", "f8", (3,))])


def _write(folder):
    video = np.zeros(3, VIDEO)
    video["timestamp"] = [5.0, 5.033, 5.066]
    video["fx"], video["fy"], video["cx"], video["cy"] = 1400.0, 1400.0, 959.5, 539.5
    video["bgr"][..., 0] = 200  # blue
    video["depth"] = 1.5
    video["depth"][:, 0, 0] = 0.0
    imu = np.zeros(5, IMU)
    imu["timestamp"] = 5.0 + 0.01 * np.arange(5)
    imu["acc"] = [0.0, 0.0, 0.1]
    imu["gyro"] = [0.1, 0.2, 0.3]
    np.save(folder / "video_data_7.npy", video)
    np.save(folder / "imu_data_7.npy", imu)


def test_generated_recording(tmp_path):
    _write(tmp_path)
    src = open_source(tmp_path / "video_data_7.npy")
    assert isinstance(src, IlocoNpySource)
    meta = src.metadata
    assert meta["gravity_removed"] and meta["timing"] == "send" and meta["warnings"] == []
    events = list(src.events())
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    imu = [e for e in events if not isinstance(e, RgbdFrame)]
    assert len(frames) == 3 and len(imu) == 5
    f = frames[0]
    assert f.colour[0, 0].tolist() == [0, 0, 200]  # BGR -> RGB
    assert f.intrinsics.width == 320 and f.intrinsics.fx == pytest.approx(1400 / 6)
    assert f.intrinsics.cx == pytest.approx(159.5)
    assert np.isnan(f.depth[0, 0]) and f.depth[1, 1] == pytest.approx(1.5)
    s = imu[0]
    assert isinstance(s, DeviceMotionSample) and s.gravity_removed
    assert s.accel == pytest.approx([0.0, 0.0, -0.980665])
    assert all(a.t <= b.t for a, b in zip(events, events[1:], strict=False))
    assert src.reference() is None
