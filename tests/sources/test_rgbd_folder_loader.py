"""Plain RGB-D folders: the real 5-frame Kinect folder and a generated one with camera.yaml."""

import cv2
import numpy as np
import pytest

from iloco.sources import SourceError
from iloco.sources.dataset_io import MmDepthFrame
from iloco.sources.rgbd_folder import RgbdFolderSource

KINECT = {"fx": 518.0, "fy": 519.0, "cx": 325.5, "cy": 253.5, "depth_scale": 1000.0}


def test_real_kinect_folder(shared_data):
    src = RgbdFolderSource(shared_data("kinect-rgbd-5"), **KINECT)
    meta = src.metadata
    assert meta["timing"] == "nominal" and meta["nominal_rate_hz"] == 30.0
    assert meta["warnings"] == []
    frames = list(src.events())
    assert len(frames) == 5
    f = frames[0]
    assert isinstance(f, MmDepthFrame) and f.colour.shape == (480, 640, 3)
    assert f.intrinsics.fx == 518.0 and f.depth.shape == (480, 640)
    assert 0.5 < np.nanmedian(f.depth) < 6.0 and np.isfinite(f.depth).mean() > 0.5
    assert [e.t for e in frames] == pytest.approx(np.arange(5) / 30.0)
    ref = src.reference()
    assert len(ref) == 5
    assert ref.positions[0] == pytest.approx([-0.228993, 0.00645704, 0.0287837])


def test_real_folder_needs_intrinsics(shared_data):
    with pytest.raises(SourceError, match="intrinsics fx, fy, cx, cy unknown"):
        RgbdFolderSource(shared_data("kinect-rgbd-5"))


def test_camera_yaml_and_depth_scale(tmp_path):
    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "color" / f"{i:04d}.png"), np.full((8, 10, 3), 7, np.uint8))
        cv2.imwrite(str(tmp_path / "depth" / f"{i:04d}.png"), np.full((8, 10), 5000, np.uint16))
    (tmp_path / "camera.yaml").write_text("fx: 10\nfy: 11\ncx: 4.5\ncy: 3.5\ndepth_scale: 5000\n")
    src = RgbdFolderSource(tmp_path, rate_hz=10)
    frames = list(src.events())
    assert len(frames) == 3 and frames[2].t == pytest.approx(0.2)
    assert frames[0].depth[0, 0] == pytest.approx(1.0) and frames[0].intrinsics.fy == 11
    assert src.metadata["depth_units"] == "1/5000 m" and src.reference() is None
    (tmp_path / "pose.txt").write_text("0 0 0 0 0 0 1\n")
    with pytest.raises(SourceError, match="pose.txt: 1 poses for 3 frames"):
        RgbdFolderSource(tmp_path)
