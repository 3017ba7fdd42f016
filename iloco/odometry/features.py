"""ORB features spread over the picture, and FLANN-LSH matching with ratio and mutual checks.

Why a grid: a picture's strongest corners bunch on its busiest texture, and a pose from
points in one corner of the picture is poorly conditioned. Capping the count per cell spreads
the features, as ORB-SLAM does. Why ratio + mutual: LSH is approximate and textures repeat;
Lowe's ratio test drops ambiguous matches and the mutual check drops one-sided ones, so
RANSAC sees few outliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from iloco.odometry.normals import jit_cached
from iloco.odometry.settings import MatchConfig, OrbConfig

__all__ = ["Features", "LshIndex", "MatchConfig", "OrbConfig", "OrbExtractor"]

#: FLANN's index kind for binary descriptors (locality-sensitive hashing).
_FLANN_INDEX_LSH = 6
#: The seed of every LSH index's hash tables (any fixed value: the same tables every time).
_LSH_SEED = 0x7FFFFFFF


@dataclass(frozen=True)
class Features:
    """Keypoints of one picture: pixel positions (N, 2), descriptors (N, 32) uint8, octaves."""

    uv: NDArray[np.float64]
    descriptors: NDArray[np.uint8]
    octave: NDArray[np.int32]
    response: NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    def subset(self, index: NDArray) -> Features:
        return Features(
            self.uv[index], self.descriptors[index], self.octave[index], self.response[index]
        )


class OrbExtractor:
    """ORB with a per-cell cap, so features cover the picture; ORB's detection done here.

    ``cv2.ORB.detect`` scores (Harris) and orients every FAST corner of every level, ~5k of
    them, though the grid keeps ~1k: the orientation (a moment over a 31-pixel disc) was most
    of its cost. Here the same pyramid, FAST corners, border cut and Harris scores are made
    (bit for bit: see tests/odometry/test_orb_detection.py), the grid trims the corners, and
    only the kept ones are oriented and described. The descriptors stay OpenCV's: each
    level's kept corners go to ``cv2.ORB.compute`` on that level's picture, so the pyramid is
    not built a second time.
    """

    def __init__(self, config: OrbConfig | None = None) -> None:
        self.config = config or OrbConfig()
        c = self.config
        if c.edge_threshold < _HALF_PATCH:
            raise ValueError(f"edge_threshold must be at least {_HALF_PATCH} (the patch radius)")
        self._fast = cv2.FastFeatureDetector_create(c.fast_threshold, True)
        # Describes corners given in one level's pixels (octave 0 of its own picture).
        self._orb = cv2.ORB_create(
            nfeatures=c.max_candidates,
            scaleFactor=c.scale_factor,
            nlevels=1,
            edgeThreshold=c.edge_threshold,
            patchSize=2 * _HALF_PATCH + 1,
            fastThreshold=c.fast_threshold,
        )
        self._scales = level_scales(c.n_levels, c.scale_factor)
        self._clahe = (
            cv2.createCLAHE(clipLimit=c.clahe_clip, tileGridSize=c.clahe_tiles)
            if c.clahe_clip
            else None
        )

    def detect(self, gray: NDArray[np.uint8]) -> Features:
        """Features of a greyscale picture (H, W) uint8.

        Every FAST corner above one threshold (tuned low enough for quiet cells) on every
        level is scored; each grid cell keeps its strongest ``cap`` and only those are
        oriented and described. No global cut: with one, a busy part of the picture crowds
        whole cells out, and refilling them with a second detection pass (ORB-SLAM's
        per-cell threshold) cost a whole second pass over the pyramid.
        """
        c = self.config
        if self._clahe is not None:
            gray = self._clahe.apply(gray)
        h, w = gray.shape
        levels = orb_pyramid(gray, self._scales, c.edge_threshold)
        xs, ys, octave, response = [], [], [], []
        for level, image in enumerate(levels):
            corners = np.asarray(cv2.KeyPoint_convert(self._fast.detect(image)), np.float32)
            x, y, r = _inside_and_harris(image, corners.reshape(-1, 2), c.edge_threshold)
            xs.append(x)
            ys.append(y)
            octave.append(np.full(len(x), level, np.int32))
            response.append(r)
        x, y = np.concatenate(xs), np.concatenate(ys)
        octave, response = np.concatenate(octave), np.concatenate(response)
        if len(x) == 0:
            return _empty()
        # Level-0 positions as ORB gives them (float32 products).
        s = self._scales[octave]
        uv = np.stack([x.astype(np.float32) * s, y.astype(np.float32) * s], 1).astype(np.float64)
        keep = grid_cap(uv, response, (w, h), c.grid, c.n_features)
        x, y, octave, response, uv = x[keep], y[keep], octave[keep], response[keep], uv[keep]
        descriptors = np.empty((len(keep), 32), np.uint8)
        for level in np.unique(octave).tolist():
            at = np.flatnonzero(octave == level)
            image = levels[level]
            angle = ic_angles(image, x[at], y[at])
            keypoints = [
                cv2.KeyPoint(u, v, 2.0 * _HALF_PATCH + 1, a)
                for u, v, a in zip(x[at].tolist(), y[at].tolist(), angle.tolist(), strict=True)
            ]
            kept, desc = self._orb.compute(image, keypoints)
            if desc is None or len(kept) != len(at):  # cannot happen: inside the same border
                raise RuntimeError("ORB dropped corners inside its border")
            descriptors[at] = desc
        return Features(uv, descriptors, octave, response)


#: ORB's patch radius (31-pixel patches): the orientation disc and the descriptor's extent.
_HALF_PATCH = 15
#: ORB's Harris window (pixels) and constant.
_HARRIS_BLOCK = 7
_HARRIS_K = np.float32(0.04)


def level_scales(n_levels: int, scale_factor: float) -> NDArray[np.float32]:
    """Each level's scale against level 0, as ORB computes it: the factor in single
    precision raised to the level in double, rounded to single (so positions match)."""
    f = float(np.float32(scale_factor))
    return np.array([np.float32(f**level) for level in range(n_levels)], np.float32)


def orb_pyramid(
    gray: NDArray[np.uint8], scales: NDArray[np.float32], edge: int
) -> list[NDArray[np.uint8]]:
    """ORB's scale pyramid: level ``l`` is level ``l - 1`` resized (bilinear, exact) to the
    picture's size over ``scales[l]``, rounded. Levels too small to hold a corner ``edge``
    pixels inside their border are left out (ORB finds nothing there either)."""
    h, w = gray.shape
    levels = [gray]
    for s in scales[1:].tolist():
        size = (int(round(w / s)), int(round(h / s)))
        if min(size) <= 2 * edge:
            break
        levels.append(cv2.resize(levels[-1], size, interpolation=cv2.INTER_LINEAR_EXACT))
    return levels


def harris_responses(
    image: NDArray[np.uint8], x: NDArray[np.int64], y: NDArray[np.int64]
) -> NDArray[np.float32]:
    """ORB's Harris score at integer pixels (at least 4 from the border): 3x3 Sobel
    gradients summed over a 7x7 window, ``det - 0.04 trace^2``, scaled as ORB scales it."""
    out = np.empty(len(x), np.float32)
    _harris_kernel(image, np.asarray(x, np.int64), np.asarray(y, np.int64), out)
    return out


def ic_angles(
    image: NDArray[np.uint8], x: NDArray[np.int64], y: NDArray[np.int64]
) -> NDArray[np.float32]:
    """ORB's orientation (degrees, [0, 360)) at integer pixels (at least 15 from the
    border): the direction of the intensity centroid over a disc of radius 15, through
    OpenCV's polynomial arctangent, so descriptors come out as ORB's."""
    out = np.empty(len(x), np.float32)
    _angle_kernel(
        image, np.asarray(x, np.int64), np.asarray(y, np.int64), _DISC_ROWS, _HALF_PATCH, out
    )
    return out


def disc_half_widths(radius: int) -> NDArray[np.int64]:
    """Half-width of each row ``v = 0..radius`` of ORB's orientation disc: rounded circle
    widths up to the 45-degree row, mirrored above it so that the disc is symmetric in
    rows and columns."""
    u = np.zeros(radius + 2, np.int64)
    diag = radius * np.sqrt(2.0) / 2
    for v in range(int(np.floor(diag + 1)) + 1):
        u[v] = int(np.round(np.sqrt(radius * radius - v * v)))
    # Above the diagonal the rows are the transpose of the columns below it: row v reaches
    # as far as the count of lower rows before the width first drops past v's turn.
    v0 = 0
    for v in range(radius, int(np.ceil(diag)) - 1, -1):
        while u[v0] == u[v0 + 1]:
            v0 += 1
        u[v] = v0
        v0 += 1
    return u[: radius + 1]


_DISC_ROWS = disc_half_widths(_HALF_PATCH)


def grid_cells(
    uv: NDArray[np.float64], size: tuple[int, int], grid: tuple[int, int]
) -> NDArray[np.int64]:
    """The grid cell (row-major index) each pixel position falls in."""
    w, h = size
    gx, gy = grid
    cu = np.clip((uv[:, 0] * gx / w).astype(np.int64), 0, gx - 1)
    cv = np.clip((uv[:, 1] * gy / h).astype(np.int64), 0, gy - 1)
    return cu + gx * cv


def grid_cap(
    uv: NDArray[np.float64],
    response: NDArray[np.float32],
    size: tuple[int, int],
    grid: tuple[int, int],
    n_features: int,
) -> NDArray[np.int64]:
    """Indices (ascending) of the points kept when each grid cell keeps its strongest
    ``ceil(n_features / cells)``: a cap per cell spreads the features over the picture."""
    gx, gy = grid
    cap = max(1, int(np.ceil(n_features / (gx * gy))))
    cell = grid_cells(uv, size, grid)
    # Strongest first (ties: in index order); a feature stays while its cell has room.
    # (Negated in its own precision: the same order as in float64, without the copy.)
    order = np.argsort(-np.asarray(response), kind="stable")
    return np.sort(_cap_kernel(cell, order, gx * gy, cap))


def _jit_with_gil(fn):
    """``numba.njit`` keeping the GIL, for kernels that run for microseconds: on a worker
    thread beside a busy tracker, each release costs a wait of up to a switch interval to
    take the GIL back, far longer than the kernel itself."""
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:  # no writable cache location (read-only install)
        return numba.njit(fn)


@_jit_with_gil
def _cap_kernel(cell, order, n_cells, cap):
    count = np.zeros(n_cells, np.int64)
    out = np.empty(order.shape[0], np.int64)
    k = 0
    for i in order:
        c = cell[i]
        if count[c] < cap:
            count[c] += 1
            out[k] = i
            k += 1
    return out[:k]


def _inside_and_harris(
    image: NDArray[np.uint8], corners: NDArray[np.float32], edge: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]:
    """The corners (FAST's, integer-valued) at least ``edge`` pixels inside the picture
    (ORB's border cut, ``edge <= x < w - edge``), in order, with their Harris scores."""
    h, w = image.shape
    return _inside_and_harris_kernel(image, corners, edge, w - edge, h - edge)


@_jit_with_gil
def _inside_and_harris_kernel(image, corners, lo, hi_x, hi_y):
    n = corners.shape[0]
    x = np.empty(n, np.int64)
    y = np.empty(n, np.int64)
    k = 0
    for i in range(n):
        u, v = corners[i, 0], corners[i, 1]
        if u >= lo and v >= lo and u < hi_x and v < hi_y:
            x[k] = int(u)
            y[k] = int(v)
            k += 1
    x, y = x[:k].copy(), y[:k].copy()
    r = np.empty(k, np.float32)
    _harris_kernel(image, x, y, r)
    return x, y, r


@_jit_with_gil
def _harris_kernel(image, xs, ys, out):
    # ORB's arithmetic: integer gradient sums, then the score in single precision, scaled
    # by (4 * block * 255)^-4.
    half = _HARRIS_BLOCK // 2
    scale = np.float32(1.0) / (np.float32(4 * _HARRIS_BLOCK) * np.float32(255.0))
    scale4 = scale * scale * scale * scale
    for i in range(xs.shape[0]):
        a = 0
        b = 0
        c = 0
        for y in range(ys[i] - half, ys[i] + half + 1):
            for x in range(xs[i] - half, xs[i] + half + 1):
                ne = np.int32(image[y - 1, x + 1])
                nw = np.int32(image[y - 1, x - 1])
                se = np.int32(image[y + 1, x + 1])
                sw = np.int32(image[y + 1, x - 1])
                gx = 2 * (np.int32(image[y, x + 1]) - np.int32(image[y, x - 1])) + ne - nw + se - sw
                gy = 2 * (np.int32(image[y + 1, x]) - np.int32(image[y - 1, x])) + sw - nw + se - ne
                a += gx * gx
                b += gy * gy
                c += gx * gy
        fa, fb, fc = np.float32(a), np.float32(b), np.float32(c)
        t = fa + fb
        out[i] = (fa * fb - fc * fc - _HARRIS_K * t * t) * scale4


#: OpenCV's ``fastAtan2`` polynomial (degrees), in single precision.
_ATAN_P1 = np.float32(np.float32(0.9997878412794807) * np.float32(180 / np.pi))
_ATAN_P3 = np.float32(np.float32(-0.3258083974640975) * np.float32(180 / np.pi))
_ATAN_P5 = np.float32(np.float32(0.1555786518463281) * np.float32(180 / np.pi))
_ATAN_P7 = np.float32(np.float32(-0.04432655554792128) * np.float32(180 / np.pi))
_ATAN_EPS = np.float32(np.finfo(np.float64).eps)


@_jit_with_gil
def _fast_atan2(y, x):
    ax, ay = abs(x), abs(y)
    if ax >= ay:
        c = ay / (ax + _ATAN_EPS)
        c2 = c * c
        a = (((_ATAN_P7 * c2 + _ATAN_P5) * c2 + _ATAN_P3) * c2 + _ATAN_P1) * c
    else:
        c = ax / (ay + _ATAN_EPS)
        c2 = c * c
        a = np.float32(90.0) - (((_ATAN_P7 * c2 + _ATAN_P5) * c2 + _ATAN_P3) * c2 + _ATAN_P1) * c
    if x < 0:
        a = np.float32(180.0) - a
    if y < 0:
        a = np.float32(360.0) - a
    return a


@_jit_with_gil
def _angle_kernel(image, xs, ys, rows, half, out):
    for i in range(xs.shape[0]):
        x, y = xs[i], ys[i]
        m10 = 0
        m01 = 0
        for u in range(-half, half + 1):
            m10 += u * np.int32(image[y, x + u])
        for v in range(1, half + 1):
            d = rows[v]
            dv = 0
            for u in range(-d, d + 1):
                below = np.int32(image[y + v, x + u])
                above = np.int32(image[y - v, x + u])
                dv += below - above
                m10 += u * (below + above)
            m01 += v * dv
        out[i] = _fast_atan2(np.float32(m01), np.float32(m10))


def _empty() -> Features:
    return Features(
        np.zeros((0, 2)),
        np.zeros((0, 32), np.uint8),
        np.zeros(0, np.int32),
        np.zeros(0, np.float32),
    )


class LshIndex:
    """A FLANN-LSH index over one set of descriptors, built once and queried many times.

    The front end builds one per keyframe, so each frame pays only for its queries.
    """

    def __init__(self, descriptors: NDArray[np.uint8], config: MatchConfig | None = None) -> None:
        self.config = config or MatchConfig()
        c = self.config
        self.descriptors = np.ascontiguousarray(descriptors, dtype=np.uint8)
        self._matcher = cv2.FlannBasedMatcher(
            {
                "algorithm": _FLANN_INDEX_LSH,
                "table_number": c.lsh_tables,
                "key_size": c.lsh_key_size,
                "multi_probe_level": c.lsh_probe_level,
            },
            {"checks": c.checks},
        )
        if len(self.descriptors):
            self._matcher.add([self.descriptors])
            # FLANN draws its hash functions from OpenCV's default generator, whose state is
            # per thread and moves on with every index: seeded here, the tables (so the
            # matches) depend on the descriptors only, not on what ran before, or where.
            cv2.setRNGSeed(_LSH_SEED)
            self._matcher.train()

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])

    def nearest_two(
        self, queries: NDArray[np.uint8]
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """For each query: index of the nearest train descriptor, its distance, the second's.

        Missing neighbours (LSH may find fewer than two) get index -1 / distance inf.
        """
        n = len(queries)
        best = np.full(n, -1, dtype=np.int64)
        d1 = np.full(n, np.inf)
        d2 = np.full(n, np.inf)
        if n == 0 or len(self) == 0:
            return best, d1, d2
        for qi, pair in enumerate(self._matcher.knnMatch(queries, k=2)):
            if len(pair) >= 1:
                best[qi] = pair[0].trainIdx
                d1[qi] = pair[0].distance
            if len(pair) >= 2:
                d2[qi] = pair[1].distance
        return best, d1, d2


def match(
    query: NDArray[np.uint8],
    train: LshIndex,
    query_index: LshIndex | None = None,
    config: MatchConfig | None = None,
) -> NDArray[np.int64]:
    """Matches (K, 2) of ``(query_i, train_j)`` passing the ratio test and the mutual check.

    ``query_index`` (an index over ``query``) serves the mutual check; without one it is
    built here.
    """
    c = config or train.config
    q = np.ascontiguousarray(query, dtype=np.uint8)
    if len(q) == 0 or len(train) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    j, d1, d2 = train.nearest_two(q)
    ok = (j >= 0) & (d1 <= c.max_distance) & ((d1 < c.ratio * d2) | (c.ratio >= 1.0))
    i = np.flatnonzero(ok)
    j = j[ok]
    if c.mutual and len(i):
        if query_index is None:
            query_index = LshIndex(q, c)
        back, _, _ = query_index.nearest_two(train.descriptors[j])
        keep = back == i
        i, j = i[keep], j[keep]
    # One query per train descriptor: LSH misses can leave two queries on one target.
    order = np.argsort(d1[i], kind="stable")
    _, first = np.unique(j[order], return_index=True)
    sel = order[first]
    return np.stack([i[sel], j[sel]], axis=1).astype(np.int64)


def hamming_pairs(
    a: NDArray[np.uint8], b: NDArray[np.uint8], ia: NDArray[np.int64], ib: NDArray[np.int64]
) -> NDArray[np.int64]:
    """Hamming distances between descriptors ``a[ia[k]]`` and ``b[ib[k]]`` (32 bytes each)."""
    a64 = np.ascontiguousarray(a).view(np.uint64)
    b64 = np.ascontiguousarray(b).view(np.uint64)
    return np.bitwise_count(a64[ia] ^ b64[ib]).sum(axis=1, dtype=np.int64)


def match_candidates(
    query: NDArray[np.uint8],
    train: NDArray[np.uint8],
    qi: NDArray[np.int64],
    tj: NDArray[np.int64],
    config: MatchConfig | None = None,
) -> NDArray[np.int64]:
    """Matches (K, 2) among candidate pairs ``(qi[k], tj[k])`` only, with exact distances.

    For guided matching: when a prediction says where each train point should appear, the
    candidates are the query features near there. The ratio test compares the two nearest
    candidates of each query, the mutual check the nearest candidate of each train point.
    """
    c = config or MatchConfig()
    qi = np.asarray(qi, dtype=np.int64)
    tj = np.asarray(tj, dtype=np.int64)
    if len(qi) == 0:
        return np.zeros((0, 2), np.int64)
    dist = hamming_pairs(query, train, qi, tj)
    # Pairs too far apart to be a best match, or to fail one's ratio test as the second
    # nearest, change nothing: dropping them first leaves few to sort (random ORB
    # descriptors lie ~128 bits apart).
    near = dist <= c.max_distance / max(c.ratio, 1e-6)
    qi, tj, dist = qi[near], tj[near], dist[near]
    if len(qi) == 0:
        return np.zeros((0, 2), np.int64)
    # Nearest two per query: sort the pairs by (query, distance) in one key (distance < 512).
    order = np.argsort(qi * 512 + dist, kind="stable")
    sq, sd, st = qi[order], dist[order], tj[order]
    starts = np.flatnonzero(np.r_[True, sq[1:] != sq[:-1]])
    ends = np.r_[starts[1:], len(sq)]
    d1 = sd[starts].astype(float)
    d2 = np.where(ends - starts > 1, sd[np.minimum(starts + 1, len(sd) - 1)], np.inf)
    q_best, t_best = sq[starts], st[starts]
    ok = (d1 <= c.max_distance) & ((d1 < c.ratio * d2) | (c.ratio >= 1.0))
    if c.mutual:
        # Nearest query per train point: sort the pairs by (train, distance).
        order_t = np.argsort(tj * 512 + dist, kind="stable")
        st_t = tj[order_t]
        first_t = order_t[np.r_[True, st_t[1:] != st_t[:-1]]]
        best_q_of_t = np.full(len(train), -1, dtype=np.int64)
        best_q_of_t[tj[first_t]] = qi[first_t]
        ok &= best_q_of_t[t_best] == q_best
    return np.stack([q_best[ok], t_best[ok]], axis=1).astype(np.int64)


def guided_match(
    query_uv: NDArray[np.float64],
    query: NDArray[np.uint8],
    predicted_uv: NDArray[np.float64],
    train: NDArray[np.uint8],
    gate_px: float,
    config: MatchConfig | None = None,
) -> NDArray[np.int64]:
    """Matches (K, 2) of ``(query_i, train_j)`` where query ``i`` lies within ``gate_px`` of
    train point ``j``'s predicted pixel; ratio test and mutual check among those candidates.

    The same matches as :func:`match_candidates` over every pair within the gate, found in
    one compiled pass: queries are bucketed in cells of side ``gate_px``, so each predicted
    position looks at the 3x3 cells around it and cost grows with the pairs, not with
    queries x train points. Train points with a non-finite prediction are skipped.
    """
    c = config or MatchConfig()
    quv = np.ascontiguousarray(query_uv, dtype=np.float64).reshape(-1, 2)
    puv = np.ascontiguousarray(predicted_uv, dtype=np.float64).reshape(-1, 2)
    if len(quv) == 0 or len(puv) == 0 or gate_px <= 0:
        return np.zeros((0, 2), np.int64)
    q64 = np.ascontiguousarray(query, dtype=np.uint8).view(np.uint64)
    t64 = np.ascontiguousarray(train, dtype=np.uint8).view(np.uint64)
    return _guided_match_kernel(
        quv, q64, puv, t64, float(gate_px), float(c.ratio), int(c.max_distance), bool(c.mutual)
    )


@jit_cached
def _popcount64(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (x * np.uint64(0x0101010101010101)) >> np.uint64(56)


@jit_cached
def _guided_match_kernel(quv, q64, puv, t64, gate, ratio, max_distance, mutual):
    n, m, words = quv.shape[0], puv.shape[0], q64.shape[1]
    # Bucket the queries (counting sort by cell).
    u0, v0 = quv[0, 0], quv[0, 1]
    u1, v1 = u0, v0
    for i in range(n):
        u0, u1 = min(u0, quv[i, 0]), max(u1, quv[i, 0])
        v0, v1 = min(v0, quv[i, 1]), max(v1, quv[i, 1])
    cols = int((u1 - u0) / gate) + 1
    rows = int((v1 - v0) / gate) + 1
    cell = np.empty(n, np.int64)
    start = np.zeros(cols * rows + 1, np.int64)
    for i in range(n):
        cell[i] = int((quv[i, 0] - u0) / gate) + cols * int((quv[i, 1] - v0) / gate)
        start[cell[i] + 1] += 1
    for k in range(cols * rows):
        start[k + 1] += start[k]
    fill = start[:-1].copy()
    members = np.empty(n, np.int64)
    for i in range(n):
        members[fill[cell[i]]] = i
        fill[cell[i]] += 1
    big = 1 << 20
    q_d1 = np.full(n, big, np.int64)
    q_d2 = np.full(n, big, np.int64)
    q_t = np.full(n, -1, np.int64)
    t_d = np.full(m, big, np.int64)
    t_q = np.full(m, -1, np.int64)
    gate2 = gate * gate
    for j in range(m):
        pu, pv = puv[j, 0], puv[j, 1]
        if not (np.isfinite(pu) and np.isfinite(pv)):
            continue
        cu = int(np.floor((pu - u0) / gate))
        cv = int(np.floor((pv - v0) / gate))
        for r in range(max(cv - 1, 0), min(cv + 2, rows)):
            for col in range(max(cu - 1, 0), min(cu + 2, cols)):
                k = col + cols * r
                for s in range(start[k], start[k + 1]):
                    i = members[s]
                    du, dv = quv[i, 0] - pu, quv[i, 1] - pv
                    if du * du + dv * dv >= gate2:
                        continue
                    d = 0
                    for w in range(words):
                        d += _popcount64(q64[i, w] ^ t64[j, w])
                    if d < q_d1[i]:
                        q_d2[i] = q_d1[i]
                        q_d1[i] = d
                        q_t[i] = j
                    elif d < q_d2[i]:
                        q_d2[i] = d
                    if d < t_d[j]:
                        t_d[j] = d
                        t_q[j] = i
    out = np.empty((n, 2), np.int64)
    k = 0
    for i in range(n):
        j = q_t[i]
        if j < 0 or q_d1[i] > max_distance:
            continue
        if ratio < 1.0 and q_d2[i] < big and not (q_d1[i] < ratio * q_d2[i]):
            continue
        if mutual and t_q[j] != i:
            continue
        out[k, 0] = i
        out[k, 1] = j
        k += 1
    return out[:k].copy()
