"""The in-memory place database of the lean runtime: enrolled embeddings, their places, poses and metadata.

A ``PlaceDB`` holds one L2-normalised embedding per enrolled frame (an *entry*), with the entry's place
id, an optional camera-to-world pose and a small JSON metadata dict. Queries are exact brute-force
cosine search (``vpr.runtime.placedb_search``: a float32 matrix product, ``argpartition`` for the top k, the
few candidates re-scored in float64 so results are reproducible and ties go to the lower row; bench/placedb.py
measures it against faiss). It needs nothing beyond numpy.

Rows and entry ids: a *row* is the position of an entry in the current arrays (``query_batch`` returns
rows, ``db.places[rows]`` looks them up); rows shift when entries are removed. An *entry id* is
assigned once, monotonically, and never reused, not after ``remove`` and not after ``save``/``load``
(the file stores the next id). Rows are always in ascending entry-id order.

Scene structure: an entry may keep the blobs of its frame's graph (``vpr.runtime.verify.Structure``:
class, 3-D centre in the camera frame, pixel area and box of each node), which geometric verification
checks a query against. Entries enrolled without it (and every entry of a version-1 file) are
*unverifiable*: they are still found by embedding, and ``Recognizer`` reports them as such.

File format (``save``/``load``): an uncompressed ``.npz`` without pickles, ``format="graphvpr-places"``,
version 2 (version 1, without scene structure, still loads); its arrays are listed in
``vpr.runtime.placedb_format``.

Turned views (``turns``): a database made with ``PlaceDB(..., turns=(30, -30))`` keeps, beside each
entry's embedding, the embeddings of its frame's graph as seen from cameras turned by those angles
(``vpr.runtime.turn``; ``Recognizer.enroll`` and ``vpr-db build --turns`` make them), so that a robot
that comes back with another heading still finds the place. An entry scores its best view, each turned
view's similarity lowered by ``turn_margin`` (a straight view wins a near tie); ``similarity`` is that
score. Verification still checks the entry's one scene structure (it fits any rotation). The views cost
memory and search time in proportion (1 + len(turns)).

Not thread-safe: guard a database shared between threads with a lock.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.files import atomic_path
from vpr.runtime.placedb_format import (
    Entries,
    check_header,
    pack,
    read_arrays,
    read_turns,
    scalar_int,
    scalar_str,
    unpack,
)
from vpr.runtime.placedb_inputs import (
    as_float_array,
    as_int_array,
    check_embeddings,
    check_metadata,
    check_places,
    check_poses,
    check_structures,
    check_turns,
    unit_rows,
)
from vpr.runtime.placedb_search import search
from vpr.runtime.verify import Structure

DTYPES = ("float32", "float16")
_MIN_CAPACITY = 16


def _live_rows(attr: str, doc: str) -> property:
    """A property: a read-only view of the live rows (the first ``len(db)``) of the capacity array ``attr``.
    Adds write past them and removes replace the arrays, so a view handed out stays a valid snapshot."""

    def get(db: PlaceDB) -> np.ndarray:
        v = getattr(db, attr)[: db._n].view()
        v.flags.writeable = False
        return v

    return property(get, doc=doc)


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
        turns: the turned views each entry keeps (module docstring), in degrees, left positive: distinct,
            non-zero, each strictly between -90 and 90; empty (the default) for none.
        turn_margin: what a turned view's similarity is lowered by, in [0, 1] (``DEFAULT_TURN_MARGIN``).
    """

    #: the default ``turn_margin``: chosen on a development world (seed 41, bench/generalisation.md)
    DEFAULT_TURN_MARGIN = 0.02

    def __init__(
        self,
        dim: int,
        model_id: str,
        dtype: str = "float32",
        turns: Sequence[float] = (),
        turn_margin: float = DEFAULT_TURN_MARGIN,
    ) -> None:
        if isinstance(dim, bool) or not isinstance(dim, int | np.integer) or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        if not isinstance(model_id, str) or not model_id:
            raise ValueError(f"model_id must be a non-empty string, got {model_id!r}")
        if dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
        self._turns = check_turns(turns)
        if isinstance(turn_margin, bool) or not isinstance(turn_margin, int | float) or not 0 <= turn_margin <= 1:
            raise ValueError(f"turn_margin must be a number in [0, 1], got {turn_margin!r}")
        self._turn_margin = float(turn_margin)
        self._dim = int(dim)
        self._model_id = model_id
        self._dtype = dtype
        self._n = 0
        self._next_id = 0
        # Capacity arrays (amortised doubling); only the first _n rows are live. _views[0] holds the entries'
        # embeddings, _views[1 + t] their views turned by turns[t].
        self._views = np.empty((1 + len(self._turns), 0, self._dim), dtype=dtype)
        self._places = np.empty(0, dtype=np.int64)
        self._ids = np.empty(0, dtype=np.int64)
        self._poses = np.empty((0, 4, 4), dtype=np.float64)  # NaN where an entry has no pose
        self._meta: list[dict] = []
        self._struct: list[Structure | None] = []
        # float16 storage only: a float32 copy of _views searched by queries, made on the first query and then
        # kept up to date by add (dropped by remove). Converting float16 on every query instead (chunked) is
        # slower than searching the cached copy (bench/placedb.py), at the price of the float32 copy's memory
        # while the database is being queried.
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
    def turns(self) -> tuple[float, ...]:
        """The turned views each entry keeps, in degrees (left positive); empty for none."""
        return self._turns

    @property
    def turn_margin(self) -> float:
        """What a turned view's similarity is lowered by before an entry's best view counts."""
        return self._turn_margin

    @property
    def _emb(self) -> np.ndarray:
        """The capacity array of the entries' (straight) embeddings."""
        return self._views[0]

    @property
    def path(self) -> Path | None:
        """The file this database was last loaded from or saved to, if any."""
        return self._path

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        turns = f", turns={self._turns}" if self._turns else ""
        return (
            f"PlaceDB(entries={self._n}, places={len(np.unique(self.places))}, dim={self._dim}, "
            f"dtype={self._dtype!r}, model_id={self._model_id!r}{turns})"
        )

    embeddings = _live_rows(
        "_emb",
        "[N, D] unit embeddings in the storage dtype (a read-only view; it stays valid, as a snapshot, after "
        "later adds and removes).",
    )
    places = _live_rows("_places", "[N] int64 place id of each row (read-only view).")

    @property
    def turned(self) -> np.ndarray:
        """[T, N, D] the entries' turned views, ``turns[t]`` in ``[t]`` (a read-only view; [0, N, D] without
        turns)."""
        v = self._views[1:, : self._n].view()
        v.flags.writeable = False
        return v

    entry_ids = _live_rows("_ids", "[N] int64 entry id of each row, ascending (read-only view).")
    poses = _live_rows(
        "_poses", "[N, 4, 4] float64 camera-to-world poses, all-NaN for entries without one (read-only view)."
    )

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
        ``entry_ids`` [M], ``places`` [M], ``embeddings`` [M, D] float32, ``turned`` [M, T, D] float32 (the
        turned views, ``turns``; T may be 0), ``poses`` [M, 4, 4] (NaN where absent) and ``metadata`` (list
        of M dicts)."""
        r = self._check_rows(rows)
        return {
            "entry_ids": self._ids[r],
            "places": self._places[r],
            "embeddings": self._emb[r].astype(np.float32),
            "turned": self._views[1:, r].transpose(1, 0, 2).astype(np.float32),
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
        p = as_float_array(position, "position")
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
        turned: Any = None,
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
                ``placedb_format.STRUCT_DTYPES`` (``placedb_format.canonical_structure``).
            turned: the entries' turned views, [N, T, D] (or [T, D] for one [D] embedding) in the order of
                ``turns``, checked and stored as ``embeddings``: required when the database keeps turned views,
                refused when it does not.

        Raises:
            ValueError: if any input is invalid; the database is then unchanged.
        """
        emb, single = check_embeddings(embeddings, self._dim)
        n = len(emb)
        views = np.concatenate([emb[None], self._check_turned(turned, n, single)]).astype(self._dtype)
        pl = check_places(places, n, single)
        pose_arr = check_poses(poses, n, single)
        meta = check_metadata(metadata, n, self._next_id)
        structs = check_structures(structures, n)

        # All validated: now change the database.
        self._reserve(self._n + n)
        a, b = self._n, self._n + n
        self._views[:, a:b] = views
        if self._search32 is not None:
            self._search32[:, a:b] = views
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
        self._views = self._views[:, keep]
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
        q = as_float_array(embedding, "query embedding")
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
        q = as_float_array(embeddings, "query embeddings")
        if q.ndim != 2:
            raise ValueError(f"query_batch takes [Q, {self._dim}] vectors, got shape {q.shape}")
        if q.shape[1] != self._dim:
            raise ValueError(f"query dimension {q.shape[1]} does not match the database dimension {self._dim}")
        unit = unit_rows(q, "query embeddings", "query")
        if self._n == 0:
            raise ValueError("the place database is empty")
        return search(self._search_matrix(), unit, min(int(k), self._n), self._penalties())

    # ------------------------------------------------------------------ files

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the database to ``path`` (an ``.npz``, the name is used as given) atomically: a temporary
        file in the same folder is written, synced and renamed onto ``path``, so a crash or error leaves any
        existing file intact. Returns the path."""
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"{path} is a folder; give a file path such as {path / 'places.npz'}")
        n = self._n
        entries = Entries(
            self._emb[:n],
            self._places[:n],
            self._ids[:n],
            self._poses[:n],
            self._meta,
            self._struct,
            self._next_id,
            turns=self._turns,
            turn_margin=self._turn_margin,
            turned=self._views[1:, :n],
        )
        arrays = pack(self._model_id, entries)
        with atomic_path(path, suffix=".npz", durable=True) as tmp:
            np.savez(tmp, **arrays)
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
        arrays = read_arrays(path)
        version = check_header(arrays, path)
        built_with = scalar_str(arrays, "model_id", path)
        if model_id is not None and built_with != model_id:
            raise ValueError(
                f"{path} was built with model {built_with}, but the model in use is {model_id}; "
                "rebuild it with vpr-db build"
            )
        try:
            turns, margin = read_turns(arrays, path, version)
            db = cls(scalar_int(arrays, "dim", path), built_with, scalar_str(arrays, "dtype", path), turns, margin)
        except ValueError as exc:
            raise ValueError(f"{path} is inconsistent: {exc}") from None
        db._take(unpack(arrays, path, db.dim, db.dtype, version))
        db._path = path
        db._file_bytes = path.stat().st_size
        return db

    def summary(self) -> dict[str, Any]:
        """Counts for a status line: entries, distinct places, dim, dtype, model_id, entries per place
        (min and max, 0 when empty), entries with a pose and with scene structure, the turned views (turns
        in degrees and their margin), next id, and the file (path and size in bytes, None unless loaded or
        saved)."""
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
            "turns": list(self._turns),
            "turn_margin": self._turn_margin,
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
        shape = (len(self._views), new_cap, self._dim)
        views = np.empty(shape, dtype=self._dtype)
        places = np.empty(new_cap, dtype=np.int64)
        ids = np.empty(new_cap, dtype=np.int64)
        poses = np.full((new_cap, 4, 4), np.nan)
        search32 = None if self._search32 is None else np.empty(shape, dtype=np.float32)
        views[:, :n], places[:n], ids[:n], poses[:n] = (
            self._views[:, :n],
            self._places[:n],
            self._ids[:n],
            self._poses[:n],
        )
        if search32 is not None:
            search32[:, :n] = self._search32[:, :n]
        self._views, self._places, self._ids, self._poses, self._search32 = views, places, ids, poses, search32

    def _search_matrix(self) -> np.ndarray:
        """The [N, D] float32 matrix queries are scored against ([V, N, D] with turned views)."""
        if self._dtype == "float32":
            mat = self._views[:, : self._n]
        else:
            if self._search32 is None:
                self._search32 = np.empty(self._views.shape, dtype=np.float32)
                self._search32[:, : self._n] = self._views[:, : self._n]
            mat = self._search32[:, : self._n]
        return mat[0] if len(mat) == 1 else mat

    def _penalties(self) -> np.ndarray:
        """What each view's similarity is lowered by in search: 0 for the straight one, ``turn_margin``."""
        return np.array([0.0] + [self._turn_margin] * len(self._turns))

    def _check_turned(self, turned: Any, n: int, single: bool) -> np.ndarray:
        """``add``'s ``turned`` as [T, N, D] float64 unit rows (checked like embeddings)."""
        t = len(self._turns)
        if turned is None:
            if t:
                raise ValueError(
                    f"this database keeps turned views (turns {', '.join(f'{d:g}' for d in self._turns)} degrees): "
                    f"add needs each entry's {t} turned embeddings (Recognizer.enroll makes them)"
                )
            return np.zeros((0, n, self._dim))
        if not t:
            raise ValueError("this database keeps no turned views (turns is empty); add takes no turned embeddings")
        arr = as_float_array(turned, "turned embeddings")
        want = (t, self._dim) if single else (n, t, self._dim)
        if arr.shape != want:
            raise ValueError(f"turned embeddings must have shape {list(want)} (turns {self._turns}), got {arr.shape}")
        rows = unit_rows(arr.reshape(-1, self._dim), "turned embeddings", "turned view")
        return rows.reshape(n, t, self._dim).transpose(1, 0, 2)

    def _check_rows(self, rows: Any) -> np.ndarray:
        r = as_int_array(rows, "rows")
        if r.ndim != 1:
            raise ValueError(f"rows must be 1-D, got shape {r.shape}")
        if len(r) and (r.min() < 0 or r.max() >= self._n):
            bad = int(r[(r < 0) | (r >= self._n)][0])
            raise IndexError(f"row {bad} out of range: the database has {self._n} rows (0..{self._n - 1})")
        return r

    def _take(self, entries: Entries) -> None:
        """Take over the (checked) entries of a loaded file."""
        turned = entries.turned if entries.turned is not None else np.zeros((0, *entries.embeddings.shape))
        self._views = np.ascontiguousarray(np.concatenate([entries.embeddings[None], turned.astype(self._dtype)]))
        self._places = entries.places
        self._ids = entries.entry_ids
        self._poses = entries.poses
        self._meta = entries.metadata
        self._struct = entries.structures
        self._n = len(entries.entry_ids)
        self._posed = None
        self._next_id = entries.next_id
