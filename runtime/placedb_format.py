"""The file format of the place database (``places.npz``): the arrays ``PlaceDB.save`` writes, the checks
``PlaceDB.load`` runs on a file's arrays, and the dtypes scene structure is stored in.

An uncompressed ``.npz`` without pickles, ``format="graphvpr-places"``, ``format_version=2`` for a database
without turned views and 3 for one with them (version 1, without the ``struct_*`` arrays, still loads):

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
    turns         [V] float64, version 3 only: the turned views' angles in degrees (``PlaceDB``'s ``turns``)
    turn_margin   0-d float64, version 3 only
    turned        [V, N, dim] in the storage dtype, version 3 only: the views, unit rows
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.files import check_format, read_npz
from vpr.runtime.verify import Structure

FORMAT_NAME = "graphvpr-places"
FORMAT_VERSION = 2
#: the version of a file with turned views
TURNED_VERSION = 3
SUPPORTED_VERSIONS = (1, 2, 3)
STRUCT_KEYS = ("struct_counts", "struct_image_size", "struct_labels", "struct_xyz", "struct_areas", "struct_boxes")
#: The dtype each ``Structure`` array is stored in (``places.npz`` and the service's journal).
STRUCT_DTYPES = {
    "labels": np.dtype(np.uint8),
    "xyz": np.dtype(np.float32),
    "areas": np.dtype(np.int32),
    "boxes": np.dtype(np.int16),
}
_STRUCT_ROW = {"labels": (), "xyz": (3,), "areas": (), "boxes": (4,)}  # the shape of one blob's row
_REQUIRED = ("embeddings", "places", "entry_ids", "pose_rows", "poses", "metadata_json", "next_id")
# Stored rows are unit vectors; a file whose rows are further off than this was not written by PlaceDB.
_NORM_TOLERANCE = {"float32": 1e-4, "float16": 1e-2}


@dataclass(frozen=True)
class Entries:
    """A database's entries as a file holds them (what ``save`` writes and ``load`` takes over).

    Attributes:
        embeddings: [N, D] unit rows in the storage dtype.
        places: [N] int64 place ids.
        entry_ids: [N] int64, strictly increasing.
        poses: [N, 4, 4] float64 camera-to-world, all-NaN for an entry without a pose.
        metadata: N dicts.
        structures: N ``Structure`` (in ``STRUCT_DTYPES``) or None.
        next_id: the entry id the next added entry gets.
        turns: the turned views' angles in degrees (empty for none).
        turn_margin: what a turned view's similarity is lowered by.
        turned: [T, N, D] unit rows in the storage dtype, the views of ``turns`` (None or [0, N, D] for none).
    """

    embeddings: np.ndarray
    places: np.ndarray
    entry_ids: np.ndarray
    poses: np.ndarray
    metadata: list[dict]
    structures: list[Structure | None]
    next_id: int
    turns: tuple[float, ...] = ()
    turn_margin: float = 0.0
    turned: np.ndarray | None = None


def pack(model_id: str, entries: Entries) -> dict[str, np.ndarray]:
    """The arrays of the file (module docstring) holding ``entries``, built with ``model_id``."""
    emb = entries.embeddings
    has_pose = ~np.isnan(entries.poses[:, 0, 0])
    arrays = {
        "format": np.array(FORMAT_NAME),
        "format_version": np.array(TURNED_VERSION if entries.turns else FORMAT_VERSION, dtype=np.int64),
        "model_id": np.array(model_id),
        "dim": np.array(emb.shape[1], dtype=np.int64),
        "dtype": np.array(emb.dtype.name),
        "embeddings": emb,
        "places": entries.places,
        "entry_ids": entries.entry_ids,
        "pose_rows": np.flatnonzero(has_pose).astype(np.int64),
        "poses": entries.poses[has_pose],
        "metadata_json": np.frombuffer(json.dumps(entries.metadata).encode("utf-8"), dtype=np.uint8),
        "next_id": np.array(entries.next_id, dtype=np.int64),
        **_pack_structures(entries.structures),
    }
    if entries.turns:
        assert entries.turned is not None and entries.turned.shape == (len(entries.turns), *emb.shape)
        arrays |= {
            "turns": np.array(entries.turns, dtype=np.float64),
            "turn_margin": np.array(entries.turn_margin, dtype=np.float64),
            "turned": entries.turned,
        }
    assert all(a.dtype.kind in "biufU" for a in arrays.values()), "np.savez must not need pickles"
    return arrays


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """The arrays of the ``.npz`` at ``path`` (``files.read_npz``); ValueError for a file that is not one."""
    return read_npz(path, "place database", ". Restore it from a backup or rebuild it with vpr-db build")


def check_header(a: dict[str, np.ndarray], path: Path) -> int:
    """Check the file's ``format`` and ``format_version`` (``files.check_format``); returns the version."""
    fmt = a.get("format")
    meta: dict[str, Any] = {"format": str(fmt) if fmt is not None and fmt.ndim == 0 and fmt.dtype.kind == "U" else None}
    if meta["format"] == FORMAT_NAME:  # the version of a file of another format is not read
        meta["format_version"] = scalar_int(a, "format_version", path)
    return check_format(meta, path, FORMAT_NAME, SUPPORTED_VERSIONS, f"a {FORMAT_NAME!r} place database")


def read_turns(a: dict[str, np.ndarray], path: Path, version: int) -> tuple[tuple[float, ...], float]:
    """A file's turned views: ``(turns, turn_margin)``, none before version 3."""
    if version < TURNED_VERSION:
        return (), 0.0
    for key in ("turns", "turn_margin", "turned"):
        if key not in a:
            raise ValueError(f"{path} is missing arrays: {key}")
    turns, margin = a["turns"], a["turn_margin"]
    if turns.dtype.kind != "f" or turns.ndim != 1 or not len(turns):
        raise _inconsistent(path, f"turns must be a non-empty 1-D float array, got {turns.dtype} {turns.shape}")
    if margin.dtype.kind != "f" or margin.ndim != 0:
        raise _inconsistent(path, f"turn_margin must be a 0-d float, got {margin.dtype} {margin.shape}")
    return tuple(float(t) for t in turns), float(margin)


def unpack(a: dict[str, np.ndarray], path: Path, dim: int, dtype: str, version: int) -> Entries:
    """The entries of a file's arrays ``a`` (of format ``version``, ``check_header``), checked for consistency
    with each other and with the database's ``dim`` and storage ``dtype``."""
    missing = [key for key in _REQUIRED if key not in a]
    if missing:
        raise ValueError(f"{path} is missing arrays: {', '.join(missing)}")
    n, next_id = _check_rows(a, path, dim, dtype)
    poses = _full_poses(a, n, path)
    _check_unit_rows(a["embeddings"], path)
    metadata = _unpack_metadata(a["metadata_json"], n, path)
    turned = None
    if version >= TURNED_VERSION:
        turned = a["turned"]
        want = (len(a["turns"]), n, dim)
        if turned.dtype != np.dtype(dtype) or turned.shape != want:
            raise _inconsistent(path, f"turned views are {turned.dtype} {turned.shape}, expected {dtype} {list(want)}")
        _check_unit_rows(turned.reshape(-1, dim), path)
    return Entries(
        embeddings=np.ascontiguousarray(a["embeddings"]),
        places=a["places"],
        entry_ids=a["entry_ids"],
        poses=poses,
        metadata=metadata,
        structures=_unpack_structures(a, n, path) if version >= 2 else [None] * n,
        next_id=next_id,
        turns=tuple(float(t) for t in a["turns"]) if turned is not None else (),
        turn_margin=float(a["turn_margin"]) if turned is not None else 0.0,
        turned=None if turned is None else np.ascontiguousarray(turned),
    )


def _inconsistent(path: Path, what: str) -> ValueError:
    return ValueError(f"{path} is inconsistent: {what}")


def _check_rows(a: dict[str, np.ndarray], path: Path, dim: int, dtype: str) -> tuple[int, int]:
    """Check the embeddings, places and entry ids; returns the number of entries and the next id."""
    emb = a["embeddings"]
    if emb.dtype != np.dtype(dtype) or emb.ndim != 2 or emb.shape[1] != dim:
        raise _inconsistent(path, f"embeddings are {emb.dtype} {emb.shape}, expected {dtype} [N, {dim}]")
    n = emb.shape[0]
    for key in ("places", "entry_ids", "pose_rows"):
        if a[key].dtype != np.int64 or a[key].ndim != 1:
            raise _inconsistent(path, f"{key} must be a 1-D int64 array, got {a[key].dtype} {a[key].shape}")
    places, ids = a["places"], a["entry_ids"]
    if len(places) != n or len(ids) != n:
        raise _inconsistent(path, f"{n} embeddings but {len(places)} places and {len(ids)} entry ids")
    if n and places.min() < 0:
        raise _inconsistent(path, "negative place ids")
    next_id = scalar_int(a, "next_id", path)
    if n and (ids[0] < 0 or (np.diff(ids) <= 0).any() or ids[-1] >= next_id):
        raise _inconsistent(path, f"entry ids must be strictly increasing, non-negative and below next_id {next_id}")
    if next_id < 0:
        raise _inconsistent(path, f"next_id is {next_id}")
    return n, next_id


def _full_poses(a: dict[str, np.ndarray], n: int, path: Path) -> np.ndarray:
    """The [N, 4, 4] poses (NaN where an entry has none) from ``pose_rows`` and ``poses``."""
    pose_rows, poses = a["pose_rows"], a["poses"]
    m = len(pose_rows)
    if poses.dtype != np.float64 or poses.shape != (m, 4, 4):
        raise _inconsistent(
            path, f"poses are {poses.dtype} {poses.shape}, expected float64 [{m}, 4, 4] (one per pose row)"
        )
    if m and (pose_rows[0] < 0 or pose_rows[-1] >= n or (np.diff(pose_rows) <= 0).any()):
        raise _inconsistent(path, f"pose_rows must be strictly increasing rows in 0..{n - 1}")
    if not np.isfinite(poses).all():
        raise _inconsistent(path, "poses are not finite")
    full = np.full((n, 4, 4), np.nan)
    full[pose_rows] = poses
    return full


def _check_unit_rows(emb: np.ndarray, path: Path) -> None:
    """Check that the stored embeddings are finite unit rows (as ``PlaceDB.add`` stores them)."""
    if not np.isfinite(emb).all():
        raise _inconsistent(path, "embeddings are not finite")
    norms = np.linalg.norm(emb.astype(np.float32), axis=1)
    if len(emb) and np.abs(norms - 1).max() > _NORM_TOLERANCE[emb.dtype.name]:
        raise _inconsistent(path, "embeddings are not unit vectors")


def _unpack_metadata(raw: np.ndarray, n: int, path: Path) -> list[dict]:
    """The N metadata dicts of ``metadata_json``."""
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise _inconsistent(path, f"metadata_json must be 1-D uint8 (UTF-8 JSON), got {raw.dtype} {raw.shape}")
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _inconsistent(path, f"metadata_json is not UTF-8 JSON: {exc}") from None
    if not isinstance(meta, list) or len(meta) != n or not all(isinstance(x, dict) for x in meta):
        raise _inconsistent(path, f"metadata_json must be a list of {n} dicts")
    return meta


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
    out = {
        name: np.ascontiguousarray(_cast_structure_array(name, np.asarray(getattr(structure, name)), dtype))
        for name, dtype in STRUCT_DTYPES.items()
    }
    return Structure(**out, image_size=(int(size[0]), int(size[1])))


def _cast_structure_array(name: str, a: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``a`` in ``dtype``; ValueError where ``dtype`` cannot hold its values exactly (NaN is fine, inf not)."""
    if dtype.kind == "f":
        if a.dtype.kind not in "iuf":
            raise ValueError(f"structure {name} must be numbers, got dtype {a.dtype}")
        with np.errstate(over="ignore", invalid="ignore"):
            cast = a.astype(dtype)
        if np.isinf(cast).any():
            raise ValueError(f"structure {name} holds an infinite value (NaN marks a blob without depth)")
        return cast
    if a.dtype.kind not in "biu":
        raise ValueError(f"structure {name} must be integers, got dtype {a.dtype}")
    info = np.iinfo(dtype)
    if a.size and (int(a.min()) < info.min or int(a.max()) > info.max):
        raise ValueError(f"structure {name} has values outside {dtype} ({info.min}..{info.max})")
    return a.astype(dtype)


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
        raise _inconsistent(path, f"struct_counts must be [{n}] int32 >= -1")
    if size.dtype != np.int32 or size.shape != (n, 2):
        raise _inconsistent(path, f"struct_image_size must be [{n}, 2] int32")
    t = int(np.maximum(counts, 0).sum())
    for name, dt in STRUCT_DTYPES.items():
        key, arr, shape = f"struct_{name}", a[f"struct_{name}"], (t, *_STRUCT_ROW[name])
        if arr.dtype != dt or arr.shape != shape:
            raise _inconsistent(path, f"{key} is {arr.dtype} {arr.shape}, expected {np.dtype(dt)} {list(shape)}")
    if np.isinf(xyz).any():
        raise _inconsistent(path, "struct_xyz holds inf")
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


def scalar_int(a: dict[str, np.ndarray], key: str, path: Path) -> int:
    """The 0-d integer array ``a[key]`` as an int; ValueError naming the file if it is not one."""
    v = a.get(key)
    if v is None or v.ndim != 0 or v.dtype.kind not in "iu":
        raise ValueError(f"{path}: {key} must be a 0-d integer array, got {None if v is None else (v.dtype, v.shape)}")
    return int(v)


def scalar_str(a: dict[str, np.ndarray], key: str, path: Path) -> str:
    """The 0-d string array ``a[key]`` as a str; ValueError naming the file if it is not one."""
    v = a.get(key)
    if v is None or v.ndim != 0 or v.dtype.kind != "U":
        raise ValueError(f"{path}: {key} must be a 0-d string array, got {None if v is None else (v.dtype, v.shape)}")
    return str(v)
