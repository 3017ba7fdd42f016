"""The loop closer: keyframes in, verified and confirmed loops out (a worker's tenant).

For every keyframe with pictures, in order:

1. **place recognition**: with features, a bag of binary words (:mod:`iloco.loop.vocabulary`)
   queried in an inverted index (:mod:`iloco.loop.database`) for keyframes that are neither
   covisible with it nor younger than ``min_age_s``, kept as ORB-SLAM3 keeps them (sharing more
   than 0.8x the best candidate's words, scoring at least ``min_score_ratio`` of what its
   own neighbours score, scores summed over each candidate's neighbours, the best groups
   first); without colour, density images of the depth (:mod:`iloco.loop.geometric`);
2. **verification** (:mod:`iloco.loop.verify`): vision, then depth ICP, up to
   ``max_verified`` candidates, the first that passes wins;
3. **consistency**: a detection is confirmed when ``consistent_detections`` detections on
   query keyframes at most ``consistency_window_s`` apart agree (``_depth_s`` for the depth
   detector's, which asks once a submap): the odometry between the queries and between the
   matches carries one loop's relative pose onto the other's within
   ``consistency_tolerance``. Then every detection of the chain is handed out, and the next
   ``cooldown_s`` are not verified (the loop and the local map join them to the old place).
4. **nearby loops** (depth only; RTAB-Map's proximity detection): where the density images
   found nothing, each ``cooldown_s`` a keyframe is registered by depth ICP against the old
   keyframe nearest its view where the latest loop puts it (its relative pose carried on by
   the odometry; before any loop, where the odometry itself puts it). Within
   ``track_revisit_m`` of travel after a loop such a loop **follows** that revisit and is
   handed out at once; elsewhere it is a detection, confirmed as the detector's are. The
   density images ask once per submap (a handful of loops a lap, the first one a submap's
   length into the revisit); a revisit followed this way is tied to the old map all along,
   as vision's loops tie it. A revisit the pose graph refused a loop of is not followed
   further (:meth:`LoopCloser.verdict`).

Nothing here knows the pose graph: whether a loop fits it (chi-square, tilt) is judged where
the graph is (:class:`iloco.slam.loop_closing.LoopClosing`). The closer reads the keyframe
store in place (features in memory, pictures from disk), so a request is a keyframe index.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np
from numpy.typing import NDArray

from iloco.config import LoopClosingConfig
from iloco.geometry import invert_pose
from iloco.keyframes import Keyframe, KeyframeStore
from iloco.loop.verify import VerifiedLoop, verify_depth, verify_visual
from iloco.odometry.pose_solvers import relative_motion
from iloco.odometry.settings import IcpConfig, RgbdVoConfig

FloatArray = NDArray[np.float64]
log = logging.getLogger("iloco.loop")


@dataclass
class CloserStats:
    """What the closer did, for ``run.json``."""

    keyframes: int = 0
    queries: int = 0
    candidates: int = 0
    verified: int = 0
    confirmed: int = 0
    followed: int = 0
    unconfirmed: int = 0
    errors: int = 0
    rejections: dict[str, int] = field(default_factory=dict)
    query_ms: list[float] = field(default_factory=list)
    verify_ms: list[float] = field(default_factory=list)

    def reject(self, why: str) -> None:
        key = why.split(" (")[0].split(":")[0] if why else "unknown"
        self.rejections[key] = self.rejections.get(key, 0) + 1

    def as_dict(self) -> dict:
        def median(v: list[float]) -> float | None:
            return float(np.median(v)) if v else None

        return {
            "keyframes": self.keyframes,
            "queries": self.queries,
            "candidates": self.candidates,
            "verified": self.verified,
            "confirmed": self.confirmed,
            "followed": self.followed,
            "unconfirmed": self.unconfirmed,
            "errors": self.errors,
            "rejections": dict(self.rejections),
            "query_ms_median": median(self.query_ms),
            "query_ms_p95": float(np.percentile(self.query_ms, 95)) if self.query_ms else None,
            "verify_ms_median": median(self.verify_ms),
        }


def _view_cost(angle_deg, distance_m):
    """How far an old keyframe's view is from the query's, to rank them: the angle between
    their optical axes, 10 deg counting as much as a metre between the cameras."""
    return np.asarray(angle_deg) / 10.0 + np.asarray(distance_m)


class LoopCloser:
    """Loops for the keyframes of ``store`` (see the module docstring).

    ``up``: the world's up where it is gravity-aligned, or a callable giving it when first
    needed (None: the depth-only detector estimates its own).
    """

    def __init__(
        self,
        store: KeyframeStore,
        config: LoopClosingConfig,
        vo: RgbdVoConfig,
        icp: IcpConfig,
        up: FloatArray | Callable[[], FloatArray | None] | None = None,
    ) -> None:
        from iloco.loop.database import BowDatabase
        from iloco.loop.vocabulary import VocabularyError, default_vocabulary

        self.store = store
        self.config = config
        self.vo = vo
        self.icp = icp
        self.up = up
        #: The vocabulary (None: it could not be read, and vision finds no loops; said in
        #: the report).
        self.vocabulary = None
        self.vocabulary_error: str | None = None
        try:
            self.vocabulary = default_vocabulary()
            #: The trained words and those this session grows (RTAB-Map's incremental
            #: vocabulary): a thin default still tells real rooms apart.
            self.words = self.vocabulary.session()
        except VocabularyError as err:
            self.vocabulary_error = str(err)
            log.error("loop closing: no vocabulary (%s): loops from vision are off", err)
        self.database = BowDatabase()
        self._visual: list[int] = []  # keyframes in the database, in order
        self._places = None  # the depth-only detector, made for the first keyframe without features
        self._pending: list[VerifiedLoop] = []  # detections waiting for confirmation
        self._confirmed_queries: set[int] = set()
        self._last_confirmed_t = -np.inf
        self._before: int | None = None  # the keyframe's relocalise_before
        #: The latest loop handed out: the revisit it found is followed from it (depth only),
        #: and where it moves the odometry's world (identity before any).
        self._last_loop: VerifiedLoop | None = None
        self._T_loop_from_odom = np.eye(4)
        self._depth_keyframes: list[int] = []  # keyframes with depth, for nearby loops
        self._path: list[float] = []  # the odometry's path length to each keyframe
        #: Which revisit each loop handed out belongs to ((query, match) -> the query of the
        #: detection it was followed from), and the revisits the pose graph refused.
        self._revisit_of: dict[tuple[int, int], int] = {}
        self._refused: set[int] = set()
        self.stats = CloserStats()

    def handle(self, method: str, args: tuple):
        if method == "keyframe":
            try:
                return self.keyframe(*args)
            except Exception as err:  # one bad keyframe must not end the session's loops
                self.stats.errors += 1
                if self.stats.errors <= 3:
                    log.exception("loop closing failed on keyframe %s: %s", args[0], err)
                return []
        if method == "report":
            return self.report()
        if method == "verdict":
            return self.verdict(*args)
        raise ValueError(f"the loop closer has no request {method!r}")

    def report(self) -> dict:
        out = self.stats.as_dict()
        out["vocabulary"] = getattr(self.vocabulary, "id", None)
        if self.vocabulary is not None:
            out["words_grown"] = int(self.words.n_new_words)
            out["words_bytes"] = int(self.words.nbytes)
        if self.vocabulary_error:
            out["vocabulary_error"] = self.vocabulary_error
        if self._places is not None:
            out["depth_places"] = self._places.info
        return out

    @property
    def following(self) -> VerifiedLoop | None:
        """The loop whose revisit nearby loops follow now (None: none)."""
        return self._last_loop

    def verdict(self, query: int, match: int, accepted: bool) -> None:
        """What the pose graph made of loop ``query -> match``: a revisit with a loop it
        refused (its gates, or the optimisation) is not followed any further, and its depth
        detections confirm no others. It comes in the requests' order, so a run repeats."""
        revisit = self._revisit_of.get((int(query), int(match)))
        if accepted or revisit is None:
            return
        self._refused.add(revisit)
        # Its depth detections no longer confirm others. (Vision's stay: in the corridor a
        # true loop was confirmed by one the chi-square gate had refused, seed 0.)
        self._pending = [
            p
            for p in self._pending
            if p.method != "depth" or self._revisit_of.get((p.query, p.match)) != revisit
        ]
        last = self._last_loop
        if last is not None and self._revisit_of.get((last.query, last.match)) == revisit:
            self._follow(None)

    def _follow(self, loop: VerifiedLoop | None) -> None:
        """Follow the revisit ``loop`` found (None: none, and the odometry's world as it is)."""
        self._last_loop = loop
        if loop is None:
            self._T_loop_from_odom = np.eye(4)
            return
        pose = self.store.pose_online
        T_match = pose(loop.match) @ loop.T_match_from_query
        self._T_loop_from_odom = T_match @ invert_pose(pose(loop.query))

    # --- one keyframe ----------------------------------------------------------------------
    def keyframe(self, index: int, relocalise_before: int | None = None) -> list[VerifiedLoop]:
        """Keyframe ``index`` is in the store: the loops confirmed by it (often none).
        ``relocalise_before``: the tracker lost the map and started its own at this keyframe;
        every keyframe before it is a candidate, however recent (``min_age_s`` keeps the
        tracker's own recent past out; this is not it)."""
        self._before = relocalise_before
        last = self._last_loop
        if relocalise_before is not None and last is not None and last.query < relocalise_before:
            self._follow(None)  # the odometry since it crosses the loss: it carries nothing
        kf = self.store[index]
        if not kf.has_images:
            return []
        self.stats.keyframes += 1
        frame = self.store.frame(index)
        found: VerifiedLoop | None = None
        if kf.has_features:
            if self.vocabulary is not None:
                found = self._visual_loop(kf, frame)
        elif self.config.depth_only and frame.depth is not None:
            found = self._depth_loop(kf, frame) if self.config.depth_places else None
            followed = False
            if found is None:
                found, followed = self._nearby_loop(kf, frame)
            self._depth_keyframes.append(kf.index)
            if found is not None and followed:
                self._expire(index)
                found = replace(found, info={**found.info, "followed": True})
                return self._hand_out([found], followed=True)
        self._expire(index)
        if found is None:
            return []
        return self._confirm(found)

    def _visual_loop(self, kf: Keyframe, frame) -> VerifiedLoop | None:
        cfg = self.config
        t0 = time.perf_counter()
        bow = self.words.transform(kf.descriptors)
        candidates = self._candidates(kf, bow)
        self.database.add(kf.index, bow)
        self._visual.append(kf.index)
        self.stats.query_ms.append(1e3 * (time.perf_counter() - t0))
        if kf.t - self._last_confirmed_t < cfg.cooldown_s:
            return None
        return self._first_verified(
            [partial(self._verify_visual, kf, frame, m) for m in candidates[: cfg.max_verified]]
        )

    def _verify_visual(self, kf: Keyframe, frame, m: int) -> tuple[VerifiedLoop | None, str]:
        other, other_frame = self.store[m], self.store.frame(m)
        return verify_visual(kf, frame, other, other_frame, self.config, self.vo, self.icp)

    def _first_verified(self, attempts) -> VerifiedLoop | None:
        """The first verification that passes (each one timed, each failure counted)."""
        for attempt in attempts:
            self.stats.candidates += 1
            t1 = time.perf_counter()
            loop, why = attempt()
            self.stats.verify_ms.append(1e3 * (time.perf_counter() - t1))
            if loop is not None:
                self.stats.verified += 1
                return loop
            self.stats.reject(why)
        return None

    def _candidates(self, kf: Keyframe, bow) -> list[int]:
        """Keyframes that may show the same place, best first (ORB-SLAM3's selection)."""
        cfg = self.config
        if len(self._visual) < cfg.min_keyframes:
            return []
        self.stats.queries += 1
        t_max = kf.t - cfg.min_age_s
        excluded = set(kf.covisible)
        before = self._before

        def exclude(entry: int) -> bool:
            if entry in excluded:
                return True
            return self.store[entry].t > t_max and (before is None or entry >= before)

        matches = self.database.query(bow, max_results=50, exclude=exclude)
        if not matches:
            return []
        expected = self._neighbour_score(bow)
        best_shared = max(m.shared_words for m in matches)
        kept = {
            m.entry: m.score
            for m in matches
            if m.shared_words > 0.8 * best_shared and m.score >= cfg.min_score_ratio * expected
        }
        if not kept:
            return []
        # Scores summed over each candidate's neighbours (the keyframes just before and after
        # it: what it is covisible with); the best of each group represents it.
        groups = []
        for entry in kept:
            group = [e for e in kept if abs(e - entry) <= 2]
            total = sum(kept[e] for e in group)
            best = max(group, key=kept.get)
            groups.append((total, best))
        top = max(total for total, _ in groups)
        out: list[int] = []
        for total, best in sorted(groups, reverse=True):
            if total >= 0.75 * top and best not in out:
                out.append(best)
        return out

    def _neighbour_score(self, bow) -> float:
        """What the query scores against its own latest keyframes: a place revisited should
        look about as alike as the view a moment ago."""
        recent = self._visual[-3:]
        if not recent:
            return 0.0
        return float(max(self.database.score(bow, e) for e in recent))

    def _depth_loop(self, kf: Keyframe, frame) -> VerifiedLoop | None:
        from iloco.loop.geometric import DepthPlaceRecognizer

        cfg = self.config
        if self._places is None:
            up = self.up() if callable(self.up) else self.up
            self._places = DepthPlaceRecognizer(up=up)
        t0 = time.perf_counter()
        t_max = kf.t - cfg.min_age_s
        enough = len(self.store) >= cfg.min_keyframes
        candidates = self._places.add_keyframe(
            kf.index,
            kf.T_world_from_cam_online,
            frame.depth,
            frame.depth_intrinsics,
            frame.confidence,
            eligible=lambda i: enough and self.store[i].t <= t_max,
        )
        self.stats.query_ms.append(1e3 * (time.perf_counter() - t0))
        if candidates:
            self.stats.queries += 1
        if kf.t - self._last_confirmed_t < cfg.cooldown_s:
            return None
        return self._first_verified(
            [partial(self._verify_depth, kf, frame, c) for c in candidates[: cfg.max_verified]]
        )

    def _verify_depth(self, kf: Keyframe, frame, cand) -> tuple[VerifiedLoop | None, str]:
        """ICP of the query against the old keyframe that looks most like it: the density
        images match submaps (metres of travel), whose anchor keyframes may look elsewhere;
        the guess carries over to its neighbours by the odometry, locally exact. The first
        view ICP pins down in every direction wins, else the one it pins down best."""
        query = self.store[cand.query_index]
        qframe = frame if query.index == kf.index else self.store.frame(query.index)
        why = "no view of the place"
        best: VerifiedLoop | None = None
        for match, T_guess in self._views_of(cand):
            loop, why = verify_depth(
                query, qframe, match, self.store.frame(match.index), T_guess, self.config, self.icp
            )
            if loop is None:
                continue
            if loop.info["degenerate"] == 0:
                return loop, ""
            # Along a degenerate direction ICP keeps the density image's guess (5-25 cm
            # off): another view of the place may fix it.
            if best is None or loop.info["degenerate"] < best.info["degenerate"]:
                best = loop
        return (best, "") if best is not None else (None, why)

    def _nearby_loop(self, kf: Keyframe, frame) -> tuple[VerifiedLoop | None, bool]:
        """The old keyframe nearest keyframe ``kf``'s view where the latest loop (or, before
        any, the odometry) puts it, registered by depth ICP (module docstring, step 4), and
        whether it follows a revisit (within ``track_revisit_m`` of the latest loop: handed
        out at once) or is a detection of its own (confirmed as the detector's are)."""
        cfg = self.config
        if cfg.nearby_radius_m <= 0 or self._before is not None:
            return None, False  # relocalising: the odometry's world is not the map's
        if len(self.store) < cfg.min_keyframes or kf.t - self._last_confirmed_t < cfg.cooldown_s:
            return None, False
        last = self._last_loop
        followed = (
            last is not None
            and cfg.track_revisit_m > 0
            and self._travel(last.query, kf.index) <= cfg.track_revisit_m
        )
        T_pred = self._T_loop_from_odom @ self.store.pose_online(kf.index)
        views = self._nearby(kf, T_pred)
        loop = self._first_verified(
            [partial(self._verify_nearby, kf, frame, m, T) for m, T in views[: cfg.max_verified]]
        )
        return loop, followed

    def _nearby(self, kf: Keyframe, T_pred: FloatArray) -> list[tuple[Keyframe, FloatArray]]:
        """Old keyframes (``min_age_s``, not covisible) within ``nearby_radius_m`` of the
        predicted camera ``T_pred`` and looking within ``max_angle_deg`` of it, nearest view
        first, each with its guess ``T_kf_from_query``."""
        cfg = self.config
        t_max = kf.t - cfg.min_age_s
        old = [i for i in self._depth_keyframes if self.store[i].t <= t_max]
        old = [i for i in old if i not in kf.covisible]
        if not old:
            return []
        poses = np.array([self.store.pose_online(i) for i in old])
        dist = np.linalg.norm(poses[:, :3, 3] - T_pred[:3, 3], axis=1)
        cos = np.clip(poses[:, :3, 2] @ T_pred[:3, 2], -1.0, 1.0)
        angle = np.degrees(np.arccos(cos))
        near = np.flatnonzero((dist <= cfg.nearby_radius_m) & (angle <= cfg.nearby_angle_deg))
        order = near[np.argsort(_view_cost(angle[near], dist[near]))]
        return [(self.store[old[k]], invert_pose(poses[k]) @ T_pred) for k in order]

    def _verify_nearby(self, kf: Keyframe, frame, match: Keyframe, T_guess: FloatArray):
        loop, why = verify_depth(
            kf,
            frame,
            match,
            self.store.frame(match.index),
            T_guess,
            self.config,
            self.icp,
            max_degenerate=self.config.nearby_max_degenerate,
        )
        if loop is None:
            return None, why
        if loop.icp_overlap < self.config.nearby_min_overlap:
            return None, f"nearby: ICP overlap {loop.icp_overlap:.2f}"
        return replace(loop, info={**loop.info, "nearby": True}), ""

    def _travel(self, first: int, last: int) -> float:
        """The odometry's path length (m) from keyframe ``first`` to ``last``: from the path
        to each keyframe, kept as they come (a keyframe's odometry pose never changes), so
        a session that walks on long after its last loop does not sum it again each time."""
        path = self._path
        pose = self.store.pose_online
        for k in range(len(path), last + 1):
            step = np.linalg.norm(pose(k)[:3, 3] - pose(k - 1)[:3, 3]) if k else 0.0
            path.append(path[-1] + float(step) if k else 0.0)
        return path[last] - path[first]

    def _views_of(self, cand, window_s: float = 3.0, max_angle_deg: float = 35.0, most: int = 3):
        """Keyframes near the candidate's match (in time) whose camera the guess puts closest
        to the query's view, with the guess moved to each: ``[(keyframe, T_kf_from_query)]``."""
        anchor = self.store[cand.match_index]
        T_w_anchor = self.store.pose_online(anchor.index)
        scored = []
        lo = anchor.index
        while lo > 0 and anchor.t - self.store[lo - 1].t <= window_s:
            lo -= 1
        hi = anchor.index
        while hi + 1 < len(self.store) and self.store[hi + 1].t - anchor.t <= window_s:
            hi += 1
        for k in range(lo, hi + 1):
            other = self.store[k]
            if not other.has_images or other.index == cand.query_index:
                continue
            T = invert_pose(self.store.pose_online(k)) @ T_w_anchor @ cand.T_match_from_query
            angle = float(np.degrees(np.arccos(np.clip(T[2, 2], -1.0, 1.0))))
            if angle <= max_angle_deg:
                scored.append((float(_view_cost(angle, np.linalg.norm(T[:3, 3]))), k, T))
        scored.sort(key=lambda s: s[0])
        return [(self.store[k], T) for _, k, T in scored[:most]]

    # --- consistency -----------------------------------------------------------------------
    def _confirm(self, loop: VerifiedLoop) -> list[VerifiedLoop]:
        """Add ``loop`` to the pending detections; the chain it completes, if it does."""
        cfg = self.config
        agreeing = [p for p in self._pending if self._agree(p, loop)]
        self._pending.append(loop)
        if len(agreeing) + 1 < cfg.consistent_detections:
            return []
        chain = [*agreeing, loop]
        self._pending = [p for p in self._pending if p not in chain]
        return self._hand_out(chain)

    def _hand_out(self, chain: list[VerifiedLoop], followed: bool = False) -> list[VerifiedLoop]:
        """The loops of a confirmed ``chain`` (the last one latest; ``followed``: one loop
        that follows the latest revisit) not handed out before; its latest stays pending
        (the next detections may lean on it) and is the revisit followed from now on."""
        loop = chain[-1]
        last = self._last_loop
        revisit = self._revisit_of[(last.query, last.match)] if followed and last else loop.query
        out = [p for p in chain if p.query not in self._confirmed_queries]
        for p in out:
            self._confirmed_queries.add(p.query)
            self._revisit_of[(p.query, p.match)] = revisit
        self._pending.append(loop)
        self._follow(None if revisit in self._refused else loop)
        self.stats.confirmed += len(out)
        if followed:
            self.stats.followed += len(out)
        self._last_confirmed_t = max(self._last_confirmed_t, self.store[loop.query].t)
        return out

    def _agree(self, a: VerifiedLoop, b: VerifiedLoop) -> bool:
        """Whether two detections tell one story: the odometry between their queries and
        between their matches carries ``a``'s relative pose onto ``b``'s."""
        dt_s = self.store[b.query].t - self.store[a.query].t
        if b.query == a.query or dt_s > self._window_s(b):
            return False
        pose = self.store.pose_online
        T_ma_mb = invert_pose(pose(a.match)) @ pose(b.match)
        T_qa_qb = invert_pose(pose(a.query)) @ pose(b.query)
        predicted = invert_pose(T_ma_mb) @ a.T_match_from_query @ T_qa_qb
        dt, dr = relative_motion(predicted, b.T_match_from_query)
        tol_m, tol_deg = self.config.consistency_tolerance
        return dt <= tol_m and np.degrees(dr) <= tol_deg

    def _window_s(self, loop: VerifiedLoop) -> float:
        if loop.method == "depth":
            return self.config.consistency_window_depth_s
        return self.config.consistency_window_s

    def _expire(self, index: int) -> None:
        t = self.store[index].t
        keep = []
        for p in self._pending:
            if t - self.store[p.query].t <= self._window_s(p):
                keep.append(p)
            elif p.query not in self._confirmed_queries:
                self.stats.unconfirmed += 1
        self._pending = keep
