import numpy as np
import pytest

from vpr.runtime.metrics import evaluate_retrieval, pr_curve, recall_at_k, top_k


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_top_k_and_recall_on_literal_vectors():
    db = _unit([[1, 0], [0, 1], [-1, 0], [0.9, 0.1]])
    db_place = np.array([10, 20, 30, 40])
    q = _unit([[1, 0.05], [0, 1], [-1, -0.2]])
    idx, sims = top_k(q, db, 2)
    assert idx.tolist() == [[0, 3], [1, 3], [2, 1]]
    assert np.all(np.diff(sims, axis=1) <= 0)
    r = recall_at_k(q, np.array([40, 20, 10]), db, db_place, ks=(1, 2))
    assert r == {"recall@1": 1 / 3, "recall@2": 2 / 3}


def test_pr_curve_follows_vpr_bench():
    # scores 0.9 (right), 0.8 (wrong), 0.7 (right), 0.6 (right); 5 queries have a match in the db
    curve = pr_curve(np.array([0.7, 0.9, 0.6, 0.8]), np.array([True, True, True, False]), np.ones(5, bool))
    np.testing.assert_allclose(curve.recall, [0, 0.2, 0.2, 0.4, 0.6])
    np.testing.assert_allclose(curve.precision, [1, 1, 0.5, 2 / 3, 0.75])
    assert curve.recall_at_100_precision == pytest.approx(0.2)
    want = 0.2 * 1 + 0 + 0.2 * (0.5 + 2 / 3) / 2 + 0.2 * (2 / 3 + 0.75) / 2
    assert curve.auc == pytest.approx(want)


def test_a_perfect_retrieval_has_auc_one():
    rng = np.random.default_rng(0)
    db = _unit(rng.standard_normal((20, 8)))
    q = _unit(db + 0.01 * rng.standard_normal((20, 8)))
    m, _ = evaluate_retrieval(q, np.arange(20), db, np.arange(20))
    assert m["recall@1"] == 1.0 and m["pr_auc"] == pytest.approx(1.0) and m["recall@100%precision"] == 1.0


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="same D"):
        top_k(np.zeros((2, 3)), np.zeros((4, 2)), 1)
    with pytest.raises(ValueError, match="in the database"):
        pr_curve(np.array([0.5]), np.array([False]), np.array([False]))


def test_match_calibration_recovers_a_known_logistic_relation():
    from vpr.runtime.metrics import fit_match_calibration, match_probability

    rng = np.random.default_rng(0)
    s = rng.uniform(0.0, 1.0, 20000)
    correct = rng.random(20000) < match_probability(s, 12.0, -7.0)
    a, b = fit_match_calibration(s, correct)
    assert a == pytest.approx(12.0, rel=0.1) and b == pytest.approx(-7.0, rel=0.1)
    p = match_probability(np.array([0.2, 0.6, 0.9]), a, b)
    assert (np.diff(p) > 0).all() and ((p > 0) & (p < 1)).all()
    a, b = fit_match_calibration(np.array([0.1, 0.9]), np.array([True, True]))  # all right: still finite
    assert np.isfinite([a, b]).all()
    with pytest.raises(ValueError, match="calibration needs"):
        fit_match_calibration(np.array([0.5]), np.array([True]))


# ------------------------------------------------------------------------------------------ all pairs (paper)


def _brute_pairwise(score: np.ndarray, places: np.ndarray) -> dict[str, np.ndarray | float]:
    """The paper's PR curve the slow way: every pair i < j in loops, every distinct score as a threshold
    (a pair accepted when it scores at least it), precision and recall counted afresh at each."""
    pairs = [(score[i, j], places[i] == places[j]) for i in range(len(places)) for j in range(i + 1, len(places))]
    positives = sum(same for _, same in pairs)
    precision, recall = [1.0], [0.0]
    for t in sorted({s for s, _ in pairs}, reverse=True):
        accepted = [same for s, same in pairs if s >= t]
        precision.append(sum(accepted) / len(accepted))
        recall.append(sum(accepted) / positives)
    p, r = np.array(precision), np.array(recall)
    auc = sum((r[k] - r[k - 1]) * (p[k] + p[k - 1]) / 2 for k in range(1, len(r)))
    ap = sum((r[k] - r[k - 1]) * p[k] for k in range(1, len(r)))
    perfect = max(r[k] for k in range(len(r)) if p[k] >= 1.0)
    return {"precision": p, "recall": r, "auc": auc, "ap": ap, "perfect": perfect, "positives": positives}


def test_pairwise_pr_on_a_literal_case():
    from vpr.runtime.metrics import pairwise_pr

    # four items on a line at 0, 1, 3, 7; places 0, 0, 1, 1. Pairs by distance: 1 (same), 2, 3, 4 (same), 6, 7.
    x = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [7.0, 0.0]])
    curve = pairwise_pr(x, np.array([0, 0, 1, 1]))
    np.testing.assert_allclose(curve.recall, [0, 0.5, 0.5, 0.5, 1, 1, 1])
    np.testing.assert_allclose(curve.precision, [1, 1, 1 / 2, 1 / 3, 1 / 2, 2 / 5, 2 / 6])
    np.testing.assert_allclose(curve.thresholds, [np.inf, -1, -2, -3, -4, -6, -7])
    assert curve.auc == pytest.approx(0.5 + 0.5 * (1 / 3 + 1 / 2) / 2)  # 17/24
    assert curve.average_precision == pytest.approx(0.5 * 1 + 0.5 * 0.5)
    assert curve.recall_at_100_precision == 0.5
    assert (curve.positives, curve.pairs, curve.chance) == (2, 6, pytest.approx(1 / 3))


@pytest.mark.parametrize("seed", range(4))
def test_pairwise_pr_matches_a_brute_force_reference(seed):
    from vpr.runtime.metrics import pairwise_pr, pairwise_pr_scores

    rng = np.random.default_rng(seed)
    places = rng.integers(0, 4, 13)
    x = _unit(rng.standard_normal((13, 5)) + 1.5 * np.eye(5)[places % 5])
    dist = np.linalg.norm(x[:, None] - x[None], axis=-1)
    want = _brute_pairwise(-dist, places)
    got = pairwise_pr(x, places)
    np.testing.assert_allclose(got.precision, want["precision"], atol=1e-12)
    np.testing.assert_allclose(got.recall, want["recall"], atol=1e-12)
    assert got.auc == pytest.approx(want["auc"], abs=1e-12)
    assert got.average_precision == pytest.approx(want["ap"], abs=1e-12)
    assert got.recall_at_100_precision == pytest.approx(want["perfect"])
    assert got.positives == want["positives"] and got.pairs == 13 * 12 // 2

    # a score matrix with ties (a bag of words' integer-like scores), asymmetric: only i < j counts
    scores = rng.integers(0, 5, (13, 13)).astype(float)
    want = _brute_pairwise(scores, places)
    got = pairwise_pr_scores(scores, places)
    np.testing.assert_allclose(got.precision, want["precision"], atol=1e-12)
    np.testing.assert_allclose(got.recall, want["recall"], atol=1e-12)
    assert got.average_precision == pytest.approx(want["ap"], abs=1e-12)
    assert len(got.recall) == 1 + len(np.unique(scores[np.triu_indices(13, 1)]))


def test_pairwise_pr_of_separated_places_is_perfect_and_bad_input_is_refused():
    from vpr.runtime.metrics import pairwise_pr, pairwise_pr_scores

    places = np.repeat(np.arange(5), 4)
    x = np.eye(5)[places] + 1e-3 * np.random.default_rng(0).standard_normal((20, 5))
    curve = pairwise_pr(x, places)
    assert curve.auc == pytest.approx(1.0) and curve.average_precision == pytest.approx(1.0)
    assert curve.recall_at_100_precision == 1.0 and curve.positives == 5 * 6
    with pytest.raises(ValueError, match="two items of one place"):
        pairwise_pr(x[:5], np.arange(5))
    with pytest.raises(ValueError, match="at least 2 items"):
        pairwise_pr(x[:1], places[:1])
    with pytest.raises(ValueError, match=r"must be \(N, N\)"):
        pairwise_pr_scores(np.zeros((3, 4)), np.arange(3))
    with pytest.raises(ValueError, match="finite"):
        pairwise_pr_scores(np.full((3, 3), np.nan), np.zeros(3))
