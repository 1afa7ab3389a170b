"""The DBoW2-style bag of words: Hamming kernels, k-majority clustering, the vocabulary tree, tf-idf and
DBoW2's L1 score, on literal values and slow references."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vpr.baselines.base import ImageDescriptor
from vpr.baselines.bow import (
    BagOfWords,
    BoWConfig,
    bit_majority,
    build_tree,
    dbow_l1_score,
    hamming,
    inverse_document_frequency,
    kmajority,
    l1_similarity,
    tfidf_vectors,
    xor_popcount,
)
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics


def _slow_hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([[sum(bin(int(x) ^ int(y)).count("1") for x, y in zip(r, s, strict=True)) for s in b] for r in a])


def _frame(seed: int, place: int = 0, size: tuple[int, int] = (160, 120)) -> Frame:
    """A blocky random texture: plenty of FAST corners for ORB."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size[1] // 6, size[0] // 6, 3), dtype=np.uint8)
    rgb = cv2.resize(small, size, interpolation=cv2.INTER_NEAREST)
    depth = np.full(rgb.shape[:2], 5.0, np.float32)
    return Frame(rgb, depth, None, Intrinsics(80.0, 80.0, 79.5, 59.5), meta=FrameMeta(place=place, index=seed))


def test_hamming_matches_a_slow_reference_on_literal_bytes():
    a = np.array([[0x00] * 32, [0xFF] * 32, [0x0F, 0xF0, 0x01, 0x80] * 8], np.uint8)
    b = np.array([[0x00] * 32, [0x01] * 32, [0xAA, 0x55, 0xFF, 0x00] * 8], np.uint8)
    want = _slow_hamming(a, b)
    assert want[0].tolist() == [0, 32, 128]
    np.testing.assert_array_equal(hamming(a, b), want)
    # a width that is not a multiple of 8 bytes goes through the popcount table
    c = np.array([[0b1011_0000, 0xFF, 0x00], [0x00, 0x0F, 0x01]], np.uint8)
    np.testing.assert_array_equal(hamming(c, c), [[0, 3 + 4 + 1], [8, 0]])
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 256, (7, 32), dtype=np.uint8), rng.integers(0, 256, (5, 32), dtype=np.uint8)
    np.testing.assert_array_equal(hamming(x, y), _slow_hamming(x, y))
    np.testing.assert_array_equal(xor_popcount(x[:, None], y[None]), _slow_hamming(x, y))
    with pytest.raises(ValueError, match="uint8"):
        xor_popcount(x.astype(np.int16), y)


def test_bit_majority_sets_bits_at_least_half_the_rows_set():
    rows = np.array([[0b1100_0000], [0b1010_0000], [0b1001_0000]], np.uint8)
    assert bit_majority(rows).tolist() == [0b1000_0000]
    # two rows: a bit set in one of them is set (DBoW2's FORB::meanValue: count >= ceil(n / 2))
    assert bit_majority(rows[:2]).tolist() == [0b1110_0000]


def _clusters(seed: int, n_protos: int, per: int, flips: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    protos = rng.integers(0, 256, (n_protos, 32), dtype=np.uint8)
    bits = np.unpackbits(np.repeat(protos, per, axis=0), axis=1)
    for row in bits:
        row[rng.choice(256, flips, replace=False)] ^= 1
    return protos, np.packbits(bits, axis=1), np.repeat(np.arange(n_protos), per)


def test_kmajority_recovers_well_separated_clusters_and_their_prototypes():
    protos, desc, truth = _clusters(1, 3, 40, 3)
    centres, assign = kmajority(desc, 3, np.random.default_rng(0))
    assert len(centres) == 3
    # the same partition, up to the numbering of the clusters
    pairs = set(zip(truth.tolist(), assign.tolist(), strict=True))
    assert len(pairs) == 3
    for t, a in pairs:
        np.testing.assert_array_equal(centres[a], protos[t])  # majority of small flips = the prototype


def _slow_descent(tree, d: np.ndarray) -> int:
    node = 0
    while tree.children[node, 0] >= 0:
        best, best_dist = -1, None
        for c in tree.children[node]:
            if c < 0:
                continue
            dist = _slow_hamming(d[None], tree.centres[c][None])[0, 0]
            if best_dist is None or dist < best_dist:  # the first child on a tie
                best, best_dist = int(c), dist
        node = best
    return int(tree.word[node])


def test_quantise_is_greedy_descent_to_the_nearest_child_at_each_level():
    rng = np.random.default_rng(2)
    train = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    tree = build_tree(train, 3, 3, np.random.default_rng(0), max_iterations=5)
    assert tree.num_words > 9
    queries = np.concatenate([train[:20], rng.integers(0, 256, (30, 32), dtype=np.uint8)])
    want = [_slow_descent(tree, q) for q in queries]
    assert tree.quantise(queries).tolist() == want


def test_a_one_level_vocabulary_quantises_to_the_nearest_word():
    rng = np.random.default_rng(3)
    tree = build_tree(rng.integers(0, 256, (200, 32), dtype=np.uint8), 8, 1, np.random.default_rng(0))
    q = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    leaves = np.flatnonzero(tree.word >= 0)
    brute = tree.word[leaves[hamming(q, tree.centres[leaves]).argmin(1)]]
    np.testing.assert_array_equal(tree.quantise(q), brute)


def test_few_training_descriptors_each_become_a_word_that_they_quantise_to():
    # DBoW2's trivial case: a node with at most k descriptors has one child per descriptor
    desc = np.random.default_rng(4).integers(0, 256, (5, 32), dtype=np.uint8)
    tree = build_tree(desc, 10, 4, np.random.default_rng(0))
    assert tree.num_words == 5
    words = tree.quantise(desc)
    assert sorted(words.tolist()) == [0, 1, 2, 3, 4]
    leaves = np.flatnonzero(tree.word >= 0)
    np.testing.assert_array_equal(tree.centres[leaves[words]], desc)


def test_tfidf_on_a_literal_example():
    words = [np.array([0, 0, 1]), np.array([1, 2]), np.array([2])]
    idf = inverse_document_frequency(words, 4)
    np.testing.assert_allclose(idf, [np.log(3), np.log(1.5), np.log(1.5), 0.0])
    v = tfidf_vectors([*words, np.array([], np.int64)], idf)
    raw = np.array([2 * np.log(3), np.log(1.5), 0, 0])
    np.testing.assert_allclose(v[0], raw / raw.sum(), rtol=1e-6)
    np.testing.assert_allclose(v[1], [0, 0.5, 0.5, 0], rtol=1e-6)
    np.testing.assert_allclose(v[2], [0, 0, 1, 0])
    np.testing.assert_array_equal(v[3], 0)  # no words, no vector


def test_dbow_l1_score_of_identical_is_one_and_of_disjoint_is_zero():
    v = np.array([0.2, 0.0, 0.5, 0.3])
    assert dbow_l1_score(v, 3 * v) == pytest.approx(1.0)
    assert dbow_l1_score(v, np.array([0.0, 1.0, 0.0, 0.0])) == pytest.approx(0.0)
    assert dbow_l1_score(v, np.zeros(4)) == 0.0
    rng = np.random.default_rng(5)
    q = rng.random((4, 12)) * (rng.random((4, 12)) < 0.5)
    db = rng.random((6, 12)) * (rng.random((6, 12)) < 0.5)
    want = [[dbow_l1_score(a, b) for b in db] for a in q]
    np.testing.assert_allclose(l1_similarity(q, db), want, rtol=1e-5, atol=1e-6)


def test_each_frame_retrieves_itself_and_a_brightened_copy_retrieves_its_original():
    frames = [_frame(s, place=s) for s in range(6)]
    cfg = BoWConfig(n_features=300, branching=4, depth=3, max_iterations=10)
    bow = BagOfWords(cfg).fit(frames, [f.meta.place for f in frames])
    assert isinstance(bow, ImageDescriptor)
    assert bow.train_info["words"] == bow.dim > 16
    db = bow.describe(frames)
    assert db.dtype == np.float32 and db.shape == (6, bow.dim)
    np.testing.assert_allclose(np.linalg.norm(db, axis=1), 1.0, rtol=1e-5)
    s = bow.similarity(db, db)
    assert s.argmax(1).tolist() == list(range(6))
    np.testing.assert_allclose(np.diag(s), 1.0, rtol=1e-5)
    brighter = [
        Frame(np.clip(f.rgb.astype(int) + 12, 0, 255).astype(np.uint8), f.depth, None, f.intrinsics) for f in frames
    ]
    assert bow.similarity(bow.describe(brighter), db).argmax(1).tolist() == list(range(6))
    assert 0 < bow.descriptor_bytes(db) <= 8 * 300


def test_fitting_is_seeded_and_a_saved_vocabulary_describes_the_same(tmp_path):
    frames = [_frame(s) for s in range(4)]
    cfg = BoWConfig(n_features=200, branching=4, depth=2)
    a = BagOfWords(cfg).fit(frames, [0, 0, 1, 1])
    b = BagOfWords(cfg).fit(frames, [0, 0, 1, 1])
    np.testing.assert_array_equal(a.tree.centres, b.tree.centres)
    loaded = BagOfWords.load(a.save(tmp_path / "bow.npz"))
    np.testing.assert_array_equal(loaded.describe(frames), a.describe(frames))
    assert loaded.config == cfg


def test_errors_name_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="not fitted"):
        BagOfWords().describe([_frame(0)])
    with pytest.raises(ValueError, match="one place id per training frame"):
        BagOfWords().fit([_frame(0)], [0, 1])
    with pytest.raises(ValueError, match="branching"):
        BoWConfig(branching=1)
    with pytest.raises(FileNotFoundError):
        BagOfWords.load(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"bad\.npz \(9 bytes\) is not a readable bag-of-words file"):
        BagOfWords.load(tmp_path / "bad.npz")
