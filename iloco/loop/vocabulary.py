"""A vocabulary of binary words over ORB descriptors, for recognising places (bag of words).

Why a tree: a keyframe's 1000 descriptors must each find their nearest word among 10^5 in
well under a millisecond. A hierarchical k-medians tree (DBoW2's design) answers in
``levels * branching`` Hamming distances per descriptor instead of ``n_words``. The centres
are bitwise majorities (the medians of Hamming space) and the tree is trained once, offline
(:mod:`iloco.loop.train`), on pictures no test scene uses.

Why TF-IDF: a word seen in every training picture says nothing about *where* the camera is;
``idf = log(N_images / n_images_with_word)`` weighs the rare words up. Vectors are L1-normalised
so that DBoW2's L1 score (:mod:`iloco.loop.database`) lies in [0, 1].

Growing words (:class:`SessionVocabulary`, after RTAB-Map's incremental vocabulary): a
vocabulary trained on a few dozen pictures quantises what it never saw coarsely; in a
session, a descriptor farther than ``grow_distance`` bits from its leaf founds a new word,
so that the descriptors of a real room get words of their own. The trained tree is never
changed: new words live in the session object, take ids after the tree's, and weigh by the
session's counts. **On by default** (``Vocabulary.session()``), by measurement
(``bench/bench_bow.py``: 1000 keyframes, revisits of test textures and of real pictures):
growing at 65 bits raised real pictures' recall@1 from 0.82 to 0.86 (96 revisits; 0.81 to
0.90 over 192) and left the test textures' alone (0.73), for ~1.2 ms more per keyframe at
1000 keyframes (2.1 ms with the query, p95 5.8) and ~300 bytes per grown word (~120 words
per keyframe, 41 MB at 1000 keyframes; at most ``max_new_words``).
:meth:`Vocabulary.transform` itself never grows words.

Why words are shared so rarely: two views of one corner (descriptors < 50 bits apart) reach
the same leaf of a 10 x 4 tree 17% of the time only (75% the same node at depth 1, 50% at
depth 2), as greedy descent in Hamming space goes; a place is recognised by the many
features that do, against the few that two unrelated pictures share by chance.
"""

from __future__ import annotations

import hashlib
import json
import threading
import zipfile
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from iloco.odometry.normals import jit_cached

__all__ = [
    "DEFAULT_BRANCHING",
    "DEFAULT_GROW_DISTANCE",
    "DEFAULT_LEVELS",
    "FORMAT_VERSION",
    "BowVector",
    "SessionVocabulary",
    "Vocabulary",
    "VocabularyError",
    "default_vocabulary",
    "hamming",
    "majority_centre",
]

#: Version of the ``.npz`` layout that :meth:`Vocabulary.save` writes.
FORMAT_VERSION = 1
#: Children per node and depth of the tree: 10 x 5, ~10^5 words (3.4 MB). Measured with
#: ``bench/bench_bow.py`` on revisits of real pictures, the best place's score over the best
#: other picture's had a median of 1.17-1.19 (two training seeds) with 10^5 words, 1.08 with
#: 10^4 (10 x 4) and 1.02 with 10^3 (10 x 3); the share of revisits finding their place first
#: was 0.80-0.81 against 0.74-0.81 and 0.68 (32 x 3 and 6 x 6: between). Transform of 1000
#: descriptors costs ~0.5 ms against ~0.2 ms for 10^4 words.
DEFAULT_BRANCHING = 10
DEFAULT_LEVELS = 5
#: Hamming distance (bits) to its leaf beyond which a descriptor founds a new word in a
#: session. On ORB of real pictures the nearest of 10^5 leaves lies 45-57 bits away (median),
#: and two views of one corner differ by ~35 bits (median, among pairs under 50). Measured
#: (real recall@1, ms per keyframe at ~1000 keyframes): 50 bits 0.95, 20 ms; 55: 0.91, 9 ms;
#: 60: 0.90, 4-5 ms; 65: 0.90, 2-3 ms; 70: 0.84, 1 ms; off: 0.81, 1 ms.
DEFAULT_GROW_DISTANCE = 65
#: Hash tables over a session's grown words, and the bits that key each (see
#: :class:`SessionVocabulary`).
LSH_TABLES = 16
LSH_BITS = 13
_LSH_SEED = 0x1C0C0
#: A grown word is compared in full only when 32 of its bits differ from the descriptor's in
#: at most this many: a word within 60 bits passes ~88% of the time, one within 35 bits
#: ~99.9%, a random one 2.6%, so most entries of a key are dismissed without reading them.
_SKETCH_MAX = 10
#: Entries per chunk of a hash table's list (a cache line of ids and sketches).
_CHUNK = 8
#: Bits per descriptor (ORB: 32 bytes).
DESCRIPTOR_BYTES = 32

_SHIPPED = Path(__file__).resolve().parent / "data" / "vocabulary.npz"
_FIELDS = ("id", "centres", "parent", "idf", "n_images", "branching", "levels", "meta")


class VocabularyError(ValueError):
    """A vocabulary file that cannot be used: truncated, corrupt, or of another version."""


@dataclass(frozen=True, eq=False)
class BowVector:
    """One picture as words: ``words`` sorted unique (int32), ``weights`` their TF-IDF,
    L1-normalised (float64, positive); ``descriptor_words`` the word of each descriptor, in
    the input's order (the direct index: descriptors that share a word or node are the only
    candidate matches between two pictures)."""

    words: NDArray[np.int32]
    weights: NDArray[np.float64]
    descriptor_words: NDArray[np.int32]

    def __len__(self) -> int:
        return int(self.words.shape[0])


# --- Hamming space -----------------------------------------------------------------------


def _as_u64(descriptors: NDArray[np.uint8]) -> NDArray[np.uint64]:
    d = np.ascontiguousarray(descriptors, dtype=np.uint8)
    if d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"descriptors must be uint8 (N, {DESCRIPTOR_BYTES}), not {d.shape}")
    return d.view(np.uint64)


def hamming(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> NDArray[np.int64]:
    """Bits that differ between rows of ``a`` (N, 32) and ``b`` (N, 32) or one row (32,)."""
    a64 = _as_u64(np.atleast_2d(a))
    b64 = _as_u64(np.atleast_2d(b))
    return np.bitwise_count(a64 ^ b64).sum(axis=1, dtype=np.int64)


def majority_centre(descriptors: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The bitwise majority (ties: 0) of a set: the point minimising the summed Hamming
    distance to it, the k-medians centre of binary descriptors."""
    d = np.ascontiguousarray(descriptors, dtype=np.uint8)
    if len(d) == 0:
        raise ValueError("the majority of no descriptors is undefined")
    bits = np.unpackbits(d, axis=1)
    return np.packbits(2 * bits.sum(axis=0, dtype=np.int64) > len(d))


@jit_cached
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return np.int64((x * np.uint64(0x0101010101010101)) >> np.uint64(56))


@jit_cached
def _distance(a, i, b, j):
    return (
        _popcount(a[i, 0] ^ b[j, 0])
        + _popcount(a[i, 1] ^ b[j, 1])
        + _popcount(a[i, 2] ^ b[j, 2])
        + _popcount(a[i, 3] ^ b[j, 3])
    )


# --- training kernels --------------------------------------------------------------------


@jit_cached
def _assign(x, centres):
    n, k = x.shape[0], centres.shape[0]
    labels = np.empty(n, np.int32)
    dist = np.empty(n, np.int64)
    for i in range(n):
        best, bd = 0, 1 << 30
        for c in range(k):
            d = _distance(x, i, centres, c)
            if d < bd:
                best, bd = c, d
        labels[i] = best
        dist[i] = bd
    return labels, dist


@jit_cached
def _majority(x8, labels, k):
    # Byte histograms per cluster (32 adds per descriptor, not 256), then bit counts.
    n = x8.shape[0]
    hist = np.zeros((k, 32, 256), np.int64)
    size = np.zeros(k, np.int64)
    for i in range(n):
        c = labels[i]
        size[c] += 1
        for j in range(32):
            hist[c, j, x8[i, j]] += 1
    out = np.zeros((k, 32), np.uint8)
    for c in range(k):
        for j in range(32):
            byte = 0
            for b in range(8):
                ones = 0
                for v in range(256):
                    if (v >> (7 - b)) & 1:
                        ones += hist[c, j, v]
                if 2 * ones > size[c]:
                    byte |= 1 << (7 - b)
            out[c, j] = byte
    return out, size


@jit_cached
def _kmeanspp(x, k, draws):
    # k-means++ in Hamming space: each next centre drawn with probability ~ D(x)^2.
    n = x.shape[0]
    chosen = np.empty(k, np.int64)
    chosen[0] = min(int(draws[0] * n), n - 1)
    nearest = np.empty(n, np.float64)
    for i in range(n):
        nearest[i] = _distance(x, i, x, chosen[0])
    m = 1
    for c in range(1, k):
        total = 0.0
        for i in range(n):
            total += nearest[i] * nearest[i]
        if total <= 0.0:
            break
        target = draws[c] * total
        acc = 0.0
        pick = n - 1
        for i in range(n):
            acc += nearest[i] * nearest[i]
            if acc > target:
                pick = i
                break
        chosen[m] = pick
        m += 1
        for i in range(n):
            d = _distance(x, i, x, pick)
            if d < nearest[i]:
                nearest[i] = d
    return chosen[:m].copy()


def _kmedians(
    x8: NDArray[np.uint8], k: int, rng: np.random.Generator, iterations: int
) -> NDArray[np.int32]:
    """Cluster labels 0..m-1 (m <= k) of ``x8`` (more than ``k`` rows) after k-medians."""
    x = x8.view(np.uint64)
    seeds = _kmeanspp(x, k, rng.random(k))
    centres = np.ascontiguousarray(x8[seeds])
    labels = np.full(len(x8), -1, np.int32)
    for _ in range(iterations):
        new, _ = _assign(x, centres.view(np.uint64))
        if np.array_equal(new, labels):
            break
        labels = new
        centres, size = _majority(x8, labels, len(centres))
        centres = np.ascontiguousarray(centres[size > 0])  # empty clusters are dropped
    labels, _ = _assign(x, centres.view(np.uint64))
    # Dense labels (a centre may end up nearest to nothing).
    _, labels = np.unique(labels, return_inverse=True)
    return labels.astype(np.int32)


# --- lookup kernels ----------------------------------------------------------------------


@jit_cached
def _descend(x, centres, first_child, n_children, node_word, words, dist):
    for i in range(x.shape[0]):
        node = 0
        bd = 0
        while n_children[node] > 0:
            start = first_child[node]
            best, bd = start, 1 << 30
            for c in range(start, start + n_children[node]):
                d = _distance(x, i, centres, c)
                if d < bd:
                    best, bd = c, d
            node = best
        words[i] = node_word[node]
        dist[i] = bd


@jit_cached
def _lsh_key(x, i, words, shifts, t):
    key = 0
    for j in range(words.shape[1]):
        key |= np.int64((x[i, words[t, j]] >> shifts[t, j]) & np.uint64(1)) << j
    return key


@jit_cached
def _sketch(x, i, t):
    # 32 bits of the descriptor (a different quarter per table), stored beside each entry.
    return x[i, t & 3] & np.uint64(0xFFFFFFFF)


@jit_cached
def _grow(x, dist, words, grow, learn, n_base, bit_words, bit_shifts, sketch_max, centres,
          leaf_of, head, fill, chunk_id, chunk_sketch, chunk_next, n_chunks, n_new):  # fmt: skip
    # Descriptors far from their leaf: the nearest grown word that shares an LSH key with
    # them (and is closer than the leaf), else, beyond ``grow`` and learning, a new word.
    # Each (table, key) holds a list of chunks, newest first; only the newest is partly
    # full. The caller has made room for every descriptor to found a word.
    tables, size = head.shape[0], chunk_id.shape[1]
    for i in range(x.shape[0]):
        if dist[i] <= grow:
            continue
        best, bd = -1, dist[i]
        for t in range(tables):
            k = _lsh_key(x, i, bit_words, bit_shifts, t)
            sk = _sketch(x, i, t)
            c = head[t, k]
            n = fill[t, k]
            while c >= 0:
                for e in range(n):
                    ds = _popcount(sk ^ np.uint64(chunk_sketch[c, e]))
                    if ds > sketch_max or ds >= bd:
                        continue
                    j = chunk_id[c, e]
                    d = _distance(x, i, centres, j)
                    if d < bd:
                        best, bd = j, d
                c = chunk_next[c]
                n = size
        if bd > grow and learn and n_new < centres.shape[0]:
            for w in range(4):
                centres[n_new, w] = x[i, w]
            leaf_of[n_new] = words[i]
            for t in range(tables):
                k = _lsh_key(x, i, bit_words, bit_shifts, t)
                if head[t, k] < 0 or fill[t, k] == size:
                    chunk_next[n_chunks] = head[t, k]
                    head[t, k] = n_chunks
                    fill[t, k] = 0
                    n_chunks += 1
                c = head[t, k]
                chunk_id[c, fill[t, k]] = n_new
                chunk_sketch[c, fill[t, k]] = np.uint32(_sketch(x, i, t))
                fill[t, k] += 1
            best = n_new
            n_new += 1
        if best >= 0:
            words[i] = n_base + best
    return n_chunks, n_new


@jit_cached
def _bow(words, idf, seen, total):
    # Sorted unique words, their counts x idf, zero weights dropped, L1-normalised. Words
    # past the trained ones (grown) weigh log(total / seen).
    n, n_base = words.shape[0], idf.shape[0]
    order = np.sort(words)
    out_w = np.empty(n, np.int32)
    out_v = np.empty(n, np.float64)
    m = 0
    norm = 0.0
    i = 0
    while i < n:
        w = order[i]
        j = i
        while j < n and order[j] == w:
            j += 1
        if w < n_base:
            v = (j - i) * idf[w]
        else:
            v = (j - i) * np.log(total / max(seen[w - n_base], 1))
        if v > 0.0:
            out_w[m] = w
            out_v[m] = v
            norm += v
            m += 1
        i = j
    if norm > 0.0:
        for a in range(m):
            out_v[a] /= norm
    return out_w[:m].copy(), out_v[:m].copy()


_NO_SEEN = np.zeros(0, np.int64)


# --- the vocabulary ----------------------------------------------------------------------


class Vocabulary:
    """A trained tree of binary words with their idf weights; immutable once made.

    Nodes are stored breadth first (node 0 the root, which has no centre), so each node's
    children are contiguous: ``first_child[n] .. first_child[n] + n_children[n]``. Leaves are
    the words, numbered in node order.
    """

    def __init__(
        self,
        centres: NDArray[np.uint8],
        parent: NDArray[np.int32],
        idf: NDArray[np.float64],
        n_images: int,
        branching: int,
        levels: int,
        meta: dict | None = None,
    ) -> None:
        self.centres = np.ascontiguousarray(centres, dtype=np.uint8)
        self.parent = np.ascontiguousarray(parent, dtype=np.int32)
        n_nodes = len(self.parent)
        if self.centres.shape != (n_nodes, DESCRIPTOR_BYTES):
            raise VocabularyError(f"vocabulary: centres {self.centres.shape} for {n_nodes} nodes")
        if n_nodes < 2 or self.parent[0] != -1 or np.any(self.parent[1:] >= np.arange(1, n_nodes)):
            raise VocabularyError("vocabulary: the nodes are not a breadth-first tree")
        if np.any(self.parent[1:] < 0) or np.any(np.diff(self.parent[1:]) < 0):
            raise VocabularyError("vocabulary: the nodes are not a breadth-first tree")
        self.n_children = np.bincount(self.parent[1:], minlength=n_nodes).astype(np.int32)
        self.first_child = np.zeros(n_nodes, np.int32)
        has = self.n_children > 0
        self.first_child[has] = np.searchsorted(self.parent[1:], np.flatnonzero(has)) + 1
        self.word_node = np.flatnonzero(~has).astype(np.int32)
        self.node_word = np.full(n_nodes, -1, np.int32)
        self.node_word[self.word_node] = np.arange(len(self.word_node), dtype=np.int32)
        self.idf = np.ascontiguousarray(idf, dtype=np.float64)
        if self.idf.shape != (len(self.word_node),) or not np.all(np.isfinite(self.idf)):
            raise VocabularyError(
                f"vocabulary: idf {self.idf.shape} (finite?) for {len(self.word_node)} words"
            )
        self.depth = np.zeros(n_nodes, np.int32)
        while True:  # one pass per level (parents come before their children)
            depth = np.concatenate([[0], self.depth[self.parent[1:]] + 1]).astype(np.int32)
            if np.array_equal(depth, self.depth):
                break
            self.depth = depth
        self.n_images = int(n_images)
        self.branching = int(branching)
        self.levels = int(levels)
        self.meta = dict(meta or {})
        self.id = _content_id(self.centres, self.parent, self.idf, self.n_images)
        self._centres64 = self.centres.view(np.uint64)
        for a in (self.centres, self.parent, self.idf, self.node_word, self.word_node):
            a.setflags(write=False)

    def __repr__(self) -> str:
        return (
            f"Vocabulary(id={self.id}, words={self.n_words}, k={self.branching}, "
            f"L={self.levels}, images={self.n_images})"
        )

    @property
    def n_words(self) -> int:
        return int(self.word_node.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.parent.shape[0])

    # --- lookup ---

    def quantise(
        self, descriptors: NDArray[np.uint8]
    ) -> tuple[NDArray[np.int32], NDArray[np.int64]]:
        """The leaf word of each descriptor and its Hamming distance to that word's centre."""
        x = _as_u64(descriptors)
        words = np.empty(len(x), np.int32)
        dist = np.empty(len(x), np.int64)
        if len(x):
            _descend(
                x, self._centres64, self.first_child, self.n_children, self.node_word, words, dist
            )
        return words, dist

    def transform(self, descriptors: NDArray[np.uint8]) -> BowVector:
        """The picture's bag of (trained) words."""
        words, _ = self.quantise(descriptors)
        w, v = _bow(words, self.idf, _NO_SEEN, 1.0)
        return BowVector(w, v, words)

    def nodes(self, words: NDArray[np.int32], depth: int) -> NDArray[np.int32]:
        """The ancestor at ``depth`` (1: a child of the root) of each word's leaf, or the leaf
        itself where it is shallower: descriptors under one node are the candidate matches
        of a picture pair (ORB-SLAM matches per node a few levels above the leaves)."""
        if depth < 1:
            raise ValueError("depth must be at least 1 (the root's children)")
        node = self.word_node[np.asarray(words, np.int64)]
        for _ in range(int(self.depth.max()) - depth):
            deeper = self.depth[node] > depth
            node = np.where(deeper, self.parent[node], node)
        return node.astype(np.int32)

    def session(self, grow_distance: int | None = DEFAULT_GROW_DISTANCE) -> SessionVocabulary:
        """A session's view of this vocabulary, which grows words beyond ``grow_distance``
        bits from the tree (None: never; see the module's notes for the default)."""
        return SessionVocabulary(self, grow_distance)

    # --- training ---

    @classmethod
    def train(
        cls,
        images: list[NDArray[np.uint8]],
        branching: int = DEFAULT_BRANCHING,
        levels: int = DEFAULT_LEVELS,
        seed: int = 0,
        iterations: int = 10,
        meta: dict | None = None,
    ) -> Vocabulary:
        """A tree over the descriptors of ``images`` (one (N_i, 32) array per picture), with
        idf from the same pictures. The same inputs and ``seed`` give the same vocabulary."""
        if branching < 2 or levels < 1:
            raise ValueError("branching must be at least 2 and levels at least 1")
        arrays = [np.ascontiguousarray(d, np.uint8).reshape(-1, DESCRIPTOR_BYTES) for d in images]
        data = np.concatenate(arrays) if arrays else np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
        if len(data) == 0:
            raise ValueError("no descriptors to train a vocabulary on")
        image_of = np.repeat(np.arange(len(arrays)), [len(a) for a in arrays])
        centres, parent = _build_tree(data, branching, levels, seed, iterations)
        n_leaves = int(np.sum(_leaf_mask(parent)))
        vocab = cls(centres, parent, np.zeros(n_leaves), 1, branching, levels)
        # idf from the final tree's assignment of the training descriptors (as a query sees it).
        words, _ = vocab.quantise(data)
        pairs = np.unique(words.astype(np.int64) * len(arrays) + image_of)
        seen = np.bincount(pairs // len(arrays), minlength=vocab.n_words)
        idf = np.log(len(arrays) / np.maximum(seen, 1))
        meta = {
            "seed": int(seed),
            "iterations": int(iterations),
            "descriptors": len(data),
            **(meta or {}),
        }
        return cls(centres, parent, idf, len(arrays), branching, levels, meta)

    # --- files ---

    def save(self, path: str | Path) -> Path:
        """Write the vocabulary as ``.npz`` (compressed), named by its content id inside."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            np.savez_compressed(
                f,
                format_version=np.int64(FORMAT_VERSION),
                id=np.str_(self.id),
                centres=self.centres,
                parent=self.parent,
                idf=self.idf,
                n_images=np.int64(self.n_images),
                branching=np.int64(self.branching),
                levels=np.int64(self.levels),
                meta=np.str_(json.dumps(self.meta, sort_keys=True)),
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> Vocabulary:
        """The vocabulary in ``path``; :class:`VocabularyError` if it cannot be trusted."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                version = int(z["format_version"])
                if version != FORMAT_VERSION:
                    raise VocabularyError(
                        f"{path}: vocabulary format {version}, this iloco reads {FORMAT_VERSION}"
                    )
                fields = {name: z[name] for name in _FIELDS}
        except VocabularyError:
            raise
        except FileNotFoundError:
            raise VocabularyError(f"{path}: no such vocabulary file") from None
        except (OSError, ValueError, TypeError, KeyError, EOFError, zipfile.BadZipFile,
                zlib.error) as err:  # fmt: skip
            raise VocabularyError(
                f"{path}: not a readable vocabulary file ({_one_line(err)})"
            ) from None
        try:
            vocab = cls(
                fields["centres"],
                fields["parent"],
                fields["idf"],
                int(fields["n_images"]),
                int(fields["branching"]),
                int(fields["levels"]),
                json.loads(str(fields["meta"])),
            )
        except VocabularyError as err:
            raise VocabularyError(f"{path}: {err}") from None
        except (ValueError, TypeError, IndexError) as err:
            raise VocabularyError(f"{path}: inconsistent vocabulary ({_one_line(err)})") from None
        if vocab.id != str(fields["id"]):
            raise VocabularyError(
                f"{path}: content does not match its id {fields['id']} (corrupt file)"
            )
        return vocab


@lru_cache(maxsize=1)
def default_vocabulary() -> Vocabulary:
    """The vocabulary shipped with iloco (``iloco vocab train --seed 0``), loaded once."""
    return Vocabulary.load(_SHIPPED)


def _one_line(err: Exception) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _leaf_mask(parent: NDArray[np.int32]) -> NDArray[np.bool_]:
    return np.bincount(parent[1:], minlength=len(parent)) == 0


def _content_id(centres, parent, idf, n_images: int) -> str:
    """A short hash of what decides every lookup: a saved map names its vocabulary by it."""
    h = hashlib.sha256()
    h.update(f"iloco-vocabulary-v{FORMAT_VERSION}:{n_images}:".encode())
    for a in (centres, parent, np.asarray(idf, "<f8")):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _build_tree(
    data: NDArray[np.uint8], branching: int, levels: int, seed: int, iterations: int
) -> tuple[NDArray[np.uint8], NDArray[np.int32]]:
    """Centres and parents of a breadth-first k-medians tree over ``data``."""
    rng = np.random.default_rng(seed)
    centres = [np.zeros(DESCRIPTOR_BYTES, np.uint8)]
    parent = [-1]
    # Breadth first: a FIFO of (node, descriptors under it, depth).
    queue: list[tuple[int, NDArray[np.uint8], int]] = [(0, data, 0)]
    head = 0
    while head < len(queue):
        node, x, depth = queue[head]
        head += 1
        if depth >= levels or len(x) <= 1:
            continue
        if len(x) <= 4 * branching:  # small: duplicates are cheap to drop
            x = np.unique(x, axis=0)
        if len(x) <= branching:  # each descriptor its own child
            groups = [row[None, :] for row in x]
        else:
            labels = _kmedians(np.ascontiguousarray(x), branching, rng, iterations)
            order = np.argsort(labels, kind="stable")
            bounds = np.searchsorted(labels[order], np.arange(labels.max() + 2))
            groups = [x[order[bounds[c] : bounds[c + 1]]] for c in range(len(bounds) - 1)]
        child_centres = [_majority(g, np.zeros(len(g), np.int32), 1)[0][0] for g in groups]
        if len(groups) <= 1:
            continue  # cannot split: the node stays a leaf
        for g, c in zip(groups, child_centres, strict=True):
            centres.append(c)
            parent.append(node)
            queue.append((len(parent) - 1, g, depth + 1))
    return np.array(centres, np.uint8), np.array(parent, np.int32)


# --- growing words -----------------------------------------------------------------------


class SessionVocabulary:
    """A vocabulary as one session sees it: the trained words, plus the words it grew.

    ``grow_distance=None`` grows nothing (the trained words only). New words take ids from
    ``vocabulary.n_words`` on; a new word's centre is the descriptor that founded it (never
    moved, so pictures stored earlier keep their words). Their idf is
    ``log((N_train + N_session) / n)``, with ``n`` the session pictures that hold the word:
    the word is absent from every training picture, and early in a session (few pictures)
    it still weighs as rare, not 0. The trained words keep their trained idf, so stored
    vectors stay comparable.

    Why the grown words are found by hashing, not by the tree: a descriptor far from every
    leaf is about as far from all of them, so its path down the tree is nearly arbitrary:
    a second view of it reached the same leaf 12% of the time. Filed under their leaf, the
    grown words were rarely found again and growing lost recall (real pictures 0.77 against
    0.82 at 60 bits); an exact search over all of them gained it (0.89) but cost ~50 ms.
    Locality-sensitive hashing in between (0.88-0.90, a few ms): ``LSH_TABLES`` tables,
    each keyed by ``LSH_BITS`` fixed random bits, so a twin ~35 bits away shares some
    table's key ~93% of the time while a random descriptor shares one with
    ``LSH_TABLES / 2**LSH_BITS`` of the grown words; a 32-bit sketch stored with each entry
    dismisses most of those without reading the word (memory: ~300 bytes per grown word).

    :meth:`transform` with ``learn=True`` (a keyframe) counts the picture and may grow
    words; ``learn=False`` (a query only) changes nothing. One lock serialises the calls.
    """

    def __init__(
        self,
        vocabulary: Vocabulary,
        grow_distance: int | None = DEFAULT_GROW_DISTANCE,
        max_new_words: int = 200_000,
    ) -> None:
        if grow_distance is not None and not 0 <= grow_distance <= 256:
            raise ValueError(f"grow_distance must lie in 0..256 bits, not {grow_distance}")
        self.vocabulary = vocabulary
        self.grow_distance = grow_distance
        self.max_new_words = int(max_new_words)
        self.n_images = 0
        self._n_new = 0
        rng = np.random.default_rng(_LSH_SEED)
        bits = np.stack([rng.choice(256, LSH_BITS, replace=False) for _ in range(LSH_TABLES)])
        self._bit_words = np.ascontiguousarray(bits // 64, dtype=np.int64)
        self._bit_shifts = np.ascontiguousarray(bits % 64, dtype=np.uint64)
        # Per table and key, a list of chunks of (grown word, sketch), newest first.
        shape = (LSH_TABLES, 1 << LSH_BITS)
        self._head = np.full(shape, -1, np.int32)
        self._fill = np.zeros(shape, np.int32)
        self._chunk_id = np.zeros((0, _CHUNK), np.int32)
        self._chunk_sketch = np.zeros((0, _CHUNK), np.uint32)
        self._chunk_next = np.zeros(0, np.int32)
        self._n_chunks = 0
        self._centres = np.zeros((0, 4), np.uint64)
        self._leaf = np.zeros(0, np.int32)
        self._seen = np.zeros(0, np.int64)  # session pictures holding each new word
        self._lock = threading.Lock()

    @property
    def n_words(self) -> int:
        return self.vocabulary.n_words + self._n_new

    @property
    def n_new_words(self) -> int:
        return self._n_new

    @property
    def nbytes(self) -> int:
        """Memory held for the grown words (their centres and hash tables)."""
        arrays = (
            self._centres, self._leaf, self._seen, self._head, self._fill, self._chunk_id,
            self._chunk_sketch, self._chunk_next,
        )  # fmt: skip
        return sum(a.nbytes for a in arrays)

    def _reserve(self, n: int) -> None:
        """Room for ``n`` new words (each takes at most one new chunk per table)."""
        cap = len(self._leaf)
        if self._n_new + n > cap:
            more = max(self._n_new + n, 2 * cap, 4096) - cap
            self._centres = np.concatenate([self._centres, np.zeros((more, 4), np.uint64)])
            self._leaf = np.concatenate([self._leaf, np.zeros(more, np.int32)])
            self._seen = np.concatenate([self._seen, np.zeros(more, np.int64)])
        need = self._n_chunks + n * self._head.shape[0]
        cap = len(self._chunk_next)
        if need > cap:
            more = max(need, cap + cap // 2) - cap
            self._chunk_id = np.concatenate([self._chunk_id, np.zeros((more, _CHUNK), np.int32)])
            self._chunk_sketch = np.concatenate(
                [self._chunk_sketch, np.zeros((more, _CHUNK), np.uint32)]
            )
            self._chunk_next = np.concatenate([self._chunk_next, np.zeros(more, np.int32)])

    def transform(self, descriptors: NDArray[np.uint8], learn: bool = True) -> BowVector:
        """The picture's bag of words, grown words included (``learn``: count the picture
        and let its far descriptors found words)."""
        base = self.vocabulary
        words, dist = base.quantise(descriptors)
        with self._lock:
            if self.grow_distance is not None and len(words):
                room = min(len(words), self.max_new_words - self._n_new)
                grow_here = learn and room > 0
                if grow_here:
                    self._reserve(room)
                self._n_chunks, self._n_new = _grow(
                    _as_u64(descriptors), dist, words, int(self.grow_distance), grow_here,
                    base.n_words, self._bit_words, self._bit_shifts, _SKETCH_MAX,
                    self._centres[: self._n_new + max(room, 0)], self._leaf, self._head,
                    self._fill, self._chunk_id, self._chunk_sketch, self._chunk_next,
                    self._n_chunks, self._n_new,
                )  # fmt: skip
            if learn:
                self.n_images += 1
                grown = np.unique(words[words >= base.n_words]) - base.n_words
                self._seen[grown] += 1
            total = float(base.n_images + self.n_images)
            w, v = _bow(words, base.idf, self._seen, total)
        return BowVector(w, v, words)

    def nodes(self, words: NDArray[np.int32], depth: int) -> NDArray[np.int32]:
        """As :meth:`Vocabulary.nodes`; a grown word belongs to the nodes of its leaf."""
        words = np.asarray(words, np.int64)
        base = self.vocabulary
        grown = words >= base.n_words
        leaf = words.copy()
        leaf[grown] = self._leaf[words[grown] - base.n_words]
        return base.nodes(leaf.astype(np.int32), depth)
