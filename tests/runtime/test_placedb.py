"""The place database: exact cosine top-k against a slow reference, add/remove/ids, and its file format."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from vpr.runtime import placedb_format, placedb_search
from vpr.runtime.placedb import Match, PlaceDB
from vpr.runtime.placedb_format import FORMAT_NAME

D = 16
N = 60


def reference_top_k(vectors: np.ndarray, query: np.ndarray, k: int) -> list[tuple[int, float]]:
    """Cosine top-k the slow way: a Python loop over entries in float64, sorted by (-similarity, row)."""
    qn = math.sqrt(sum(float(b) * float(b) for b in query))
    scored = []
    for row, v in enumerate(vectors):
        dot = sum(float(a) * float(b) for a, b in zip(v, query, strict=True))
        scored.append((row, dot / (math.sqrt(sum(float(a) * float(a) for a in v)) * qn)))
    scored.sort(key=lambda t: (-t[1], t[0]))
    return scored[:k]


def make_db(
    n: int = N, dtype: str = "float32", seed: int = 0, model_id: str = "gin-test"
) -> tuple[PlaceDB, np.ndarray]:
    rng = np.random.default_rng(seed)
    vectors = rng.standard_normal((n, D)) * rng.uniform(0.1, 10, size=(n, 1))  # not unit: add normalises
    db = PlaceDB(D, model_id, dtype=dtype)
    db.add(vectors, np.arange(n) // 4, metadata=[{"frame": i, "tag": f"f{i}"} for i in range(n)])
    return db, vectors


def snapshot(db: PlaceDB) -> dict:
    return {
        "len": len(db),
        "embeddings": db.embeddings.copy(),
        "places": db.places.copy(),
        "ids": db.entry_ids.copy(),
        "poses": db.poses.copy(),
        "metadata": db.metadata,
        "next_id": db.next_id,
    }


def assert_same(a: dict, b: dict) -> None:
    assert a["len"] == b["len"]
    assert a["next_id"] == b["next_id"]
    assert a["metadata"] == b["metadata"]
    for key in ("embeddings", "places", "ids", "poses"):
        np.testing.assert_array_equal(a[key], b[key])


def rigid(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    t = np.eye(4)
    t[:3, :3] = q
    t[:3, 3] = rng.uniform(-50, 50, 3)
    return t


# ---------------------------------------------------------------------- search


def test_each_entry_finds_itself_first():
    db, vectors = make_db()
    for i in range(N):
        best = db.query(vectors[i] * 3.0, k=3)[0]  # the query's scale does not matter
        assert isinstance(best, Match)
        assert best.entry_id == i
        assert best.place == i // 4
        assert best.similarity == pytest.approx(1.0, abs=1e-6)
        assert best.distance == pytest.approx(0.0, abs=1e-6)
        assert best.metadata == {"frame": i, "tag": f"f{i}"}
        assert best.pose is None
    np.testing.assert_allclose(np.linalg.norm(db.embeddings, axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize("k", [1, 3, 7, N, N + 5])
def test_top_k_equals_the_reference(k):
    db, vectors = make_db()
    rng = np.random.default_rng(1)
    for q in rng.standard_normal((4, D)):
        ref = reference_top_k(vectors, q, k)
        matches = db.query(q, k=k)
        assert len(matches) == min(k, N)
        assert [m.entry_id for m in matches] == [row for row, _ in ref]
        np.testing.assert_allclose([m.similarity for m in matches], [s for _, s in ref], atol=1e-5)
        np.testing.assert_allclose([m.distance for m in matches], [1 - s for _, s in ref], atol=1e-5)


def test_batch_query_equals_single_queries():
    db, _ = make_db()
    queries = np.random.default_rng(2).standard_normal((9, D))
    rows, sims = db.query_batch(queries, k=5)
    assert rows.shape == sims.shape == (9, 5)
    assert rows.dtype == np.int64
    assert sims.dtype == np.float32
    for i, q in enumerate(queries):
        single = db.query(q, k=5)
        assert [m.entry_id for m in single] == db.entry_ids[rows[i]].tolist()
        assert [m.similarity for m in single] == sims[i].tolist()  # exactly: candidates are re-scored alike
    assert np.all(np.diff(sims, axis=1) <= 0)  # best first
    rows_all, _ = db.query_batch(queries, k=100)
    assert rows_all.shape == (9, N)  # k' = min(k, len)


def test_batch_query_in_blocks_equals_one_block(monkeypatch):
    db, _ = make_db()
    queries = np.random.default_rng(3).standard_normal((7, D))
    whole = db.query_batch(queries, k=4)
    monkeypatch.setattr(placedb_search, "_SCORE_BLOCK", 2 * N)  # two queries per block
    blocked = db.query_batch(queries, k=4)
    np.testing.assert_array_equal(whole[0], blocked[0])
    np.testing.assert_array_equal(whole[1], blocked[1])


def test_equal_similarities_are_ordered_by_row():
    rng = np.random.default_rng(0)
    target = rng.standard_normal(D)
    others = rng.standard_normal((30, D))
    vectors = others.copy()
    copies = [3, 8, 11, 17, 22, 29]  # six identical entries scattered among the others
    vectors[copies] = target
    db = PlaceDB(D, "m")
    db.add(vectors, np.arange(30))
    for k in (2, 4, 6, 9):  # ties at the k-th place too: the lowest rows win
        rows, sims = db.query_batch(np.stack([target, target * 2]), k=k)
        assert rows[0].tolist()[: min(k, 6)] == copies[: min(k, 6)]
        np.testing.assert_array_equal(rows[0], rows[1])
        np.testing.assert_allclose(sims[0, : min(k, 6)], 1.0, atol=1e-6)
        assert [m.entry_id for m in db.query(target, k=k)] == rows[0].tolist()


def test_float16_storage_agrees_with_the_reference_and_makes_a_smaller_file(tmp_path):
    db16, vectors = make_db(dtype="float16")
    db32, _ = make_db(dtype="float32")
    assert db16.embeddings.dtype == np.float16
    queries = np.random.default_rng(4).standard_normal((6, D))
    rows, sims = db16.query_batch(queries, k=5)
    for i, q in enumerate(queries):
        ref = reference_top_k(vectors, q, N)
        ref_sim = dict(ref)
        # the ranks are right up to float16 rounding: each returned entry's true similarity is the reference's
        np.testing.assert_allclose([ref_sim[int(r)] for r in rows[i]], [s for _, s in ref[:5]], atol=2e-3)
        np.testing.assert_allclose(sims[i], [ref_sim[int(r)] for r in rows[i]], atol=2e-3)
    assert (rows[:, 0] == db32.query_batch(queries, k=1)[0][:, 0]).all()
    size16 = db16.save(tmp_path / "f16.npz").stat().st_size
    size32 = db32.save(tmp_path / "f32.npz").stat().st_size
    assert size16 < size32
    emb_bytes = N * D * 2  # the embeddings are the difference: half the bytes
    assert size32 - size16 == pytest.approx(emb_bytes, rel=0.05)


def test_float16_search_copy_follows_adds_and_removes():
    db, vectors = make_db(dtype="float16")
    extra = np.random.default_rng(5).standard_normal(D)
    assert db.query(extra, k=1)[0].similarity < 0.99  # builds the float32 search copy
    (new_id,) = db.add(extra, 999)
    assert db.query(extra, k=1)[0].entry_id == new_id
    db.remove(entry_ids=[new_id])
    assert db.query(extra, k=1)[0].entry_id != new_id
    assert db.query(vectors[5], k=1)[0].entry_id == 5


def test_tiny_and_huge_vectors_are_normalised():
    db = PlaceDB(D, "m")
    v = np.random.default_rng(9).standard_normal((2, D))
    db.add(np.stack([v[0] * 1e-300, v[1] * 1e300]), [0, 1])
    np.testing.assert_allclose(np.linalg.norm(db.embeddings, axis=1), 1.0, atol=1e-6)
    assert [m.entry_id for m in db.query(v[1] * 1e-300, k=2)] == [1, 0]


def test_adding_one_at_a_time_equals_one_batch():
    rng = np.random.default_rng(6)
    vectors = rng.standard_normal((300, D))
    places = rng.integers(0, 20, 300)
    one_by_one = PlaceDB(D, "m")
    for v, p in zip(vectors, places, strict=True):
        one_by_one.add(v, int(p))
    batch = PlaceDB(D, "m")
    batch.add(vectors, places)
    np.testing.assert_array_equal(one_by_one.embeddings, batch.embeddings)
    np.testing.assert_array_equal(one_by_one.places, batch.places)
    np.testing.assert_array_equal(one_by_one.entry_ids, np.arange(300))
    q = rng.standard_normal((5, D))
    np.testing.assert_array_equal(one_by_one.query_batch(q, 8)[0], batch.query_batch(q, 8)[0])


# ---------------------------------------------------------------------- remove and ids


def test_remove_by_id_and_queries_never_return_it():
    db, vectors = make_db()
    gone = [0, 7, 33]
    assert db.remove(entry_ids=gone) == 3
    assert len(db) == N - 3
    assert not set(gone) & set(db.entry_ids.tolist())
    keep = [i for i in range(N) if i not in gone]
    for i in gone:
        hits = db.query(vectors[i], k=N)
        assert len(hits) == N - 3
        assert i not in [m.entry_id for m in hits]
    # the rest still match the reference, by entry id
    q = vectors[7] + 0.1
    ref = reference_top_k(vectors[keep], q, 5)
    assert [m.entry_id for m in db.query(q, k=5)] == [keep[row] for row, _ in ref]
    assert db.metadata[0] == {"frame": 1, "tag": "f1"}


def test_remove_unknown_ids_names_them_and_removes_nothing():
    db, _ = make_db()
    before = snapshot(db)
    with pytest.raises(ValueError, match=r"unknown entry ids.*\b999\b"):
        db.remove(entry_ids=[3, 999])
    assert_same(before, snapshot(db))
    db.remove(entry_ids=[3])
    with pytest.raises(ValueError, match=r"unknown entry ids.*\b3\b"):  # removed ids are unknown too
        db.remove(entry_ids=[3])


def test_remove_by_place():
    db, vectors = make_db()
    assert db.remove(places=[2, 5]) == 8  # four entries per place
    assert not np.isin(db.places, [2, 5]).any()
    for i in (8, 9, 10, 11, 20, 23):
        assert db.query(vectors[i], k=N)[0].place not in (2, 5)
        assert i not in [m.entry_id for m in db.query(vectors[i], k=N)]
    assert db.remove(places=[2, 1234]) == 0
    assert len(db) == N - 8


@pytest.mark.parametrize("kwargs", [{}, {"entry_ids": [1], "places": [0]}])
def test_remove_takes_exactly_one_selector(kwargs):
    db, _ = make_db()
    with pytest.raises(ValueError, match="exactly one"):
        db.remove(**kwargs)
    assert len(db) == N


def test_ids_are_never_reused(tmp_path):
    db, vectors = make_db()
    db.remove(entry_ids=[N - 1, N - 2])
    new = db.add(vectors[:2], [0, 0])
    assert new.tolist() == [N, N + 1]  # not N - 2, N - 1
    db.remove(entry_ids=new)
    loaded = PlaceDB.load(db.save(tmp_path / "db.npz"))
    assert loaded.next_id == N + 2
    assert loaded.add(vectors[0], 0).tolist() == [N + 2]


def test_views_are_read_only_snapshots():
    db, _ = make_db()
    places = db.places
    with pytest.raises(ValueError, match="read-only"):
        places[0] = 5
    with pytest.raises(ValueError, match="read-only"):
        db.embeddings[0, 0] = 1.0
    db.remove(entry_ids=[0, 1, 2, 3])
    assert places.tolist() == (np.arange(N) // 4).tolist()  # unchanged by the remove


# ---------------------------------------------------------------------- files


def test_save_load_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    db = PlaceDB(D, "gin-a", dtype="float32")
    poses = [rigid(rng), None, rigid(rng), None, None, rigid(rng)]
    meta = [{"seq": "dawn", "frame": i, "xyz": [1.5, 2.0, i]} for i in range(6)]
    db.add(rng.standard_normal((6, D)), [4, 4, 0, 1, 9, 9], poses=poses, metadata=meta)
    db.add(rng.standard_normal((2, D)), [3, 3], poses=np.stack([rigid(rng), rigid(rng)]))
    db.remove(entry_ids=[1])
    path = db.save(tmp_path / "places.db")  # any name: no .npz is appended
    assert path == tmp_path / "places.db"
    assert sorted(os.listdir(tmp_path)) == ["places.db"]

    back = PlaceDB.load(path, model_id="gin-a")
    assert (back.dim, back.model_id, back.dtype, len(back)) == (D, "gin-a", "float32", 7)
    assert_same(snapshot(db), snapshot(back))
    assert back.has_pose.tolist() == [True, True, False, False, True, True, True]
    hit = back.query(db.embeddings[1], k=1)[0]
    assert hit.entry_id == 2
    np.testing.assert_array_equal(hit.pose, poses[2])
    assert back.query(db.embeddings[2], k=1)[0].pose is None
    assert back.metadata[2] == {"seq": "dawn", "frame": 3, "xyz": [1.5, 2.0, 3]}
    s = back.summary()
    assert s["file_bytes"] == path.stat().st_size
    assert (s["entries"], s["places"], s["with_pose"], s["next_id"]) == (7, 5, 5, 8)
    assert (s["entries_per_place_min"], s["entries_per_place_max"]) == (1, 2)
    with np.load(path, allow_pickle=False) as z:  # plain arrays only, the documented keys
        assert str(z["format"]) == FORMAT_NAME
        assert all(z[key].dtype != object for key in z.files)


def test_empty_database_round_trip(tmp_path):
    db = PlaceDB(D, "m", dtype="float16")
    back = PlaceDB.load(db.save(tmp_path / "empty.npz"))
    assert (len(back), back.dtype, back.next_id) == (0, "float16", 0)
    with pytest.raises(ValueError, match="the place database is empty"):
        back.query(np.ones(D))


def boom(*args, **kwargs):
    raise OSError("disk full (simulated)")


@pytest.mark.parametrize(("target", "name"), [(os, "replace"), (os, "fsync"), (np, "savez")])
def test_failed_save_keeps_the_old_file_and_leaves_no_temp_file(tmp_path, monkeypatch, target, name):
    db, vectors = make_db()
    path = db.save(tmp_path / "db.npz")
    old = path.read_bytes()
    db.add(vectors[:3], [0, 0, 0])
    monkeypatch.setattr(target, name, boom)
    with pytest.raises(OSError, match="simulated"):
        db.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == old
    assert os.listdir(tmp_path) == ["db.npz"]
    assert len(PlaceDB.load(path)) == N


def test_truncated_file_is_refused_and_left_unchanged(tmp_path):
    db, _ = make_db()
    data = db.save(tmp_path / "db.npz").read_bytes()
    bad = tmp_path / "half.npz"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"half\.npz \(\d+ bytes\) is not a readable place database, truncated"):
        PlaceDB.load(bad)
    assert bad.read_bytes() == data[: len(data) // 2]
    assert sorted(os.listdir(tmp_path)) == ["db.npz", "half.npz"]


def test_garbage_file_is_refused(tmp_path):
    bad = tmp_path / "noise.npz"
    bad.write_bytes(np.random.default_rng(0).bytes(500))
    with pytest.raises(ValueError, match="not a readable place database"):
        PlaceDB.load(bad)


def test_corrupted_bytes_are_refused(tmp_path):
    db, _ = make_db()
    path = db.save(tmp_path / "db.npz")
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the embeddings: the zip's CRC no longer matches
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"not a readable place database.*CRC"):
        PlaceDB.load(bad)


def test_a_damaged_end_of_the_file_is_named_not_just_an_errno(tmp_path):
    db, _ = make_db()
    data = bytearray(db.save(tmp_path / "db.npz").read_bytes())
    data[-3] ^= 0x80  # the zip's end-of-directory record: Python's zipfile seeks outside the file (EINVAL)
    bad = tmp_path / "end.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"zip directory .* is damaged: it points outside the file") as exc:
        PlaceDB.load(bad)
    assert "Errno" not in str(exc.value) and "vpr-db build" in str(exc.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nothing\.npz"):
        PlaceDB.load(tmp_path / "nothing.npz")


def test_foreign_npz_names_the_expected_format(tmp_path):
    other = tmp_path / "graphs.npz"
    np.savez(other, format=np.array("graphvpr-graphs"), x=np.zeros(3))
    with pytest.raises(ValueError, match=r"not a 'graphvpr-places' place database.*graphvpr-graphs"):
        PlaceDB.load(other)
    plain = tmp_path / "plain.npz"
    np.savez(plain, a=np.zeros(3))
    with pytest.raises(ValueError, match="graphvpr-places"):
        PlaceDB.load(plain)


def rewrite(path, out, **changes):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(out, **arrays)
    return out


def test_unknown_format_version_names_the_supported_ones(tmp_path):
    db, _ = make_db()
    path = db.save(tmp_path / "db.npz")
    future = rewrite(path, tmp_path / "v9.npz", format_version=np.array(9))
    with pytest.raises(ValueError, match="format_version 9; this code reads version 1, 2"):
        PlaceDB.load(future)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"places": np.zeros(N - 1, dtype=np.int64)}, "60 embeddings but 59 places"),
        ({"entry_ids": np.zeros(N, dtype=np.int64)}, "strictly increasing"),
        ({"next_id": np.array(5)}, "below next_id"),
        ({"metadata_json": np.frombuffer(b"[{}]", dtype=np.uint8)}, "list of 60 dicts"),
        ({"pose_rows": np.array([0])}, "one per pose row"),
        ({"embeddings": np.ones((N, D), dtype=np.float32)}, "not unit"),
        ({"dtype": np.array("int8")}, "dtype must be one of float32, float16"),
    ],
)
def test_inconsistent_file_is_refused(tmp_path, changes, message):
    db, _ = make_db()
    bad = rewrite(db.save(tmp_path / "db.npz"), tmp_path / "bad.npz", **changes)
    with pytest.raises(ValueError, match=f"bad.npz is inconsistent: .*{message}"):
        PlaceDB.load(bad)


def test_model_mismatch_is_refused_by_name(tmp_path):
    db, _ = make_db(model_id="gin-2024-05")
    path = db.save(tmp_path / "db.npz")
    with pytest.raises(
        ValueError,
        match=r"db\.npz was built with model gin-2024-05, but the model in use is gin-2024-06; "
        r"rebuild it with vpr-db build",
    ):
        PlaceDB.load(path, model_id="gin-2024-06")
    assert PlaceDB.load(path, model_id="gin-2024-05").model_id == "gin-2024-05"
    assert PlaceDB.load(path).model_id == "gin-2024-05"


# ---------------------------------------------------------------------- validation


def bad_calls():
    v = np.random.default_rng(8).standard_normal((2, D))
    nan = v.copy()
    nan[1, 3] = np.nan
    zero = v.copy()
    zero[0] = 0
    return [
        ("dim mismatch", lambda db: db.add(np.ones((2, D + 1)), [0, 0]), rf"dimension {D + 1} .* dimension {D}"),
        ("NaN", lambda db: db.add(nan, [0, 0]), "finite; row 1"),
        ("inf", lambda db: db.add(v * np.inf, [0, 0]), "finite"),
        ("zero vector", lambda db: db.add(zero, [0, 0]), "non-zero; row 0"),
        ("3-D embeddings", lambda db: db.add(v[None], [0, 0]), "must be"),
        ("strings", lambda db: db.add(np.array([["a"] * D]), [0]), "numeric"),
        ("places length", lambda db: db.add(v, [0]), r"places must be \[2\]"),
        ("negative place", lambda db: db.add(v, [0, -1]), "non-negative"),
        ("float places", lambda db: db.add(v, [0.5, 1.0]), "integers"),
        ("bad metadata", lambda db: db.add(v, [0, 0], metadata=[{}, {"x": object()}]), r"metadata\[1\] .*JSON"),
        ("NaN metadata", lambda db: db.add(v, [0, 0], metadata=[{"x": float("nan")}, {}]), r"metadata\[0\]"),
        ("metadata count", lambda db: db.add(v, [0, 0], metadata=[{}]), "one dict per embedding"),
        ("metadata not dict", lambda db: db.add(v, [0, 0], metadata=[{}, 3]), "must be a dict"),
        ("pose shape", lambda db: db.add(v, [0, 0], poses=np.zeros((2, 3, 4))), r"shape \[2, 4, 4\]"),
        ("pose NaN", lambda db: db.add(v, [0, 0], poses=[None, np.full((4, 4), np.nan)]), "pose 1 must be finite"),
        ("k=0", lambda db: db.query(v[0], k=0), "k must be an integer >= 1"),
        ("batch k=0", lambda db: db.query_batch(v, k=0), "k must be"),
        ("query dim", lambda db: db.query(np.ones(D - 1)), rf"query dimension {D - 1} .* dimension {D}"),
        ("query NaN", lambda db: db.query(nan[1]), "finite"),
        ("query zero", lambda db: db.query(np.zeros(D)), "non-zero"),
        ("query 2-D", lambda db: db.query(v), "query_batch"),
    ]


@pytest.mark.parametrize(("call", "message"), [c[1:] for c in bad_calls()], ids=[c[0] for c in bad_calls()])
def test_bad_input_raises_and_changes_nothing(call, message):
    db, _ = make_db()
    db.query(np.ones(D))  # the search state exists
    before = snapshot(db)
    with pytest.raises(ValueError, match=message):
        call(db)
    assert_same(before, snapshot(db))
    assert db.add(np.ones(D), 0).tolist() == [N]  # and the next id was not consumed


def test_empty_database_query_is_refused():
    db = PlaceDB(D, "m")
    with pytest.raises(ValueError, match="the place database is empty"):
        db.query(np.ones(D))
    with pytest.raises(ValueError, match="the place database is empty"):
        db.query_batch(np.ones((2, D)))


@pytest.mark.parametrize(
    ("args", "message"),
    [((0, "m"), "dim must be a positive integer"), ((D, ""), "model_id"), ((D, "m", "int8"), "float32, float16")],
)
def test_bad_constructor_arguments(args, message):
    with pytest.raises(ValueError, match=message):
        PlaceDB(*args)


def test_match_row_out_of_range():
    db, _ = make_db(n=4)
    assert db.match(2, 0.5).distance == pytest.approx(0.5)
    with pytest.raises(IndexError, match="row 4 out of range"):
        db.match(4, 0.5)


# ---------------------------------------------------------------------- scene structure (format version 2)


def _structure(rng: np.random.Generator, n: int):
    from vpr.runtime.verify import Structure

    xyz = rng.normal(0, 5, (n, 3)).astype(np.float32)
    xyz[::3] = np.nan  # blobs without depth are kept as they are
    boxes = rng.integers(0, 300, (n, 4)).astype(np.int16)
    return Structure(
        rng.integers(0, 18, n).astype(np.uint8), xyz, rng.integers(20, 900, n).astype(np.int32), boxes, (320, 240)
    )


def test_structures_round_trip_and_follow_removes(tmp_path):
    rng = np.random.default_rng(0)
    db = PlaceDB(D, "gin-test")
    structs = [_structure(rng, n) for n in (5, 0, 12)]
    db.add(rng.standard_normal((3, D)), [0, 1, 2], structures=[structs[0], None, structs[1]])
    db.add(rng.standard_normal(D), 3, structures=[structs[2]])
    assert db.has_structure.tolist() == [True, False, True, True]
    loaded = PlaceDB.load(db.save(tmp_path / "p.npz"))
    assert loaded.has_structure.tolist() == [True, False, True, True]
    assert loaded.summary()["with_structure"] == 3
    for got, want in zip(loaded.structures([0, 2, 3]), [structs[0], structs[1], structs[2]], strict=True):
        for key in ("labels", "xyz", "areas", "boxes"):
            np.testing.assert_array_equal(getattr(got, key), getattr(want, key))
        assert got.image_size == want.image_size
    assert loaded.structures([1]) == [None]
    loaded.remove(entry_ids=[0])
    (first,) = loaded.structures([0])
    assert first is None and loaded.structures([2])[0].num_nodes == 12


def test_a_version_1_file_loads_without_structure(tmp_path):
    """A database written before scene structure existed: every entry is found by embedding and none
    can be verified (Recognizer reports them as unverifiable)."""
    db, _ = make_db(8)
    path = db.save(tmp_path / "v2.npz")
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files if not k.startswith("struct_")}
    arrays["format_version"] = np.array(1, dtype=np.int64)
    old = tmp_path / "v1.npz"
    np.savez(old, **arrays)
    loaded = PlaceDB.load(old)
    assert len(loaded) == 8 and not loaded.has_structure.any()
    assert loaded.structures([0, 7]) == [None, None]
    resaved = PlaceDB.load(loaded.save(tmp_path / "again.npz"))  # written as version 2
    with np.load(tmp_path / "again.npz") as f:
        assert int(f["format_version"]) == placedb_format.FORMAT_VERSION == 2
    assert not resaved.has_structure.any()


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("struct_counts", np.array([3, 3, 3], np.int32), "struct_counts"),
        ("struct_xyz", np.zeros((2, 3), np.float32), "struct_xyz"),
        ("struct_labels", np.zeros(9, np.int64), "struct_labels"),
    ],
)
def test_inconsistent_structure_is_refused(tmp_path, key, value, message):
    rng = np.random.default_rng(1)
    db = PlaceDB(D, "gin-test")
    db.add(rng.standard_normal((2, D)), [0, 1], structures=[_structure(rng, 4), _structure(rng, 5)])
    path = db.save(tmp_path / "p.npz")
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays[key] = value
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=message):
        PlaceDB.load(path)
    del arrays[key]
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="missing arrays"):
        PlaceDB.load(path)


def test_structures_must_be_structures():
    db = PlaceDB(D, "gin-test")
    with pytest.raises(ValueError, match="structures must be 2 items"):
        db.add(np.ones((2, D)), [0, 1], structures=[None])
    with pytest.raises(ValueError, match="structures"):
        db.add(np.ones((1, D)), [0], structures=["graph"])
    # what the file cannot hold exactly is refused on the way in, not wrapped when saved
    s = _structure(np.random.default_rng(0), 3)
    wide = type(s)(s.labels.astype(np.int64) + 300, s.xyz, s.areas, s.boxes, s.image_size)
    with pytest.raises(ValueError, match=r"structures\[0\]: structure labels has values outside uint8"):
        db.add(np.ones((1, D)), [0], structures=[wide])
    assert len(db) == 0
    db.add(np.ones((1, D)), [0], structures=[type(s)(s.labels.astype(np.int64), s.xyz, s.areas, s.boxes, (320, 240))])
    assert db.structures([0])[0].labels.dtype == np.uint8


def test_place_at_finds_the_nearest_entry_and_the_border():
    db = PlaceDB(D, "gin-test")
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 2.0, 3.0]  # entries 1 m apart on a line; places 0, 0, 1, 1
    db.add(np.eye(D)[:4], [0, 0, 1, 1], poses)
    row, place, margin = db.place_at([1.3, 0.0, 0.0])
    assert (row, place) == (1, 0) and margin == pytest.approx(0.7 - 0.3)
    row, place, margin = db.place_at([2.9, 0.5, 0.0])
    assert (row, place) == (3, 1) and margin > 0
    assert PlaceDB(D, "x").place_at([0, 0, 0]) is None
    with pytest.raises(ValueError, match="position"):
        db.place_at([0, 0])


def test_matches_of_rows_equal_match_and_can_share_metadata():
    db, _ = make_db(10)
    ms = db.matches([3, 0, 7], [0.5, 0.25, -0.1])
    assert ms == [db.match(3, 0.5), db.match(0, 0.25), db.match(7, -0.1)]
    shared = db.matches([3], [0.5], copy_metadata=False)[0]
    assert shared.metadata is db._meta[3] and ms[0].metadata is not db._meta[3]
    with pytest.raises(ValueError, match="2 rows but 1 similarities"):
        db.matches([1, 2], [0.1])
    with pytest.raises(IndexError):
        db.matches([10], [0.1])


def test_place_at_follows_adds_and_removes():
    db = PlaceDB(D, "gin-test")
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[:, 0, 3] = [0.0, 10.0]
    db.add(np.eye(D)[:2], [0, 1], poses)
    assert db.place_at([4.0, 0.0, 0.0])[:2] == (0, 0)
    near = np.eye(4)
    near[0, 3] = 4.5
    (new,) = db.add(np.eye(D)[2], 2, near)
    assert db.place_at([4.0, 0.0, 0.0])[:2] == (2, 2)  # the new entry, not the cached index
    db.remove(entry_ids=[new])
    assert db.place_at([4.0, 0.0, 0.0])[:2] == (0, 0)
