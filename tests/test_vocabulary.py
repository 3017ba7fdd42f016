"""The vocabulary of binary words: training, lookup, growing words, files, the shipped one."""

import numpy as np
import pytest
from typer.testing import CliRunner

from iloco.cli import app
from iloco.loop.database import l1_score
from iloco.loop.train import texture_grey, training_descriptors, view_homography, warp_view
from iloco.loop.vocabulary import (
    DEFAULT_BRANCHING,
    DEFAULT_LEVELS,
    FORMAT_VERSION,
    SessionVocabulary,
    Vocabulary,
    VocabularyError,
    default_vocabulary,
    hamming,
    majority_centre,
)
from iloco.odometry.features import OrbExtractor
from iloco.odometry.settings import RgbdVoConfig


def flip_bits(d: np.ndarray, flips: int, rng: np.random.Generator) -> np.ndarray:
    """Each row of ``d`` with ``flips`` distinct random bits flipped."""
    bits = np.unpackbits(np.atleast_2d(d), axis=1)
    for row in bits:
        row[rng.choice(256, flips, replace=False)] ^= 1
    return np.packbits(bits, axis=1)


def clustered_images(n_centres=24, n_images=30, per_image=8, copies=12, flips=12, seed=0):
    """Pictures made of noisy copies of a few random centres (each picture sees some)."""
    rng = np.random.default_rng(seed)
    centres = rng.integers(0, 256, (n_centres, 32), dtype=np.uint8)
    images = []
    for _ in range(n_images):
        chosen = rng.choice(n_centres, per_image, replace=False)
        images.append(
            np.concatenate(
                [flip_bits(np.repeat(centres[c][None], copies, 0), flips, rng) for c in chosen]
            )
        )
    return centres, images


@pytest.fixture(scope="module")
def small():
    centres, images = clustered_images()
    return centres, images, Vocabulary.train(images, branching=4, levels=3, seed=0)


def test_hamming_counts_differing_bits():
    a = np.zeros((2, 32), np.uint8)
    b = a.copy()
    b[0, 0] = 0b1011
    b[1, 31] = 0xFF
    assert hamming(a, b).tolist() == [3, 8]
    assert hamming(a, a[0]).tolist() == [0, 0]


def test_majority_centre_of_a_tiny_set():
    d = np.zeros((3, 32), np.uint8)
    d[0, 0], d[1, 0], d[2, 0] = 0b1100, 0b1010, 0b1001  # bit 3 in all, others in one each
    d[:2, 5] = 0x80  # two of three: majority
    c = majority_centre(d)
    assert c[0] == 0b1000 and c[5] == 0x80 and c[1:5].sum() == 0
    # A tie (one of two) is 0; the centre minimises the summed Hamming distance.
    assert majority_centre(d[:2])[0] == 0b1000
    assert hamming(d, c).sum() <= min(hamming(d, row).sum() for row in d)


def test_noisy_copies_of_a_centre_share_a_word(small):
    centres, _, vocab = small
    rng = np.random.default_rng(5)
    modal, share, dists = [], [], []
    for c in centres:
        words, dist = vocab.quantise(flip_bits(np.repeat(c[None], 40, 0), 12, rng))
        counts = np.bincount(words)
        share.append(counts.max() / 40)
        dists.append(dist)
        modal.append(int(counts.argmax()))
    # Near their word's centre (random pairs lie ~128 bits apart).
    assert np.median(np.concatenate(dists)) < 40
    # Mostly one word per centre (a tree with more leaves than clusters splits a few), and
    # the centres' words differ.
    assert np.mean(share) >= 0.9 and np.median(share) == 1.0
    assert len(set(modal)) >= 0.9 * len(centres)


def test_training_is_deterministic_in_the_seed():
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (60, 32), dtype=np.uint8) for _ in range(10)]
    a = Vocabulary.train(images, branching=5, levels=2, seed=3)
    b = Vocabulary.train(images, branching=5, levels=2, seed=3)
    c = Vocabulary.train(images, branching=5, levels=2, seed=4)
    assert a.id == b.id and np.array_equal(a.centres, b.centres)
    assert c.id != a.id
    assert a.n_words <= 25 and a.n_nodes == 1 + 5 + a.n_words


def test_tree_is_breadth_first_with_words_at_its_leaves(small):
    _, _, vocab = small
    assert vocab.parent[0] == -1 and np.all(np.diff(vocab.parent[1:]) >= 0)
    assert np.all(vocab.n_children[vocab.word_node] == 0)
    assert vocab.depth.max() <= 3
    words = np.arange(vocab.n_words, dtype=np.int32)
    top = vocab.nodes(words, 1)
    assert set(top.tolist()) <= set(np.flatnonzero(vocab.parent == 0).tolist())
    assert np.array_equal(vocab.nodes(words, 3), vocab.word_node)


def test_idf_and_tf_idf_weights():
    rng = np.random.default_rng(2)
    common = rng.integers(0, 256, 32, dtype=np.uint8)
    rare = [rng.integers(0, 256, 32, dtype=np.uint8) for _ in range(4)]
    # The common descriptor in all 4 pictures, each rare one in one picture only.
    images = [np.stack([common, common, rare[i]]) for i in range(4)]
    vocab = Vocabulary.train(images, branching=8, levels=1, seed=0)
    assert vocab.n_words == 5
    (w_common,), _ = vocab.quantise(common[None])
    (w_rare,), _ = vocab.quantise(rare[0][None])
    assert vocab.idf[w_common] == 0.0
    assert vocab.idf[w_rare] == pytest.approx(np.log(4.0))
    bow = vocab.transform(np.stack([common, rare[0], rare[0], rare[1]]))
    # The word in every picture says nothing: dropped. The rest: count x idf, L1-normalised.
    assert w_common not in bow.words
    assert np.all(np.diff(bow.words) > 0) and bow.weights.sum() == pytest.approx(1.0)
    assert dict(zip(bow.words.tolist(), bow.weights.tolist(), strict=True))[w_rare] == (
        pytest.approx(2 / 3)
    )
    assert len(bow.descriptor_words) == 4 and bow.descriptor_words[0] == w_common


def test_transform_matches_quantise_and_handles_no_descriptors(small):
    _, images, vocab = small
    bow = vocab.transform(images[0])
    words, _ = vocab.quantise(images[0])
    assert np.array_equal(bow.descriptor_words, words)
    assert set(bow.words.tolist()) <= set(words.tolist())
    empty = vocab.transform(np.zeros((0, 32), np.uint8))
    assert len(empty) == 0 and len(empty.descriptor_words) == 0
    with pytest.raises(ValueError):
        vocab.transform(np.zeros((3, 16), np.uint8))


def test_far_descriptors_grow_words_that_then_match_themselves(small):
    _, images, vocab = small
    rng = np.random.default_rng(9)
    far = rng.integers(0, 256, (30, 32), dtype=np.uint8)
    _, dist = vocab.quantise(far)
    assert np.all(dist > 60)  # random descriptors: far from every trained word
    session = vocab.session(grow_distance=60)
    seen = session.transform(far)
    assert session.n_new_words == 30 and session.n_images == 1
    assert np.all(seen.descriptor_words >= vocab.n_words)
    assert len(set(seen.descriptor_words.tolist())) == 30
    # Noisy copies find those words again; a query (learn=False) grows nothing.
    again = session.transform(flip_bits(far, 8, rng), learn=False)
    assert np.array_equal(again.descriptor_words, seen.descriptor_words)
    assert session.n_new_words == 30 and session.n_images == 1
    assert l1_score(seen, again) == pytest.approx(1.0)
    # Near descriptors keep their trained words; far ones found words; the trained
    # vocabulary is untouched.
    trained, dist = vocab.quantise(images[0])
    near = session.transform(images[0]).descriptor_words
    assert np.array_equal(near[dist <= 60], trained[dist <= 60]) and np.sum(dist <= 60) > 50
    assert np.all(near[dist > 60] >= vocab.n_words)
    assert vocab.n_words + 30 <= session.n_words and vocab.id == small[2].id
    # New words belong to the nodes of the leaf they grew under.
    leaves = vocab.quantise(far)[0]
    assert np.array_equal(session.nodes(seen.descriptor_words, 2), vocab.nodes(leaves, 2))


def test_grown_words_weigh_by_the_session_counts(small):
    _, _, vocab = small
    rng = np.random.default_rng(4)
    a, b = rng.integers(0, 256, (2, 1, 32), dtype=np.uint8)
    session = vocab.session(grow_distance=60)
    first = session.transform(np.concatenate([a, b]))
    session.transform(a)  # a second picture with a: its word is now commoner than b's
    second = session.transform(np.concatenate([a, b]), learn=False)
    n = vocab.n_images
    assert first.weights.tolist() == pytest.approx([0.5, 0.5])
    wa, wb = np.log((n + 2) / 2), np.log((n + 2) / 1)
    assert second.weights.tolist() == pytest.approx([wa / (wa + wb), wb / (wa + wb)])


def test_sessions_grow_words_by_default_and_not_with_none(small):
    _, _, vocab = small
    far = np.random.default_rng(3).integers(0, 256, (10, 32), dtype=np.uint8)
    grows = vocab.session()
    assert grows.transform(far).descriptor_words.min() >= vocab.n_words
    assert grows.n_new_words == 10
    fixed = vocab.session(grow_distance=None)
    assert np.array_equal(fixed.transform(far).descriptor_words, vocab.quantise(far)[0])
    assert fixed.n_new_words == 0 and fixed.n_images == 1
    with pytest.raises(ValueError):
        vocab.session(grow_distance=300)


def test_many_grown_words_are_still_found_and_the_cap_holds(small):
    _, _, vocab = small
    rng = np.random.default_rng(8)
    pictures = [rng.integers(0, 256, (1000, 32), dtype=np.uint8) for _ in range(40)]
    session = SessionVocabulary(vocab, grow_distance=60, max_new_words=35_000)
    first = session.transform(pictures[0])
    for p in pictures[1:]:
        session.transform(p)  # the hash tables' pool grows on the way
    assert session.n_new_words == 35_000 and session.n_images == 40
    assert session.nbytes > 35_000 * 16 * 4
    again = session.transform(flip_bits(pictures[0], 6, rng), learn=False)
    assert np.mean(again.descriptor_words == first.descriptor_words) > 0.99
    # Past the cap, far descriptors found no words (they take a nearer grown word or their
    # trained one).
    session.transform(rng.integers(0, 256, (500, 32), dtype=np.uint8))
    assert session.n_new_words == 35_000 and session.n_images == 41


def test_save_load_round_trip_keeps_the_id_and_the_words(small, tmp_path):
    _, images, vocab = small
    path = vocab.save(tmp_path / "v.npz")
    back = Vocabulary.load(path)
    assert back.id == vocab.id and back.n_words == vocab.n_words
    assert (back.branching, back.levels, back.n_images) == (4, 3, len(images))
    a, b = vocab.transform(images[3]), back.transform(images[3])
    assert np.array_equal(a.words, b.words) and np.array_equal(a.weights, b.weights)
    assert back.meta["seed"] == 0


def _rewrite(path, out, **changes):
    with np.load(path) as z:
        fields = {k: z[k] for k in z.files}
    fields.update(changes)
    np.savez(out, **fields)
    return out


def _one_line_error(path) -> str:
    with pytest.raises(VocabularyError) as err:
        Vocabulary.load(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message
    return message


def test_bad_files_raise_a_vocabulary_error(small, tmp_path):
    _, _, vocab = small
    path = vocab.save(tmp_path / "v.npz")
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    _one_line_error(tmp_path / "cut.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all" * 10)
    _one_line_error(tmp_path / "junk.npz")
    assert "no such" in _one_line_error(tmp_path / "missing.npz")
    version = _rewrite(path, tmp_path / "v2.npz", format_version=np.int64(FORMAT_VERSION + 1))
    assert "format" in _one_line_error(version)
    idf = vocab.idf.copy()
    idf[0] += 1.0
    assert "corrupt" in _one_line_error(_rewrite(path, tmp_path / "idf.npz", idf=idf))
    missing = tmp_path / "noidf.npz"
    with np.load(path) as z:
        np.savez(missing, **{k: z[k] for k in z.files if k != "idf"})
    _one_line_error(missing)
    parent = vocab.parent.copy()
    parent[5] = 7  # no longer breadth first
    _one_line_error(_rewrite(path, tmp_path / "tree.npz", parent=parent))
    assert issubclass(VocabularyError, ValueError)


def test_the_shipped_vocabulary_loads_with_its_documented_size():
    vocab = default_vocabulary()
    assert default_vocabulary() is vocab  # cached
    assert (vocab.branching, vocab.levels) == (DEFAULT_BRANCHING, DEFAULT_LEVELS) == (10, 5)
    assert 0.9 * 10**5 <= vocab.n_words <= 10**5
    assert vocab.meta["seed"] == 0 and vocab.n_images > 1000
    assert np.all(vocab.idf >= 0) and vocab.idf.max() == pytest.approx(np.log(vocab.n_images))
    from iloco.loop import vocabulary as module

    assert module._SHIPPED.stat().st_size < 5e6


def _view(name: str, seed: int, move: np.ndarray | None = None) -> np.ndarray:
    """ORB descriptors of a camera's view of a test texture (optionally moved a little)."""
    grey = texture_grey(name)
    rng = np.random.default_rng([seed, 11])
    H = view_homography(grey.shape, rng, scale=(0.5, 0.7), max_roll_deg=15, tilt=0.05)
    if move is not None:
        H = move @ H
    return OrbExtractor(RgbdVoConfig().orb).detect(warp_view(grey, H)).descriptors


def test_two_views_of_a_test_picture_score_above_other_pictures():
    vocab = default_vocabulary()
    c, s = np.cos(0.15), np.sin(0.15)
    move = np.array([[c, -s, 60.0], [s, c, -20.0], [0.0, 0.0, 1.0]])  # roll and shift
    a = vocab.transform(_view("photo:astronaut", 0))
    b = vocab.transform(_view("photo:astronaut", 0, move))
    same = l1_score(a, b)
    for other in ("photo:coffee", "bricks:0"):
        assert same > 1.5 * l1_score(a, vocab.transform(_view(other, 0)))


def test_training_pictures_are_reproducible_and_never_the_test_textures():
    a = training_descriptors(("photo:gravel", "tiles:10"), views=2, seed=0)
    b = training_descriptors(("photo:gravel", "tiles:10"), views=2, seed=0)
    c = training_descriptors(("photo:gravel",), views=1, seed=1)
    assert len(a) == 4 and all(len(d) > 500 for d in a)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])
    with pytest.raises(ValueError, match="test textures"):
        training_descriptors(("photo:gravel", "photo:astronaut"), views=1)


def test_cli_trains_a_small_vocabulary(tmp_path):
    out = tmp_path / "v.npz"
    args = ["vocab", "train", "--seed", "0", "--out", str(out), "--views", "1"]
    result = CliRunner().invoke(app, [*args, "--branching", "4", "--levels", "2"])
    assert result.exit_code == 0, result.output
    vocab = Vocabulary.load(out)
    assert vocab.id in result.output and vocab.n_words <= 16
    assert "23 images" in result.output.replace("\n", " ")
    again = CliRunner().invoke(app, [*args, "--branching", "4", "--levels", "2"])
    assert again.exit_code == 0 and Vocabulary.load(out).id == vocab.id
