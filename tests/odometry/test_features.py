"""Feature matching that depends on the descriptors only: the same matches every time."""

import cv2
import numpy as np

from iloco.odometry.features import LshIndex, match


def test_lsh_matches_do_not_depend_on_what_used_opencvs_generator_before():
    """FLANN's LSH tables are drawn from OpenCV's per-thread generator; an index built after
    other draws (or on another thread) must still give the same neighbours and matches."""
    rng = np.random.default_rng(0)
    train = rng.integers(0, 256, (800, 32), dtype=np.uint8)
    query = train.copy()
    flip = rng.random(query.shape) < 0.08
    query[flip] ^= rng.integers(1, 256, int(flip.sum()), dtype=np.uint8)

    def neighbours(seed: int):
        cv2.setRNGSeed(seed)  # as if something else had drawn from it before
        cv2.randu(np.empty(100), 0, 1)
        index = LshIndex(train)
        return index.nearest_two(query), match(query, index)

    (best_a, d1_a, d2_a), pairs_a = neighbours(1)
    (best_b, d1_b, d2_b), pairs_b = neighbours(12345)
    np.testing.assert_array_equal(best_a, best_b)
    np.testing.assert_array_equal(d2_a, d2_b)
    np.testing.assert_array_equal(pairs_a, pairs_b)
    assert len(pairs_a) > 600  # and it does match: 8 % of the bits flipped
