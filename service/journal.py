"""The write-ahead journal of the ``vpr-serve`` place database, and ``DurableDB``: nothing acknowledged is lost.

Every change (an enroll or a remove) is appended to the journal and fsynced *before* it is applied to the
in-memory ``PlaceDB`` and before the caller is answered, so an acknowledged change survives ``kill -9`` (or a
power loss) of the server: on start the journal is replayed on top of the last saved ``places.npz``. ``save``
compacts: it writes the database file atomically (``PlaceDB.save``) and then atomically replaces the journal
by a fresh one that holds only the recent request keys.

The journal's record format and reading rules (a torn tail is quarantined and cut off, damage before the
end is refused) are those of ``vpr.service.journal_file``.

``DurableDB`` records (every record carries ``"op"`` and ``"model_id"``):

    enroll    {"op": "enroll", "entry_id", "place", "metadata", "request_key"}; arrays "embedding" [D] float64
              (exactly as given, before normalisation, so replay stores the same bits), if there is a
              pose, "pose" [4, 4] float64, and, if the entry keeps its scene structure (what geometric
              verification checks, ``vpr.runtime.verify.Structure``), its N blobs: "struct_labels" [N]
              uint8, "struct_xyz" [N, 3] float32 (NaN: no depth), "struct_areas" [N] int32, "struct_boxes"
              [N, 4] int16 and "struct_image_size" [2] int32 (width, height). A record without the
              ``struct_*`` arrays (every record written before they existed) replays as an entry without
              structure; a record with only some of them is a ValueError. An entry of a database with
              turned views (``PlaceDB``'s ``turns``) also has "turned" [T, D] float64, its turned embeddings.
    remove    {"op": "remove", "count", "request_key"}; array "entry_ids" [M] int64: the ids the remove
              resolved to (a remove by places is journaled as the entry ids it removed, so replaying it
              never touches entries enrolled later)
    requests  {"op": "requests", "keys": [[request_key, op, value], ...]}: the request-key map, written as
              the first record of the fresh journal by ``save``

Replay rules (``DurableDB``), which make replaying idempotent, so a crash at any point (in particular
between writing the database file and replacing the journal in ``save``) replays safely:

* an enroll whose entry id is below the loaded database's ``next_id`` is already in the file (or was
  enrolled and removed before the file was saved): skipped. One with entry id equal to the current
  ``next_id`` is applied (it gets that id again, since ids are assigned in order). A larger id means the
  journal does not belong to the database file (e.g. the file was replaced by an older one): ValueError.
* a remove removes those of its entry ids that are still in the database; ids already gone are a no-op
  (they were removed before the file was saved). An id that was never assigned is a ValueError.
* request keys of every enroll and remove record (applied or skipped) and of ``requests`` records are
  remembered again, so a retried request is still recognised after a restart.
* a record written for another ``model_id`` is a ValueError naming both models.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.files import atomic_path
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.placedb_format import STRUCT_DTYPES
from vpr.runtime.placedb_inputs import as_int_array
from vpr.runtime.verify import Structure
from vpr.service.journal_file import MAGIC, Journal, JournalDamage, JournalReplay, quarantine, valid_records

log = logging.getLogger("vpr.service.journal")
DEFAULT_MAX_REQUEST_KEYS = 100_000
#: The journal arrays of an enroll's scene structure (module docstring), and the dtype each is stored as.
STRUCT_ARRAYS = {f"struct_{name}": dtype for name, dtype in STRUCT_DTYPES.items()} | {
    "struct_image_size": np.dtype(np.int32)
}

__all__ = ["DEFAULT_MAX_REQUEST_KEYS", "STRUCT_ARRAYS", "DurableDB", "RepairReport", "repair_journal"]


@dataclass(frozen=True)
class RepairReport:
    """What ``repair_journal`` did.

    Attributes:
        journal: the journal file.
        damaged_at: byte offset of the damage, or None if the journal was sound (nothing changed).
        quarantined: the file holding the bytes taken out, or None.
        quarantined_bytes: how many.
        kept_after: valid records after the damage that the journal keeps (0 if it had to be cut there).
        cut_after: valid records after the damage that could not be kept (they are in the quarantine file).
    """

    journal: Path
    damaged_at: int | None = None
    quarantined: Path | None = None
    quarantined_bytes: int = 0
    kept_after: int = 0
    cut_after: int = 0


def repair_journal(db_path: str | os.PathLike[str], model_id: str, dim: int) -> RepairReport:
    """Repair the journal of ``db_path`` (``<db_path>.journal``) that ``DurableDB`` refuses to open
    because of damage before its end (``JournalDamage``). Nothing is deleted:

    1. the damaged span (from the damage to the next valid record) goes to a quarantine file beside the
       journal, and the journal keeps every record before and after it, if the result replays onto the
       database (a lost enroll breaks the sequence of entry ids, so it may not);
    2. else everything from the damage on goes to the quarantine file, and the journal keeps the records
       before it; the report counts the valid records that had to go with it.

    A sound journal is left as it is. Run it with the server stopped (the journal is locked while one
    runs). Returns a ``RepairReport``.
    """
    db_path = Path(db_path)
    journal = db_path.with_name(db_path.name + ".journal")
    try:
        for _ in Journal.replay(journal):
            pass
        return RepairReport(journal)
    except JournalDamage as exc:
        damage = exc
    raw = journal.read_bytes()
    off, nxt = damage.offset, damage.next_record
    head, tail = raw[:off], raw[nxt:]
    after = valid_records(raw, nxt)
    with Journal(journal):  # refuses while a server holds the journal
        pass
    with atomic_path(journal, durable=True) as tmp:
        tmp.write_bytes(head + tail)
        try:
            DurableDB(db_path, model_id, dim, journal_path=tmp).close()
            skip_only = True
        except ValueError:
            skip_only = False
        if skip_only:
            where = quarantine(journal, raw[off:nxt], off, "damaged")
            report = RepairReport(journal, off, where, nxt - off, kept_after=after)
        else:
            where = quarantine(journal, raw[off:], off, "damaged")
            tmp.write_bytes(head)
            report = RepairReport(journal, off, where, len(raw) - off, cut_after=after)
    log.warning(
        "repaired %s: %d damaged bytes at byte offset %d moved to %s; %d valid record(s) after them kept, %d cut "
        "(they are in the quarantine file)",
        journal,
        report.quarantined_bytes,
        off,
        report.quarantined,
        report.kept_after,
        report.cut_after,
    )
    return report


# ---------------------------------------------------------------------------------------------- DurableDB


class DurableDB:
    """A PlaceDB plus its journal: every change is journaled and fsynced before it is applied and acknowledged.

    Opening loads ``db_path`` if it exists (refusing a file built with another model or of another dimension;
    its storage dtype wins over ``dtype``), else starts an empty ``PlaceDB(dim, model_id, dtype)``, and
    replays the journal on top (see the module docstring for the rules): afterwards the state equals the
    state before a crash. Nothing is written while opening, except that a torn journal tail is cut off (and
    an empty journal created if there was none).

    Thread-safe: every method holds one lock, ``lock``; hold it too while querying ``db`` from a thread while
    other threads may enroll or remove.

    Args:
        db_path: the database file (``places.npz``); ``save`` writes it.
        model_id: the model in use.
        dim: embedding length (checked against an existing file).
        journal_path: the journal; default ``db_path`` plus ``.journal`` (``places.npz.journal``).
        dtype: storage dtype of a new database.
        max_request_keys: how many recent request keys are remembered for de-duplicating retries.

    Attributes:
        replayed: journal records re-applied on open (enrolls and removes not yet in the file).
        skipped: journal records on open that were already in the file (or removes already done).
        torn_bytes: bytes of a torn journal tail ignored (and cut off) on open.
        torn_reason: what was wrong there, or None.
        quarantined: the file the torn tail's bytes were copied to before the cut, or None.
    """

    def __init__(
        self,
        db_path: str | os.PathLike[str],
        model_id: str,
        dim: int,
        journal_path: str | os.PathLike[str] | None = None,
        dtype: str = "float32",
        max_request_keys: int = DEFAULT_MAX_REQUEST_KEYS,
    ) -> None:
        self._lock = threading.Lock()
        self._db_path = Path(db_path)
        self._journal_path = (
            Path(journal_path) if journal_path is not None else self._db_path.with_name(self._db_path.name + ".journal")
        )
        if self._journal_path == self._db_path:
            raise ValueError(f"the journal and the database are the same file: {self._db_path}")
        if isinstance(max_request_keys, bool) or not isinstance(max_request_keys, int) or max_request_keys < 0:
            raise ValueError(f"max_request_keys must be a non-negative integer, got {max_request_keys!r}")
        self._max_keys = max_request_keys
        self._requests: OrderedDict[str, tuple[str, int]] = OrderedDict()
        self._failed: str | None = None
        self.replayed = 0
        self.skipped = 0
        self.torn_bytes = 0
        self.torn_reason: str | None = None
        self.quarantined: Path | None = None

        if self._db_path.exists():
            db = PlaceDB.load(self._db_path, model_id=model_id)
            if db.dim != dim:
                raise ValueError(f"{self._db_path} holds {db.dim}-dimensional embeddings, but the model's have {dim}")
        else:
            db = PlaceDB(dim, model_id, dtype)
        self._db = db
        journal = Journal(self._journal_path)
        try:
            replay = Journal.replay(self._journal_path)
            self._replay(replay)
            if replay.torn_bytes:
                with open(self._journal_path, "rb") as f:
                    f.seek(replay.valid_bytes)
                    torn = f.read()
                self.quarantined = quarantine(self._journal_path, torn, replay.valid_bytes, "torn")
                log.warning(
                    "journal %s: %d bytes at byte offset %d after %d good records were damaged or torn (%s; "
                    "%d record start(s) among them); copied to %s and cut off",
                    self._journal_path,
                    replay.torn_bytes,
                    replay.valid_bytes,
                    replay.records,
                    replay.torn_reason,
                    torn.count(MAGIC),
                    self.quarantined,
                )
                journal.cut_tail(replay.valid_bytes)
        except BaseException:
            journal.close()
            raise
        self.torn_bytes = replay.torn_bytes
        self.torn_reason = replay.torn_reason
        self._journal = journal

    # ------------------------------------------------------------------ properties

    @property
    def db(self) -> PlaceDB:
        """The in-memory database. Change it only through this object (else changes are not journaled)."""
        return self._db

    @property
    def lock(self) -> threading.Lock:
        """The lock every method holds."""
        return self._lock

    @property
    def db_path(self) -> Path:
        """The database file."""
        return self._db_path

    @property
    def journal_path(self) -> Path:
        """The journal file."""
        return self._journal_path

    def __len__(self) -> int:
        return len(self._db)

    def __repr__(self) -> str:
        return f"DurableDB({str(self._db_path)!r}, entries={len(self._db)}, journal_bytes={self._journal.size})"

    def __enter__(self) -> DurableDB:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def journal_summary(self) -> dict[str, Any]:
        """Counts for a log line: records replayed and skipped on open, torn tail bytes ignored (and why), the
        journal's current size and how many request keys are remembered."""
        with self._lock:
            return {
                "journal": str(self._journal_path),
                "replayed": self.replayed,
                "skipped": self.skipped,
                "torn_bytes": self.torn_bytes,
                "torn_reason": self.torn_reason,
                "journal_bytes": self._journal.size,
                "request_keys": len(self._requests),
            }

    # ------------------------------------------------------------------ changes

    def enroll(
        self,
        embedding: Any,
        place: Any,
        pose: Any = None,
        metadata: dict | None = None,
        request_key: str | None = None,
        structure: Structure | None = None,
        turned: Any = None,
    ) -> tuple[int, bool]:
        """Enroll one [D] embedding of ``place`` (with an optional 4x4 camera-to-world ``pose``, a metadata
        dict and the frame's scene ``structure``, ``Structure.of_graph(graph)``, which geometric verification
        checks queries against), durably: it is validated, journaled and fsynced, then added. Returns
        ``(entry_id, duplicate)``. The structure is journaled with the entry, so it survives a restart (journal
        replay) and ``save``; an entry enrolled without one is found by its embedding but is unverifiable.
        A database with turned views needs the entry's ``turned`` [T, D] embeddings (``PlaceDB.add``).

        With a ``request_key`` (e.g. ``f"{client_identity_hex}:{request_id}"``) seen before (among the last
        ``max_request_keys``, across restarts), nothing is enrolled and the original entry id is returned with
        ``duplicate=True``.

        Raises:
            ValueError: for invalid input (as ``PlaceDB.add`` checks it), before anything is journaled; or for
                a request key used before by a remove.
            OSError: if the journal cannot be written; nothing is enrolled then.
        """
        with self._lock:
            self._check_usable()
            key = _check_key(request_key)
            seen = self._seen(key, "enroll")
            if seen is not None:
                return seen, True
            emb, place_id, pose_arr, meta, struct, views = self._validate_enroll(
                embedding, place, pose, metadata, structure, turned
            )
            entry_id = self._db.next_id
            record = {
                "op": "enroll",
                "model_id": self._db.model_id,
                "entry_id": entry_id,
                "place": place_id,
                "metadata": meta,
                "request_key": key,
            }
            arrays = {"embedding": emb}
            if pose_arr is not None:
                arrays["pose"] = pose_arr
            if struct is not None:
                arrays |= _structure_arrays(struct)
            if views is not None:
                arrays["turned"] = views
            self._journal.append(record, arrays)
            ids = self._apply(
                lambda: self._db.add(emb, place_id, poses=pose_arr, metadata=[meta], structures=[struct], turned=views)
            )
            assert ids.tolist() == [entry_id], f"the enroll got entry ids {ids.tolist()}, journaled as {entry_id}"
            self._remember(key, "enroll", entry_id)
            return entry_id, False

    def remove(self, entry_ids: Any = None, places: Any = None, request_key: str | None = None) -> int:
        """Remove entries by ``entry_ids`` (all must exist) or all entries of ``places``; give exactly one.
        Journaled (as the resolved entry ids) and fsynced before it is applied. Returns the number removed;
        for a ``request_key`` seen before, nothing is removed and the original count is returned.

        Raises:
            ValueError: for unknown entry ids or invalid input, before anything is journaled.
        """
        with self._lock:
            self._check_usable()
            key = _check_key(request_key)
            seen = self._seen(key, "remove")
            if seen is not None:
                return seen
            if (entry_ids is None) == (places is None):
                raise ValueError("remove takes exactly one of entry_ids or places")
            if entry_ids is not None:
                ids = self._db.entry_ids[np.unique(self._db.rows_of(entry_ids))]
            else:
                ids = self._db.entry_ids[np.isin(self._db.places, as_int_array(places, "places").reshape(-1))]
            ids = np.array(ids, dtype=np.int64)
            if len(ids) == 0 and key is None:
                return 0
            record = {"op": "remove", "model_id": self._db.model_id, "count": len(ids), "request_key": key}
            self._journal.append(record, {"entry_ids": ids})
            removed = self._apply(lambda: self._db.remove(entry_ids=ids)) if len(ids) else 0
            assert removed == len(ids), f"removed {removed} entries, journaled {len(ids)}"
            self._remember(key, "remove", removed)
            return removed

    def save(self) -> Path:
        """Compact: write the database to ``db_path`` atomically, then replace the journal atomically by one
        holding only the remembered request keys. A crash between the two replays the old journal safely (its
        enrolls are skipped, its removes are no-ops). Returns the database path."""
        with self._lock:
            self._check_usable()
            path = self._db.save(self._db_path)
            keys = [[k, op, value] for k, (op, value) in self._requests.items()]
            records = [({"op": "requests", "model_id": self._db.model_id, "keys": keys}, None)] if keys else []
            self._journal.reset(records)
            return path

    def close(self) -> None:
        """Close the journal (everything acknowledged is already on disk). Does not save. Idempotent."""
        with self._lock:
            self._journal.close()

    # ------------------------------------------------------------------ internals

    def _check_usable(self) -> None:
        if self._journal.closed:
            raise ValueError(f"the durable database {self._db_path} is closed")
        if self._failed is not None:
            raise RuntimeError(f"the durable database {self._db_path} is unusable: {self._failed}; reopen it")

    def _apply(self, change: Any) -> Any:
        """Run a change that is already journaled; if it fails the memory state is behind the journal, so the
        object refuses further use (reopening replays the journal)."""
        try:
            return change()
        except BaseException as exc:
            self._failed = f"a journaled change could not be applied ({type(exc).__name__}: {exc})"
            raise

    def _validate_enroll(
        self, embedding: Any, place: Any, pose: Any, metadata: Any, structure: Any, turned: Any
    ) -> tuple[np.ndarray, int, np.ndarray | None, dict, Structure | None, np.ndarray | None]:
        """Run PlaceDB.add's checks on a scratch database; returns what to journal and add: the embedding as
        float64 [D], the place id, the pose (float64 4x4) or None, the metadata's JSON round trip, the
        structure in its stored dtypes (``placedb_format.canonical_structure``) or None, and the turned
        embeddings as float64 [T, D] (None without turns)."""
        db = self._db
        scratch = PlaceDB(db.dim, db.model_id, db.dtype, db.turns, db.turn_margin)
        scratch.add(embedding, place, poses=pose, metadata=metadata, structures=[structure], turned=turned)
        if len(scratch) != 1:
            raise ValueError(f"enroll takes one [{db.dim}] embedding, got {len(scratch)}")
        emb = np.asarray(embedding).astype(np.float64).reshape(db.dim)
        views = None if turned is None else np.asarray(turned).astype(np.float64).reshape(len(db.turns), db.dim)
        pose_arr = scratch.poses[0].copy() if scratch.has_pose[0] else None
        return emb, int(scratch.places[0]), pose_arr, scratch.metadata[0], scratch.structures([0])[0], views

    def _seen(self, key: str | None, op: str) -> int | None:
        if key is None or key not in self._requests:
            return None
        done, value = self._requests[key]
        if done != op:
            raise ValueError(f"request key {key!r} was already used by a {done}, not a {op}")
        return value

    def _remember(self, key: str | None, op: str, value: int) -> None:
        if key is None or self._max_keys == 0:
            return
        self._requests[key] = (op, value)
        self._requests.move_to_end(key)
        while len(self._requests) > self._max_keys:
            self._requests.popitem(last=False)

    def _replay(self, replay: JournalReplay) -> None:
        """Apply the journal's records that the loaded database does not contain yet."""
        db = self._db
        loaded_next = db.next_id
        path = replay.path
        for record, arrays in replay:
            off = replay.offset

            def bad(what: str, off: int = off) -> ValueError:
                return ValueError(f"{path}: the record at byte offset {off} {what}")

            built_with = record.get("model_id")
            if built_with != db.model_id:
                raise ValueError(
                    f"{path} was written for model {built_with!r}, but the model in use is {db.model_id!r} "
                    f"(record at byte offset {off}); it does not belong to this database"
                )
            op = record.get("op")
            try:
                if op == "enroll":
                    self._replay_enroll(record, arrays, loaded_next, bad)
                elif op == "remove":
                    self._replay_remove(record, arrays, bad)
                elif op == "requests":
                    self._replay_requests(record, bad)
                else:
                    raise bad(f"has an unknown op {op!r}")
            except (KeyError, TypeError) as exc:
                raise bad(f"is not a valid {op} record: {type(exc).__name__}: {exc}") from None

    def _replay_enroll(self, record: dict, arrays: dict[str, np.ndarray], loaded_next: int, bad: Any) -> None:
        entry_id = int(record["entry_id"])
        key = record.get("request_key")
        if entry_id < loaded_next:
            self.skipped += 1
        elif entry_id == self._db.next_id:
            try:
                struct = _structure_of_arrays(arrays)
                ids = self._db.add(
                    arrays["embedding"],
                    int(record["place"]),
                    poses=arrays.get("pose"),
                    metadata=[record["metadata"]],
                    structures=[struct],
                    turned=arrays.get("turned"),
                )
            except ValueError as exc:
                raise bad(f"(enroll of entry {entry_id}) cannot be applied: {exc}") from None
            assert ids.tolist() == [entry_id]
            self.replayed += 1
        else:
            raise bad(
                f"enrolls entry {entry_id}, but the database's next entry id is {self._db.next_id}: the journal "
                f"does not belong to {self._db_path} (was that file replaced by an older one?)"
            )
        if key is not None:
            self._remember(str(key), "enroll", entry_id)

    def _replay_requests(self, record: dict, bad: Any) -> None:
        keys = record["keys"]
        if not isinstance(keys, list):
            raise bad("has a keys field that is not a list")
        for item in keys:
            if not (isinstance(item, list) and len(item) == 3 and isinstance(item[0], str) and item[0]):
                raise bad(f"has an invalid request key entry {item!r}, expected [key, op, value]")
            key, op, value = item
            if op not in ("enroll", "remove") or isinstance(value, bool) or not isinstance(value, int):
                raise bad(f"has an invalid request key entry {item!r}, expected [key, op, value]")
            self._remember(key, op, value)

    def _replay_remove(self, record: dict, arrays: dict[str, np.ndarray], bad: Any) -> None:
        ids = arrays["entry_ids"]
        if ids.dtype.kind not in "iu" or ids.ndim != 1:
            raise bad(f"has entry_ids of dtype {ids.dtype} and shape {ids.shape}, expected [M] int64")
        if len(ids) and int(ids.max()) >= self._db.next_id:
            raise bad(
                f"removes entry {int(ids.max())}, which was never assigned (next entry id {self._db.next_id}): "
                f"the journal does not belong to {self._db_path}"
            )
        present = ids[np.isin(ids, self._db.entry_ids)]
        if len(present):
            self._db.remove(entry_ids=present)
            self.replayed += 1
        else:
            self.skipped += 1
        key = record.get("request_key")
        if key is not None:
            self._remember(str(key), "remove", int(record["count"]))


# ---------------------------------------------------------------------------------------------- helpers


def _structure_arrays(structure: Structure) -> dict[str, np.ndarray]:
    """The journal arrays of a (canonical) structure."""
    return {
        "struct_labels": structure.labels,
        "struct_xyz": structure.xyz,
        "struct_areas": structure.areas,
        "struct_boxes": structure.boxes,
        "struct_image_size": np.array(structure.image_size, dtype=np.int32),
    }


def _structure_of_arrays(arrays: Mapping[str, np.ndarray]) -> Structure | None:
    """The structure an enroll record's arrays hold; None when it has none (an older record); ValueError when
    it has only some of them or they disagree."""
    present = [name for name in STRUCT_ARRAYS if name in arrays]
    if not present:
        return None
    if len(present) != len(STRUCT_ARRAYS):
        missing = [name for name in STRUCT_ARRAYS if name not in arrays]
        raise ValueError(f"has the structure arrays {', '.join(present)} but not {', '.join(missing)}")
    for name, dtype in STRUCT_ARRAYS.items():
        if arrays[name].dtype != dtype:
            raise ValueError(f"has a {name} of dtype {arrays[name].dtype}, expected {dtype}")
    size, labels = arrays["struct_image_size"], arrays["struct_labels"]
    if size.shape != (2,) or labels.ndim != 1:
        raise ValueError(
            f"has a struct_image_size of shape {size.shape} and struct_labels of shape {labels.shape}, "
            "expected [2] and [N]"
        )
    if np.isinf(arrays["struct_xyz"]).any():
        raise ValueError("has a struct_xyz holding an infinite value")
    return Structure(
        labels=labels,
        xyz=arrays["struct_xyz"],
        areas=arrays["struct_areas"],
        boxes=arrays["struct_boxes"],
        image_size=(int(size[0]), int(size[1])),
    )


def _check_key(key: Any) -> str | None:
    if key is None:
        return None
    if not isinstance(key, str) or not key:
        raise ValueError(f"request_key must be a non-empty string or None, got {key!r}")
    return key
