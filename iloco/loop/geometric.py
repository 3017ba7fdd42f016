"""Place recognition from LiDAR depth alone: bird's-eye density images of local submaps.

Why: phones walk through dark rooms and many recordings have no colour, so loops must also
be found from the depth. The method follows MapClosures (Gupta et al., "Effectively
Detecting Loop Closures using Point Cloud Density Maps", ICRA 2024): the depth of the last
few metres of travel becomes a submap, the submap seen from above becomes an image of how
many occupied voxels each floor cell holds (walls and furniture bright; floor, ceiling and
table tops dropped, since the edge of the floor seen is where the view ended, not a place),
ORB describes that image, and a 2D rigid RANSAC (x, y, yaw) on the features matched
between two submaps gives a candidate and its relative pose, refined by ICP of the two
submaps' wall cells. Per submap only the features, the wall cells (int16) and the anchor's
pose are kept, never the points.

Unlike MapClosures, descriptors are upright by default: every submap's image is drawn in
the world's heading, and ORB's own orientation is not used (on a voxel-sparse picture it is
noisy, and a box room's corners are each other's 90- and 180-degree turns). Queries are
also described turned by +-10 degrees, for the odometry's heading drift between visits.

The up direction: a gravity-aligned world (raw IMU) passes it in; the iLoco app's stream
has no gravity (its world is the first camera's frame), so :func:`estimate_up` finds it
from the first few metres (the cameras' sweep, snapped to the floor and ceiling).

What a candidate's pose is worth: x, y and yaw come from the density images, the height
from the two submaps' floors (else ceilings, else the odometry), roll and pitch from the
odometry (its tilt about up). The caller verifies it further (depth ICP, a chi-square gate
against its pose graph): identical rooms match each other with as many inliers as a true
loop has.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import backproject_depth_map, invert_pose, wrap_angle
from iloco.odometry.features import _popcount64
from iloco.odometry.normals import depth_weights, jit_cached, vertex_normal_map
from iloco.types import Intrinsics

__all__ = [
    "DensityPlaceConfig",
    "DepthPlaceRecognizer",
    "PlaceCandidate",
    "UpEstimate",
    "density_image",
    "depth_normals",
    "estimate_up",
    "fit_rigid_2d",
    "gravity_frame",
    "height_offset",
    "horizontal_mask",
    "plane_heights",
    "ransac_rigid_2d",
    "refine_rigid_2d",
    "voxel_downsample",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class DensityPlaceConfig:
    """Settings of :class:`DepthPlaceRecognizer` (lengths in metres).

    The defaults were chosen on the simulated sessions (room loop seeds 0-2, corridor,
    two rooms; every 6th frame a keyframe; odometry drifting 2 deg and 5 cm a lap): wrong
    candidates (off by > 30 cm or 10 deg) had at most 9 inliers, true ones a median of 14;
    twins of identical rooms had up to 19, which only the caller's gate can reject.
    """

    #: Voxel of the submaps, and pixel of their density images.
    voxel: float = 0.05
    pixel: float = 0.05
    #: Depth pixels used (every ``stride``-th row and column) and the range trusted.
    stride: int = 2
    min_depth: float = 0.2
    max_depth: float = 5.0
    #: LiDAR confidence below this is dropped (where the source has a confidence).
    min_confidence: int = 1
    #: A submap every ``submap_spacing`` of travel, or every ``submap_every`` keyframes
    #: (turning on the spot also shows new walls), over the last ``submap_length`` of travel
    #: (at most ``submap_max_keyframes`` keyframes).
    submap_spacing: float = 0.75
    submap_every: int = 15
    submap_length: float = 3.5
    submap_max_keyframes: int = 40
    #: Horizontal surfaces (floor, ceiling, table tops) are dropped: the edge of the floor
    #: seen is where the view ended, not a place. A height slice is one when it holds more
    #: than this many times the median slice.
    plane_factor: float = 3.0
    #: ORB on the raw image, one scale (the image is metric): a low FAST threshold, since
    #: the corners of a few walls are all a room has (blurring, capping the counts, more
    #: levels or a higher threshold each found fewer loops); a 47 px patch is 2.35 m.
    orb_features: int = 300
    orb_fast_threshold: int = 2
    orb_patch: int = 47
    #: Upright descriptors: submaps are drawn in the world's heading instead of their
    #: camera's, and ORB's orientation is not used. Far more loops found (no 90/180-degree
    #: twins of a box room's corners either), while the odometry's heading drift between
    #: the two visits stays within ~15 degrees: queries are also described turned by
    #: ``upright_steps_deg``. False: MapClosures' rotation-invariant ORB (any drift).
    upright: bool = True
    upright_steps_deg: tuple[float, ...] = (-10.0, 10.0)
    #: Largest turn of a match from the odometry's relative heading (deg): 180 for any,
    #: as a rotation-invariant (``upright=False``) search of a drifted map needs.
    max_yaw_deg: float = 30.0
    #: Matching: Lowe's ratio and the largest Hamming distance of a putative match.
    ratio: float = 0.85
    max_hamming: int = 70
    #: 2D RANSAC: inlier distance, hypotheses, and the inliers a candidate needs (see above).
    ransac_tol: float = 0.1
    ransac_iters: int = 200
    min_inliers: int = 10
    #: Submaps never matched to the query: the last ``min_travel_gap`` metres of travel.
    min_travel_gap: float = 4.0
    #: Refine the features' pose by ICP of the submaps' wall cells (with at least
    #: ``cell_min_points`` voxels); the candidate's score is then the cells' overlap.
    refine: bool = True
    cell_min_points: int = 2
    #: Candidates returned per query, at most.
    max_candidates: int = 3
    #: Without a given up: travel and keyframes gathered before estimating it (at most
    #: ``up_max_keyframes``: someone turning on the spot), and the cone of the snap.
    up_travel: float = 3.0
    up_min_keyframes: int = 15
    up_max_keyframes: int = 150
    up_snap_deg: float = 15.0
    seed: int = 0


@dataclass(frozen=True, eq=False)
class PlaceCandidate:
    """A loop candidate: keyframe ``query_index`` is at the place of keyframe
    ``match_index``; ``T_match_from_query`` (4x4, camera frames) is the guess of their
    relative pose. ``inliers`` of ``putative`` feature matches agree with it; ``score``
    (0..1) is the share of the query's wall cells that lie on the match's once aligned
    (without the refinement: the inlier share of the smaller submap's features)."""

    query_index: int
    match_index: int
    inliers: int
    T_match_from_query: FloatArray
    score: float
    putative: int = 0


@dataclass(frozen=True)
class UpEstimate:
    """The world's up, and how it was found: ``snapped`` to the floor and ceiling (their
    normals, ``support`` of them), the angle (deg) that moved it from the cameras' own
    estimate, and what chose its sign ("planes": more floor than ceiling seen, "gaze": the
    cameras look down on average)."""

    up: FloatArray
    snapped: bool
    support: int
    moved_deg: float
    sign_from: str


@dataclass(frozen=True, eq=False)
class _Submap:
    index: int  # the anchor keyframe
    travel: float  # path length at the anchor
    T_grav_from_cam: FloatArray  # anchor camera in its up-aligned frame
    heading: float  # of the up-aligned frame's x in the world, about up
    height: float  # of the anchor along up, in the world
    xy: NDArray[np.float32]  # (K, 2) feature positions in the up-aligned frame
    descriptors: NDArray[np.uint8]  # (K, 32)
    planes: tuple[float, float]  # floor and ceiling heights in the frame (NaN: not seen)
    cells: NDArray[np.int16]  # (C, 2) floor cells holding walls, in pixels of the frame


@dataclass(eq=False)
class _Keyframe:
    index: int
    travel: float
    T_world_from_cam: FloatArray
    points: NDArray[np.float32]  # (M, 3) world, voxelised
    normals: NDArray[np.float32] | None = None  # (L, 3) world, while up is unknown


#: Heights kept in a submap, relative to its anchor camera (a room's, not a stairwell's).
_Z_LO, _Z_HI = -3.0, 3.0
#: How far the floors' (or ceilings') alignment may move the odometry's height offset.
_MAX_DZ = 0.2


# --- pure functions -------------------------------------------------------------------


def voxel_downsample(
    points: ArrayLike, voxel: float, T: ArrayLike | None = None
) -> NDArray[np.float32]:
    """One point per occupied voxel (the mean of its points), of the points moved by ``T``
    (4x4) first when given: density then counts surfaces, not how long the camera dwelt on
    them."""
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return np.zeros((0, 3), np.float32)
    M = np.eye(4) if T is None else np.asarray(T, dtype=np.float64)
    sums = np.empty((len(p), 3), np.float64)
    counts = np.empty(len(p), np.int64)
    m = _voxel_sums(p, np.ascontiguousarray(M[:3]), 1.0 / voxel, sums, counts)
    return (sums[:m] / counts[:m, None]).astype(np.float32)


@jit_cached
def _voxel_sums(p, M, inv_voxel, sums, counts):
    """Per-voxel sums and counts of the points (N, 3) moved by M (3x4), into rows 0..m-1
    (returns m): one pass through an open-addressing hash of the voxels' integer
    coordinates, its table kept small (cache-resident) and doubled as it fills."""
    n = p.shape[0]
    size = 1 << 12
    row_of = np.full(size, -1, np.int64)
    kx = np.empty(n, np.int64)
    ky = np.empty(n, np.int64)
    kz = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        x0, y0, z0 = p[i, 0], p[i, 1], p[i, 2]
        px = M[0, 0] * x0 + M[0, 1] * y0 + M[0, 2] * z0 + M[0, 3]
        py = M[1, 0] * x0 + M[1, 1] * y0 + M[1, 2] * z0 + M[1, 3]
        pz = M[2, 0] * x0 + M[2, 1] * y0 + M[2, 2] * z0 + M[2, 3]
        x = np.int64(np.floor(px * inv_voxel))
        y = np.int64(np.floor(py * inv_voxel))
        z = np.int64(np.floor(pz * inv_voxel))
        h = _voxel_hash(x, y, z, size)
        while True:
            r = row_of[h]
            if r < 0:
                row_of[h] = m
                kx[m], ky[m], kz[m] = x, y, z
                sums[m, 0], sums[m, 1], sums[m, 2] = px, py, pz
                counts[m] = 1
                m += 1
                break
            if kx[r] == x and ky[r] == y and kz[r] == z:
                sums[r, 0] += px
                sums[r, 1] += py
                sums[r, 2] += pz
                counts[r] += 1
                break
            h = (h + 1) & (size - 1)
        if 2 * m > size:  # half full: double the table and re-insert the voxels
            size *= 2
            row_of = np.full(size, -1, np.int64)
            for r in range(m):
                h = _voxel_hash(kx[r], ky[r], kz[r], size)
                while row_of[h] >= 0:
                    h = (h + 1) & (size - 1)
                row_of[h] = r
    return m


@jit_cached
def _voxel_hash(x, y, z, size):
    return ((x * 73856093) ^ (y * 19349663) ^ (z * 83492791)) & (size - 1)


def gravity_frame(
    T_world_from_cam: ArrayLike, up: ArrayLike, heading: ArrayLike | None = None
) -> FloatArray:
    """T_world_from_grav: at the camera, z along ``up``, x along ``heading`` (a world
    direction; default the camera's optical axis, else its picture's axes) flattened onto
    the horizontal plane."""
    T = np.asarray(T_world_from_cam, dtype=float)
    u = np.asarray(up, dtype=float)
    u = u / np.linalg.norm(u)
    options = [np.asarray(heading, dtype=float)] if heading is not None else []
    for d in options + [T[:3, 2], T[:3, 0], T[:3, 1]]:
        h = d - (d @ u) * u
        n = np.linalg.norm(h)
        if n > 0.1:
            break
    x = h / n
    out = np.eye(4)
    out[:3, 0] = x
    out[:3, 1] = np.cross(u, x)
    out[:3, 2] = u
    out[:3, 3] = T[:3, 3]
    return out


def horizontal_mask(z: ArrayLike, bin_size: float, factor: float) -> NDArray[np.bool_]:
    """Points in height slices crowded like a horizontal surface (more than ``factor``
    times the median occupied slice), and their neighbour slices."""
    z = np.asarray(z, dtype=float)
    if len(z) == 0:
        return np.zeros(0, bool)
    k = np.floor(z / bin_size).astype(np.int64)
    k -= k.min()
    counts = np.bincount(k)
    occupied = counts[counts > 0]
    crowded = counts > factor * np.median(occupied)
    crowded = crowded | np.r_[crowded[1:], False] | np.r_[False, crowded[:-1]]
    return crowded[k]


def density_image(
    xy: ArrayLike, pixel: float, origin: ArrayLike, size: tuple[int, int]
) -> NDArray[np.uint8]:
    """Points per floor cell scaled so that the fullest is 255 (MapClosures' count / max:
    with one point per voxel, a cell's count is how tall the structure on it was seen):
    rows are y, columns x, from ``origin`` (the corner of pixel (0, 0)) in steps of
    ``pixel``; ``size`` is (w, h)."""
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    w, h = size
    col = np.floor((p[:, 0] - origin[0]) / pixel).astype(np.int64)
    row = np.floor((p[:, 1] - origin[1]) / pixel).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    counts = np.bincount(row[inside] * w + col[inside], minlength=w * h).reshape(h, w)
    peak = counts.max() if counts.size else 0
    if peak == 0:
        return np.zeros((h, w), np.uint8)
    return np.round(counts * (255.0 / peak)).astype(np.uint8)


def fit_rigid_2d(src: ArrayLike, dst: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Least-squares rotation R (2x2) and translation t with dst ~ R src + t."""
    a = np.asarray(src, dtype=float)
    b = np.asarray(dst, dtype=float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    a0, b0 = a - ca, b - cb
    # The angle maximising sum b0 . R a0, in closed form.
    s = np.sum(a0[:, 0] * b0[:, 1] - a0[:, 1] * b0[:, 0])
    c = np.sum(a0[:, 0] * b0[:, 0] + a0[:, 1] * b0[:, 1])
    th = np.arctan2(s, c)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return R, cb - R @ ca


def ransac_rigid_2d(
    src: ArrayLike,
    dst: ArrayLike,
    tol: float,
    iters: int = 200,
    rng: np.random.Generator | None = None,
    yaw_prior: float = 0.0,
    max_yaw: float = np.pi,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """The rigid 2D motion (R, t) with dst ~ R src + t that most matches agree with
    (within ``tol``), refit on its inliers; and the inlier mask.

    Hypotheses come from pairs of matches whose lengths agree (a rigid motion keeps them),
    all scored at once; only those turning within ``max_yaw`` of ``yaw_prior`` (rad) count.
    """
    a = np.asarray(src, dtype=float).reshape(-1, 2)
    b = np.asarray(dst, dtype=float).reshape(-1, 2)
    n = len(a)
    if n < 2:
        return np.eye(2), np.zeros(2), np.zeros(n, bool)
    rng = rng or np.random.default_rng(0)
    i = rng.integers(0, n, iters)
    j = rng.integers(0, n, iters)
    da, db = a[j] - a[i], b[j] - b[i]
    la, lb = np.linalg.norm(da, axis=1), np.linalg.norm(db, axis=1)
    ok = (i != j) & (la > 4 * tol) & (np.abs(la - lb) < 2 * tol)
    if not ok.any():
        return np.eye(2), np.zeros(2), np.zeros(n, bool)
    i, j, da, db = i[ok], j[ok], da[ok], db[ok]
    th = np.arctan2(da[:, 0] * db[:, 1] - da[:, 1] * db[:, 0], (da * db).sum(axis=1))
    if max_yaw < np.pi:
        near = np.abs(wrap_angle(th - yaw_prior)) <= max_yaw
        if not near.any():
            return np.eye(2), np.zeros(2), np.zeros(n, bool)
        i, j, th = i[near], j[near], th[near]
    c, s = np.cos(th), np.sin(th)
    mid_a, mid_b = 0.5 * (a[i] + a[j]), 0.5 * (b[i] + b[j])
    tx = mid_b[:, 0] - (c * mid_a[:, 0] - s * mid_a[:, 1])
    ty = mid_b[:, 1] - (s * mid_a[:, 0] + c * mid_a[:, 1])
    # (H, N) residuals of every hypothesis on every match.
    px = c[:, None] * a[None, :, 0] - s[:, None] * a[None, :, 1] + tx[:, None]
    py = s[:, None] * a[None, :, 0] + c[:, None] * a[None, :, 1] + ty[:, None]
    inl = (px - b[None, :, 0]) ** 2 + (py - b[None, :, 1]) ** 2 < tol * tol
    best = int(np.argmax(inl.sum(axis=1)))
    mask = inl[best]
    R = np.array([[c[best], -s[best]], [s[best], c[best]]])
    t = np.array([tx[best], ty[best]])
    for _ in range(2):  # refit on the inliers, then take those of the refit
        if mask.sum() < 2:
            break
        R_new, t_new = fit_rigid_2d(a[mask], b[mask])
        th_new = np.arctan2(R_new[1, 0], R_new[0, 0])
        if abs(wrap_angle(th_new - yaw_prior)) > max_yaw:
            break
        R, t = R_new, t_new
        mask = np.sum((a @ R.T + t - b) ** 2, axis=1) < tol * tol
    return R, t, mask


def refine_rigid_2d(
    src: ArrayLike,
    dst: ArrayLike,
    R: ArrayLike,
    t: ArrayLike,
    max_dist: float,
    iters: int = 10,
) -> tuple[FloatArray, FloatArray, float]:
    """(R, t) refined by point-to-line ICP of the cells ``src`` onto ``dst`` (pairs within
    ``max_dist``, then half that; each ``dst`` cell's line from its 7 nearest), and the
    share of ``src`` then within half ``max_dist`` of ``dst``.

    Why: the features' corners sit a pixel or two off, while a few metres of wall pin the
    yaw to a tenth of a degree; point-to-line, since point-to-point slides along walls only
    slowly. Along a single straight wall nothing moves (its direction is damped).
    """
    from scipy.spatial import cKDTree

    a = np.asarray(src, dtype=float).reshape(-1, 2)
    b = np.asarray(dst, dtype=float).reshape(-1, 2)
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    if len(a) < 3 or len(b) < 3:
        return R, t, 0.0
    tree = cKDTree(b)
    _, nb = tree.query(b, k=min(7, len(b)))
    q = b[nb] - b[nb].mean(axis=1, keepdims=True)
    sxx, syy = (q[..., 0] ** 2).sum(axis=1), (q[..., 1] ** 2).sum(axis=1)
    sxy = (q[..., 0] * q[..., 1]).sum(axis=1)
    along = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    normal = np.c_[-np.sin(along), np.cos(along)]
    for k in range(iters):
        gate = max_dist if k < iters // 2 else 0.5 * max_dist
        p = a @ R.T + t
        d, j = tree.query(p, distance_upper_bound=gate)
        near = np.isfinite(d)
        if near.sum() < 3:
            break
        p, n = p[near], normal[j[near]]
        r = ((p - b[j[near]]) * n).sum(axis=1)
        # A turn dth about the origin and a shift (dx, dy), applied after (R, t).
        J = np.c_[n[:, 1] * p[:, 0] - n[:, 0] * p[:, 1], n]
        H = J.T @ J
        delta = np.linalg.solve(H + 1e-6 * np.trace(H) * np.eye(3), -J.T @ r)
        dR = np.array([[np.cos(delta[0]), -np.sin(delta[0])], [np.sin(delta[0]), np.cos(delta[0])]])
        R, t = dR @ R, dR @ t + delta[1:]
        if np.abs(delta).max() < 1e-5:
            break
    d, _ = tree.query(a @ R.T + t, distance_upper_bound=0.5 * max_dist)
    return R, t, float(np.isfinite(d).mean())


def plane_heights(z: ArrayLike, bin_size: float, factor: float) -> tuple[float, float]:
    """Heights of the floor (the lowest crowded slice below 0, the camera) and of the
    ceiling (the highest above it), each the mean of its points; NaN where none is seen."""
    z = np.asarray(z, dtype=float)
    if len(z) == 0:
        return float("nan"), float("nan")
    k = np.floor(z / bin_size).astype(np.int64)
    k0 = k.min()
    counts = np.bincount(k - k0)
    crowded = np.flatnonzero(counts > factor * np.median(counts[counts > 0])) + k0
    centres = (crowded + 0.5) * bin_size
    out = []
    for side in (crowded[centres < 0], crowded[centres > 0][::-1]):
        if len(side) == 0:
            out.append(float("nan"))
            continue
        near = np.abs(k - side[0]) <= 1
        out.append(float(z[near].mean()))
    return out[0], out[1]


def height_offset(
    planes_query: tuple[float, float],
    planes_match: tuple[float, float],
    prior: float,
    window: float,
) -> float:
    """dz with z_match = z_query + dz for two submaps' (floor, ceiling) heights: from the
    floor both see, else the ceiling, within ``window`` of the odometry's ``prior``; else
    the prior (a table top taken for the floor is off by its height)."""
    for a, b in zip(planes_query, planes_match, strict=True):
        if np.isfinite(a) and np.isfinite(b) and abs((b - a) - prior) <= window:
            return float(b - a)
    return float(prior)


def depth_normals(
    depth: ArrayLike,
    K: Intrinsics,
    confidence: NDArray[np.uint8] | None = None,
    step: int = 4,
    max_depth: float = 5.0,
) -> NDArray[np.float32]:
    """Unit surface normals (M, 3) in the camera frame, each facing the camera, of every
    ``step``-th depth pixel that has a clean one (for :func:`estimate_up`)."""
    d = np.asarray(depth, dtype=np.float32)
    wt = depth_weights(d, confidence, max_depth=max_depth)
    level = vertex_normal_map(d, wt, K, normal_radius=2)
    N = level.N[::step, ::step].reshape(-1, 3)
    W = level.W[::step, ::step].reshape(-1)
    return np.ascontiguousarray(N[W > 0], dtype=np.float32)


def estimate_up(
    R_world_from_cams: ArrayLike,
    normals: ArrayLike | None = None,
    points: ArrayLike | None = None,
    snap_deg: float = 15.0,
    min_support: int = 50,
) -> UpEstimate:
    """The world's up from camera orientations (N, 3, 3) and, optionally, world-frame
    surface normals (M, 3) facing the cameras that saw them and world points (K, 3).

    Cameras: people look at walls and hold the phone level, so the optical axis and the
    picture's horizontal axis (of x and y, the one that strays less from a plane) sweep a
    plane; its normal is the up line (5-7 degrees off on the simulated walks: the gaze
    dips). Normals: those within ``snap_deg`` of that line (floor and ceiling) are
    averaged, twice, with the cone narrowing, when at least ``min_support`` of them are
    there (1.5-2 degrees off: grazing views bias the normals). Points: the floor's and the
    ceiling's (the crowded height slices along that up) are fitted by planes, twice (a
    fraction of a degree). Sign: more floor-facing than ceiling-facing normals (by 1.5x),
    else the cameras looking down on average.
    """
    R = np.asarray(R_world_from_cams, dtype=float).reshape(-1, 3, 3)
    gaze, ax_x, ax_y = R[:, :, 2], R[:, :, 0], R[:, :, 1]
    # The picture's vertical axis keeps to one line: its scatter has one big eigenvalue.
    top_x = np.linalg.eigvalsh(ax_x.T @ ax_x)[-1]
    top_y = np.linalg.eigvalsh(ax_y.T @ ax_y)[-1]
    level_axis = ax_y if top_x >= top_y else ax_x
    scatter = gaze.T @ gaze + level_axis.T @ level_axis
    u = np.linalg.eigh(scatter)[1][:, 0]
    u_cams = u.copy()
    snapped, support, sign_from = False, 0, "gaze"
    n = None
    if normals is not None:
        n = np.asarray(normals, dtype=float).reshape(-1, 3)
        n = n[np.isfinite(n).all(axis=1)]
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        for cone in (snap_deg, snap_deg / 3.0):
            c = n @ u
            sel = np.abs(c) >= np.cos(np.radians(cone))
            if sel.sum() < min_support:
                break
            mean = (n[sel] * np.sign(c[sel])[:, None]).sum(axis=0)
            u = mean / np.linalg.norm(mean)
            snapped, support = True, int(sel.sum())
        if snapped:
            c = n @ u
            tight = np.cos(np.radians(snap_deg / 3.0))
            facing_up, facing_down = int((c >= tight).sum()), int((c <= -tight).sum())
            if max(facing_up, facing_down) >= 1.5 * max(min(facing_up, facing_down), 1):
                sign_from = "planes"
                if facing_down > facing_up:
                    u = -u
    if snapped and points is not None:
        u = _fit_planes_up(np.asarray(points, dtype=float).reshape(-1, 3), u, min_support)
    if sign_from == "gaze" and np.mean(gaze @ u) > 0:
        u = -u
    change = float(np.degrees(np.arccos(np.clip(abs(u @ u_cams), -1.0, 1.0))))
    return UpEstimate(u, snapped, support, change, sign_from)


def _fit_planes_up(points: FloatArray, u: FloatArray, min_support: int) -> FloatArray:
    """``u`` refined as the mean normal of plane fits to the floor's and the ceiling's
    points (within 10 cm, then 3 cm, of the crowded height slices along ``u``)."""
    p = points[np.isfinite(points).all(axis=1)]
    if len(p) < min_support:
        return u
    for slab in (0.1, 0.03):
        h = p @ u
        mid = float(np.median(h))  # between floor and ceiling: the walls' middle
        total = np.zeros(3)
        for level in plane_heights(h - mid, 0.05, 3.0):
            sel = np.abs(h - mid - level) <= slab
            if not np.isfinite(level) or sel.sum() < min_support:
                continue
            q = p[sel] - p[sel].mean(axis=0)
            normal = np.linalg.eigh(q.T @ q)[1][:, 0]
            total += normal * np.sign(normal @ u) * sel.sum()
        if not total.any():
            break
        u = total / np.linalg.norm(total)
    return u


@jit_cached
def _best_two(q64, db64, starts, chosen, out_j, out_d1, out_d2):
    """Nearest and second-nearest (Hamming) of each query descriptor within each chosen
    submap's slice ``starts[s]:starts[s + 1]`` of the database."""
    nq, words = q64.shape
    for k in range(chosen.shape[0]):
        s = chosen[k]
        lo, hi = starts[s], starts[s + 1]
        for i in range(nq):
            d1 = 1 << 20
            d2 = 1 << 20
            j1 = -1
            for j in range(lo, hi):
                d = 0
                for w in range(words):
                    d += _popcount64(q64[i, w] ^ db64[j, w])
                if d < d1:
                    d2 = d1
                    d1 = d
                    j1 = j
                elif d < d2:
                    d2 = d
            out_j[k, i] = j1
            out_d1[k, i] = d1
            out_d2[k, i] = d2


# --- the recognizer -------------------------------------------------------------------


@dataclass(eq=False)
class _Database:
    """Every submap's descriptors in one growing array (one kernel call per query)."""

    desc: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((1024, 32), np.uint8))
    xy: NDArray[np.float32] = field(default_factory=lambda: np.zeros((1024, 2), np.float32))
    starts: list[int] = field(default_factory=lambda: [0])

    def add(self, descriptors: NDArray[np.uint8], xy: NDArray[np.float32]) -> None:
        end, n = self.starts[-1], len(descriptors)
        if end + n > len(self.desc):
            grow = max(2 * len(self.desc), end + n)
            self.desc = np.concatenate([self.desc, np.zeros((grow - len(self.desc), 32), np.uint8)])
            self.xy = np.concatenate([self.xy, np.zeros((grow - len(self.xy), 2), np.float32)])
        self.desc[end : end + n] = descriptors
        self.xy[end : end + n] = xy
        self.starts.append(end + n)


class DepthPlaceRecognizer:
    """Loop candidates from depth keyframes: a submap of the last metres of travel every
    ~0.75 m, matched against every earlier one outside the recent travel.

    ``up``: the world's up when it is gravity-aligned (e.g. (0, 0, 1)); None (the app's
    stream): estimated from the first :attr:`DensityPlaceConfig.up_travel` metres of
    keyframes, then frozen (``info["up"]`` says which and how). Poses are the odometry's,
    whose world must not turn under the recognizer: submaps keep only features in their
    own up-aligned frames, so later corrections of positions and headings do not matter,
    but the up is fixed once.
    """

    def __init__(self, config: DensityPlaceConfig | None = None, up: ArrayLike | None = None):
        self.config = config or DensityPlaceConfig()
        self._up: FloatArray | None = None
        self._up_info: dict = {"source": "pending"}
        if up is not None:
            u = np.asarray(up, dtype=float).reshape(3)
            self._up = u / np.linalg.norm(u)
            self._up_info = {"source": "given"}
        self._rng = np.random.default_rng(self.config.seed)
        self._orb = cv2.ORB_create(
            nfeatures=self.config.orb_features,
            nlevels=1,
            edgeThreshold=self.config.orb_patch,
            patchSize=self.config.orb_patch,
            fastThreshold=self.config.orb_fast_threshold,
        )
        self._recent: list[_Keyframe] = []
        self._pending: list[_Keyframe] = []  # keyframes waiting for the up estimate
        self._submaps: list[_Submap] = []
        self._db = _Database()
        self._travel = 0.0
        self._last_position: FloatArray | None = None
        self._last_submap_travel = -np.inf
        self._since_submap = 0
        self.stats = {"keyframes": 0, "submaps": 0, "queries": 0}

    # --- public -----------------------------------------------------------------------
    @property
    def up(self) -> FloatArray | None:
        """The up in use; None until estimated."""
        return None if self._up is None else self._up.copy()

    @property
    def info(self) -> dict:
        """What the recognizer did: counts and the up (given or estimated, and how)."""
        up = None if self._up is None else [round(float(v), 4) for v in self._up]
        return {**self.stats, "up": up, "up_source": dict(self._up_info)}

    @property
    def submap_anchors(self) -> list[int]:
        """The keyframe index each submap is anchored to (its ``match_index``), in order."""
        return [m.index for m in self._submaps]

    def __len__(self) -> int:
        return len(self._submaps)

    def add_keyframe(
        self,
        index: int,
        T_world_from_cam: ArrayLike,
        depth: NDArray[np.floating],
        K: Intrinsics,
        confidence: NDArray[np.uint8] | None = None,
        eligible: Callable[[int], bool] | None = None,
    ) -> list[PlaceCandidate]:
        """Take one keyframe (odometry pose, depth in metres with NaN for none, the depth's
        intrinsics); when it closes a submap, the loop candidates of that submap, best first.

        ``eligible(match_index)`` says which earlier submaps (by their anchor keyframe) may
        be matched, on top of the last ``min_travel_gap`` metres never being.
        """
        c = self.config
        T = np.asarray(T_world_from_cam, dtype=float)
        p = T[:3, 3]
        if self._last_position is not None:
            self._travel += float(np.linalg.norm(p - self._last_position))
        self._last_position = p.copy()
        self.stats["keyframes"] += 1
        points = voxel_downsample(self._points(depth, K, confidence), c.voxel, T)
        kf = _Keyframe(int(index), self._travel, T.copy(), points)
        if self._up is None:
            n = depth_normals(depth, K, confidence, max_depth=c.max_depth)
            kf.normals = (n @ T[:3, :3].T).astype(np.float32)
            self._pending.append(kf)
            if not self._ready_for_up():
                return []
            self._freeze_up()
            out: list[PlaceCandidate] = []
            for waiting in self._pending:
                waiting.normals = None
                out.extend(self._take(waiting, eligible))
            self._pending = []
            return out
        return self._take(kf, eligible)

    # --- steps --------------------------------------------------------------------------
    def _points(
        self, depth: NDArray[np.floating], K: Intrinsics, confidence: NDArray[np.uint8] | None
    ) -> NDArray[np.float32]:
        c = self.config
        s = max(1, int(c.stride))
        P = backproject_depth_map(depth, K)[::s, ::s]
        z = P[..., 2]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(z) & (z >= c.min_depth) & (z <= c.max_depth)
        if confidence is not None:
            ok &= np.asarray(confidence)[::s, ::s] >= c.min_confidence
        return P[ok].astype(np.float32)

    def _ready_for_up(self) -> bool:
        c = self.config
        kfs = self._pending
        if len(kfs) >= c.up_max_keyframes:
            return True
        return len(kfs) >= c.up_min_keyframes and kfs[-1].travel - kfs[0].travel >= c.up_travel

    def _freeze_up(self) -> None:
        R = np.stack([k.T_world_from_cam[:3, :3] for k in self._pending])
        normals = np.concatenate([k.normals for k in self._pending if k.normals is not None])
        points = voxel_downsample(np.concatenate([k.points for k in self._pending]), 0.05)
        est = estimate_up(R, normals, points, snap_deg=self.config.up_snap_deg)
        self._up = est.up
        self._up_info = {
            "source": "estimated",
            "keyframes": len(self._pending),
            "snapped": est.snapped,
            "support": est.support,
            "moved_deg": round(est.moved_deg, 2),
            "sign_from": est.sign_from,
        }

    def _take(self, kf: _Keyframe, eligible: Callable[[int], bool] | None) -> list[PlaceCandidate]:
        c = self.config
        self._recent.append(kf)
        while len(self._recent) > 1 and (
            kf.travel - self._recent[1].travel >= c.submap_length
            or len(self._recent) > c.submap_max_keyframes
        ):
            self._recent.pop(0)
        self._since_submap += 1
        if kf.travel - self._last_submap_travel < c.submap_spacing and (
            self._since_submap < c.submap_every
        ):
            return []
        self._last_submap_travel = kf.travel
        self._since_submap = 0
        made = self._make_submap(kf)
        if made is None:
            return []
        sub, steered = made
        out = self._query(sub, steered, eligible)
        self._submaps.append(sub)
        self._db.add(sub.descriptors, sub.xy)
        self.stats["submaps"] = len(self._submaps)
        return out

    def _make_submap(self, anchor: _Keyframe) -> tuple[_Submap, list[NDArray[np.uint8]]] | None:
        c = self.config
        assert self._up is not None
        ref = self._reference_heading()
        T_wg = gravity_frame(anchor.T_world_from_cam, self._up, ref if c.upright else None)
        x = T_wg[:3, 0]
        heading = float(np.arctan2(np.cross(ref, x) @ self._up, ref @ x))
        pts = np.concatenate([k.points for k in self._recent])
        pts = voxel_downsample(pts, c.voxel, invert_pose(T_wg))
        pts = pts[(pts[:, 2] > _Z_LO) & (pts[:, 2] < _Z_HI)]
        if len(pts) < 50:
            return None
        planes = plane_heights(pts[:, 2], c.voxel, c.plane_factor)
        walls = pts[~horizontal_mask(pts[:, 2], c.voxel, c.plane_factor)]
        steps = tuple(float(a) for a in c.upright_steps_deg) if c.upright else ()
        xy, sets = self._features(walls[:, :2], (0.0, *steps))
        T_gc = invert_pose(T_wg) @ anchor.T_world_from_cam
        cells = self._wall_cells(walls[:, :2])
        height = float(T_wg[:3, 3] @ self._up)
        sub = _Submap(
            anchor.index, anchor.travel, T_gc, heading, height, xy, sets[0], planes, cells
        )
        return sub, sets[1:]

    def _wall_cells(self, xy: NDArray[np.float32]) -> NDArray[np.int16]:
        """Floor cells (pixel indices) holding at least ``cell_min_points`` wall voxels."""
        c = self.config
        if len(xy) == 0:
            return np.zeros((0, 2), np.int16)
        ij = np.floor(xy / c.pixel).astype(np.int64)
        lo = ij.min(axis=0)
        ij -= lo
        span = int(ij[:, 1].max()) + 1
        keys, counts = np.unique(ij[:, 0] * span + ij[:, 1], return_counts=True)
        keys = keys[counts >= c.cell_min_points]
        return np.stack([keys // span + lo[0], keys % span + lo[1]], axis=1).astype(np.int16)

    def _reference_heading(self) -> FloatArray:
        """A fixed horizontal world direction: the world axis farthest from up, flattened."""
        assert self._up is not None
        axis = np.eye(3)[int(np.argmin(np.abs(self._up)))]
        h = axis - (axis @ self._up) * self._up
        return h / np.linalg.norm(h)

    def _features(
        self, xy: NDArray[np.float32], angles: tuple[float, ...] = (0.0,)
    ) -> tuple[NDArray[np.float32], list[NDArray[np.uint8]]]:
        """ORB keypoints of the density image of ``xy`` (metric positions) and their
        descriptors, one set per steering angle (deg) when upright."""
        c = self.config
        empty = np.zeros((0, 2), np.float32), [np.zeros((0, 32), np.uint8) for _ in angles]
        if len(xy) < 10:
            return empty
        pad = c.orb_patch + 1
        lo = xy.min(axis=0) - pad * c.pixel
        hi = xy.max(axis=0) + pad * c.pixel
        size = tuple(int(v) for v in np.ceil((hi - lo) / c.pixel))
        image = density_image(xy, c.pixel, lo, size)
        kps = self._orb.detect(image, None)
        if not c.upright:
            kps, desc = self._orb.compute(image, kps)
            sets = [desc]
        else:
            sets = []
            for a in angles:
                steered = [cv2.KeyPoint(k.pt[0], k.pt[1], k.size, a, k.response) for k in kps]
                kps_a, desc = self._orb.compute(image, steered)
                if not sets:  # the first set's keypoints are those inside the border
                    kps = kps_a
                elif desc is None or len(desc) != len(kps):
                    desc = sets[0]  # (the same positions: never, but keep the sets aligned)
                sets.append(desc)
        if sets[0] is None or not kps:
            return empty
        uv = np.array([k.pt for k in kps], dtype=np.float64)
        # OpenCV puts pixel centres at integer coordinates.
        pos = lo + (uv + 0.5) * c.pixel
        return pos.astype(np.float32), [np.ascontiguousarray(d, dtype=np.uint8) for d in sets]

    def _query(
        self,
        sub: _Submap,
        steered: list[NDArray[np.uint8]],
        eligible: Callable[[int], bool] | None,
    ) -> list[PlaceCandidate]:
        c = self.config
        self.stats["queries"] += 1
        chosen = [
            s
            for s, m in enumerate(self._submaps)
            if sub.travel - m.travel >= c.min_travel_gap and (eligible is None or eligible(m.index))
        ]
        nq = len(sub.descriptors)
        if not chosen or nq < 2:
            return []
        chosen_a = np.asarray(chosen, dtype=np.int64)
        starts = np.asarray(self._db.starts, dtype=np.int64)
        db64 = self._db.desc.view(np.uint64)
        best: dict[int, tuple[int, int, FloatArray, FloatArray]] = {}
        for desc in [sub.descriptors, *steered]:
            out_j = np.empty((len(chosen), nq), np.int64)
            out_d1 = np.empty((len(chosen), nq), np.int64)
            out_d2 = np.empty((len(chosen), nq), np.int64)
            q64 = np.ascontiguousarray(desc).view(np.uint64)
            _best_two(q64, db64, starts, chosen_a, out_j, out_d1, out_d2)
            ok = (out_j >= 0) & (out_d1 <= c.max_hamming) & (out_d1 < c.ratio * out_d2)
            for k in np.flatnonzero(ok.sum(axis=1) >= c.min_inliers):
                m = self._submaps[chosen[k]]
                qi = np.flatnonzero(ok[k])
                tj = out_j[k, qi]
                # One query feature per match feature: the nearest.
                order = np.argsort(out_d1[k, qi], kind="stable")
                _, first = np.unique(tj[order], return_index=True)
                qi, tj = qi[order[first]], tj[order[first]]
                if len(qi) < c.min_inliers:
                    continue
                R, t, inl = ransac_rigid_2d(
                    sub.xy[qi],
                    self._db.xy[tj],
                    c.ransac_tol,
                    c.ransac_iters,
                    self._rng,
                    yaw_prior=sub.heading - m.heading,
                    max_yaw=np.radians(c.max_yaw_deg),
                )
                n_in = int(inl.sum())
                if n_in >= c.min_inliers and n_in > best.get(chosen[k], (0,))[0]:
                    best[chosen[k]] = (n_in, len(qi), R, t)
        found: list[PlaceCandidate] = []
        ranked = sorted(best.items(), key=lambda item: -item[1][0])[: c.max_candidates]
        for s, (n_in, n_put, R, t) in ranked:
            m = self._submaps[s]
            overlap = 0.0
            if c.refine:
                R0, t0 = R, t
                # (At most ~300 of the query's cells: they pin the pose as well as all do.)
                src = sub.cells[:: max(1, len(sub.cells) // 300)]
                R, t, overlap = refine_rigid_2d(
                    (src + 0.5) * c.pixel, (m.cells + 0.5) * c.pixel, R, t, 2 * c.ransac_tol, 6
                )
                # Keep the features' answer where the walls slid far from it (a corridor).
                if np.abs(t - t0).max() > 2 * c.ransac_tol:
                    R, t = R0, t0
            dz = height_offset(sub.planes, m.planes, sub.height - m.height, _MAX_DZ)
            T_gm_gq = np.eye(4)
            T_gm_gq[:2, :2] = R
            T_gm_gq[:2, 3] = t
            T_gm_gq[2, 3] = dz
            T_mq = invert_pose(m.T_grav_from_cam) @ T_gm_gq @ sub.T_grav_from_cam
            score = overlap if c.refine else n_in / max(1, min(nq, len(m.descriptors)))
            found.append(PlaceCandidate(sub.index, m.index, n_in, T_mq, float(score), n_put))
        found.sort(key=lambda cand: (-cand.inliers, -cand.score))
        return found[: c.max_candidates]
