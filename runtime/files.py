"""File helpers every writer and reader shares: atomic replacement and format/version checks.

``atomic_path`` is the one way this project replaces a file: the content is written to a hidden temporary
file next to the destination and renamed over it, so a reader (or a crash) sees the old file or the new one,
never half of one. ``durable=True`` adds the fsyncs that make the rename survive a power cut (the place
database and the service's journal need that; generated datasets and exported models do not).

``read_npz`` is the one way to read a whole ``.npz`` (no pickles), with errors that name the file and what it
should have been.

``arrays_digest`` is the one digest of a set of named arrays (a graph file's, the padded sets training
reads): what a recorded run or a training state is matched by.

``check_format`` is the one check of a file's ``format`` and ``format_version`` fields, with an error that
names the file, what it found and what this code reads.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import shutil
import uuid
import zipfile
import zlib
from collections.abc import Collection, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np


def arrays_digest(arrays: Iterable[tuple[str, np.ndarray]]) -> str:
    """A short digest (16 hex digits of SHA-256) of named arrays, in the order given: each one's name,
    dtype, shape and values, so equal arrays give equal digests however they were stored."""
    digest = hashlib.sha256()
    for name, array in arrays:
        a = np.ascontiguousarray(array)
        digest.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        digest.update(a.data)
    return digest.hexdigest()[:16]


def fsync_dir(folder: Path) -> None:
    """Make a file creation or rename in ``folder`` durable; best effort (Windows cannot open folders)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask, read without changing it (``os.umask`` sets it, racing other threads)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str = "", durable: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; when the block ends without an exception, rename it over
    ``path``. On an exception the temporary file (or folder) is removed and ``path`` is left as it was.

    Args:
        path: the destination; its folder is created if missing.
        suffix: the temporary name's ending, for writers that choose a format by it (``np.savez`` adds
            ``.npz`` to a name without it).
        durable: fsync the file before the rename and the folder after it, and give the file the mode an
            ordinary ``open`` would have (temporary files are created 0600 by some writers).

    The block must write a file (or a folder) at the yielded path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp{suffix}")
    try:
        yield tmp
        if durable and tmp.is_file():
            mode = path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_umask()
            fd = os.open(tmp, os.O_RDONLY)
            try:
                if hasattr(os, "fchmod"):
                    os.fchmod(fd, mode)
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                tmp.unlink()
        raise
    if durable:
        fsync_dir(path.parent)


def read_npz(path: str | Path, what: str, hint: str = "") -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` at ``path`` (``allow_pickle=False``).

    Raises ``FileNotFoundError`` ("{what} not found: path") for a missing file and ``ValueError`` naming the
    file, its size and ``what`` for one that is not a readable ``.npz`` (truncated, corrupt, a ``.npy``);
    ``hint`` (a sentence, for example how to rebuild the file) is appended to that message.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    arrays: dict[str, np.ndarray] | None = None
    try:
        loaded = np.load(path, allow_pickle=False)
        if isinstance(loaded, np.lib.npyio.NpzFile):  # else a .npy file: np.load returned one array
            with loaded:
                arrays = {key: loaded[key] for key in loaded.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        if isinstance(exc, OSError) and exc.errno == errno.EINVAL:  # a seek outside the file
            why = "its zip directory (at the end of the file) is damaged: it points outside the file"
        else:
            why = str(exc) or type(exc).__name__
        raise ValueError(
            f"{path} ({path.stat().st_size} bytes) is not a readable {what}, truncated or corrupt: {why}{hint}"
        ) from None
    if arrays is None:
        raise ValueError(f"{path} is a single .npy array, not a readable {what} (an .npz of named arrays)")
    return arrays


def check_format(
    meta: Mapping[str, Any], path: str | Path, expected: str, versions: int | Collection[int], what: str = ""
) -> int:
    """Check ``meta["format"] == expected`` and ``meta["format_version"] in versions``; return the version.

    Raises ``ValueError`` naming ``path``, the format or version found and the ones this code reads. ``what``
    (for example "a segmenter checkpoint (vpr-train-seg writes them)") says what was expected in words.
    """
    known = (versions,) if isinstance(versions, int) else tuple(versions)
    fmt = meta.get("format")
    if fmt != expected:
        if what:
            raise ValueError(f"{path} is not {what} (format {fmt!r}, expected {expected!r})")
        raise ValueError(f"{path}: format is {fmt!r}, expected {expected!r}")
    version = meta.get("format_version")
    if isinstance(version, bool) or version not in known:
        reads = ", ".join(str(v) for v in known)
        raise ValueError(f"{path}: {expected} format_version {version!r}; this code reads version {reads}")
    return int(version)
