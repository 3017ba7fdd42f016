"""The paper's visual odometry (its section 3.3), as it describes it: OpenCV ORB on each
colour frame, FLANN with LSH indexing and Lowe's ratio test between consecutive frames, the
matched keypoints lifted to 3D with the depth map, RANSAC + SVD on the 3D-3D matches.

Pure functions over :class:`PaperFrame`s, so that the loop closure (:mod:`.loop_closure`)
verifies its candidates with the same matching and fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from iloco.geometry import backproject, rotation_angle
from iloco.odometry.pose_solvers import ransac_rigid
from iloco.types import RgbdFrame

FloatArray = NDArray[np.float64]

#: FLANN's LSH index as OpenCV's feature-matching tutorial sets it up for ORB.
FLANN_INDEX_LSH = 6
LSH_INDEX = {
    "algorithm": FLANN_INDEX_LSH,
    "table_number": 6,
    "key_size": 12,
    "multi_probe_level": 1,
}


@dataclass(frozen=True, eq=False)
class PaperFrame:
    """One frame's ORB features: ``descriptors`` (n, 32) uint8 and, per feature, its
    camera-frame 3D point (NaN where the depth map has no valid depth)."""

    t: float
    descriptors: NDArray[np.uint8]
    points: FloatArray

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])


@dataclass(frozen=True)
class Motion:
    """``T_a_from_b`` between two frames, from ``inliers`` of ``matches`` 3D-3D matches."""

    T_a_from_b: FloatArray
    matches: int
    inliers: int


def orb_extractor(n_features: int) -> cv2.ORB:
    """OpenCV's ORB with its defaults but the number of features."""
    return cv2.ORB_create(nfeatures=n_features)


def frame_features(
    frame: RgbdFrame, orb: cv2.ORB, min_depth: float = 0.1, max_depth: float = 10.0
) -> PaperFrame:
    """ORB on the grey picture; each keypoint's depth from the depth map's nearest pixel."""
    if frame.colour is None or frame.depth is None:
        raise ValueError("the paper's visual odometry needs colour and depth")
    gray = cv2.cvtColor(frame.colour, cv2.COLOR_RGB2GRAY)
    keypoints, descriptors = orb.detectAndCompute(gray, None)
    if descriptors is None or not keypoints:
        return PaperFrame(frame.t, np.zeros((0, 32), np.uint8), np.zeros((0, 3)))
    uv = np.array([k.pt for k in keypoints], dtype=float)
    return PaperFrame(frame.t, descriptors, keypoint_points(uv, frame, min_depth, max_depth))


def keypoint_points(
    uv: FloatArray, frame: RgbdFrame, min_depth: float = 0.1, max_depth: float = 10.0
) -> FloatArray:
    """Camera-frame points of colour pixels ``uv`` (n, 2); NaN rows where depth is invalid
    (NaN, outside ``[min_depth, max_depth]``) or the pixel falls off the depth map."""
    depth = frame.depth
    h, w = depth.shape
    sx, sy = w / frame.intrinsics.width, h / frame.intrinsics.height
    # Nearest depth pixel of the colour pixel (image corners coincide, as in Intrinsics.scaled).
    du = np.rint((uv[:, 0] + 0.5) * sx - 0.5).astype(int)
    dv = np.rint((uv[:, 1] + 0.5) * sy - 0.5).astype(int)
    inside = (du >= 0) & (du < w) & (dv >= 0) & (dv < h)
    z = np.full(len(uv), np.nan)
    z[inside] = depth[dv[inside], du[inside]]
    z[~((z >= min_depth) & (z <= max_depth))] = np.nan
    return backproject(uv[:, 0], uv[:, 1], z, frame.intrinsics)


def ratio_matches(
    query: NDArray[np.uint8], train: NDArray[np.uint8], ratio: float = 0.75
) -> NDArray[np.int64]:
    """(k, 2) index pairs (query, train) that pass Lowe's ratio test, with FLANN-LSH."""
    if len(query) < 2 or len(train) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    matcher = cv2.FlannBasedMatcher(LSH_INDEX, {"checks": 50})
    pairs = []
    for candidates in matcher.knnMatch(query, train, k=2):
        # LSH may find fewer than two neighbours for a descriptor: it then has no ratio.
        if len(candidates) == 2 and candidates[0].distance < ratio * candidates[1].distance:
            pairs.append((candidates[0].queryIdx, candidates[0].trainIdx))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def estimate_motion(
    a: PaperFrame,
    b: PaperFrame,
    ratio: float = 0.75,
    threshold: float = 0.05,
    min_inliers: int = 10,
    rng: np.random.Generator | None = None,
) -> tuple[Motion | None, int]:
    """``T_a_from_b`` from the matches of ``b``'s features in ``a`` (None when RANSAC finds
    fewer than ``min_inliers``), and how many ratio-test matches there were."""
    pairs = ratio_matches(b.descriptors, a.descriptors, ratio)
    if len(pairs) == 0:
        return None, 0
    src, dst = b.points[pairs[:, 0]], a.points[pairs[:, 1]]
    valid = np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1)
    fit = ransac_rigid(src[valid], dst[valid], threshold=threshold, rng=rng)
    if fit is None or fit.n_inliers < min_inliers:
        return None, len(pairs)
    return Motion(fit.T, int(valid.sum()), fit.n_inliers), len(pairs)


def plausible_step(T: FloatArray, dt: float, max_speed: float, max_rate: float) -> bool:
    """Whether motion ``T`` over ``dt`` seconds is within a hand-held phone's speed and turn
    rate (an interval of under 1/60 s is taken as 1/60 s: stamps jitter)."""
    dt = max(dt, 1.0 / 60.0)
    return bool(
        np.linalg.norm(T[:3, 3]) <= max_speed * dt and rotation_angle(T[:3, :3]) <= max_rate * dt
    )
