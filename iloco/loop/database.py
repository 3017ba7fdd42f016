"""Keyframes by their words: an inverted index that finds the pictures sharing words with one.

Why inverted: a query must not look at every keyframe of an hour-long session. Each word
keeps the list of the entries that hold it (with their weight there), so a query visits only
the postings of its own words, and its cost grows with the words it shares, not with the
entries stored. Each word's postings lie contiguously (a vector per word, doubled in place
when full), so a query reads them in order instead of chasing pointers across memory.

The score is DBoW2's L1 score between L1-normalised vectors,
``s = 1 - 0.5 * |v - w|_1 = 0.5 * sum over shared words (|v_i| + |w_i| - |v_i - w_i|)``:
1 for identical vectors, 0 for vectors with no word in common, and only shared words add to
it. Each match also reports how many words it shares with the query, which ORB-SLAM uses to
keep only the candidates sharing more than 0.8x the best candidate's words.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.loop.vocabulary import BowVector
from iloco.odometry.normals import jit_cached

__all__ = ["BowDatabase", "Match", "l1_score"]


@dataclass(frozen=True)
class Match:
    """A stored entry that shares words with a query: its L1 score and the words shared."""

    entry: int
    score: float
    shared_words: int


def l1_score(a: BowVector, b: BowVector) -> float:
    """DBoW2's L1 score of two L1-normalised vectors (0: no word in common, 1: the same)."""
    _, ia, ib = np.intersect1d(a.words, b.words, assume_unique=True, return_indices=True)
    va, vb = a.weights[ia], b.weights[ib]
    return float(0.5 * np.sum(np.abs(va) + np.abs(vb) - np.abs(va - vb)))


@jit_cached
def _add_postings(words, weights, entry, off, length, cap, p_entry, p_weight, used):
    # Append (entry, weight) to each word's vector; a full vector moves to the pool's end
    # with twice the room. The caller has made room for the worst case.
    for a in range(words.shape[0]):
        w = words[a]
        if length[w] == cap[w]:
            new_cap = max(4, 2 * cap[w])
            o = off[w]
            for t in range(length[w]):
                p_entry[used + t] = p_entry[o + t]
                p_weight[used + t] = p_weight[o + t]
            off[w] = used
            cap[w] = new_cap
            used += new_cap
        k = off[w] + length[w]
        p_entry[k] = entry
        p_weight[k] = weights[a]
        length[w] += 1
    return used


@jit_cached
def _room_needed(words, length, cap):
    extra = 0
    for a in range(words.shape[0]):
        w = words[a]
        if length[w] == cap[w]:
            extra += max(4, 2 * cap[w])
    return extra


@jit_cached
def _accumulate(words, weights, off, length, p_entry, p_weight, score, shared, touched):
    # Scores of every entry sharing a word; ``touched`` lists them (scratch reset by caller).
    nt = 0
    n_words = off.shape[0]
    for a in range(words.shape[0]):
        w = words[a]
        if w >= n_words:
            continue
        q = weights[a]
        o = off[w]
        for t in range(o, o + length[w]):
            e = p_entry[t]
            if shared[e] == 0:
                touched[nt] = e
                nt += 1
            shared[e] += 1
            v = p_weight[t]
            score[e] += 0.5 * (abs(q) + abs(v) - abs(q - v))
    return nt


@jit_cached
def _compact_kernel(off, length, cap, p_entry, p_weight, alive, new_entry, new_weight):
    # Pack each word's live postings into a vector of the next power of two (at least 4).
    used = 0
    for w in range(off.shape[0]):
        o, n = off[w], length[w]
        k = 0
        for t in range(o, o + n):
            if alive[p_entry[t]]:
                new_entry[used + k] = p_entry[t]
                new_weight[used + k] = p_weight[t]
                k += 1
        length[w] = k
        if k == 0:
            off[w] = 0
            cap[w] = 0
            continue
        c = 4
        while c < k:
            c *= 2
        off[w] = used
        cap[w] = c
        used += c
    return used


class BowDatabase:
    """Stored bags of words, found again by the words they share with a query.

    Entries are the caller's ids (keyframe ids, any ints). Thread-safe: one lock around
    each call (the loop closer adds and queries from its own thread while others read).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ids = np.zeros(64, np.int64)
        self._stamp = np.zeros(64, np.int64)  # the last query that touched each entry
        self._last_shared = np.zeros(64, np.int32)
        self._queries = 0
        self._n = 0
        self._index: dict[int, int] = {}
        self._bows: list[BowVector | None] = []
        self._alive = np.zeros(64, bool)
        self._score = np.zeros(64, np.float64)
        self._shared = np.zeros(64, np.int32)
        self._touched = np.zeros(64, np.int32)
        self._off = np.zeros(0, np.int64)
        self._len = np.zeros(0, np.int64)
        self._cap = np.zeros(0, np.int64)
        self._p_entry = np.zeros(1 << 16, np.int32)
        self._p_weight = np.zeros(1 << 16, np.float64)
        self._used = 0
        self._live_postings = 0
        self._n_alive = 0

    def __len__(self) -> int:
        return self._n_alive

    def __contains__(self, entry: object) -> bool:
        return entry in self._index

    def entries(self) -> list[int]:
        """The stored entries, in the order they were added."""
        with self._lock:
            return list(self._index)

    def bow(self, entry: int) -> BowVector:
        """The vector stored for ``entry`` (KeyError if none)."""
        bow = self._bows[self._index[entry]]
        if bow is None:  # cannot be: removed entries leave the index
            raise KeyError(entry)
        return bow

    def shared_words(self, entry: int, bow: BowVector | None = None) -> int:
        """How many words ``entry`` shares with ``bow``; without ``bow``, with the last
        query's vector, in O(1) (for a candidate's neighbours that the query did not
        return: 0 where it shared none)."""
        if bow is not None:
            return int(np.intersect1d(self.bow(entry).words, bow.words, assume_unique=True).size)
        i = self._index[entry]
        return int(self._last_shared[i]) if self._stamp[i] == self._queries else 0

    def score(self, a: BowVector | int, b: BowVector | int) -> float:
        """The L1 score of two vectors, each given as itself or as a stored entry."""
        va = a if isinstance(a, BowVector) else self.bow(a)
        vb = b if isinstance(b, BowVector) else self.bow(b)
        return l1_score(va, vb)

    # --- changes ---

    def add(self, entry: int, bow: BowVector) -> None:
        """Store ``bow`` as ``entry`` (a new id: ValueError if it is already there)."""
        entry = int(entry)
        words = np.ascontiguousarray(bow.words, dtype=np.int64)
        weights = np.ascontiguousarray(bow.weights, dtype=np.float64)
        if len(words) != len(weights):
            raise ValueError("a bag of words needs one weight per word")
        if len(words) and words.min() < 0:
            raise ValueError("word ids are never negative")
        with self._lock:
            if entry in self._index:
                raise ValueError(f"entry {entry} is already in the database")
            i = self._n
            self._grow_entries(i + 1)
            if len(words) and words.max() >= len(self._off):
                self._grow_words(int(words.max()) + 1)
            self._make_room(words)
            self._used = int(
                _add_postings(
                    words, weights, i, self._off, self._len, self._cap, self._p_entry,
                    self._p_weight, self._used,
                )
            )  # fmt: skip
            self._ids[i] = entry
            self._n += 1
            self._index[entry] = i
            self._bows.append(bow)
            self._alive[i] = True
            self._n_alive += 1
            self._live_postings += len(words)

    def remove(self, entry: int) -> None:
        """Forget ``entry`` (a culled keyframe; its id may be added again). Its postings are
        skipped, and dropped when the pool is packed."""
        with self._lock:
            i = self._index.pop(entry)
            self._alive[i] = False
            self._n_alive -= 1
            bow = self._bows[i]
            self._live_postings -= len(bow) if bow is not None else 0
            self._bows[i] = None

    # --- queries ---

    def query(
        self,
        bow: BowVector,
        max_results: int = 10,
        exclude: Callable[[int], bool] | Iterable[int] | None = None,
        min_score: float = 0.0,
        min_shared_ratio: float = 0.0,
    ) -> list[Match]:
        """The entries sharing words with ``bow``, best score first (ties: older first).

        ``exclude`` drops entries (a predicate, or a set of ids: e.g. the query's own
        covisible keyframes). ``min_shared_ratio`` keeps only entries sharing more than that
        fraction of the most words any kept entry shares (ORB-SLAM: 0.8).
        """
        words = np.ascontiguousarray(bow.words, dtype=np.int64)
        weights = np.ascontiguousarray(bow.weights, dtype=np.float64)
        with self._lock:
            nt = int(
                _accumulate(
                    words, weights, self._off, self._len, self._p_entry, self._p_weight,
                    self._score, self._shared, self._touched,
                )
            )  # fmt: skip
            cand = self._touched[:nt].copy()
            score = self._score[cand]
            shared = self._shared[cand]
            self._queries += 1
            self._stamp[cand] = self._queries
            self._last_shared[cand] = shared
            self._score[cand] = 0.0
            self._shared[cand] = 0
            keep = self._alive[cand]
            ids = self._ids[cand]
        predicate = None
        if callable(exclude):
            predicate = exclude
        elif exclude is not None:
            drop = np.fromiter((int(e) for e in exclude), np.int64)
            keep &= ~np.isin(ids, drop)
        cand, score, shared, ids = cand[keep], score[keep], shared[keep], ids[keep]
        # Best first; equal scores: the entry added first.
        order = np.lexsort((cand, -score))
        limit = max(int(max_results), 0)
        if predicate is not None:
            # Asked lazily, best first, unless the shared-words cut needs every candidate.
            everyone = min_shared_ratio > 0.0
            kept = []
            for k in order.tolist():
                if not everyone and (len(kept) >= limit or score[k] < min_score):
                    break
                if not predicate(int(ids[k])):
                    kept.append(k)
            order = np.asarray(kept, np.int64)
        if min_shared_ratio > 0.0 and len(order):
            # ORB-SLAM's cut: against the most words any candidate shares, whatever it scores.
            most = shared[order].max()
            order = order[shared[order] > min_shared_ratio * most]
        order = order[score[order] >= min_score][:limit]
        return [Match(int(ids[k]), float(score[k]), int(shared[k])) for k in order.tolist()]

    # --- storage ---

    def _grow_entries(self, n: int) -> None:
        cap = len(self._alive)
        if n <= cap:
            return
        more = max(n, 2 * cap) - cap
        self._alive = np.concatenate([self._alive, np.zeros(more, bool)])
        self._score = np.concatenate([self._score, np.zeros(more, np.float64)])
        self._shared = np.concatenate([self._shared, np.zeros(more, np.int32)])
        self._touched = np.concatenate([self._touched, np.zeros(more, np.int32)])
        self._ids = np.concatenate([self._ids, np.zeros(more, np.int64)])
        self._stamp = np.concatenate([self._stamp, np.zeros(more, np.int64)])
        self._last_shared = np.concatenate([self._last_shared, np.zeros(more, np.int32)])

    def _grow_words(self, n: int) -> None:
        more = max(n, 2 * len(self._off), 1024) - len(self._off)
        self._off = np.concatenate([self._off, np.zeros(more, np.int64)])
        self._len = np.concatenate([self._len, np.zeros(more, np.int64)])
        self._cap = np.concatenate([self._cap, np.zeros(more, np.int64)])

    def _make_room(self, words: NDArray[np.int64]) -> None:
        # Pack the pool when most of it is holes (moved vectors, removed entries), then make
        # room for the worst case of this add.
        if self._used > 4 * self._live_postings + 4096:
            self._compact()
        need = self._used + int(_room_needed(words, self._len, self._cap))
        cap = len(self._p_entry)
        if need <= cap:
            return
        more = max(need, 2 * cap) - cap
        self._p_entry = np.concatenate([self._p_entry, np.zeros(more, np.int32)])
        self._p_weight = np.concatenate([self._p_weight, np.zeros(more, np.float64)])

    def _compact(self) -> None:
        size = max(len(self._p_entry), 2 * self._live_postings + 4 * len(self._off))
        new_entry = np.zeros(size, np.int32)
        new_weight = np.zeros(size, np.float64)
        self._used = int(
            _compact_kernel(
                self._off, self._len, self._cap, self._p_entry, self._p_weight, self._alive,
                new_entry, new_weight,
            )
        )  # fmt: skip
        self._p_entry, self._p_weight = new_entry, new_weight
