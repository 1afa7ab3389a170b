"""The write-ahead journal of the ``vpr-serve`` place database, and ``DurableDB``: nothing acknowledged is lost.

Every change (an enroll or a remove) is appended to the journal and fsynced *before* it is applied to the
in-memory ``PlaceDB`` and before the caller is answered, so an acknowledged change survives ``kill -9`` (or a
power loss) of the server: on start the journal is replayed on top of the last saved ``places.npz``. ``save``
compacts: it writes the database file atomically (``PlaceDB.save``) and then atomically replaces the journal
by a fresh one that holds only the recent request keys.

Record format (``Journal``): the file is a sequence of records, each

    header   16 bytes, struct "<4sIII": magic b"GVJ1", u32 length J of the JSON part,
             u32 length B of the binary part, u32 CRC32 (zlib) of the JSON part followed by the binary part
    JSON     J bytes of UTF-8 JSON: {"record": {...the caller's dict...},
             "arrays": [{"name": str, "dtype": numpy dtype string, e.g. "<f8", "shape": [int, ...]}, ...]}
    binary   B bytes: the arrays' raw C-order bytes, little-endian, concatenated in the order of "arrays"

All integers are little-endian whatever the machine. Only bool, integer and float arrays are stored (no
pickles, no object arrays).

Reading rules (``Journal.replay``): records are read in order from offset 0. At the first offset where no
complete, checksum-valid record starts, the rest of the file is searched for the magic followed by a
complete, checksum-valid record:

* none: the rest is a *torn tail* (a crash in the middle of an append), reported as ``torn_bytes``.
  A complete last record with a bad checksum cannot be told apart from a torn write and is treated the
  same way. ``DurableDB`` never erases such a tail: it copies the bytes to a quarantine file beside the
  journal (``places.npz.journal.torn-<UTC time>-at-<offset>``), logs a WARNING with the bytes, the
  offset and how many record starts they hold, and only then cuts them off before appending.
* one: the damage is in the *middle* of the journal: ``JournalDamage`` (a ``ValueError``) naming the
  file and the byte offsets; the database does not open. Records are never skipped silently.
  ``repair_journal`` (``vpr-serve repair``) is the explicit way out: it moves the damaged bytes to a
  quarantine file and keeps every valid record it can (module function's docstring).

A checksum-valid record whose JSON cannot be decoded is a ``ValueError`` too.

``DurableDB`` records (every record carries ``"op"`` and ``"model_id"``):

    enroll    {"op": "enroll", "entry_id", "place", "metadata", "request_key"}; arrays "embedding" [D] float64
              (exactly as given, before normalisation, so replay stores the same bits), if there is a
              pose, "pose" [4, 4] float64, and, if the entry keeps its scene structure (what geometric
              verification checks, ``vpr.runtime.verify.Structure``), its N blobs: "struct_labels" [N]
              uint8, "struct_xyz" [N, 3] float32 (NaN: no depth), "struct_areas" [N] int32, "struct_boxes"
              [N, 4] int16 and "struct_image_size" [2] int32 (width, height). A record without the
              ``struct_*`` arrays (every record written before they existed) replays as an entry without
              structure; a record with only some of them is a ValueError.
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

The journal file is locked (``flock``, where available) while a ``Journal`` has it open, so two servers
cannot interleave records in one journal.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import mmap
import os
import struct
import threading
import time
import uuid
import zlib
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.placedb import STRUCT_DTYPES, PlaceDB, as_int_array, fsync_dir
from vpr.runtime.verify import Structure

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger("vpr.service.journal")
MAGIC = b"GVJ1"
HEADER = struct.Struct("<4sIII")
_U32_MAX = 0xFFFFFFFF
_ARRAY_KINDS = "biuf"
DEFAULT_MAX_REQUEST_KEYS = 100_000
#: The journal arrays of an enroll's scene structure (module docstring), and the dtype each is stored as.
STRUCT_ARRAYS = {f"struct_{name}": dtype for name, dtype in STRUCT_DTYPES.items()} | {
    "struct_image_size": np.dtype(np.int32)
}

__all__ = [
    "DEFAULT_MAX_REQUEST_KEYS",
    "HEADER",
    "MAGIC",
    "STRUCT_ARRAYS",
    "DurableDB",
    "Journal",
    "JournalDamage",
    "JournalReplay",
    "RepairReport",
    "repair_journal",
]


class JournalDamage(ValueError):
    """A journal damaged before its end: no valid record at ``offset``, a valid one at ``next_record``."""

    def __init__(self, message: str, path: Path, offset: int, next_record: int) -> None:
        super().__init__(message)
        self.path, self.offset, self.next_record = path, offset, next_record


# ---------------------------------------------------------------------------------------------- Journal


class Journal:
    """An append-only file of records (see the module docstring for the format).

    Opening creates the file (and its folder) if needed and takes an exclusive lock on it; a file locked by
    another open ``Journal`` (in this or another process) raises ValueError. ``append`` returns only once
    the record is on disk (fsync). Thread-safe (an internal lock), though ``DurableDB`` serialises calls anyway.

    Args:
        path: the journal file.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self._path = Path(path)
        if self._path.is_dir():
            raise ValueError(f"{self._path} is a folder, not a journal file")
        self._lock = threading.Lock()
        self._path.parent.mkdir(parents=True, exist_ok=True)
        created = not self._path.exists()
        fd = os.open(self._path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            _lock_file(fd, self._path)
            self._size = os.fstat(fd).st_size
        except BaseException:
            os.close(fd)
            raise
        if created:
            fsync_dir(self._path.parent)
        self._fd: int | None = fd
        self._broken: str | None = None

    @property
    def path(self) -> Path:
        """The journal file."""
        return self._path

    @property
    def size(self) -> int:
        """The file's length in bytes (as this object wrote it)."""
        return self._size

    @property
    def closed(self) -> bool:
        """Whether ``close`` was called."""
        return self._fd is None

    def __repr__(self) -> str:
        return f"Journal({str(self._path)!r}, bytes={self._size}{', closed' if self.closed else ''})"

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def append(self, record: Mapping[str, Any], arrays: Mapping[str, np.ndarray] | None = None) -> None:
        """Write one record and fsync it before returning.

        Args:
            record: a JSON-serialisable dict (no NaN or infinity).
            arrays: named bool, integer or float arrays stored as raw little-endian bytes.

        Raises:
            ValueError: if the record or an array cannot be stored (nothing is written then).
            OSError: if writing fails; the file is cut back to its previous length, so the journal stays
                readable (if even that fails, the journal refuses further appends).
        """
        data = encode_record(record, arrays)
        with self._lock:
            fd = self._usable_fd()
            before = self._size
            try:
                _write_all(fd, data)
                _sync(fd)
            except BaseException:
                try:
                    os.ftruncate(fd, before)
                    _sync(fd)
                except OSError as exc:
                    self._broken = f"a failed append could not be rolled back ({exc})"
                raise
            self._size = before + len(data)

    def truncate(self) -> None:
        """Empty the journal in place (and fsync)."""
        with self._lock:
            fd = self._usable_fd()
            os.ftruncate(fd, 0)
            _sync(fd)
            self._size = 0

    def cut_tail(self, valid_bytes: int) -> None:
        """Cut the file to its first ``valid_bytes`` bytes: drops a torn tail found by ``replay`` (whose
        ``valid_bytes`` this takes) so that new records do not follow garbage."""
        with self._lock:
            fd = self._usable_fd()
            if not 0 <= valid_bytes <= self._size:
                raise ValueError(f"{self._path}: cannot cut to {valid_bytes} bytes, the journal has {self._size}")
            if valid_bytes < self._size:
                os.ftruncate(fd, valid_bytes)
                _sync(fd)
                self._size = valid_bytes

    def reset(self, records: Iterable[tuple[Mapping[str, Any], Mapping[str, np.ndarray] | None]] = ()) -> None:
        """Replace the journal atomically by one holding just ``records`` (after a compaction): a new file is
        written next to it, fsynced, locked and renamed over it, so a crash leaves either the old or the new
        journal, never a mix."""
        data = b"".join(encode_record(rec, arrs) for rec, arrs in records)
        with self._lock:
            old = self._usable_fd()
            tmp = self._path.with_name(f".{self._path.name}.{uuid.uuid4().hex}.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL, 0o666)
            try:
                _lock_file(fd, tmp)
                _write_all(fd, data)
                _sync(fd)
                os.replace(tmp, self._path)
            except BaseException:
                os.close(fd)
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
                raise
            fsync_dir(self._path.parent)
            self._fd = fd
            self._size = len(data)
            os.close(old)

    def close(self) -> None:
        """Close the file (everything appended is already on disk). Idempotent."""
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    @staticmethod
    def replay(path: str | os.PathLike[str]) -> JournalReplay:
        """The records of the journal at ``path``, in order: iterate over the returned ``JournalReplay`` to get
        ``(record, arrays)`` pairs; afterwards its ``records``, ``valid_bytes`` and ``torn_bytes`` tell what was
        read. Raises FileNotFoundError if there is no such file, and (while iterating) ValueError on a corrupt
        record in the middle of the file."""
        path = Path(path)
        if not path.is_file():
            if path.exists():
                raise ValueError(f"{path} is not a journal file (a folder?)")
            raise FileNotFoundError(f"journal not found: {path}")
        return JournalReplay(path)

    def _usable_fd(self) -> int:
        if self._fd is None:
            raise ValueError(f"journal {self._path} is closed")
        if self._broken is not None:
            raise OSError(f"journal {self._path} is unusable: {self._broken}; reopen it")
        return self._fd


class JournalReplay:
    """The records of one journal file (``Journal.replay``). Iterating yields ``(record, arrays)``; each pass
    re-reads the file. Attributes, set while iterating:

    Attributes:
        path: the journal file.
        offset: byte offset of the record last yielded.
        records: how many complete, valid records were read.
        valid_bytes: the length of the valid part (where the next record would go).
        torn_bytes: the length of the ignored torn tail (0 if the file ends cleanly).
        torn_reason: what was wrong at ``valid_bytes`` (None if nothing).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.records = 0
        self.valid_bytes = 0
        self.torn_bytes = 0
        self.torn_reason: str | None = None

    def __iter__(self) -> Iterator[tuple[dict[str, Any], dict[str, np.ndarray]]]:
        self.offset = self.records = self.valid_bytes = self.torn_bytes = 0
        self.torn_reason = None
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                off = 0
                while off < size:
                    got = _read_record(buf, off, size)
                    if isinstance(got, str):
                        self._torn_or_corrupt(buf, off, size, got)
                        return
                    end, jpart, bpart = got
                    record, arrays = _decode_payload(jpart, bpart, self.path, off)
                    self.offset = off
                    self.records += 1
                    self.valid_bytes = end
                    yield record, arrays
                    off = end

    def _torn_or_corrupt(self, buf: mmap.mmap, off: int, size: int, reason: str) -> None:
        """Classify the bad data at ``off``: a torn tail if no valid record follows, else raise."""
        pos = buf.find(MAGIC, off + 1)
        while pos != -1:
            if not isinstance(_read_record(buf, pos, size), str):
                raise JournalDamage(
                    f"{self.path}: the journal is corrupt at byte offset {off} ({reason}), but a valid record "
                    f"follows at byte offset {pos}; refusing to skip data. Restore the journal from a backup, "
                    "or run `vpr-serve repair --db DB` to move the damaged bytes to a quarantine file and keep "
                    "every valid record it can",
                    self.path,
                    off,
                    pos,
                )
            pos = buf.find(MAGIC, pos + 1)
        self.torn_bytes = size - off
        self.torn_reason = reason


def _quarantine(journal: Path, data: bytes, start: int, kind: str) -> Path:
    """Write ``data``, the bytes of ``journal`` from byte ``start``, to a new file beside it (fsynced);
    returns its path."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    out = journal.with_name(f"{journal.name}.{kind}-{stamp}-at-{start}")
    n = 1
    while out.exists():  # never overwrite an earlier quarantine
        out = journal.with_name(f"{journal.name}.{kind}-{stamp}-at-{start}.{n}")
        n += 1
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        _write_all(fd, data)
        _sync(fd)
    finally:
        os.close(fd)
    fsync_dir(journal.parent)
    return out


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
    after = _valid_records(raw, nxt)
    tmp = journal.with_name(f".{journal.name}.{uuid.uuid4().hex}.repair")
    try:
        with Journal(journal):  # refuses while a server holds the journal
            pass
        tmp.write_bytes(head + tail)
        try:
            DurableDB(db_path, model_id, dim, journal_path=tmp).close()
            skip_only = True
        except ValueError:
            skip_only = False
        if skip_only:
            where = _quarantine(journal, raw[off:nxt], off, "damaged")
            _replace_synced(tmp, journal)
            report = RepairReport(journal, off, where, nxt - off, kept_after=after)
        else:
            where = _quarantine(journal, raw[off:], off, "damaged")
            tmp.write_bytes(head)
            _replace_synced(tmp, journal)
            report = RepairReport(journal, off, where, len(raw) - off, cut_after=after)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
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


def _valid_records(raw: bytes, start: int) -> int:
    """How many valid records follow each other from byte ``start`` of a journal's bytes ``raw``."""
    n, off = 0, start
    while off < len(raw):
        got = _read_record(raw, off, len(raw))
        if isinstance(got, str):
            break
        off, n = got[0], n + 1
    return n


def _replace_synced(src: Path, dst: Path) -> None:
    with open(src, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(src, dst)
    fsync_dir(dst.parent)


def encode_record(record: Mapping[str, Any], arrays: Mapping[str, np.ndarray] | None = None) -> bytes:
    """One journal record as bytes (header, JSON, array bytes). Raises ValueError for what cannot be stored."""
    if not isinstance(record, Mapping):
        raise ValueError(f"a journal record must be a dict, got {type(record).__name__}")
    descr = []
    blobs = []
    for name, value in (arrays or {}).items():
        if not isinstance(name, str):
            raise ValueError(f"journal array names must be strings, got {name!r}")
        a = np.asarray(value)
        if a.dtype.kind not in _ARRAY_KINDS:
            raise ValueError(f"journal array {name!r} must be bool, integer or float, got dtype {a.dtype}")
        a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
        descr.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape)})
        blobs.append(a.tobytes())
    try:
        text = json.dumps({"record": dict(record), "arrays": descr}, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"journal record is not JSON-serialisable: {exc}") from None
    jpart = text.encode("utf-8")
    bpart = b"".join(blobs)
    if len(jpart) > _U32_MAX or len(bpart) > _U32_MAX:
        raise ValueError(f"journal record too large: {len(jpart)} JSON and {len(bpart)} array bytes (max 4 GiB each)")
    crc = zlib.crc32(bpart, zlib.crc32(jpart))
    return HEADER.pack(MAGIC, len(jpart), len(bpart), crc) + jpart + bpart


def _read_record(buf: mmap.mmap | bytes, off: int, size: int) -> tuple[int, bytes, bytes] | str:
    """The record at ``off``: ``(end offset, JSON bytes, binary bytes)``, or a string saying what is wrong."""
    if size - off < HEADER.size:
        return f"a partial header of {size - off} bytes"
    magic, jlen, blen, crc = HEADER.unpack_from(buf, off)
    if magic != MAGIC:
        return f"no record magic (found {bytes(magic)!r})"
    start = off + HEADER.size
    end = start + jlen + blen
    if end > size:
        return f"an incomplete record: {jlen + blen} bytes declared, {size - start} present"
    jpart, bpart = buf[start : start + jlen], buf[start + jlen : end]
    if zlib.crc32(bpart, zlib.crc32(jpart)) != crc:
        return "a checksum mismatch"
    return end, jpart, bpart


def _decode_payload(jpart: bytes, bpart: bytes, path: Path, off: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Decode a checksum-valid record; anything unreadable is a ValueError naming the file and offset."""

    def bad(what: str) -> ValueError:
        return ValueError(f"{path}: the record at byte offset {off} has a valid checksum but {what}")

    try:
        doc = json.loads(jpart.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise bad(f"its JSON part is unreadable: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("record"), dict) or not isinstance(doc.get("arrays"), list):
        raise bad('its JSON part is not {"record": {...}, "arrays": [...]}')
    arrays: dict[str, np.ndarray] = {}
    pos = 0
    for d in doc["arrays"]:
        try:
            name, dtype, shape = d["name"], np.dtype(d["dtype"]), tuple(int(s) for s in d["shape"])
        except (KeyError, TypeError, ValueError) as exc:
            raise bad(f"an unreadable array description {d!r}: {exc}") from None
        if not isinstance(name, str) or dtype.kind not in _ARRAY_KINDS or any(s < 0 for s in shape):
            raise bad(f"an invalid array description {d!r}")
        nbytes = dtype.itemsize * math.prod(shape)
        if pos + nbytes > len(bpart):
            raise bad(f"array {name!r} needs {nbytes} bytes, only {len(bpart) - pos} left")
        a = np.frombuffer(bpart, dtype=dtype, count=math.prod(shape), offset=pos).reshape(shape)
        arrays[name] = a.astype(dtype.newbyteorder("="))  # a writable copy in native byte order
        pos += nbytes
    if pos != len(bpart):
        raise bad(f"{len(bpart) - pos} binary bytes no array describes")
    return doc["record"], arrays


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
                self.quarantined = _quarantine(self._journal_path, torn, replay.valid_bytes, "torn")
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
    ) -> tuple[int, bool]:
        """Enroll one [D] embedding of ``place`` (with an optional 4x4 camera-to-world ``pose``, a metadata
        dict and the frame's scene ``structure``, ``Structure.of_graph(graph)``, which geometric verification
        checks queries against), durably: it is validated, journaled and fsynced, then added. Returns
        ``(entry_id, duplicate)``. The structure is journaled with the entry, so it survives a restart (journal
        replay) and ``save``; an entry enrolled without one is found by its embedding but is unverifiable.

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
            emb, place_id, pose_arr, meta, struct = self._validate_enroll(embedding, place, pose, metadata, structure)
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
            self._journal.append(record, arrays)
            ids = self._apply(lambda: self._db.add(emb, place_id, poses=pose_arr, metadata=[meta], structures=[struct]))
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
        self, embedding: Any, place: Any, pose: Any, metadata: Any, structure: Any
    ) -> tuple[np.ndarray, int, np.ndarray | None, dict, Structure | None]:
        """Run PlaceDB.add's checks on a scratch database; returns what to journal and add: the embedding as
        float64 [D], the place id, the pose (float64 4x4) or None, the metadata's JSON round trip and the
        structure in its stored dtypes (``placedb.canonical_structure``) or None."""
        scratch = PlaceDB(self._db.dim, self._db.model_id, self._db.dtype)
        scratch.add(embedding, place, poses=pose, metadata=metadata, structures=[structure])
        if len(scratch) != 1:
            raise ValueError(f"enroll takes one [{self._db.dim}] embedding, got {len(scratch)}")
        emb = np.asarray(embedding).astype(np.float64).reshape(self._db.dim)
        pose_arr = scratch.poses[0].copy() if scratch.has_pose[0] else None
        return emb, int(scratch.places[0]), pose_arr, scratch.metadata[0], scratch.structures([0])[0]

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


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(fd, view)
        view = view[written:]


def _sync(fd: int) -> None:
    (os.fdatasync if hasattr(os, "fdatasync") else os.fsync)(fd)


def _lock_file(fd: int, path: Path) -> None:
    """Take an exclusive, non-blocking lock on ``fd`` (Unix ``flock``; nothing elsewhere)."""
    if fcntl is None:  # pragma: no cover
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise ValueError(
            f"{path} is in use: another process (or another open Journal/DurableDB in this one) has it open"
        ) from None
