"""Loop closures judged against ground truth: which keyframes truly revisit older ones, and
whether the loops a run accepted are right.

The yardstick is the true geometry, not the detector's: a keyframe is a *revisit* when its
true view shares at least ``min_overlap`` of its valid depth pixels with a keyframe at least
``min_age_s`` older (:func:`depth_overlap`), and consecutive revisiting keyframes form one
*revisit episode* (:func:`revisit_episodes`). A loop is *false* when its relative pose is off
the truth's by more than 10 cm or 5 deg (:func:`loop_errors`); :func:`score_loops` gives the
recall over episodes and the precision over accepted loops.

Frames are tied to the truth by their stamps as the source gave them
(:class:`GroundTruth`): the simulator records one reference pose per frame in capture order,
so with send-time ("app") stamps, which lead the capture times by 20-40 ms, the k-th frame is
paired with the k-th reference pose, as ``bench_fusion_seeds.capture_stamped`` does. A source
whose reference is stamped like its frames is paired by time instead, nearest within 10 ms,
as :func:`iloco.eval.evaluate` pairs trajectories.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.eval.associate import associate
from iloco.geometry import invert_pose, rotation_angle
from iloco.types import Intrinsics, RgbdFrame, Trajectory

FloatArray = NDArray[np.float64]

#: The issue's definitions.
MIN_AGE_S = 20.0
MIN_OVERLAP = 0.3
DEPTH_TOL_M = 0.05
MAX_TRANSLATION_M = 0.10
MAX_ROTATION_DEG = 5.0
#: Pairs farther apart or looking further away than this are not worth an overlap: a LiDAR's
#: few metres of range and a ~70 deg field of view leave them nothing in common in a room.
MAX_DISTANCE_M = 4.0
MAX_ANGLE_DEG = 90.0
#: Two stamps name the same frame when this close (frames are >= 1/60 s apart).
STAMP_TOL_S = 1e-4
#: Frames paired with a reference stamped like them, as ``iloco eval`` pairs poses.
MAX_DIFF_S = 0.01
#: Paired by order, a frame's stamp is at most this far from its reference pose's time (the
#: simulator's send stamps lag capture by 20-40 ms); further, the two are not the same frames.
MAX_ORDER_LAG_S = 0.1
#: Candidate keyframes projected at once: bounds the memory of one batch (~30 MB).
_BATCH = 256


# --- depth overlap -----------------------------------------------------------------------


def _camera(K: Intrinsics | ArrayLike, shape: tuple[int, int]) -> tuple[float, ...]:
    """fx, fy, cx, cy of ``K`` (intrinsics or a 3x3 matrix) for a depth map of ``shape``."""
    h, w = shape
    if isinstance(K, Intrinsics):
        if (K.width, K.height) != (w, h):
            K = K.scaled(w, h)
        return K.fx, K.fy, K.cx, K.cy
    M = np.asarray(K, dtype=float)
    if M.shape != (3, 3):
        raise ValueError(f"K must be Intrinsics or a 3x3 matrix, not shape {M.shape}")
    return float(M[0, 0]), float(M[1, 1]), float(M[0, 2]), float(M[1, 2])


def _sample_points(depth: NDArray, K: Intrinsics | ArrayLike, stride: int) -> FloatArray:
    """Camera-frame points (N, 3) of every ``stride``-th valid pixel in both directions."""
    if stride < 1:
        raise ValueError("stride must be >= 1")
    depth = np.asarray(depth, dtype=np.float64)
    fx, fy, cx, cy = _camera(K, depth.shape)
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    z = depth[v, u]
    ok = np.isfinite(z) & (z > 0)
    u, v, z = u[ok], v[ok], z[ok]
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)


def _seen_counts(
    points_world: FloatArray,
    depths: NDArray,
    which: NDArray[np.int64],
    cams: NDArray[np.float64],
    T_world: FloatArray,
    tol_m: float,
) -> NDArray[np.int64]:
    """How many of ``points_world`` each camera ``which[m]`` sees where its own depth puts a
    surface.

    ``depths`` (K, h, w), ``cams`` (K, 4) fx, fy, cx, cy, ``T_world`` (K, 4, 4); the cameras
    are indexed in place rather than copied out. A point counts when it projects in front of
    the camera, inside the image (pixel centres at integers), onto a valid depth within
    ``tol_m`` of its own depth there.
    """
    M = len(which)
    _, h, w = depths.shape
    if M == 0 or len(points_world) == 0:
        return np.zeros(M, dtype=np.int64)
    T_cam = invert_pose(T_world[which])
    # (M, 3, N): a batched matrix product (einsum took 5x longer here).
    p = np.matmul(T_cam[:, :3, :3], points_world.T) + T_cam[:, :3, 3, None]
    k = cams[which]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zi = np.where(z > 1e-6, 1.0 / z, np.nan)
        u = np.floor(k[:, 0, None] * x * zi + k[:, 2, None] + 0.5)
        v = np.floor(k[:, 1, None] * y * zi + k[:, 3, None] + 0.5)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)  # False where NaN
    flat = np.where(inside, (which[:, None] * h + v) * w + u, 0).astype(np.int64)
    seen_depth = depths.reshape(-1)[flat]
    with np.errstate(invalid="ignore"):
        hit = inside & (np.abs(seen_depth - z) <= tol_m)  # NaN depth: False
    return hit.sum(axis=1)


def depth_overlap(
    depth_a: ArrayLike,
    K_a: Intrinsics | ArrayLike,
    T_world_a: ArrayLike,
    depth_b: ArrayLike,
    K_b: Intrinsics | ArrayLike,
    T_world_b: ArrayLike,
    stride: int = 4,
    tol_m: float = DEPTH_TOL_M,
) -> float:
    """Share of a's valid depth pixels that b sees too: the surface itself, not just the
    same direction, so a wall hidden behind another from b does not count.

    Every ``stride``-th pixel of a (both ways) is back-projected with ``T_world_a``
    (T_world_from_cam, OpenCV axes) and projected into b; it is seen when it lands inside b's
    image with b's own depth there within ``tol_m``. 0 when a has no valid depth.
    """
    pa = _sample_points(np.asarray(depth_a), K_a, stride)
    if len(pa) == 0:
        return 0.0
    Ta = np.asarray(T_world_a, dtype=float)
    pw = pa @ Ta[:3, :3].T + Ta[:3, 3]
    db = np.asarray(depth_b, dtype=np.float64)[None]
    cam_b = np.array([_camera(K_b, db.shape[1:])])
    Tb = np.asarray(T_world_b, dtype=float)[None]
    seen = _seen_counts(pw, db, np.zeros(1, dtype=np.int64), cam_b, Tb, tol_m)
    return float(seen[0]) / len(pa)


# --- revisit episodes --------------------------------------------------------------------


@dataclass(frozen=True)
class Episode:
    """A run of consecutive revisiting keyframes: one place come back to, counted once."""

    first: int  # position of its first keyframe in the keyframe list
    last: int  # position of its last (inclusive)
    stamps: tuple[float, ...]  # the stamps of its keyframes, first to last
    revisits: tuple[int, ...]  # positions of the older keyframes its keyframes revisit
    best_overlap: float  # the largest overlap of one of its keyframes with an older one

    def __len__(self) -> int:
        return self.last - self.first + 1

    def contains(self, stamp: float, tol_s: float = STAMP_TOL_S) -> bool:
        """Whether a frame of this stamp falls within the episode's keyframes."""
        return self.stamps[0] - tol_s <= stamp <= self.stamps[-1] + tol_s

    def as_dict(self) -> dict:
        return {
            "first": self.first,
            "last": self.last,
            "keyframes": len(self),
            "stamp_first": self.stamps[0],
            "stamp_last": self.stamps[-1],
            "stamps": list(self.stamps),
            "revisits": list(self.revisits),
            "best_overlap": self.best_overlap,
        }


def revisit_overlaps(
    times: ArrayLike,
    poses_true: ArrayLike,
    depths: Sequence[ArrayLike],
    K: Intrinsics | ArrayLike | Sequence[Intrinsics],
    min_age_s: float = MIN_AGE_S,
    stride: int = 4,
    tol_m: float = DEPTH_TOL_M,
    max_distance_m: float = MAX_DISTANCE_M,
    max_angle_deg: float = MAX_ANGLE_DEG,
) -> dict[int, dict[int, float]]:
    """For each keyframe, its overlap with every keyframe ``min_age_s`` older that passes
    the prefilter (cameras closer than ``max_distance_m``, optical axes within
    ``max_angle_deg``): ``{i: {j: overlap}}``, only keyframes with candidates."""
    t = np.asarray(times, dtype=float)
    T = np.asarray(poses_true, dtype=float)
    n = len(t)
    if T.shape != (n, 4, 4) or len(depths) != n:
        raise ValueError(f"need one pose and one depth per time: {n}, {T.shape}, {len(depths)}")
    if n == 0:
        return {}
    Ks = list(K) if isinstance(K, Sequence) and not isinstance(K, Intrinsics) else [K] * n
    if len(Ks) != n:
        raise ValueError(f"{len(Ks)} intrinsics for {n} keyframes")
    shapes = {np.shape(d) for d in depths}
    if len(shapes) != 1:
        raise ValueError(f"depth maps of different sizes: {sorted(shapes)}")
    stack = np.stack([np.asarray(d, dtype=np.float32) for d in depths])
    cams = np.array([_camera(k, stack.shape[1:]) for k in Ks])
    positions, axes = T[:, :3, 3], T[:, :3, 2]
    cos_max = math.cos(math.radians(max_angle_deg))
    out: dict[int, dict[int, float]] = {}
    for i in range(n):
        cand = np.nonzero(
            (t <= t[i] - min_age_s)
            & (np.linalg.norm(positions - positions[i], axis=1) < max_distance_m)
            & (axes @ axes[i] > cos_max)
        )[0]
        if cand.size == 0:
            continue
        pa = _sample_points(stack[i], Ks[i], stride)
        if len(pa) == 0:
            continue
        pw = pa @ T[i, :3, :3].T + T[i, :3, 3]
        row: dict[int, float] = {}
        for start in range(0, cand.size, _BATCH):
            js = cand[start : start + _BATCH]
            seen = _seen_counts(pw, stack, js, cams, T, tol_m)
            row.update({int(j): float(s) / len(pa) for j, s in zip(js, seen, strict=True)})
        out[i] = row
    return out


def revisit_episodes(
    times: ArrayLike,
    poses_true: ArrayLike,
    depths: Sequence[ArrayLike],
    K: Intrinsics | ArrayLike | Sequence[Intrinsics],
    min_age_s: float = MIN_AGE_S,
    min_overlap: float = MIN_OVERLAP,
    stamps: ArrayLike | None = None,
    stride: int = 4,
    tol_m: float = DEPTH_TOL_M,
    max_distance_m: float = MAX_DISTANCE_M,
    max_angle_deg: float = MAX_ANGLE_DEG,
) -> list[Episode]:
    """The true revisits among keyframes, merged into episodes so that a loop detector that
    finds a place once is not charged for every keyframe spent there.

    ``times`` (s) date the keyframes for ``min_age_s``; ``stamps`` (default: ``times``) are
    what an episode records, to be matched with a run's loops (the source's stamps).
    ``poses_true`` are T_world_from_cam (OpenCV axes), ``depths`` metres with NaN for none,
    ``K`` one intrinsics for all or one per keyframe.
    """
    overlaps = revisit_overlaps(
        times, poses_true, depths, K, min_age_s, stride, tol_m, max_distance_m, max_angle_deg
    )
    n = len(np.asarray(times))
    stamps_arr = np.asarray(times if stamps is None else stamps, dtype=float)
    if len(stamps_arr) != n:
        raise ValueError(f"{len(stamps_arr)} stamps for {n} keyframes")
    revisiting = {
        i: {j: o for j, o in row.items() if o >= min_overlap} for i, row in overlaps.items()
    }
    revisiting = {i: row for i, row in revisiting.items() if row}
    episodes: list[Episode] = []
    i = 0
    while i < n:
        if i not in revisiting:
            i += 1
            continue
        last = i
        while last + 1 in revisiting:
            last += 1
        rows = [revisiting[k] for k in range(i, last + 1)]
        episodes.append(
            Episode(
                first=i,
                last=last,
                stamps=tuple(float(s) for s in stamps_arr[i : last + 1]),
                revisits=tuple(sorted({j for row in rows for j in row})),
                best_overlap=max(o for row in rows for o in row.values()),
            )
        )
        i = last + 1
    return episodes


# --- ground truth ------------------------------------------------------------------------


@dataclass(frozen=True)
class GroundTruth:
    """The true camera pose of every frame, found by the frame's stamp as the source gave
    it (a loop record names its frames so), or by capture time on the reference's clock."""

    stamps: FloatArray  # (N,) each frame's stamp, increasing
    times: FloatArray  # (N,) its capture time (the reference's stamp)
    poses: FloatArray  # (N, 4, 4) T_world_from_cam, OpenCV axes
    max_diff: float = MAX_DIFF_S

    def __post_init__(self) -> None:
        s = np.asarray(self.stamps, dtype=float).reshape(-1)
        t = np.asarray(self.times, dtype=float).reshape(-1)
        T = np.asarray(self.poses, dtype=float)
        if len(s) == 0 or t.shape != s.shape or T.shape != (len(s), 4, 4):
            raise ValueError(f"need N > 0 stamps, times and poses: {s.shape} {t.shape} {T.shape}")
        if np.any(np.diff(s) <= 0):
            raise ValueError("frame stamps must increase")
        object.__setattr__(self, "stamps", s)
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "poses", T)

    def index_of_stamps(self, stamps: ArrayLike, tol_s: float = STAMP_TOL_S) -> NDArray[np.int64]:
        """Frame index of each stamp; -1 where no frame has it."""
        q = np.atleast_1d(np.asarray(stamps, dtype=float))
        return _nearest_index(self.stamps, q, tol_s)

    def index_at_times(self, times: ArrayLike) -> NDArray[np.int64]:
        """Frame index nearest each capture time within ``max_diff``; -1 where none."""
        q = np.atleast_1d(np.asarray(times, dtype=float))
        order = np.argsort(self.times, kind="stable")
        idx = _nearest_index(self.times[order], q, self.max_diff)
        return np.where(idx >= 0, order[np.maximum(idx, 0)], -1)

    def frame_of(self, stamp: float | None, t: float | None = None) -> int:
        """The frame a loop's side names: by its stamp, else by its (IMU-clock) time."""
        if stamp is not None and np.isfinite(stamp):
            return int(self.index_of_stamps([stamp])[0])
        if t is not None and np.isfinite(t):
            return int(self.index_at_times([t])[0])
        return -1


def _nearest_index(sorted_ref: FloatArray, q: FloatArray, tol: float) -> NDArray[np.int64]:
    n = len(sorted_ref)
    j = np.clip(np.searchsorted(sorted_ref, q), 1, max(n - 1, 1))
    lo = np.maximum(j - 1, 0)
    hi = np.minimum(j, n - 1)
    best = np.where(np.abs(sorted_ref[lo] - q) <= np.abs(sorted_ref[hi] - q), lo, hi)
    return np.where(np.abs(sorted_ref[best] - q) <= tol, best, -1).astype(np.int64)


@dataclass(frozen=True)
class KeyframeViews:
    """The true views of chosen frames: what :func:`revisit_episodes` takes."""

    stamps: FloatArray
    times: FloatArray
    poses: FloatArray
    depths: list[NDArray[np.float32]] = field(repr=False)
    intrinsics: list[Intrinsics] = field(repr=False)

    def __len__(self) -> int:
        return len(self.stamps)

    def select(self, stamps: ArrayLike) -> KeyframeViews:
        """The views of these stamps, in their order: one read of a session serves every run
        of it, each with its own keyframes."""
        idx = _nearest_index(self.stamps, np.asarray(stamps, dtype=float).reshape(-1), STAMP_TOL_S)
        if np.any(idx < 0):
            raise ValueError(f"{int(np.sum(idx < 0))} stamps have no view here")
        return KeyframeViews(
            self.stamps[idx],
            self.times[idx],
            self.poses[idx],
            [self.depths[i] for i in idx],
            [self.intrinsics[i] for i in idx],
        )

    def episodes(self, **kwargs) -> list[Episode]:
        """:func:`revisit_episodes` of these views (its keyword arguments pass through)."""
        return revisit_episodes(
            self.times, self.poses, self.depths, self.intrinsics, stamps=self.stamps, **kwargs
        )


def _frames(source) -> Iterable[RgbdFrame]:
    """The source's frames, without decoding video where the source can skip it: only the
    depth and the stamps matter here."""
    try:
        events = source.events(decode_video=False)
    except TypeError:
        events = source.events()
    return (e for e in events if isinstance(e, RgbdFrame))


def _pair_with_reference(
    stamps: FloatArray, reference: Trajectory, metadata: Mapping
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(frame index, reference index) pairs: by order where the reference has one pose per
    frame (the simulator's, in capture order), else by time as ``iloco eval`` pairs them."""
    if len(reference) == len(stamps):
        lag = np.abs(stamps - reference.timestamps)
        if lag.max() <= MAX_ORDER_LAG_S:
            idx = np.arange(len(stamps))
            return idx, idx
    if metadata.get("timing") == "send":
        raise ValueError(
            f"{len(stamps)} frames and {len(reference)} reference poses, with send-time stamps: "
            f"not one pose per frame within {MAX_ORDER_LAG_S} s, and the stamps are not "
            "capture times to pair by"
        )
    i_ref, i_frame = associate(
        reference, Trajectory(stamps, np.broadcast_to(np.eye(4), (len(stamps), 4, 4))), MAX_DIFF_S
    )
    order = np.argsort(i_frame)
    return i_frame[order], i_ref[order]


def read_truth(
    source,
    keyframe_stamps: ArrayLike | None = None,
    every: int | None = 6,
) -> tuple[GroundTruth, KeyframeViews]:
    """The source's ground truth for every frame, and the true views (depth and pose) of
    its keyframes: those of ``keyframe_stamps`` (a run's), else every ``every``-th frame.

    One pass over the source's depth (the video is not decoded where the source allows).
    """
    wanted = None if keyframe_stamps is None else np.sort(np.asarray(keyframe_stamps, float))
    if wanted is None and (every is None or every < 1):
        raise ValueError("give keyframe_stamps or every >= 1")
    stamps: list[float] = []
    kept: dict[int, tuple[NDArray[np.float32], Intrinsics]] = {}
    for k, frame in enumerate(_frames(source)):
        stamps.append(frame.t)
        if frame.depth is None:
            continue
        if wanted is None:
            keep = k % every == 0
        else:
            keep = bool(_nearest_index(wanted, np.array([frame.t]), STAMP_TOL_S)[0] >= 0)
        if keep:
            kept[k] = (np.asarray(frame.depth, dtype=np.float32), frame.depth_intrinsics)
    reference = source.reference()
    if reference is None or len(reference) == 0:
        raise ValueError(f"{getattr(source, 'name', source)}: no reference trajectory")
    if not stamps:
        raise ValueError(f"{getattr(source, 'name', source)}: no frames")
    s = np.asarray(stamps)
    i_frame, i_ref = _pair_with_reference(s, reference, getattr(source, "metadata", {}) or {})
    truth = GroundTruth(s[i_frame], reference.timestamps[i_ref], reference.poses[i_ref])
    frame_to_truth = dict(zip(i_frame.tolist(), range(len(i_frame)), strict=True))
    chosen = sorted(k for k in kept if k in frame_to_truth)
    rows = [frame_to_truth[k] for k in chosen]
    views = KeyframeViews(
        stamps=truth.stamps[rows],
        times=truth.times[rows],
        poses=truth.poses[rows],
        depths=[kept[k][0] for k in chosen],
        intrinsics=[kept[k][1] for k in chosen],
    )
    if wanted is not None and len(views) < len(wanted):
        missing = len(wanted) - len(views)
        raise ValueError(f"{missing} of {len(wanted)} keyframe stamps name no frame with depth")
    return truth, views


# --- loops -------------------------------------------------------------------------------


def _stamp(loop: Mapping, side: str) -> float | None:
    value = loop.get(f"stamp_{side}")
    return None if value is None else float(value)


def _time(loop: Mapping, side: str) -> float | None:
    value = loop.get(f"t_{side}")
    return None if value is None else float(value)


def true_relative_pose(loop: Mapping, truth: GroundTruth) -> FloatArray:
    """The true ``T_match_from_query`` (camera frames) of a loop record."""
    iq = truth.frame_of(_stamp(loop, "query"), _time(loop, "query"))
    im = truth.frame_of(_stamp(loop, "match"), _time(loop, "match"))
    if iq < 0 or im < 0:
        side = "query" if iq < 0 else "match"
        raise ValueError(
            f"loop {loop.get('query')}->{loop.get('match')}: its {side} frame "
            f"(stamp {loop.get('stamp_' + side)}, t {loop.get('t_' + side)}) is not in the truth"
        )
    return invert_pose(truth.poses[im]) @ truth.poses[iq]


def loop_errors(loops: Sequence[Mapping], truth: GroundTruth) -> tuple[FloatArray, FloatArray]:
    """Per loop: how far its ``T_match_from_query`` is from the truth's, translation (m) and
    rotation (deg), the two a false loop is judged by."""
    trans, rot = np.zeros(len(loops)), np.zeros(len(loops))
    for k, loop in enumerate(loops):
        T_est = np.asarray(loop["T_match_from_query"], dtype=float)
        if T_est.shape != (4, 4):
            raise ValueError(f"loop {k}: T_match_from_query must be 4x4, not {T_est.shape}")
        E = invert_pose(true_relative_pose(loop, truth)) @ T_est
        trans[k] = float(np.linalg.norm(E[:3, 3]))
        rot[k] = float(np.degrees(rotation_angle(E[:3, :3])))
    return trans, rot


def _share(part: int, whole: int) -> float:
    return part / whole if whole else float("nan")


def _finite_or_none(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


@dataclass(frozen=True)
class LoopScore:
    """How a run's loop closures compare with the true revisits."""

    recall: float  # share of episodes with an accepted loop whose query is in it (NaN: none)
    precision: float  # share of accepted loops that are not false (NaN: none accepted)
    episodes: int
    detected_episodes: int
    accepted: int
    false: int
    removed: int
    #: Share of episodes with a right (not false) accepted loop in them: recall that a false
    #: loop cannot buy.
    recall_correct: float
    #: Accepted loops whose query keyframe is in no revisit episode.
    outside_episodes: int
    per_loop: list[dict] = field(default_factory=list)
    episode_list: list[Episode] = field(default_factory=list)

    def as_dict(self) -> dict:
        """JSON-ready (NaN shares as null)."""
        return {
            "recall": _finite_or_none(self.recall),
            "precision": _finite_or_none(self.precision),
            "recall_correct": _finite_or_none(self.recall_correct),
            "episodes": self.episodes,
            "detected_episodes": self.detected_episodes,
            "accepted": self.accepted,
            "false": self.false,
            "removed": self.removed,
            "outside_episodes": self.outside_episodes,
            "per_loop": self.per_loop,
            "episode_list": [e.as_dict() for e in self.episode_list],
        }


def score_loops(
    loops: Sequence[Mapping],
    truth: GroundTruth,
    episodes: Sequence[Episode],
    max_translation_m: float = MAX_TRANSLATION_M,
    max_rotation_deg: float = MAX_ROTATION_DEG,
) -> LoopScore:
    """Recall over ``episodes`` and precision over the accepted loops (``removed`` ones are
    scored per loop but count for neither).

    A loop is in an episode when its query stamp (else its ``t_query`` time, looked up in
    the truth) falls within the episode's keyframes: compute the episodes on the run's own
    keyframe stamps so that every query keyframe is one of them.
    """
    trans, rot = loop_errors(loops, truth)
    per_loop: list[dict] = []
    hit_any: set[int] = set()
    hit_right: set[int] = set()
    accepted = false = removed = outside = 0
    for loop, dt, dr in zip(loops, trans, rot, strict=True):
        is_false = bool(dt > max_translation_m or dr > max_rotation_deg)
        is_removed = bool(loop.get("removed", False))
        stamp = _stamp(loop, "query")
        if stamp is None:
            stamp = float(truth.stamps[truth.frame_of(None, _time(loop, "query"))])
        inside = [k for k, e in enumerate(episodes) if e.contains(stamp)]
        if is_removed:
            removed += 1
        else:
            accepted += 1
            false += is_false
            outside += not inside
            hit_any.update(inside)
            if not is_false:
                hit_right.update(inside)
        per_loop.append(
            {
                "query": loop.get("query"),
                "match": loop.get("match"),
                "stamp_query": stamp,
                "stamp_match": _stamp(loop, "match"),
                "method": loop.get("method"),
                "inliers": loop.get("inliers"),
                "removed": is_removed,
                "translation_error_m": float(dt),
                "rotation_error_deg": float(dr),
                "false": is_false,
                "episode": inside[0] if inside else None,
            }
        )
    n = len(episodes)
    return LoopScore(
        recall=_share(len(hit_any), n),
        precision=_share(accepted - false, accepted),
        episodes=n,
        detected_episodes=len(hit_any),
        accepted=accepted,
        false=false,
        removed=removed,
        recall_correct=_share(len(hit_right), n),
        outside_episodes=outside,
        per_loop=per_loop,
        episode_list=list(episodes),
    )


# --- run folders -------------------------------------------------------------------------


def run_loops(run_dir: str | Path) -> dict | None:
    """The loop section of a run folder's ``run.json`` (``fused.loops``); None without one
    or with loops off (``enabled: false``): such a run has no loops to score, not zero."""
    data = json.loads((Path(run_dir) / "run.json").read_text())
    fused = data.get("fused")
    loops = fused.get("loops") if isinstance(fused, dict) else None
    if not isinstance(loops, dict) or loops.get("enabled") is False:
        return None
    return loops


def score_run(
    run_dir: str | Path, truth: GroundTruth, views: KeyframeViews, **kwargs
) -> LoopScore | None:
    """:func:`score_loops` of a run folder's loops against episodes on ``views`` (read with
    the run's ``keyframe_stamps``); None when the run has no loop section."""
    section = run_loops(run_dir)
    if section is None:
        return None
    return score_loops(section.get("events", []), truth, views.episodes(), **kwargs)
