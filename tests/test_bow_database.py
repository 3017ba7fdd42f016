"""The inverted index of bags of words: DBoW2's L1 score, retrieval, exclusion, removal."""

import numpy as np
import pytest

from iloco.loop.database import BowDatabase, Match, l1_score
from iloco.loop.vocabulary import BowVector, Vocabulary


def bow(words, weights) -> BowVector:
    w = np.asarray(words, np.int32)
    v = np.asarray(weights, np.float64)
    order = np.argsort(w)
    return BowVector(w[order], v[order] / v.sum(), w[order])


def random_bow(rng: np.random.Generator, n_words: int = 5000, size: int = 300) -> BowVector:
    words = rng.choice(n_words, size, replace=False)
    return bow(words, rng.random(size) + 0.01)


def brute_l1(a: BowVector, b: BowVector) -> float:
    """1 - 0.5 |a - b|_1 over the union of the words (the definition, not the shortcut)."""
    union = np.union1d(a.words, b.words)
    va = np.zeros(len(union))
    vb = np.zeros(len(union))
    va[np.searchsorted(union, a.words)] = a.weights
    vb[np.searchsorted(union, b.words)] = b.weights
    return 1.0 - 0.5 * np.abs(va - vb).sum()


def test_l1_score_of_identical_disjoint_and_partial_vectors():
    a = bow([1, 2, 3], [1, 1, 2])
    assert l1_score(a, a) == pytest.approx(1.0)
    assert l1_score(a, bow([4, 5], [1, 1])) == 0.0
    b = bow([2, 9], [1, 1])  # shares word 2: min(0.25, 0.5)
    assert l1_score(a, b) == pytest.approx(0.25) == pytest.approx(brute_l1(a, b))


def test_query_scores_are_dbow2_l1_scores_and_shared_words_are_counted():
    rng = np.random.default_rng(0)
    db = BowDatabase()
    stored = {}
    for e in range(60):
        stored[10 * e] = random_bow(rng, n_words=800, size=60)
        db.add(10 * e, stored[10 * e])
    q = random_bow(rng, n_words=800, size=60)
    matches = db.query(q, max_results=1000)
    expected = {e: brute_l1(q, b) for e, b in stored.items()}
    shared = {e: len(np.intersect1d(q.words, b.words)) for e, b in stored.items()}
    assert {m.entry for m in matches} == {e for e in stored if shared[e] > 0}
    for m in matches:
        assert m.score == pytest.approx(expected[m.entry], abs=1e-12)
        assert m.shared_words == shared[m.entry]
        assert db.shared_words(m.entry) == m.shared_words == db.shared_words(m.entry, q)
    scores = [m.score for m in matches]
    assert scores == sorted(scores, reverse=True)
    assert db.score(q, matches[0].entry) == pytest.approx(matches[0].score)
    top = db.query(q, max_results=3)
    assert top == matches[:3] and all(isinstance(m, Match) for m in top)


def test_a_noisy_copy_of_a_stored_picture_retrieves_it_first():
    rng = np.random.default_rng(1)
    centres = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    bits = np.unpackbits(centres, axis=1)

    def noisy(index: np.ndarray, flips: int) -> np.ndarray:
        b = bits[index].copy()
        for row in b:
            row[rng.choice(256, flips, replace=False)] ^= 1
        return np.packbits(b, axis=1)

    # 200 pictures, each 60 of the 400 "corners"; the vocabulary knows every corner.
    pictures = [rng.choice(400, 60, replace=False) for _ in range(200)]
    vocab = Vocabulary.train([noisy(p, 8) for p in pictures[:100]], branching=8, levels=3, seed=0)
    db = BowDatabase()
    for e, p in enumerate(pictures):
        db.add(e, vocab.transform(noisy(p, 8)))
    for target in (7, 123, 199):
        matches = db.query(vocab.transform(noisy(pictures[target], 8)), max_results=5)
        assert matches[0].entry == target
        assert matches[0].score > 1.5 * matches[1].score


def test_excluded_entries_are_not_returned():
    rng = np.random.default_rng(2)
    db = BowDatabase()
    base = random_bow(rng)
    for e in range(20):
        # Entry e keeps the first 300 - 10 e of the query's words: lower e scores higher.
        keep = slice(0, 300 - 10 * e)
        db.add(e, bow(base.words[keep], base.weights[keep]))
    assert [m.entry for m in db.query(base, max_results=3)] == [0, 1, 2]
    assert [m.entry for m in db.query(base, max_results=3, exclude={0, 2})] == [1, 3, 4]
    asked = []

    def odd(entry: int) -> bool:
        asked.append(entry)
        return entry % 2 == 1

    assert [m.entry for m in db.query(base, max_results=3, exclude=odd)] == [0, 2, 4]
    assert len(asked) < 20  # asked lazily, best first
    assert db.query(base, exclude=set(range(20))) == []
    assert db.query(bow([4999], [1.0]), max_results=3) == []  # no word in common


def test_min_shared_ratio_keeps_candidates_sharing_most_words():
    db = BowDatabase()
    db.add(1, bow(range(100), np.ones(100)))  # shares 100 words with the query
    db.add(2, bow(range(85), np.ones(85)))  # 85 > 0.8 x 100
    db.add(3, bow(range(50), np.ones(50)))
    q = bow(range(100), np.ones(100))
    assert [m.entry for m in db.query(q)] == [1, 2, 3]
    kept = db.query(q, min_shared_ratio=0.8)
    assert [(m.entry, m.shared_words) for m in kept] == [(1, 100), (2, 85)]
    # Measured among the entries that are not excluded.
    assert [m.entry for m in db.query(q, exclude={1}, min_shared_ratio=0.8)] == [2]
    assert [m.entry for m in db.query(q, min_score=0.6)] == [1, 2]


def test_add_remove_len_and_lookups():
    db = BowDatabase()
    a, b = bow([1, 2], [1, 1]), bow([2, 3], [1, 1])
    db.add(5, a)
    db.add(9, b)
    assert len(db) == 2 and 5 in db and 7 not in db
    with pytest.raises(ValueError):
        db.add(5, b)
    assert db.bow(9) is b and db.entries() == [5, 9]
    assert db.shared_words(5, b) == 1
    db.remove(5)
    assert len(db) == 1 and 5 not in db and db.entries() == [9]
    assert [m.entry for m in db.query(a)] == [9]
    with pytest.raises(KeyError):
        db.remove(5)
    with pytest.raises(KeyError):
        db.bow(5)
    db.add(5, b)  # a removed id may come back
    assert db.entries() == [9, 5] and db.shared_words(5, a) == 1
    assert sorted(m.entry for m in db.query(b)) == [5, 9]
    with pytest.raises(ValueError):
        db.add(11, bow([-1, 2], [1, 1]))


def test_many_entries_with_removals_and_grown_word_ids_stay_exact():
    # Enough postings to grow every array and pack the pool; word ids far past a trained
    # vocabulary's (a session's grown words) included.
    rng = np.random.default_rng(3)
    db = BowDatabase()
    stored = {}
    for e in range(400):
        stored[e] = random_bow(rng, n_words=200_000 if e % 3 == 0 else 3000, size=400)
        db.add(e, stored[e])
    for e in range(0, 400, 2):
        db.remove(e)
        del stored[e]
    for e in range(400, 700):
        stored[e] = random_bow(rng, n_words=3000, size=400)
        db.add(e, stored[e])
    assert len(db) == len(stored) == 500
    for _ in range(3):
        q = random_bow(rng, n_words=3000, size=400)
        matches = db.query(q, max_results=10_000)
        sharing = [e for e, b in stored.items() if np.intersect1d(q.words, b.words).size]
        expected = {e: brute_l1(q, stored[e]) for e in sharing}
        assert {m.entry for m in matches} == set(expected)
        assert all(m.score == pytest.approx(expected[m.entry], abs=1e-12) for m in matches)
