"""The place database's turned views: search by each entry's best view against a slow reference, adds,
removes and the version-3 file, and the errors that name what is wrong."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vpr.runtime import placedb_format
from vpr.runtime.placedb import PlaceDB

D = 12
N = 40
TURNS = (30.0, -30.0)


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def make_turned(n: int = N, dtype: str = "float32", margin: float = 0.02, seed: int = 0):
    rng = np.random.default_rng(seed)
    emb = rng.standard_normal((n, D))
    turned = rng.standard_normal((n, len(TURNS), D)) * 3  # not unit: add normalises them too
    db = PlaceDB(D, "gin-test", dtype, TURNS, margin)
    db.add(emb, np.arange(n) // 2, turned=turned)
    return db, emb, turned


def reference(emb, turned, margin, query, k):
    """Each entry's best view the slow way: a Python loop in float64, ties by row."""
    scored = []
    for row in range(len(emb)):
        views = [(emb[row], 0.0)] + [(t, margin) for t in turned[row]]
        best = max(sum(float(a) * float(b) for a, b in zip(unit(v), query, strict=True)) - pen for v, pen in views)
        scored.append((row, best))
    scored.sort(key=lambda t: (-t[1], t[0]))
    return scored[:k]


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_each_entry_scores_its_best_view_less_the_margin(dtype):
    db, emb, turned = make_turned(dtype=dtype)
    rng = np.random.default_rng(1)
    queries = unit(np.concatenate([rng.standard_normal((6, D)), turned[[3, 17], 1], emb[[5]]]))
    rows, sims = db.query_batch(queries, 5)
    tol = 1e-6 if dtype == "float32" else 3e-3
    for q, r, s in zip(queries, rows, sims, strict=True):
        want = reference(emb, turned, 0.02, q, 5)
        np.testing.assert_allclose(s, [w[1] for w in want], atol=tol)
        if dtype == "float32":
            assert r.tolist() == [w[0] for w in want]
    assert rows[6, 0] == 3 and rows[7, 0] == 17 and rows[8, 0] == 5  # a turned view finds its entry
    assert sims[6, 0] == pytest.approx(1 - 0.02, abs=tol) and sims[8, 0] == pytest.approx(1.0, abs=tol)
    one = np.array([db.query_batch(q[None], 5)[0][0] for q in queries])
    assert (one == rows).all()  # a batch gives the same answer as single queries


def test_without_a_margin_a_turned_view_counts_fully_and_with_a_large_one_never():
    for margin, want in ((0.0, 1.0), (1.0, None)):
        db, emb, turned = make_turned(margin=margin)
        q = unit(turned[9, 0])
        m = db.query(q, 1)[0]
        if want is not None:
            assert m.entry_id == 9 and m.similarity == pytest.approx(want, abs=1e-6)
        else:  # every turned view scores at most 0: the straight views decide
            straight = unit(emb) @ q
            assert m.entry_id == int(np.argmax(straight)) and m.similarity == pytest.approx(straight.max(), abs=1e-6)


def test_views_follow_removes_and_round_trip_through_a_version_3_file(tmp_path):
    db, emb, turned = make_turned(dtype="float16")
    assert db.turned.shape == (2, N, D) and db.summary()["turns"] == [30.0, -30.0]
    db.remove(entry_ids=[0, 1, 2])
    assert db.query(unit(turned[10, 1]), 1)[0].entry_id == 10
    path = db.save(tmp_path / "turned.npz")
    with np.load(path) as z:
        assert int(z["format_version"]) == placedb_format.TURNED_VERSION and z["turned"].shape == (2, N - 3, D)
    back = PlaceDB.load(path)
    assert back.turns == TURNS and back.turn_margin == pytest.approx(0.02)
    np.testing.assert_array_equal(back.turned, db.turned)
    np.testing.assert_array_equal(back.embeddings, db.embeddings)
    got = back.entries(back.rows_of([10]))["turned"]
    np.testing.assert_allclose(got[0], unit(turned[10]), atol=2e-3)
    for q in (turned[10, 1], emb[20], np.ones(D)):
        assert back.query(unit(q), 3) == db.query(unit(q), 3)
    plain = PlaceDB(D, "gin-test")
    plain.add(emb[:3], [0, 1, 2])
    with np.load(plain.save(tmp_path / "plain.npz")) as z:  # no turns: the version-2 file older readers read
        assert int(z["format_version"]) == placedb_format.FORMAT_VERSION and "turned" not in z


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.pop("turned"), "missing arrays: turned"),
        (lambda a: a.__setitem__("turned", a["turned"][:1]), "turned views are"),
        (lambda a: a.__setitem__("turned", a["turned"] * 2), "unit"),
        (lambda a: a.__setitem__("turns", np.array([30.0, 30.0])), "distinct"),
        (lambda a: a.__setitem__("turns", np.array(["30", "-30"])), "turns must be"),
    ],
)
def test_an_inconsistent_turned_file_is_refused(tmp_path, change, message):
    db, _, _ = make_turned()
    with np.load(db.save(tmp_path / "t.npz")) as z:
        arrays = dict(z)
    change(arrays)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match=message):
        PlaceDB.load(tmp_path / "bad.npz")


@pytest.mark.parametrize(
    ("turns", "margin", "message"),
    [
        ((0.0,), 0.02, "non-zero"),
        ((90.0,), 0.02, "strictly between"),
        ((30.0, 30.0), 0.02, "distinct"),
        ((math.nan,), 0.02, "non-zero"),
        ("30", 0.02, "sequence"),
        ((True,), 0.02, "numbers"),
        ((30.0,), -0.1, "turn_margin"),
        ((30.0,), 1.5, "turn_margin"),
    ],
)
def test_bad_turns_are_named(turns, margin, message):
    with pytest.raises(ValueError, match=message):
        PlaceDB(D, "m", turns=turns, turn_margin=margin)


def test_adds_must_bring_exactly_the_views_the_database_keeps():
    db, emb, turned = make_turned(n=4)
    before = (db.embeddings.copy(), db.turned.copy(), len(db))
    for kwargs, message in (
        ({}, "keeps turned views"),
        ({"turned": turned[:, :1]}, "shape"),
        ({"turned": np.zeros((4, 2, D))}, "zero"),
        ({"turned": np.full((4, 2, D), np.nan)}, "finite"),
    ):
        with pytest.raises(ValueError, match=message):
            db.add(emb, [0, 1, 2, 3], **kwargs)
    assert (db.embeddings == before[0]).all() and (db.turned == before[1]).all() and len(db) == before[2]
    db.add(emb[0], 7, turned=turned[0])  # one [D] embedding takes its [T, D] views
    assert db.query(unit(turned[0, 0]), 1)[0].entry_id in (0, 4)
    plain = PlaceDB(D, "m")
    with pytest.raises(ValueError, match="keeps no turned views"):
        plain.add(emb, [0, 1, 2, 3], turned=turned)
    assert len(plain) == 0 and plain.turned.shape == (0, 0, D)
