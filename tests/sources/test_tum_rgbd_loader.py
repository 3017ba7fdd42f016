"""TUM RGB-D folders, on a tiny generated one (no real sequence is in shared data)."""

import cv2
import numpy as np
import pytest

from iloco.sources.registry import open_source
from iloco.sources.tum_rgbd import TumRgbdSource, associate


def _write_tum(folder):
    (folder / "rgb").mkdir()
    (folder / "depth").mkdir()
    rgb, depth, gt = ["# colour images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(5):
        t = 10.0 + 0.1 * i
        cv2.imwrite(
            str(folder / "rgb" / f"{t:.6f}.png"), np.full((6, 8, 3), (10, 20, 30 + i), np.uint8)
        )
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        if i != 2:  # colour image 2 gets no depth within 0.02 s
            td = t + 0.01
            cv2.imwrite(
                str(folder / "depth" / f"{td:.6f}.png"), np.full((6, 8), 5000 * (i + 1), np.uint16)
            )
            depth.append(f"{td:.6f} depth/{td:.6f}.png")
        gt.append(f"{t:.4f} {0.1 * i} 0 0 0 0 0 1")
    (folder / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    (folder / "accelerometer.txt").write_text("# acc\n10.0 0.1 -9.8 0.2\n10.1 0.1 -9.8 0.2\n")


def test_generated_folder(tmp_path):
    _write_tum(tmp_path)
    src = open_source(tmp_path, intrinsics=(5.0, 5.0, 3.5, 2.5))
    assert isinstance(src, TumRgbdSource)
    frames = list(src.events())
    assert len(frames) == 4
    assert [f.t for f in frames] == pytest.approx([10.0, 10.1, 10.3, 10.4])
    assert frames[0].colour[0, 0].tolist() == [30, 20, 10]  # BGR file -> RGB
    assert frames[2].depth[0, 0] == pytest.approx(4.0)  # 20000 / 5000
    assert frames[0].intrinsics.width == 8 and frames[0].intrinsics.fx == 5.0
    warnings = " | ".join(src.metadata["warnings"])
    assert "1 colour images without depth" in warnings and "no gyro" in warnings
    ref = src.reference()
    assert len(ref) == 5 and ref.positions[4, 0] == pytest.approx(0.4)


def test_association_is_one_to_one_and_closest_first():
    a = np.array([0.0, 0.01, 1.0])
    b = np.array([0.012, 0.5, 1.03])
    assert associate(a, b, 0.02) == [(1, 0)]
