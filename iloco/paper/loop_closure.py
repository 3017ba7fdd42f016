"""The paper's loop closure (its section 3.4): a bag-of-words vector per keyframe, the most
similar earlier keyframe by cosine similarity, accepted on enough feature matches.

The paper trained its vocabulary on frames of its own recordings, offline; a causal run has
no such frames ahead of time, so this takes iloco's shipped vocabulary
(:func:`iloco.loop.vocabulary.default_vocabulary`) and its TF-IDF weights. The paper kept the
vectors in a KD-tree; a KD-tree's nearest neighbour is the exact one, which a scan over the
keyframes (a sparse dot product each) finds too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.loop.vocabulary import Vocabulary, default_vocabulary
from iloco.paper.visual_odometry import Motion, PaperFrame, estimate_motion

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Keyframe:
    """A keyframe in the database: its graph node, features and unit-length BoW vector."""

    node: int
    features: PaperFrame
    words: NDArray[np.int32]
    weights: FloatArray


@dataclass(frozen=True)
class LoopCandidate:
    """A loop from keyframe ``old`` to the query ``new``: ``T_old_from_new`` measured."""

    old: int
    new: int
    similarity: float
    motion: Motion


def cosine(
    a_words: NDArray, a_weights: FloatArray, b_words: NDArray, b_weights: FloatArray
) -> float:
    """Cosine similarity of two unit-length sparse vectors (sorted unique word ids)."""
    _, ia, ib = np.intersect1d(a_words, b_words, assume_unique=True, return_indices=True)
    return float(a_weights[ia] @ b_weights[ib])


class BowLoopDetector:
    """The keyframe database and its query, as the paper describes them."""

    def __init__(
        self,
        min_age_s: float = 10.0,
        min_similarity: float = 0.3,
        min_matches: int = 60,
        ratio: float = 0.75,
        ransac_threshold: float = 0.05,
        min_inliers: int = 10,
        vocabulary: Vocabulary | None = None,
    ) -> None:
        self.vocabulary = vocabulary or default_vocabulary()
        self.min_age_s = min_age_s
        self.min_similarity = min_similarity
        self.min_matches = min_matches
        self.ratio = ratio
        self.ransac_threshold = ransac_threshold
        self.min_inliers = min_inliers
        self.keyframes: list[Keyframe] = []
        self.counts = {"queries": 0, "candidates": 0, "accepted": 0}
        self._rng = np.random.default_rng(0)

    def add(self, node: int, features: PaperFrame) -> LoopCandidate | None:
        """Query with this keyframe, then add it; the loop it closes, if any."""
        if len(features) == 0:
            return None
        bow = self.vocabulary.transform(features.descriptors)
        weights = bow.weights / max(float(np.linalg.norm(bow.weights)), 1e-12)
        keyframe = Keyframe(node, features, bow.words, weights)
        found = self._query(keyframe)
        self.keyframes.append(keyframe)
        return found

    def _query(self, query: Keyframe) -> LoopCandidate | None:
        self.counts["queries"] += 1
        newest = query.features.t - self.min_age_s
        best, best_score = None, self.min_similarity
        for old in self.keyframes:
            if old.features.t > newest:
                break  # (kept in time order: the rest are younger still)
            score = cosine(query.words, query.weights, old.words, old.weights)
            if score >= best_score:
                best, best_score = old, score
        if best is None:
            return None
        self.counts["candidates"] += 1
        motion, n_matches = estimate_motion(
            best.features,
            query.features,
            self.ratio,
            self.ransac_threshold,
            self.min_inliers,
            self._rng,
        )
        if motion is None or n_matches < self.min_matches:
            return None
        self.counts["accepted"] += 1
        return LoopCandidate(best.node, query.node, best_score, motion)
