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
import numpy as np
from numpy.typing import NDArray

#: FLANN's index kind for binary descriptors (locality-sensitive hashing).
_FLANN_INDEX_LSH = 6


@dataclass(frozen=True)
class OrbConfig:
    """How many ORB features to find and how to spread them."""

    #: Target number of features per picture.
    n_features: int = 1000
    #: Grid (columns, rows) over the picture; each cell keeps at most its share of features.
    grid: tuple[int, int] = (8, 6)
    scale_factor: float = 1.2
    n_levels: int = 6
    #: FAST threshold: low, so that weak cells still get corners; the cap trims strong ones.
    fast_threshold: int = 10
    #: Candidates ORB may return before the grid trims them, per target feature.
    oversample: float = 3.0
    edge_threshold: int = 19
    #: FAST threshold of the second pass over cells that got fewer than half their share
    #: (None: no second pass).
    second_pass_threshold: int | None = 5
    #: Local contrast equalisation (CLAHE clip limit; None: off) before detection, so that
    #: soft, low-contrast textures still give FAST corners. Descriptors are then computed
    #: on the same equalised picture in every frame, so they stay comparable.
    clahe_clip: float | None = 2.0
    clahe_tiles: tuple[int, int] = (8, 8)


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
    """ORB (OpenCV) with a per-cell cap, so features cover the picture."""

    def __init__(self, config: OrbConfig | None = None) -> None:
        self.config = config or OrbConfig()
        c = self.config
        self._orb = cv2.ORB_create(
            nfeatures=int(c.n_features * c.oversample),
            scaleFactor=c.scale_factor,
            nlevels=c.n_levels,
            edgeThreshold=c.edge_threshold,
            patchSize=31,
            fastThreshold=c.fast_threshold,
        )
        self._orb_low = cv2.ORB_create(
            nfeatures=int(c.n_features * c.oversample),
            scaleFactor=c.scale_factor,
            nlevels=c.n_levels,
            edgeThreshold=c.edge_threshold,
            patchSize=31,
            fastThreshold=c.second_pass_threshold or c.fast_threshold,
        )
        self._clahe = (
            cv2.createCLAHE(clipLimit=c.clahe_clip, tileGridSize=c.clahe_tiles)
            if c.clahe_clip
            else None
        )

    def detect(self, gray: NDArray[np.uint8]) -> Features:
        """Features of a greyscale picture (H, W) uint8.

        ORB keeps the globally strongest corners, which leaves quiet cells empty; a second
        pass, masked to the cells that came up short and with a lower FAST threshold, fills
        them (ORB-SLAM's per-cell threshold, in two calls instead of one per cell).
        """
        c = self.config
        if self._clahe is not None:
            gray = self._clahe.apply(gray)
        h, w = gray.shape
        gx, gy = c.grid
        cap = max(1, int(np.ceil(c.n_features / (gx * gy))))
        keypoints = list(self._orb.detect(gray, None))
        cell = self._cells(keypoints, w, h)
        counts = np.bincount(cell, minlength=gx * gy)
        short = counts < cap // 2
        if short.any() and c.second_pass_threshold is not None:
            mask = np.zeros((gy, gx), np.uint8)
            mask.flat[np.flatnonzero(short)] = 255
            mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
            self._orb_low.setMaxFeatures(int(short.sum() * cap * c.oversample))
            extra = self._orb_low.detect(gray, mask)
            if extra:
                keypoints += list(extra)
                cell = self._cells(keypoints, w, h)
        if not keypoints:
            return _empty()
        response = np.array([k.response for k in keypoints], dtype=np.float32)
        # Strongest first within each cell; a feature's rank in its cell decides if it stays.
        order = np.lexsort((-response, cell))
        sorted_cell = cell[order]
        first = np.searchsorted(sorted_cell, sorted_cell, side="left")
        rank = np.arange(len(order)) - first
        keep = np.sort(order[rank < cap])
        kept = [keypoints[i] for i in keep]
        kept, desc = self._orb.compute(gray, kept)
        if desc is None or not kept:
            return _empty()
        return Features(
            np.array([k.pt for k in kept], dtype=np.float64),
            desc,
            np.array([k.octave for k in kept], dtype=np.int32),
            np.array([k.response for k in kept], dtype=np.float32),
        )

    def _cells(self, keypoints: list, w: int, h: int) -> NDArray[np.int64]:
        gx, gy = self.config.grid
        if not keypoints:
            return np.zeros(0, dtype=np.int64)
        uv = np.array([k.pt for k in keypoints], dtype=np.float64)
        cu = np.clip((uv[:, 0] * gx / w).astype(np.int64), 0, gx - 1)
        cv = np.clip((uv[:, 1] * gy / h).astype(np.int64), 0, gy - 1)
        return cu + gx * cv


def _empty() -> Features:
    return Features(
        np.zeros((0, 2)),
        np.zeros((0, 32), np.uint8),
        np.zeros(0, np.int32),
        np.zeros(0, np.float32),
    )


@dataclass(frozen=True)
class MatchConfig:
    """Matching knobs: Lowe's ratio, the mutual check, and a hard Hamming cut-off."""

    ratio: float = 0.8
    mutual: bool = True
    max_distance: int = 80
    #: LSH index: tables, key bits, multi-probe level; ``checks`` at query time.
    lsh_tables: int = 6
    lsh_key_size: int = 12
    lsh_probe_level: int = 1
    checks: int = 32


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
    ok = (j >= 0) & (d1 <= c.max_distance) & (d1 < c.ratio * d2)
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
    # Nearest two per query: sort the pairs by (query, distance).
    order = np.lexsort((dist, qi))
    sq, sd, st = qi[order], dist[order], tj[order]
    starts = np.flatnonzero(np.r_[True, sq[1:] != sq[:-1]])
    ends = np.r_[starts[1:], len(sq)]
    d1 = sd[starts].astype(float)
    d2 = np.where(ends - starts > 1, sd[np.minimum(starts + 1, len(sd) - 1)], np.inf)
    q_best, t_best = sq[starts], st[starts]
    ok = (d1 <= c.max_distance) & (d1 < c.ratio * d2)
    if c.mutual:
        # Nearest query per train point: sort the pairs by (train, distance).
        order_t = np.lexsort((dist, tj))
        first_t = order_t[np.r_[True, tj[order_t][1:] != tj[order_t][:-1]]]
        best_q_of_t = np.full(len(train), -1, dtype=np.int64)
        best_q_of_t[tj[first_t]] = qi[first_t]
        ok &= best_q_of_t[t_best] == q_best
    return np.stack([q_best[ok], t_best[ok]], axis=1).astype(np.int64)
