"""The in-memory place database of the lean runtime: enrolled embeddings, their places, poses and metadata.

A ``PlaceDB`` holds one L2-normalised embedding per enrolled frame (an *entry*), with the entry's place
id, an optional camera-to-world pose and a small JSON metadata dict. Queries are exact brute-force
cosine search (a float32 matrix product, ``argpartition`` for the top k, the few candidates re-scored in
float64 so results are reproducible and ties go to the lower row). On one core this runs at the speed of
faiss' ``IndexFlatIP`` from about 100k entries on (a fixed ~0.1 ms per query more below that) and faster for
batches; see bench/placedb.py. It needs nothing beyond numpy.

Rows and entry ids: a *row* is the position of an entry in the current arrays (``query_batch`` returns
rows, ``db.places[rows]`` looks them up); rows shift when entries are removed. An *entry id* is
assigned once, monotonically, and never reused, not after ``remove`` and not after ``save``/``load``
(the file stores the next id). Rows are always in ascending entry-id order.

Scene structure: an entry may keep the blobs of its frame's graph (``vpr.runtime.verify.Structure``:
class, 3-D centre in the camera frame, pixel area and box of each node), which geometric verification
checks a query against. Entries enrolled without it (and every entry of a version-1 file) are
*unverifiable*: they are still found by embedding, and ``Recognizer`` reports them as such.

File format (``save``/``load``): an uncompressed ``.npz`` without pickles, ``format="graphvpr-places"``,
``format_version=2`` (version 1, the same without the ``struct_*`` arrays, still loads):

    format, model_id, dtype   0-d unicode arrays
    format_version, dim, next_id   0-d int64
    embeddings    [N, dim] in the storage dtype (float32 or float16), unit rows
    places        [N] int64, non-negative
    entry_ids     [N] int64, strictly increasing, all < next_id
    pose_rows     [M] int64, the rows that have a pose, strictly increasing
    poses         [M, 4, 4] float64 camera-to-world
    metadata_json [bytes] uint8, the UTF-8 JSON list of the N metadata dicts
    struct_counts [N] int32, each entry's number of blobs; -1 for an entry without structure
    struct_image_size [N, 2] int32, (width, height) of each entry's frame (0 without structure)
    struct_labels [T] uint8, struct_xyz [T, 3] float32 (NaN: no depth), struct_areas [T] int32,
    struct_boxes [T, 4] int16: the T = sum of the non-negative counts blobs, entry after entry

Not thread-safe: guard a database shared between threads with a lock.
"""

from __future__ import annotations

import contextlib
import copy
import errno
import json
import math
import os
import tempfile
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.verify import Structure

FORMAT_NAME = "graphvpr-places"
FORMAT_VERSION = 2
SUPPORTED_VERSIONS = (1, 2)
STRUCT_KEYS = ("struct_counts", "struct_image_size", "struct_labels", "struct_xyz", "struct_areas", "struct_boxes")
#: The dtype each ``Structure`` array is stored in (``places.npz`` and the service's journal).
STRUCT_DTYPES = {
    "labels": np.dtype(np.uint8),
    "xyz": np.dtype(np.float32),
    "areas": np.dtype(np.int32),
    "boxes": np.dtype(np.int16),
}
_STRUCT_ROW = {"labels": (), "xyz": (3,), "areas": (), "boxes": (4,)}  # the shape of one blob's row
DTYPES = ("float32", "float16")

# query_batch scores queries in blocks so the [block, N] score matrix stays below this many floats (64 MB).
_SCORE_BLOCK = 1 << 24
# Stored rows are unit vectors; a file whose rows are further off than this was not written by PlaceDB.
_NORM_TOLERANCE = {"float32": 1e-4, "float16": 1e-2}
_MIN_CAPACITY = 16


class UnknownEntryError(ValueError):
    """Entry ids that are not in the database (``rows_of``, ``remove``)."""


@dataclass(frozen=True)
class Match:
    """One database hit.

    Attributes:
        entry_id: the entry's permanent id.
        place: the entry's place id.
        similarity: cosine similarity in [-1, 1].
        distance: ``1 - similarity`` (0 for the same direction, 2 for opposite).
        pose: (4, 4) float64 camera-to-world pose of the entry, or None if it was enrolled without one.
        metadata: the entry's metadata dict (a copy).
    """

    entry_id: int
    place: int
    similarity: float
    distance: float
    pose: np.ndarray | None
    metadata: dict


class PlaceDB:
    """Enrolled place embeddings with exact cosine top-k search.

    Args:
        dim: embedding length D.
        model_id: the model the embeddings come from; ``load`` can refuse a file built with another model.
        dtype: storage dtype, ``"float32"`` or ``"float16"`` (half the file size; similarities then agree
            with float32 to about 1e-3). Search always scans a float32 matrix: for float16 storage a float32
            copy is made by the first query and kept, so a queried float16 database holds both in memory.
    """

    def __init__(self, dim: int, model_id: str, dtype: str = "float32") -> None:
        if isinstance(dim, bool) or not isinstance(dim, int | np.integer) or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        if not isinstance(model_id, str) or not model_id:
            raise ValueError(f"model_id must be a non-empty string, got {model_id!r}")
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
        self._dim = int(dim)
        self._model_id = model_id
        self._dtype = dtype
        self._n = 0
        self._next_id = 0
        # Capacity arrays (amortised doubling); only the first _n rows are live.
        self._emb = np.empty((0, self._dim), dtype=dtype)
        self._places = np.empty(0, dtype=np.int64)
        self._ids = np.empty(0, dtype=np.int64)
        self._poses = np.empty((0, 4, 4), dtype=np.float64)  # NaN where an entry has no pose
        self._meta: list[dict] = []
        self._struct: list[Structure | None] = []
        # float16 storage only: a float32 copy of _emb searched by queries, made on the first query and then
        # kept up to date by add (dropped by remove). Converting float16 on every query instead (chunked) was
        # 5x slower than searching the cached copy (100k x 256: 32 ms vs 6.5 ms on one core), at the price
        # of the float32 copy's memory while the database is being queried.
        self._search32: np.ndarray | None = None
        # place_at's index of the rows with a pose: (rows, camera positions [M, 3], places), made by its first
        # call after a change and dropped by add, remove and load
        self._posed: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._path: Path | None = None
        self._file_bytes: int | None = None

    # ------------------------------------------------------------------ properties and accessors

    @property
    def dim(self) -> int:
        """Embedding length D."""
        return self._dim

    @property
    def model_id(self) -> str:
        """The model the embeddings come from."""
        return self._model_id

    @property
    def dtype(self) -> str:
        """Storage dtype: ``"float32"`` or ``"float16"``."""
        return self._dtype

    @property
    def path(self) -> Path | None:
        """The file this database was last loaded from or saved to, if any."""
        return self._path

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        return (
            f"PlaceDB(entries={self._n}, places={len(np.unique(self.places))}, dim={self._dim}, "
            f"dtype={self._dtype!r}, model_id={self._model_id!r})"
        )

    @property
    def embeddings(self) -> np.ndarray:
        """[N, D] unit embeddings in the storage dtype (a read-only view; it stays valid, as a snapshot,
        after later adds and removes)."""
        return _readonly(self._emb[: self._n])

    @property
    def places(self) -> np.ndarray:
        """[N] int64 place id of each row (read-only view)."""
        return _readonly(self._places[: self._n])

    @property
    def entry_ids(self) -> np.ndarray:
        """[N] int64 entry id of each row, ascending (read-only view)."""
        return _readonly(self._ids[: self._n])

    @property
    def poses(self) -> np.ndarray:
        """[N, 4, 4] float64 camera-to-world poses, all-NaN for entries without one (read-only view)."""
        return _readonly(self._poses[: self._n])

    @property
    def has_pose(self) -> np.ndarray:
        """[N] bool: which rows have a pose."""
        return ~np.isnan(self._poses[: self._n, 0, 0])

    @property
    def metadata(self) -> list[dict]:
        """The metadata dict of each row (a new list of the stored dicts: do not mutate them)."""
        return list(self._meta)

    @property
    def has_structure(self) -> np.ndarray:
        """[N] bool: which rows keep scene structure (can be verified)."""
        return np.array([s is not None for s in self._struct], dtype=bool)

    def structures(self, rows: Any) -> list[Structure | None]:
        """The scene structure of each of ``rows`` (None where an entry has none)."""
        return [self._struct[i] for i in self._check_rows(rows)]

    @property
    def next_id(self) -> int:
        """The entry id the next added entry gets."""
        return self._next_id

    def rows_of(self, entry_ids: Any) -> np.ndarray:
        """The current rows of ``entry_ids`` ([M] int64). Unknown ids raise ValueError naming them."""
        ids = as_int_array(entry_ids, "entry_ids").reshape(-1)
        live = self._ids[: self._n]
        rows = np.searchsorted(live, ids)
        found = rows < self._n
        found[found] = live[rows[found]] == ids[found]
        if not found.all():
            missing = ids[~found]
            shown = ", ".join(str(int(i)) for i in missing[:10]) + (" ..." if len(missing) > 10 else "")
            raise UnknownEntryError(f"unknown entry ids ({len(missing)}): {shown}")
        return rows.astype(np.int64)

    def entries(self, rows: Any) -> dict[str, Any]:
        """The stored fields of ``rows`` (1-D, e.g. one row of ``query_batch``'s indices): a dict of
        ``entry_ids`` [M], ``places`` [M], ``embeddings`` [M, D] float32, ``poses`` [M, 4, 4] (NaN where
        absent) and ``metadata`` (list of M dicts)."""
        r = self._check_rows(rows)
        return {
            "entry_ids": self._ids[r],
            "places": self._places[r],
            "embeddings": self._emb[r].astype(np.float32),
            "poses": self._poses[r],
            "metadata": [copy.deepcopy(self._meta[i]) for i in r],
        }

    def match(self, row: int, similarity: float, copy_metadata: bool = True) -> Match:
        """The ``Match`` of ``row`` with the given similarity (as ``query`` builds them). With
        ``copy_metadata=False`` its metadata is the stored dict itself, not a copy: for a caller that only
        ranks candidates and copies the ones it hands out (stored dicts are replaced, never changed, so
        the reference stays a valid snapshot)."""
        (r,) = self._check_rows([row])
        return self._match(int(r), float(similarity), copy_metadata)

    def matches(self, rows: Any, similarities: Any, copy_metadata: bool = True) -> list[Match]:
        """``match`` for each of ``rows`` with its similarity (the rows checked once)."""
        r = self._check_rows(rows)
        sims = np.asarray(similarities, np.float64).reshape(-1)
        if len(sims) != len(r):
            raise ValueError(f"{len(r)} rows but {len(sims)} similarities")
        return [self._match(i, s, copy_metadata) for i, s in zip(r.tolist(), sims.tolist(), strict=True)]

    def _match(self, r: int, sim: float, copy_metadata: bool = True) -> Match:
        pose = self._poses[r]
        return Match(
            entry_id=int(self._ids[r]),
            place=int(self._places[r]),
            similarity=sim,
            distance=1.0 - sim,
            pose=None if np.isnan(pose[0, 0]) else pose.copy(),
            metadata=copy.deepcopy(self._meta[r]) if copy_metadata else self._meta[r],
        )

    def place_at(self, position: Any) -> tuple[int, int, float] | None:
        """The map at a world position: ``(row, place, margin_m)`` of the entry whose camera was nearest to
        ``position`` [3], with ``margin_m`` the distance to the nearest entry of another place minus the
        distance to that entry (inf if the database holds one place); None if no entry has a pose."""
        p = _as_float_array(position, "position")
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"position must be 3 finite numbers, got {p.shape}")
        if self._posed is None:
            rows = np.flatnonzero(self.has_pose)
            self._posed = (rows, np.ascontiguousarray(self._poses[rows, :3, 3]), self._places[rows].copy())
        rows, positions, places = self._posed
        if not len(rows):
            return None
        d = np.sqrt(((positions - p) ** 2).sum(axis=1))
        i = int(np.argmin(d))
        place = int(places[i])
        other = d[places != place]
        margin = float(other.min() - d[i]) if len(other) else math.inf
        return int(rows[i]), place, margin

    # ------------------------------------------------------------------ add / remove

    def add(
        self,
        embeddings: Any,
        places: Any,
        poses: Any = None,
        metadata: Sequence[dict] | None = None,
        structures: Sequence[Structure | None] | None = None,
    ) -> np.ndarray:
        """Enroll entries; returns their new entry ids ([N] int64).

        Args:
            embeddings: [N, D] (or one [D]) finite real vectors, none all-zero; stored L2-normalised.
            places: [N] non-negative integer place ids (a scalar for one [D] embedding).
            poses: None, an [N, 4, 4] (or [4, 4]) finite camera-to-world array, or a sequence of N items
                each a 4x4 pose or None.
            metadata: None or N JSON-serialisable dicts. They are stored as their JSON round trip (a copy:
                tuples become lists, non-string keys strings), so they come back from a file unchanged.
            structures: None or N items, each a ``Structure`` (what verification checks) or None; stored in
                ``STRUCT_DTYPES`` (``canonical_structure``).

        Raises:
            ValueError: if any input is invalid; the database is then unchanged.
        """
        emb = _as_float_array(embeddings, "embeddings")
        single = emb.ndim == 1
        if single:
            emb = emb[None, :]
        if emb.ndim != 2:
            raise ValueError(f"embeddings must be [N, {self._dim}] or [{self._dim}], got shape {emb.shape}")
        if emb.shape[1] != self._dim:
            raise ValueError(f"embedding dimension {emb.shape[1]} does not match the database dimension {self._dim}")
        n = emb.shape[0]
        unit = _normalise(emb, "embeddings", "row").astype(self._dtype)

        pl = as_int_array(places, "places")
        if single and pl.ndim == 0:
            pl = pl[None]
        if pl.shape != (n,):
            raise ValueError(f"places must be [{n}] (one per embedding), got shape {pl.shape}")
        if n and pl.min() < 0:
            raise ValueError(f"places must be non-negative, got {int(pl.min())}")

        pose_arr = self._check_poses(poses, n, single)
        meta = self._check_metadata(metadata, n)
        if structures is None:
            structs: list[Structure | None] = [None] * n
        else:
            structs = list(structures)
            if len(structs) != n:
                raise ValueError(f"structures must be {n} items, each a Structure or None, got {len(structs)}")
            for i, x in enumerate(structs):
                try:
                    structs[i] = None if x is None else canonical_structure(x)
                except ValueError as exc:
                    raise ValueError(f"structures[{i}]: {exc}") from None

        # All validated: now change the database.
        self._reserve(self._n + n)
        a, b = self._n, self._n + n
        self._emb[a:b] = unit
        if self._search32 is not None:
            self._search32[a:b] = unit
        self._places[a:b] = pl
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._ids[a:b] = ids
        self._poses[a:b] = pose_arr
        self._meta.extend(meta)
        self._struct.extend(structs)
        self._n = b
        self._posed = None
        self._next_id += n
        return ids

    def remove(self, entry_ids: Any = None, places: Any = None) -> int:
        """Remove entries by ``entry_ids`` (all must exist, else ValueError and nothing is removed) or all
        entries of ``places`` (unknown places remove nothing). Give exactly one. Returns the number removed."""
        if (entry_ids is None) == (places is None):
            raise ValueError("remove takes exactly one of entry_ids or places")
        if entry_ids is not None:
            rows = np.unique(self.rows_of(entry_ids))
            drop = np.zeros(self._n, dtype=bool)
            drop[rows] = True
        else:
            pl = as_int_array(places, "places").reshape(-1)
            drop = np.isin(self._places[: self._n], pl)
        removed = int(drop.sum())
        if removed == 0:
            return 0
        keep = np.flatnonzero(~drop)
        # New arrays rather than compacting in place, so views handed out earlier stay valid snapshots.
        self._emb = self._emb[keep]
        self._places = self._places[keep]
        self._ids = self._ids[keep]
        self._poses = self._poses[keep]
        self._meta = [self._meta[i] for i in keep]
        self._struct = [self._struct[i] for i in keep]
        self._search32 = None
        self._n = len(keep)
        self._posed = None
        return removed

    # ------------------------------------------------------------------ search

    def query(self, embedding: Any, k: int = 5) -> list[Match]:
        """The ``k`` best matches of one [D] query vector, best first (fewer if the database is smaller)."""
        q = _as_float_array(embedding, "query embedding")
        if q.ndim != 1:
            raise ValueError(f"query takes one [{self._dim}] vector, got shape {q.shape}; use query_batch")
        rows, sims = self.query_batch(q[None, :], k)
        return [self._match(r, s) for r, s in zip(rows[0].tolist(), sims[0].tolist(), strict=True)]

    def query_batch(self, embeddings: Any, k: int = 5) -> tuple[np.ndarray, np.ndarray]:
        """Top-``k`` search for [Q, D] queries.

        Returns ``(rows, similarities)``, both [Q, k'] with ``k' = min(k, len(self))``, best first: row
        indices (int64; look them up with ``places[rows]``, ``entry_ids[rows]``, ``match``) and cosine
        similarities (float32, clipped to [-1, 1]). Exact: the float32 scan's candidates are re-scored in float64,
        so a batch gives the same answer as single queries, and equal similarities are ordered by row.
        """
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
            raise ValueError(f"k must be an integer >= 1, got {k!r}")
        q = _as_float_array(embeddings, "query embeddings")
        if q.ndim != 2:
            raise ValueError(f"query_batch takes [Q, {self._dim}] vectors, got shape {q.shape}")
        if q.shape[1] != self._dim:
            raise ValueError(f"query dimension {q.shape[1]} does not match the database dimension {self._dim}")
        unit = _normalise(q, "query embeddings", "query")
        if self._n == 0:
            raise ValueError("the place database is empty")
        q32 = unit.astype(np.float32)
        mat = self._search_matrix()
        kk = min(int(k), self._n)
        nq = len(q32)
        rows = np.empty((nq, kk), dtype=np.int64)
        sims = np.empty((nq, kk), dtype=np.float32)
        if nq == 1:  # matrix-vector product: the single-query path the runtime takes per frame
            rows[:], sims[:] = _top_k(mat, (mat @ q32[0])[None, :], unit, kk)
        else:
            block = max(1, _SCORE_BLOCK // self._n)
            for s in range(0, nq, block):
                b = slice(s, s + block)
                rows[b], sims[b] = _top_k(mat, q32[b] @ mat.T, unit[b], kk)
        np.clip(sims, -1.0, 1.0, out=sims)
        return rows, sims

    # ------------------------------------------------------------------ files

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the database to ``path`` (an ``.npz``, the name is used as given) atomically: a temporary
        file in the same folder is written, synced and renamed onto ``path``, so a crash or error leaves any
        existing file intact. Returns the path."""
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"{path} is a folder; give a file path such as {path / 'places.npz'}")
        n = self._n
        has_pose = self.has_pose
        arrays = {
            "format": np.array(FORMAT_NAME),
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "model_id": np.array(self._model_id),
            "dim": np.array(self._dim, dtype=np.int64),
            "dtype": np.array(self._dtype),
            "embeddings": self._emb[:n],
            "places": self._places[:n],
            "entry_ids": self._ids[:n],
            "pose_rows": np.flatnonzero(has_pose).astype(np.int64),
            "poses": self._poses[:n][has_pose],
            "metadata_json": np.frombuffer(json.dumps(self._meta).encode("utf-8"), dtype=np.uint8),
            "next_id": np.array(self._next_id, dtype=np.int64),
            **_pack_structures(self._struct),
        }
        assert all(a.dtype.kind in "biufU" for a in arrays.values()), "np.savez must not need pickles"
        path.parent.mkdir(parents=True, exist_ok=True)
        mode = path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_umask()
        tmp: str | None = None
        try:
            with tempfile.NamedTemporaryFile(
                dir=path.parent, prefix=f".{path.name}.", suffix=".tmp", delete=False
            ) as f:
                tmp = f.name
                np.savez(f, **arrays)
                f.flush()
                if hasattr(os, "fchmod"):  # temp files are 0600; give the file the mode it would have had
                    os.fchmod(f.fileno(), mode)
                os.fsync(f.fileno())
            os.replace(tmp, path)
            tmp = None
        finally:
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
        fsync_dir(path.parent)
        self._path = path
        self._file_bytes = path.stat().st_size
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str], model_id: str | None = None) -> PlaceDB:
        """Read a database written by ``save``. With ``model_id``, refuse a file built with another model.

        Raises:
            FileNotFoundError: if ``path`` does not exist.
            ValueError: if the file is truncated or corrupt, of another format or version, internally
                inconsistent, or built with another model than ``model_id``.
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"place database not found: {path}")
        if path.is_dir():
            raise ValueError(f"{path} is a folder, not a place database file")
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
                f"{path} ({path.stat().st_size} bytes) is not a readable place database, truncated or corrupt: "
                f"{why}. Restore it from a backup or rebuild it with vpr-db build"
            ) from None
        if arrays is None:
            raise ValueError(f"{path} is a single .npy array, not a {FORMAT_NAME!r} place database (.npz)")

        fmt = arrays.get("format")
        fmt_s = str(fmt) if fmt is not None and fmt.ndim == 0 and fmt.dtype.kind == "U" else None
        if fmt_s != FORMAT_NAME:
            found = f"its format is {fmt_s!r}" if fmt_s else f"it has no format field (arrays: {sorted(arrays)})"
            raise ValueError(f"{path} is not a {FORMAT_NAME!r} place database: {found}")
        version = _scalar_int(arrays, "format_version", path)
        if version not in SUPPORTED_VERSIONS:
            raise ValueError(
                f"{path} has format_version {version}; this reader supports "
                f"{', '.join(str(v) for v in SUPPORTED_VERSIONS)}"
            )
        built_with = _scalar_str(arrays, "model_id", path)
        if model_id is not None and built_with != model_id:
            raise ValueError(
                f"{path} was built with model {built_with}, but the model in use is {model_id}; "
                "rebuild it with vpr-db build"
            )
        try:
            db = cls(_scalar_int(arrays, "dim", path), built_with, _scalar_str(arrays, "dtype", path))
        except ValueError as exc:
            raise ValueError(f"{path} is inconsistent: {exc}") from None
        db._fill_from_file(arrays, path)
        db._path = path
        db._file_bytes = path.stat().st_size
        return db

    def summary(self) -> dict[str, Any]:
        """Counts for a status line: entries, distinct places, dim, dtype, model_id, entries per place
        (min and max, 0 when empty), entries with a pose and with scene structure, next id, and the file
        (path and size in bytes, None unless loaded or saved)."""
        _, counts = np.unique(self._places[: self._n], return_counts=True)
        return {
            "entries": self._n,
            "places": len(counts),
            "dim": self._dim,
            "dtype": self._dtype,
            "model_id": self._model_id,
            "entries_per_place_min": int(counts.min()) if len(counts) else 0,
            "entries_per_place_max": int(counts.max()) if len(counts) else 0,
            "with_pose": int(self.has_pose.sum()),
            "with_structure": int(self.has_structure.sum()),
            "next_id": self._next_id,
            "file": str(self._path) if self._path is not None else None,
            "file_bytes": self._file_bytes,
        }

    # ------------------------------------------------------------------ internals

    def _reserve(self, needed: int) -> None:
        """Grow the capacity arrays (doubling) to hold ``needed`` rows; allocates everything before
        swapping anything in, so a MemoryError leaves the database as it was."""
        cap = len(self._ids)
        if needed <= cap:
            return
        new_cap = max(needed, 2 * cap, _MIN_CAPACITY)
        n = self._n
        emb = np.empty((new_cap, self._dim), dtype=self._dtype)
        places = np.empty(new_cap, dtype=np.int64)
        ids = np.empty(new_cap, dtype=np.int64)
        poses = np.full((new_cap, 4, 4), np.nan)
        search = None if self._search32 is None else np.empty((new_cap, self._dim), dtype=np.float32)
        emb[:n], places[:n], ids[:n], poses[:n] = self._emb[:n], self._places[:n], self._ids[:n], self._poses[:n]
        if search is not None:
            search[:n] = self._search32[:n]
        self._emb, self._places, self._ids, self._poses, self._search32 = emb, places, ids, poses, search

    def _search_matrix(self) -> np.ndarray:
        """The [N, D] float32 matrix queries are scored against."""
        if self._dtype == "float32":
            return self._emb[: self._n]
        if self._search32 is None:
            self._search32 = np.empty(self._emb.shape, dtype=np.float32)
            self._search32[: self._n] = self._emb[: self._n]
        return self._search32[: self._n]

    def _check_rows(self, rows: Any) -> np.ndarray:
        r = as_int_array(rows, "rows")
        if r.ndim != 1:
            raise ValueError(f"rows must be 1-D, got shape {r.shape}")
        if len(r) and (r.min() < 0 or r.max() >= self._n):
            bad = int(r[(r < 0) | (r >= self._n)][0])
            raise IndexError(f"row {bad} out of range: the database has {self._n} rows (0..{self._n - 1})")
        return r

    @staticmethod
    def _check_poses(poses: Any, n: int, single: bool) -> np.ndarray:
        out = np.full((n, 4, 4), np.nan)
        if poses is None:
            return out
        if isinstance(poses, list | tuple) and any(p is None for p in poses):
            if len(poses) != n:
                raise ValueError(f"poses must have one item per embedding ({n}), got {len(poses)}")
            for i, p in enumerate(poses):
                if p is not None:
                    out[i] = _pose_array(p, f"pose {i}", (4, 4))
            return out
        arr = _as_float_array(poses, "poses")
        if single and arr.shape == (4, 4):
            arr = arr[None]
        return _pose_array(arr, "poses", (n, 4, 4))

    def _check_metadata(self, metadata: Sequence[dict] | None, n: int) -> list[dict]:
        if metadata is None:
            return [{} for _ in range(n)]
        if isinstance(metadata, dict):
            if n != 1:
                raise ValueError(f"metadata must be a list of {n} dicts, got one dict")
            metadata = [metadata]
        if isinstance(metadata, str | bytes) or not isinstance(metadata, Sequence):
            raise ValueError(f"metadata must be a list of {n} dicts, got {type(metadata).__name__}")
        if len(metadata) != n:
            raise ValueError(f"metadata must have one dict per embedding ({n}), got {len(metadata)}")
        out = []
        for i, m in enumerate(metadata):
            name = f"metadata[{i}] (new entry {self._next_id + i})"
            if not isinstance(m, dict):
                raise ValueError(f"{name} must be a dict, got {type(m).__name__}")
            try:
                text = json.dumps(m, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name} is not JSON-serialisable: {exc}") from None
            out.append(json.loads(text))
        return out

    def _fill_from_file(self, a: dict[str, np.ndarray], path: Path) -> None:
        """Check a loaded file's arrays for consistency and take them over."""
        required = ("embeddings", "places", "entry_ids", "pose_rows", "poses", "metadata_json", "next_id")
        missing = [key for key in required if key not in a]
        if missing:
            raise ValueError(f"{path} is missing arrays: {', '.join(missing)}")

        def bad(what: str) -> ValueError:
            return ValueError(f"{path} is inconsistent: {what}")

        emb = a["embeddings"]
        if emb.dtype != np.dtype(self._dtype) or emb.ndim != 2 or emb.shape[1] != self._dim:
            raise bad(f"embeddings are {emb.dtype} {emb.shape}, expected {self._dtype} [N, {self._dim}]")
        n = emb.shape[0]
        for key in ("places", "entry_ids", "pose_rows"):
            if a[key].dtype != np.int64 or a[key].ndim != 1:
                raise bad(f"{key} must be a 1-D int64 array, got {a[key].dtype} {a[key].shape}")
        places, ids, pose_rows, poses = a["places"], a["entry_ids"], a["pose_rows"], a["poses"]
        if len(places) != n or len(ids) != n:
            raise bad(f"{n} embeddings but {len(places)} places and {len(ids)} entry ids")
        if n and places.min() < 0:
            raise bad("negative place ids")
        next_id = _scalar_int(a, "next_id", path)
        if n and (ids[0] < 0 or (np.diff(ids) <= 0).any() or ids[-1] >= next_id):
            raise bad(f"entry ids must be strictly increasing, non-negative and below next_id {next_id}")
        if next_id < 0:
            raise bad(f"next_id is {next_id}")
        m = len(pose_rows)
        if poses.dtype != np.float64 or poses.shape != (m, 4, 4):
            raise bad(f"poses are {poses.dtype} {poses.shape}, expected float64 [{m}, 4, 4] (one per pose row)")
        if m and (pose_rows[0] < 0 or pose_rows[-1] >= n or (np.diff(pose_rows) <= 0).any()):
            raise bad(f"pose_rows must be strictly increasing rows in 0..{n - 1}")
        if not np.isfinite(poses).all():
            raise bad("poses are not finite")
        if not np.isfinite(emb).all():
            raise bad("embeddings are not finite")
        norms = np.linalg.norm(emb.astype(np.float32), axis=1)
        if n and np.abs(norms - 1).max() > _NORM_TOLERANCE[self._dtype]:
            raise bad("embeddings are not unit vectors")
        raw = a["metadata_json"]
        if raw.dtype != np.uint8 or raw.ndim != 1:
            raise bad(f"metadata_json must be 1-D uint8 (UTF-8 JSON), got {raw.dtype} {raw.shape}")
        try:
            meta = json.loads(raw.tobytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise bad(f"metadata_json is not UTF-8 JSON: {exc}") from None
        if not isinstance(meta, list) or len(meta) != n or not all(isinstance(x, dict) for x in meta):
            raise bad(f"metadata_json must be a list of {n} dicts")

        full_poses = np.full((n, 4, 4), np.nan)
        full_poses[pose_rows] = poses
        self._emb = np.ascontiguousarray(emb)
        self._places = places
        self._ids = ids
        self._poses = full_poses
        self._meta = meta
        self._struct = _unpack_structures(a, n, path) if int(a["format_version"]) >= 2 else [None] * n
        self._n = n
        self._posed = None
        self._next_id = next_id


def canonical_structure(structure: Any) -> Structure:
    """``structure`` with its arrays in ``STRUCT_DTYPES`` (copies), or ValueError for what they cannot hold
    exactly: a class id, area, box coordinate or image size out of its type's range, an infinite blob centre
    (NaN, no depth, is fine). ``PlaceDB.add`` stores structures so, and the service journals them so."""
    if not isinstance(structure, Structure):
        raise ValueError(f"structure must be a vpr.runtime.verify.Structure or None, got {type(structure).__name__}")
    try:
        size = np.asarray(structure.image_size)
    except (TypeError, ValueError):
        size = np.zeros(0)
    if size.shape != (2,) or size.dtype.kind not in "iu":
        raise ValueError(f"structure.image_size must be (width, height) integers, got {structure.image_size!r}")
    if (size < 0).any():
        raise ValueError(f"structure.image_size must be non-negative, got {structure.image_size!r}")
    out = {}
    for name, dtype in STRUCT_DTYPES.items():
        a = np.asarray(getattr(structure, name))
        if dtype.kind == "f":
            if a.dtype.kind not in "iuf":
                raise ValueError(f"structure {name} must be numbers, got dtype {a.dtype}")
            with np.errstate(over="ignore", invalid="ignore"):
                cast = a.astype(dtype)
            if np.isinf(cast).any():
                raise ValueError(f"structure {name} holds an infinite value (NaN marks a blob without depth)")
        else:
            if a.dtype.kind not in "biu":
                raise ValueError(f"structure {name} must be integers, got dtype {a.dtype}")
            info = np.iinfo(dtype)
            if a.size and (int(a.min()) < info.min or int(a.max()) > info.max):
                raise ValueError(f"structure {name} has values outside {dtype} ({info.min}..{info.max})")
            cast = a.astype(dtype)
        out[name] = np.ascontiguousarray(cast)
    return Structure(**out, image_size=(int(size[0]), int(size[1])))


def _pack_structures(structs: list[Structure | None]) -> dict[str, np.ndarray]:
    """The ``struct_*`` arrays of the file format (module docstring)."""
    have = [s for s in structs if s is not None]
    return {
        "struct_counts": np.array([-1 if s is None else s.num_nodes for s in structs], dtype=np.int32),
        "struct_image_size": np.array([(0, 0) if s is None else s.image_size for s in structs], np.int32).reshape(
            -1, 2
        ),
        **{
            f"struct_{key}": np.concatenate([getattr(s, key) for s in have] or [np.zeros((0, *_STRUCT_ROW[key]), dt)])
            for key, dt in STRUCT_DTYPES.items()
        },
    }


def _unpack_structures(a: dict[str, np.ndarray], n: int, path: Path) -> list[Structure | None]:
    """The entries' structures from a file's ``struct_*`` arrays, checked for consistency."""
    missing = [key for key in STRUCT_KEYS if key not in a]
    if missing:
        raise ValueError(f"{path} is missing arrays: {', '.join(missing)}")
    counts, size = a["struct_counts"], a["struct_image_size"]
    lab, xyz, areas, boxes = a["struct_labels"], a["struct_xyz"], a["struct_areas"], a["struct_boxes"]
    if counts.dtype != np.int32 or counts.shape != (n,) or (n and counts.min() < -1):
        raise ValueError(f"{path} is inconsistent: struct_counts must be [{n}] int32 >= -1")
    if size.dtype != np.int32 or size.shape != (n, 2):
        raise ValueError(f"{path} is inconsistent: struct_image_size must be [{n}, 2] int32")
    t = int(np.maximum(counts, 0).sum())
    for name, dt in STRUCT_DTYPES.items():
        key, arr, shape = f"struct_{name}", a[f"struct_{name}"], (t, *_STRUCT_ROW[name])
        if arr.dtype != dt or arr.shape != shape:
            raise ValueError(
                f"{path} is inconsistent: {key} is {arr.dtype} {arr.shape}, expected {np.dtype(dt)} {list(shape)}"
            )
    if np.isinf(xyz).any():
        raise ValueError(f"{path} is inconsistent: struct_xyz holds inf")
    out: list[Structure | None] = []
    start = 0
    for i, c in enumerate(counts.tolist()):
        if c < 0:
            out.append(None)
            continue
        sl = slice(start, start + c)
        out.append(Structure(lab[sl], xyz[sl], areas[sl], boxes[sl], (int(size[i, 0]), int(size[i, 1]))))
        start += c
    return out


def _top_k(mat: np.ndarray, scores: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and similarities of the ``k`` best entries for each query, best first.

    ``scores`` [Q, N] are the float32 BLAS products of ``mat`` [N, D] with the unit ``queries`` [Q, D]
    (float64). BLAS rounds differently from row to row (tail rows, blocking), so identical vectors can score
    an ulp apart and a batch can disagree with single queries. Hence: every entry within a float32 error
    margin of the k-th score is a candidate, the candidates are re-scored in float64 by one elementwise
    product and sum (the same arithmetic for every row), and ordered by (-similarity, row).
    """
    nq, n = scores.shape
    rows = np.empty((nq, k), dtype=np.int64)
    sims = np.empty((nq, k), dtype=np.float32)
    if k >= n:
        cand = np.broadcast_to(np.arange(n, dtype=np.int64), (nq, n))
        return _rescore(mat, cand, queries, k, rows, sims)
    part = np.argpartition(scores, n - k, axis=1)[:, n - k :]
    # |float32 score - exact| <= (D + 1) 2^-24 for unit vectors (D products and the query's rounding to float32),
    # so an entry of the true top k scores at least kth - 2 (D + 1) 2^-24; twice that for safety.
    low = np.take_along_axis(scores, part, axis=1).min(axis=1) - 4 * (mat.shape[1] + 1) * 2.0**-24
    wide = np.count_nonzero(scores >= low[:, None], axis=1)
    plain = np.flatnonzero(wide == k)  # the usual case: no other entry near the k-th score
    if len(plain):
        rows[plain], sims[plain] = _rescore(mat, part[plain], queries[plain], k)
    for i in np.flatnonzero(wide != k):
        cand = np.flatnonzero(scores[i] >= low[i])[None, :]
        rows[i], sims[i] = _rescore(mat, cand, queries[i : i + 1], k)
    return rows, sims


def _rescore(
    mat: np.ndarray,
    cand: np.ndarray,
    queries: np.ndarray,
    k: int,
    rows: np.ndarray | None = None,
    sims: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The best ``k`` of the candidate rows ``cand`` [Q, C] by float64 similarity, ties by row."""
    nq, c = cand.shape
    if rows is None or sims is None:
        rows = np.empty((nq, k), dtype=np.int64)
        sims = np.empty((nq, k), dtype=np.float32)
    step = max(1, (1 << 22) // max(1, c * mat.shape[1]))  # bound the [step, C, D] float64 block to 32 MB
    for s in range(0, nq, step):
        cnd = cand[s : s + step]
        exact = (mat[cnd].astype(np.float64) * queries[s : s + step, None, :]).sum(axis=2)
        order = np.lexsort((cnd, -exact), axis=1)[:, :k]
        rows[s : s + step] = np.take_along_axis(cnd, order, axis=1)
        sims[s : s + step] = np.take_along_axis(exact, order, axis=1)
    return rows, sims


def _normalise(x: np.ndarray, what: str, item: str) -> np.ndarray:
    """The rows of ``x`` [N, D] scaled to unit length (float64); NaN, inf or all-zero rows raise ValueError.
    Rows are divided by their largest magnitude first, so neither tiny nor huge values under- or overflow."""
    bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
    if len(bad):
        raise ValueError(f"{what} must be finite; {item} {int(bad[0])} has NaN or inf ({len(bad)} such)")
    scale = np.abs(x).max(axis=1, initial=0.0)
    bad = np.flatnonzero(scale == 0)
    if len(bad):
        raise ValueError(f"{what} must be non-zero; {item} {int(bad[0])} is all zeros ({len(bad)} such)")
    x = x / scale[:, None]
    return x / np.linalg.norm(x, axis=1)[:, None]


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


def _as_float_array(x: Any, what: str) -> np.ndarray:
    """``x`` as a float64 array; refuses non-numeric (and bool, complex) input with a ValueError."""
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise ValueError(f"{what} must be a numeric array: {exc}") from None
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{what} must be a real numeric array, got dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


def as_int_array(x: Any, what: str) -> np.ndarray:
    """``x`` as an int64 array; refuses non-integer input with a ValueError (also used by the service's
    journal)."""
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be an integer array: {exc}") from None
    if a.size == 0 and a.dtype.kind == "f":  # np.asarray([]) is float64
        a = a.astype(np.int64)
    if a.dtype.kind not in "iu":
        raise ValueError(f"{what} must be integers, got dtype {a.dtype}")
    if a.dtype.kind == "u" and a.size and a.max() > np.iinfo(np.int64).max:
        raise ValueError(f"{what} must fit in int64, got {int(a.max())}")
    return a.astype(np.int64, copy=False)


def _pose_array(p: Any, what: str, shape: tuple[int, ...]) -> np.ndarray:
    a = _as_float_array(p, what)
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {list(shape)} (4x4 camera-to-world), got {a.shape}")
    if not np.isfinite(a).all():
        where = "" if a.ndim == 2 else f" (entry {int(np.flatnonzero(~np.isfinite(a).all(axis=(1, 2)))[0])})"
        raise ValueError(f"{what} must be finite{where}")
    return a


def _scalar_int(a: dict[str, np.ndarray], key: str, path: Path) -> int:
    v = a.get(key)
    if v is None or v.ndim != 0 or v.dtype.kind not in "iu":
        raise ValueError(f"{path}: {key} must be a 0-d integer array, got {None if v is None else (v.dtype, v.shape)}")
    return int(v)


def _scalar_str(a: dict[str, np.ndarray], key: str, path: Path) -> str:
    v = a.get(key)
    if v is None or v.ndim != 0 or v.dtype.kind != "U":
        raise ValueError(f"{path}: {key} must be a 0-d string array, got {None if v is None else (v.dtype, v.shape)}")
    return str(v)


def _umask() -> int:
    """The process umask, read without changing it (Linux: /proc/self/status), else the usual 0o022."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


def fsync_dir(folder: Path) -> None:
    """Make a file creation or rename in ``folder`` durable; best effort (Windows cannot open folders). Also
    used by the service's journal."""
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
