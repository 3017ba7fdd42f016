"""3D Scanner App "All Data" folders, on the real 45-frame export."""

import numpy as np
import pytest

from iloco.geometry import R_CAM_FROM_ARKITCAM, backproject_depth_map, invert_pose, project
from iloco.sources.scanner3d import Scanner3dSource


def test_counts_intrinsics_and_warnings(shared_data):
    src = Scanner3dSource(shared_data("iphone-3dscanner-head"))
    meta = src.metadata
    assert meta["image_streams"] == ["colour", "depth", "confidence"]
    assert meta["colour_frames"] == 15 and meta["depth_resolution"] == [256, 192]
    assert any("info.json says 436 images" in w for w in meta["warnings"])
    frames = list(src.events())
    assert len(frames) == 45
    colour = [f for f in frames if f.colour is not None]
    assert len(colour) == 15
    assert colour[0].colour.shape == (1440, 1920, 3) and colour[0].intrinsics.width == 1920
    assert colour[0].intrinsics.fx == pytest.approx(1590.2056884765625)
    depth_only = frames[1]
    assert depth_only.colour is None and depth_only.intrinsics.width == 256
    # Each frame keeps its own intrinsics (they change with focus).
    assert len({round(f.depth_intrinsics.fx, 6) for f in frames}) > 1
    ref = src.reference()
    assert len(ref) == 45
    assert ref.duration == pytest.approx(7.7, abs=0.05)
    assert ref.path_length == pytest.approx(5.1, abs=0.1)


def _reprojection_error(frames, poses, a: int, b: int) -> float:
    """Median |depth predicted from frame a - depth measured in frame b| (m)."""
    fa, fb = frames[a], frames[b]
    pa = backproject_depth_map(fa.depth, fa.depth_intrinsics).reshape(-1, 3)
    pa = pa[np.isfinite(pa[:, 2])]
    T_b_from_a = invert_pose(poses[b]) @ poses[a]
    pb = pa @ T_b_from_a[:3, :3].T + T_b_from_a[:3, 3]
    uv = np.rint(project(pb, fb.depth_intrinsics))
    h, w = fb.depth.shape
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w)
    ok &= (uv[:, 1] >= 0) & (uv[:, 1] < h)
    measured = fb.depth[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
    diff = np.abs(measured - pb[ok, 2])
    return float(np.nanmedian(diff))


def test_reference_axes_agree_with_depth(shared_data):
    """With OpenCV camera axes the depth of one frame, moved by the reference, lands on the
    next frame's depth; with ARKit's own camera axes it does not."""
    src = Scanner3dSource(shared_data("iphone-3dscanner-head"))
    frames = list(src.events())[:8]
    poses = src.reference().poses[:8]
    good = np.median([_reprojection_error(frames, poses, i, i + 2) for i in range(6)])
    wrong = poses.copy()
    wrong[:, :3, :3] = wrong[:, :3, :3] @ R_CAM_FROM_ARKITCAM
    bad = np.median([_reprojection_error(frames, wrong, i, i + 2) for i in range(6)])
    print(f"scanner3d reprojection: {good * 100:.1f} cm (ARKit axes: {bad * 100:.1f} cm)")
    assert good < 0.05
    assert bad > 3 * good
