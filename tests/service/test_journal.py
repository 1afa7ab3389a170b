"""The write-ahead journal and DurableDB: nothing acknowledged is lost (reopen, torn tails, kill -9), corruption
is refused, retries are not enrolled twice, and invalid input never reaches the journal."""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import zlib
from pathlib import Path

import numpy as np
import pytest

from vpr.runtime.placedb import PlaceDB
from vpr.runtime.verify import Structure
from vpr.service.journal import STRUCT_ARRAYS, DurableDB, repair_journal
from vpr.service.journal_file import HEADER, MAGIC, Journal, JournalDamage, encode_record

D = 8
MODEL = "gvpr-test"


def unit_vectors(n: int, seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).standard_normal((n, D))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def pose_of(i: int) -> np.ndarray:
    p = np.eye(4)
    p[:3, 3] = [i, 2.0 * i, -0.5 * i]
    return p


def enroll_some(ddb: DurableDB, n: int, seed: int = 0, start: int = 0) -> list[int]:
    """Enroll ``n`` unit vectors (place ``i // 2``, a pose on every third, metadata ``{"frame": i}``)."""
    ids = []
    for j, v in enumerate(unit_vectors(n, seed)):
        i = start + j
        entry_id, dup = ddb.enroll(v, i // 2, pose=pose_of(i) if i % 3 == 0 else None, metadata={"frame": i})
        assert not dup
        ids.append(entry_id)
    return ids


def snapshot(db: PlaceDB) -> dict:
    """What every entry keeps (``PlaceDB.entries`` of all rows: ids, places, embeddings, poses, metadata)."""
    return db.entries(np.arange(len(db))) | {"next_id": db.next_id}


def assert_same(a: dict, b: dict) -> None:
    assert (a["next_id"], a["metadata"]) == (b["next_id"], b["metadata"])
    for key in ("entry_ids", "places", "embeddings", "poses"):
        np.testing.assert_array_equal(a[key], b[key])


def record_offsets(path: Path) -> list[int]:
    replay = Journal.replay(path)
    offsets = []
    for _ in replay:
        offsets.append(replay.offset)
    return offsets


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    return tmp_path / "places.npz"


def journal_of(db_path: Path) -> Path:
    return db_path.with_name(db_path.name + ".journal")


# ---------------------------------------------------------------------------------------------- Journal


def test_record_format_is_the_documented_one(tmp_path: Path) -> None:
    path = tmp_path / "j"
    emb = np.arange(3, dtype=">f8")  # big-endian input is stored little-endian
    with Journal(path) as j:
        j.append({"op": "x", "n": 1}, {"emb": emb, "ids": np.array([[1, 2]], dtype=np.int64)})
        assert j.size == path.stat().st_size
    raw = path.read_bytes()
    magic, jlen, blen, crc = struct.unpack_from("<4sIII", raw, 0)
    assert magic == MAGIC == b"GVJ1" and HEADER.size == 16
    assert len(raw) == 16 + jlen + blen
    assert zlib.crc32(raw[16:]) == crc
    doc = json.loads(raw[16 : 16 + jlen].decode("utf-8"))
    assert doc["record"] == {"op": "x", "n": 1}
    assert doc["arrays"] == [
        {"name": "emb", "dtype": "<f8", "shape": [3]},
        {"name": "ids", "dtype": "<i8", "shape": [1, 2]},
    ]
    assert raw[16 + jlen :] == np.arange(3, dtype="<f8").tobytes() + np.array([1, 2], dtype="<i8").tobytes()


def test_journal_round_trip_and_reset(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "j"
    arrays = {
        "f4": np.linspace(0, 1, 6, dtype=np.float32).reshape(2, 3),
        "f2": np.array([1.5, -2], dtype=np.float16),
        "u1": np.array([0, 255], dtype=np.uint8),
        "b": np.array([True, False]),
        "empty": np.zeros((0, 4)),
    }
    with Journal(path) as j:
        for i in range(3):
            j.append({"i": i, "text": "é"}, arrays)
        j.append({"last": True})
    replay = Journal.replay(path)
    got = list(replay)
    assert [r for r, _ in got] == [{"i": 0, "text": "é"}, {"i": 1, "text": "é"}, {"i": 2, "text": "é"}, {"last": True}]
    for _, arrs in got[:3]:
        assert arrs.keys() == arrays.keys()
        for name, a in arrays.items():
            assert arrs[name].dtype == a.dtype and arrs[name].shape == a.shape
            np.testing.assert_array_equal(arrs[name], a)
    assert got[3][1] == {}
    assert replay.records == 4 and replay.torn_bytes == 0 and replay.valid_bytes == path.stat().st_size

    with Journal(path) as j:
        j.reset([({"fresh": 1}, None)])
        j.append({"fresh": 2})
    assert [r for r, _ in Journal.replay(path)] == [{"fresh": 1}, {"fresh": 2}]
    assert sorted(p.name for p in path.parent.iterdir()) == ["j"]  # no temporary file left
    with Journal(path) as j:
        j.truncate()
    assert path.stat().st_size == 0 and list(Journal.replay(path)) == []


def test_journal_refuses_what_it_cannot_store(tmp_path: Path) -> None:
    with Journal(tmp_path / "j") as j:
        with pytest.raises(ValueError, match="JSON"):
            j.append({"x": float("nan")})
        with pytest.raises(ValueError, match="dtype"):
            j.append({"x": 1}, {"o": np.array(["a"], dtype=object)})
        assert j.size == 0
        j.close()
        with pytest.raises(ValueError, match="closed"):
            j.append({"x": 1})
    with pytest.raises(FileNotFoundError, match="journal not found"):
        Journal.replay(tmp_path / "missing")


def test_journal_is_locked_while_open(tmp_path: Path) -> None:
    path = tmp_path / "j"
    with Journal(path):
        with pytest.raises(ValueError, match="in use"):
            Journal(path)
    Journal(path).close()  # released on close


# ---------------------------------------------------------------------------------------------- DurableDB


def test_enrolls_survive_reopen_without_save(db_path: Path) -> None:
    with DurableDB(db_path, MODEL, D) as ddb:
        assert ddb.journal_path == journal_of(db_path)
        ids = enroll_some(ddb, 20)
        before = snapshot(ddb.db)
    assert ids == list(range(20))
    assert not db_path.exists()
    with DurableDB(db_path, MODEL, D) as again:
        assert_same(snapshot(again.db), before)
        assert again.replayed == 20 and again.skipped == 0 and again.torn_bytes == 0
        assert again.db.has_pose.sum() == 7
        assert again.db.metadata[5] == {"frame": 5}
        np.testing.assert_array_equal(again.db.poses[3], pose_of(3))
        np.testing.assert_allclose(again.db.embeddings, unit_vectors(20), atol=1e-6)
        summary = again.journal_summary()
        assert summary["replayed"] == 20 and summary["torn_bytes"] == 0


def test_save_compacts_and_later_enrolls_replay(db_path: Path) -> None:
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 10)
        assert journal_of(db_path).stat().st_size > 0
        assert ddb.save() == db_path
        assert journal_of(db_path).stat().st_size == 0  # no request keys: an empty journal
        enroll_some(ddb, 5, seed=1, start=10)
        before = snapshot(ddb.db)
    assert len(list(Journal.replay(journal_of(db_path)))) == 5
    assert len(PlaceDB.load(db_path)) == 10
    with DurableDB(db_path, MODEL, D) as again:
        assert_same(snapshot(again.db), before)
        assert again.replayed == 5 and again.skipped == 0
        assert len(again) == 15


def test_crash_between_save_and_journal_reset_replays_without_duplicates(db_path: Path) -> None:
    journal = journal_of(db_path)
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 10)
        assert ddb.remove(entry_ids=[3, 4]) == 2
        assert ddb.enroll(unit_vectors(1, seed=5)[0], 9, request_key="c:1") == (10, False)
        old_journal = journal.read_bytes()
        ddb.save()
        before = snapshot(ddb.db)
    journal.write_bytes(old_journal)  # as if the crash came after the database file, before the journal reset
    with DurableDB(db_path, MODEL, D) as again:
        assert_same(snapshot(again.db), before)
        assert len(again) == 9
        assert again.replayed == 0 and again.skipped == 12
        assert again.enroll(unit_vectors(1, seed=5)[0], 9, request_key="c:1") == (10, True)


def test_remove_by_places_replays_as_entry_ids(db_path: Path) -> None:
    """A remove of place 1 before a later enroll of place 1 must not remove that later entry on replay."""
    journal = journal_of(db_path)
    v = unit_vectors(3)
    with DurableDB(db_path, MODEL, D) as ddb:
        ddb.enroll(v[0], 1)
        ddb.enroll(v[1], 2)
        assert ddb.remove(places=[1]) == 1
        assert ddb.enroll(v[2], 1) == (2, False)
        old_journal = journal.read_bytes()
        ddb.save()
    journal.write_bytes(old_journal)
    with DurableDB(db_path, MODEL, D) as again:
        assert again.db.entry_ids.tolist() == [1, 2]
        assert again.db.places.tolist() == [2, 1]


@pytest.mark.parametrize(
    "tail",
    [b"\x00" * 7, b"GVJ1\x10\x00", b"junk" * 40, "half-record"],
    ids=["zeros", "partial-header", "garbage", "half-record"],
)
def test_torn_tail_is_ignored_and_cut(db_path: Path, tail: bytes | str) -> None:
    journal = journal_of(db_path)
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 5)
        before = snapshot(ddb.db)
    size = journal.stat().st_size
    if tail == "half-record":
        rec = encode_record({"op": "enroll", "model_id": MODEL, "entry_id": 5}, {"embedding": unit_vectors(1)[0]})
        tail = rec[: len(rec) // 2]
    with journal.open("ab") as f:
        f.write(tail)
    with DurableDB(db_path, MODEL, D) as again:
        assert_same(snapshot(again.db), before)
        assert again.torn_bytes == len(tail) > 0
        assert again.torn_reason
        assert journal.stat().st_size == size  # cut off, so new records do not follow garbage
        again.enroll(unit_vectors(1, seed=3)[0], 7)
    with DurableDB(db_path, MODEL, D) as third:
        assert len(third) == 6 and third.torn_bytes == 0


@pytest.mark.parametrize("where", ["payload", "length", "magic"])
def test_corrupt_middle_record_is_an_error(db_path: Path, where: str) -> None:
    journal = journal_of(db_path)
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 3)
        ddb.save()
        enroll_some(ddb, 5, seed=1, start=3)
    offsets = record_offsets(journal)
    assert len(offsets) == 5
    raw = bytearray(journal.read_bytes())
    flip = offsets[1] + {"payload": HEADER.size + 5, "length": 4, "magic": 0}[where]
    raw[flip] ^= 0x20
    journal.write_bytes(bytes(raw))
    db_bytes = db_path.read_bytes()
    with pytest.raises(ValueError, match=rf"{journal.name}.*corrupt at byte offset {offsets[1]}\b"):
        DurableDB(db_path, MODEL, D)
    assert db_path.read_bytes() == db_bytes
    assert journal.read_bytes() == bytes(raw)  # nothing cut or rewritten either
    with pytest.raises(ValueError, match=f"byte offset {offsets[1]}"):
        list(Journal.replay(journal))
    DurableDB(db_path.with_name("other.npz"), MODEL, D).close()  # the failed open released its lock
    Journal(journal).close()


@pytest.mark.parametrize("damage", ["flipped byte in the last record", "truncated to half"])
def test_a_damaged_tail_is_kept_in_a_quarantine_file_and_logged(db_path: Path, damage: str, caplog) -> None:
    journal = journal_of(db_path)
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 18)
    raw = bytearray(journal.read_bytes())
    offsets = record_offsets(journal)
    if damage == "truncated to half":
        ends = [*offsets[1:], len(raw)]
        raw = raw[: len(raw) // 2]
        good = sum(e <= len(raw) for e in ends)  # the records that are still whole
        cut_at = offsets[good]
    else:
        raw[-1] ^= 0xFF
        good, cut_at = len(offsets) - 1, offsets[-1]
    journal.write_bytes(bytes(raw))
    with caplog.at_level("WARNING", logger="vpr.service.journal"), DurableDB(db_path, MODEL, D) as again:
        assert len(again) == good < 18
        assert again.quarantined is not None and again.quarantined.parent == journal.parent
        assert again.quarantined.read_bytes() == bytes(raw[cut_at:])  # every cut byte is kept
        assert journal.read_bytes() == bytes(raw[:cut_at])
    [line] = [r.getMessage() for r in caplog.records if "copied to" in r.getMessage()]
    assert f"{len(raw) - cut_at} bytes at byte offset {cut_at} after {good} good records" in line
    assert str(again.quarantined) in line


def test_repair_quarantines_a_damaged_middle_and_keeps_every_record_it_can(db_path: Path) -> None:
    journal = journal_of(db_path)
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 4)
        ddb.save()
        for i in range(6):  # removes: losing one leaves the later records replayable
            ddb.enroll(unit_vectors(1, seed=10 + i)[0], 40 + i, request_key=f"c:{i}")
        ddb.remove(entry_ids=[0], request_key="c:r0")
        ddb.remove(entry_ids=[1], request_key="c:r1")
        ddb.remove(entry_ids=[2], request_key="c:r2")
    offsets = record_offsets(journal)
    raw = bytearray(journal.read_bytes())
    bad = offsets[-2]  # the second-last remove
    raw[bad + HEADER.size + 3] ^= 0x20
    journal.write_bytes(bytes(raw))
    with pytest.raises(JournalDamage, match=f"byte offset {bad}.*vpr-serve repair"):
        DurableDB(db_path, MODEL, D)
    report = repair_journal(db_path, MODEL, D)
    assert (report.damaged_at, report.kept_after, report.cut_after) == (bad, 1, 0)
    assert report.quarantined.read_bytes() == bytes(raw[bad : offsets[-1]])
    with DurableDB(db_path, MODEL, D) as fixed:
        assert sorted(fixed.db.entry_ids.tolist()) == [1, 3, 4, 5, 6, 7, 8, 9]  # only the damaged remove is lost
    assert repair_journal(db_path, MODEL, D).damaged_at is None  # a sound journal is left alone


def test_repair_cuts_at_the_damage_when_what_follows_cannot_replay(db_path: Path) -> None:
    journal = journal_of(db_path)
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 6)
    offsets = record_offsets(journal)
    raw = bytearray(journal.read_bytes())
    raw[offsets[2] + HEADER.size + 3] ^= 0x20  # enroll 2 lost: enrolls 3-5 would skip an entry id
    journal.write_bytes(bytes(raw))
    report = repair_journal(db_path, MODEL, D)
    assert (report.damaged_at, report.kept_after, report.cut_after) == (offsets[2], 0, 3)
    assert report.quarantined.read_bytes() == bytes(raw[offsets[2] :])  # nothing deleted
    with DurableDB(db_path, MODEL, D) as fixed:
        assert len(fixed) == 2


def test_duplicate_request_key(db_path: Path) -> None:
    journal = journal_of(db_path)
    v = unit_vectors(3)
    with DurableDB(db_path, MODEL, D) as ddb:
        assert ddb.enroll(v[0], 0, request_key="ab12:1") == (0, False)
        assert ddb.enroll(v[1], 0, request_key="ab12:2") == (1, False)
        size = journal.stat().st_size
        assert ddb.enroll(v[0], 0, request_key="ab12:1") == (0, True)
        assert len(ddb) == 2 and journal.stat().st_size == size
        assert ddb.remove(entry_ids=[1], request_key="ab12:3") == 1
        assert ddb.remove(entry_ids=[1], request_key="ab12:3") == 1  # a retry: not an unknown-id error
        with pytest.raises(ValueError, match="already used by a remove"):
            ddb.enroll(v[2], 0, request_key="ab12:3")
        with pytest.raises(ValueError, match="request_key"):
            ddb.enroll(v[2], 0, request_key="")
    with DurableDB(db_path, MODEL, D) as again:  # keys rebuilt from the journal
        assert again.enroll(v[0], 0, request_key="ab12:1") == (0, True)
        assert again.remove(entry_ids=[1], request_key="ab12:3") == 1
        assert len(again) == 1
        again.save()  # compaction keeps the keys
        assert len(list(Journal.replay(journal))) == 1
    with DurableDB(db_path, MODEL, D) as third:
        assert third.enroll(v[0], 0, request_key="ab12:1") == (0, True)
        assert third.enroll(v[1], 0, request_key="ab12:2") == (1, True)
        assert third.enroll(v[2], 0, request_key="ab12:4") == (2, False)
        assert len(third) == 2


def test_request_keys_are_bounded(db_path: Path) -> None:
    v = unit_vectors(4)
    with DurableDB(db_path, MODEL, D, max_request_keys=2) as ddb:
        for i in range(4):
            ddb.enroll(v[i], 0, request_key=f"k{i}")
        assert ddb.journal_summary()["request_keys"] == 2
        assert ddb.enroll(v[3], 0, request_key="k3") == (3, True)
        assert ddb.enroll(v[0], 0, request_key="k0") == (4, False)  # forgotten


def test_remove_is_journaled_and_checked_first(db_path: Path) -> None:
    journal = journal_of(db_path)
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 10)
        assert ddb.remove(entry_ids=[2, 5]) == 2
        assert ddb.remove(places=[3]) == 2  # entries 6, 7
        assert ddb.remove(places=[99]) == 0
        size = journal.stat().st_size
        with pytest.raises(ValueError, match="unknown entry ids"):
            ddb.remove(entry_ids=[1, 99])
        with pytest.raises(ValueError, match="unknown entry ids"):
            ddb.remove(entry_ids=[2])  # already removed
        with pytest.raises(ValueError, match="exactly one"):
            ddb.remove()
        with pytest.raises(ValueError, match="integers"):
            ddb.remove(places=[1.5])
        assert journal.stat().st_size == size
        before = snapshot(ddb.db)
    assert before["entry_ids"].tolist() == [0, 1, 3, 4, 8, 9]
    with DurableDB(db_path, MODEL, D) as again:
        assert_same(snapshot(again.db), before)
        assert again.replayed == 12


def test_other_model_is_refused(db_path: Path, tmp_path: Path) -> None:
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 2)
        ddb.save()
    with pytest.raises(ValueError, match=f"built with model {MODEL}, but the model in use is other"):
        DurableDB(db_path, "other", D)
    with pytest.raises(ValueError, match="dimensional"):
        DurableDB(db_path, MODEL, D + 1)

    journal = tmp_path / "foreign.journal"
    with DurableDB(tmp_path / "a.npz", MODEL, D, journal_path=journal) as ddb:
        enroll_some(ddb, 2)
    with pytest.raises(ValueError, match=rf"foreign\.journal was written for model '{MODEL}'.*in use is 'other'"):
        DurableDB(tmp_path / "b.npz", "other", D, journal_path=journal)
    assert not (tmp_path / "b.npz").exists()


def test_journal_of_an_older_database_is_refused(db_path: Path, tmp_path: Path) -> None:
    """A journal that continues past the database file's next id does not belong to it."""
    with DurableDB(db_path, MODEL, D) as ddb:
        enroll_some(ddb, 2)
        ddb.save()
        shutil.copy(db_path, tmp_path / "old.npz")
        enroll_some(ddb, 2, seed=1, start=2)
        ddb.save()
        enroll_some(ddb, 1, seed=2, start=4)
    shutil.copy(tmp_path / "old.npz", db_path)
    with pytest.raises(ValueError, match="next entry id is 2"):
        DurableDB(db_path, MODEL, D)


def test_invalid_enroll_is_refused_before_journaling(db_path: Path) -> None:
    journal = journal_of(db_path)
    v = unit_vectors(1)[0]
    with DurableDB(db_path, MODEL, D) as ddb:
        ddb.enroll(v, 0)
        size = journal.stat().st_size
        bad_calls = [
            ({"embedding": np.ones(D + 1), "place": 0}, "dimension"),
            ({"embedding": np.where(np.arange(D) == 2, np.nan, v), "place": 0}, "finite"),
            ({"embedding": np.zeros(D), "place": 0}, "non-zero"),
            ({"embedding": np.ones((2, D)), "place": [0, 1]}, "one"),
            ({"embedding": v, "place": -1}, "non-negative"),
            ({"embedding": v, "place": 1.5}, "integers"),
            ({"embedding": v, "place": 0, "pose": np.eye(3)}, "shape"),
            ({"embedding": v, "place": 0, "pose": np.full((4, 4), np.inf)}, "finite"),
            ({"embedding": v, "place": 0, "metadata": {"x": object()}}, "JSON"),
            ({"embedding": ["a"] * D, "place": 0}, "numeric"),
        ]
        for kwargs, message in bad_calls:
            with pytest.raises(ValueError, match=message):
                ddb.enroll(**kwargs)
        assert journal.stat().st_size == size and len(ddb) == 1 and ddb.db.next_id == 1
        assert ddb.enroll(v, 0) == (1, False)


def test_kill_9_loses_nothing_acknowledged(db_path: Path, tmp_path: Path) -> None:
    if not hasattr(signal, "SIGKILL"):
        pytest.skip("needs SIGKILL")
    script = textwrap.dedent(
        f"""
        import sys
        import numpy as np
        from vpr.service.journal import DurableDB

        ddb = DurableDB(sys.argv[1], {MODEL!r}, {D})
        rng = np.random.default_rng(0)
        for i in range(20000):
            entry_id, _ = ddb.enroll(rng.standard_normal({D}), i % 7, metadata={{"i": i}}, request_key=f"c:{{i}}")
            print(entry_id, flush=True)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(db_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    lines: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True)
    reader.start()
    acked: list[int] = []
    try:
        while len(acked) < 50:
            try:
                line = lines.get(timeout=15)
            except queue.Empty:
                proc.kill()
                pytest.fail(f"the child acknowledged only {len(acked)} enrolls; stderr: {proc.stderr.read()}")
            acked.append(int(line))
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=15) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=15)
        proc.stdout.close()
        proc.stderr.close()
    assert acked == list(range(50))
    with DurableDB(db_path, MODEL, D) as ddb:
        ids = ddb.db.entry_ids.tolist()
        assert set(acked) <= set(ids)
        assert ids == list(range(len(ids)))
        assert ddb.db.metadata[:50] == [{"i": i} for i in range(50)]
        assert ddb.enroll(unit_vectors(1)[0], 0, request_key="c:49") == (49, True)


def test_concurrent_enrolls(db_path: Path) -> None:
    ddb = DurableDB(db_path, MODEL, D)
    vectors = unit_vectors(200)
    results: list[list[int]] = [[] for _ in range(4)]
    errors: list[BaseException] = []
    barrier = threading.Barrier(4)

    def work(t: int) -> None:
        try:
            barrier.wait(timeout=10)
            for i in range(50):
                entry_id, dup = ddb.enroll(vectors[t * 50 + i], t, metadata={"t": t, "i": i}, request_key=f"{t}:{i}")
                assert not dup
                results[t].append(entry_id)
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    assert not errors, errors
    all_ids = sorted(i for r in results for i in r)
    assert all_ids == list(range(200))
    assert len(ddb) == 200
    before = snapshot(ddb.db)
    ddb.close()
    with DurableDB(db_path, MODEL, D) as again:
        assert_same(snapshot(again.db), before)
        assert again.replayed == 200
        for t, ids in enumerate(results):
            rows = again.db.rows_of(ids)
            assert again.db.places[rows].tolist() == [t] * 50
            assert [again.db.metadata[r] for r in rows] == [{"t": t, "i": i} for i in range(50)]
            np.testing.assert_allclose(again.db.embeddings[rows], vectors[t * 50 : t * 50 + 50], atol=1e-6)


# ---------------------------------------------------------------------------------------------- scene structure


def structure_of(seed: int, n: int = 5) -> Structure:
    """A scene structure of ``n`` blobs, the first without depth (NaN centre)."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-5.0, 20.0, (n, 3)).astype(np.float32)
    if n:
        xyz[0] = np.nan
    return Structure(
        labels=rng.integers(0, 18, n).astype(np.uint8),
        xyz=xyz,
        areas=rng.integers(1, 5000, n).astype(np.int32),
        boxes=rng.integers(-10, 300, (n, 4)).astype(np.int16),
        image_size=(320, 240),
    )


def assert_same_structure(a: Structure | None, b: Structure | None) -> None:
    assert a is not None and b is not None
    for name in ("labels", "xyz", "areas", "boxes"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y)  # NaN where NaN
    assert a.image_size == b.image_size


def test_an_enrolled_structure_survives_replay_and_compaction(db_path: Path) -> None:
    v = unit_vectors(5)
    structures = [structure_of(0), None, structure_of(2, n=0), structure_of(3, n=40)]
    given = structure_of(0)
    with DurableDB(db_path, MODEL, D) as ddb:
        for i, s in enumerate(structures):
            assert ddb.enroll(v[i], i, structure=s if i else given) == (i, False)
        given.xyz[:] = 0.0  # the database keeps a copy, not the caller's arrays
        assert ddb.db.has_structure.tolist() == [True, False, True, True]
        assert_same_structure(ddb.db.structures([0])[0], structures[0])
    records = list(Journal.replay(journal_of(db_path)))
    arrays = records[0][1]
    assert {name: arrays[name].dtype for name in STRUCT_ARRAYS} == STRUCT_ARRAYS  # the documented dtypes
    assert arrays["struct_xyz"].shape == (5, 3) and arrays["struct_image_size"].tolist() == [320, 240]
    assert not set(STRUCT_ARRAYS) & set(records[1][1])  # no structure, no structure arrays

    def check(db: PlaceDB) -> None:
        assert db.has_structure.tolist()[:4] == [True, False, True, True]
        got = db.structures([0, 1, 2, 3])
        assert got[1] is None
        for i in (0, 2, 3):
            assert_same_structure(got[i], structures[i])

    with DurableDB(db_path, MODEL, D) as again:  # journal replay
        assert again.replayed == 4
        check(again.db)
        again.save()  # compaction: the structures go into places.npz
        assert len(list(Journal.replay(journal_of(db_path)))) == 0
        again.enroll(v[4], 4, structure=structure_of(4))
    check(PlaceDB.load(db_path))
    with DurableDB(db_path, MODEL, D) as third:  # the file, then the journal on top
        assert third.skipped == 0 and third.replayed == 1
        check(third.db)
        assert third.db.has_structure.tolist() == [True, False, True, True, True]
        assert_same_structure(third.db.structures([4])[0], structure_of(4))


def test_an_old_enroll_record_without_structure_still_replays(db_path: Path) -> None:
    """Journals written before enrollments kept their structure: the entry comes back without one."""
    v = unit_vectors(2)
    old = {"op": "enroll", "model_id": MODEL, "entry_id": 0, "place": 3, "metadata": {"old": True}}
    old["request_key"] = "c:1"
    with Journal(journal_of(db_path)) as j:
        j.append(old, {"embedding": v[0], "pose": pose_of(1)})
    with DurableDB(db_path, MODEL, D) as ddb:
        assert ddb.replayed == 1 and len(ddb) == 1
        assert ddb.db.has_structure.tolist() == [False] and ddb.db.structures([0]) == [None]
        assert ddb.db.metadata == [{"old": True}] and ddb.db.has_pose.tolist() == [True]
        assert ddb.enroll(v[0], 3, request_key="c:1") == (0, True)  # its request key is remembered
        assert ddb.enroll(v[1], 4, structure=structure_of(1)) == (1, False)
        ddb.save()
    with DurableDB(db_path, MODEL, D) as again:
        assert again.db.has_structure.tolist() == [False, True]
        assert_same_structure(again.db.structures([1])[0], structure_of(1))


def test_a_record_with_part_of_a_structure_is_refused(db_path: Path) -> None:
    rec = {"op": "enroll", "model_id": MODEL, "entry_id": 0, "place": 0, "metadata": {}, "request_key": None}
    with Journal(journal_of(db_path)) as j:
        j.append(rec, {"embedding": unit_vectors(1)[0], "struct_labels": np.zeros(3, np.uint8)})
    with pytest.raises(ValueError, match=r"byte offset 0 .*struct_labels but not struct_xyz"):
        DurableDB(db_path, MODEL, D)
    journal_of(db_path).unlink()
    arrays = {"embedding": unit_vectors(1)[0]} | {
        "struct_labels": np.zeros(3, np.uint8),
        "struct_xyz": np.zeros((2, 3), np.float32),  # 2 centres for 3 blobs
        "struct_areas": np.ones(3, np.int32),
        "struct_boxes": np.zeros((3, 4), np.int16),
        "struct_image_size": np.array([8, 6], np.int32),
    }
    with Journal(journal_of(db_path)) as j:
        j.append(rec, arrays)
    with pytest.raises(ValueError, match="structure arrays disagree"):
        DurableDB(db_path, MODEL, D)


def test_an_invalid_structure_is_refused_before_journaling(db_path: Path) -> None:
    journal = journal_of(db_path)
    v = unit_vectors(1)[0]
    good = structure_of(0)

    def changed(**kw) -> Structure:
        fields = {"labels": good.labels, "xyz": good.xyz, "areas": good.areas, "boxes": good.boxes}
        fields |= {"image_size": good.image_size} | kw
        return Structure(**fields)

    inf_xyz = good.xyz.copy()
    inf_xyz[1, 2] = np.inf
    with DurableDB(db_path, MODEL, D) as ddb:
        ddb.enroll(v, 0, structure=good)
        size = journal.stat().st_size
        bad = [
            ("blobs", "a vpr.runtime.verify.Structure or None"),
            ({"labels": [1]}, "a vpr.runtime.verify.Structure or None"),
            (changed(xyz=inf_xyz), "infinite"),
            (changed(xyz=good.xyz.astype(np.float64) * 1e300), "infinite"),  # overflows float32
            (changed(labels=good.labels.astype(np.int64) + 300), "outside uint8"),
            (changed(boxes=good.boxes.astype(np.int32) * 1000), "outside int16"),
            (changed(areas=good.areas.astype(np.float32)), "must be integers"),
            (changed(image_size=(320.5, 240)), "image_size"),
            (changed(image_size=(320, 240, 3)), "image_size"),
            (changed(image_size=(-1, 240)), "non-negative"),
        ]
        for structure, message in bad:
            with pytest.raises(ValueError, match=message):
                ddb.enroll(v, 0, structure=structure)
        assert journal.stat().st_size == size and len(ddb) == 1
        # wider dtypes holding representable values are stored in the file's dtypes
        wide = changed(labels=good.labels.astype(np.int64), xyz=good.xyz.astype(np.float64))
        assert ddb.enroll(v, 0, structure=wide) == (1, False)
        stored = ddb.db.structures([1])[0]
        assert stored.labels.dtype == np.uint8 and stored.xyz.dtype == np.float32
        assert_same_structure(stored, good)


def test_turned_views_are_journaled_replayed_and_required(db_path: Path) -> None:
    PlaceDB(D, MODEL, turns=(30, -30)).save(db_path)  # a database made with vpr-db build --turns
    v, t = unit_vectors(3), unit_vectors(6, seed=1).reshape(3, 2, D)
    with DurableDB(db_path, MODEL, D) as ddb:
        for i in range(2):
            assert ddb.enroll(v[i], i, turned=t[i]) == (i, False)
        for bad, message in ((None, "keeps turned views"), (t[2, :1], "shape"), (np.zeros((2, D)), "zero")):
            with pytest.raises(ValueError, match=message):
                ddb.enroll(v[2], 2, turned=bad)
        assert len(ddb.db) == 2
    records = list(Journal.replay(journal_of(db_path)))
    assert len(records) == 2 and records[0][1]["turned"].shape == (2, D)  # nothing invalid was journaled
    with DurableDB(db_path, MODEL, D) as again:  # journal replay brings the views back
        assert again.replayed == 2 and again.db.turns == (30.0, -30.0)
        np.testing.assert_allclose(again.db.turned, t[:2].transpose(1, 0, 2), atol=1e-6)
        assert again.db.query(t[1, 1], 1)[0].entry_id == 1
        again.save()
    np.testing.assert_allclose(PlaceDB.load(db_path).turned, t[:2].transpose(1, 0, 2), atol=1e-6)
