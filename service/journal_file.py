"""The journal file of the ``vpr-serve`` place database: its record format, the append-only ``Journal`` that
writes it, and ``JournalReplay``, which reads it back (``vpr.service.journal.DurableDB`` is what uses them).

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
  quarantine file and keeps every valid record it can (its docstring).

A checksum-valid record whose JSON cannot be decoded is a ``ValueError`` too.

The journal file is locked (``flock``, where available) while a ``Journal`` has it open, so two servers
cannot interleave records in one journal.
"""

from __future__ import annotations

import json
import math
import mmap
import os
import struct
import threading
import time
import zlib
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.files import atomic_path, fsync_dir

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

MAGIC = b"GVJ1"
HEADER = struct.Struct("<4sIII")
_U32_MAX = 0xFFFFFFFF
_ARRAY_KINDS = "biuf"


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
            fd: int | None = None
            try:
                with atomic_path(self._path, durable=True) as tmp:  # fsyncs the file, renames, fsyncs the folder
                    fd = os.open(tmp, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL, 0o666)
                    _lock_file(fd, tmp)  # locked before the rename: no moment when another process could take it
                    _write_all(fd, data)
            except BaseException:
                if fd is not None:
                    os.close(fd)
                raise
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


def quarantine(journal: Path, data: bytes, start: int, kind: str) -> Path:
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


def valid_records(raw: bytes, start: int) -> int:
    """How many valid records follow each other from byte ``start`` of a journal's bytes ``raw``."""
    n, off = 0, start
    while off < len(raw):
        got = _read_record(raw, off, len(raw))
        if isinstance(got, str):
            break
        off, n = got[0], n + 1
    return n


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
