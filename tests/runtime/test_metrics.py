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
