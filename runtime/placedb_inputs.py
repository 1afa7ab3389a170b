"""The checks of what ``PlaceDB`` takes: numeric arrays, embeddings, place ids, poses, metadata and scene
structures. Each returns its input in the form the database stores, or raises a ValueError saying what is
wrong (before the database changes)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from vpr.runtime.placedb_format import canonical_structure
from vpr.runtime.verify import Structure


def as_float_array(x: Any, what: str) -> np.ndarray:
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


def unit_rows(x: np.ndarray, what: str, item: str) -> np.ndarray:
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


def check_embeddings(embeddings: Any, dim: int) -> tuple[np.ndarray, bool]:
    """The [N, ``dim``] unit rows (float64) of ``embeddings`` ([N, dim] or one [dim]), and whether it was one."""
    emb = as_float_array(embeddings, "embeddings")
    single = emb.ndim == 1
    if single:
        emb = emb[None, :]
    if emb.ndim != 2:
        raise ValueError(f"embeddings must be [N, {dim}] or [{dim}], got shape {emb.shape}")
    if emb.shape[1] != dim:
        raise ValueError(f"embedding dimension {emb.shape[1]} does not match the database dimension {dim}")
    return unit_rows(emb, "embeddings", "row"), single


def check_turns(turns: Any) -> tuple[float, ...]:
    """The turned views of a database (``PlaceDB``'s ``turns``): distinct non-zero finite angles in degrees,
    each strictly between -90 and 90."""
    if isinstance(turns, str) or not isinstance(turns, Sequence | np.ndarray):
        raise ValueError(f"turns must be a sequence of angles in degrees, got {turns!r}")
    out = []
    for given in turns:
        if isinstance(given, bool) or not isinstance(given, int | float | np.integer | np.floating):
            raise ValueError(f"turns must be numbers of degrees, got {given!r}")
        t = float(given)
        if not math.isfinite(t) or t == 0 or abs(t) >= 90:
            raise ValueError(f"each turn must be non-zero and strictly between -90 and 90 degrees, got {t:g}")
        if t in out:
            raise ValueError(f"turns must be distinct, got {t:g} twice")
        out.append(t)
    return tuple(out)


def check_places(places: Any, n: int, single: bool) -> np.ndarray:
    """The [n] int64 non-negative place ids of ``places`` (a scalar for one embedding)."""
    pl = as_int_array(places, "places")
    if single and pl.ndim == 0:
        pl = pl[None]
    if pl.shape != (n,):
        raise ValueError(f"places must be [{n}] (one per embedding), got shape {pl.shape}")
    if n and pl.min() < 0:
        raise ValueError(f"places must be non-negative, got {int(pl.min())}")
    return pl


def check_poses(poses: Any, n: int, single: bool) -> np.ndarray:
    """The [n, 4, 4] float64 poses of ``poses`` (None, an array, or a sequence of 4x4 poses or None), all-NaN
    where an entry has none."""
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
    arr = as_float_array(poses, "poses")
    if single and arr.shape == (4, 4):
        arr = arr[None]
    return _pose_array(arr, "poses", (n, 4, 4))


def _pose_array(p: Any, what: str, shape: tuple[int, ...]) -> np.ndarray:
    a = as_float_array(p, what)
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {list(shape)} (4x4 camera-to-world), got {a.shape}")
    if not np.isfinite(a).all():
        where = "" if a.ndim == 2 else f" (entry {int(np.flatnonzero(~np.isfinite(a).all(axis=(1, 2)))[0])})"
        raise ValueError(f"{what} must be finite{where}")
    return a


def check_metadata(metadata: Sequence[dict] | None, n: int, next_id: int) -> list[dict]:
    """The JSON round trips of the ``n`` metadata dicts of the entries to get ids from ``next_id`` on."""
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
        name = f"metadata[{i}] (new entry {next_id + i})"
        if not isinstance(m, dict):
            raise ValueError(f"{name} must be a dict, got {type(m).__name__}")
        try:
            text = json.dumps(m, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} is not JSON-serialisable: {exc}") from None
        out.append(json.loads(text))
    return out


def check_structures(structures: Sequence[Structure | None] | None, n: int) -> list[Structure | None]:
    """The ``n`` structures (``canonical_structure``, or None where an entry has none) of ``structures``."""
    if structures is None:
        return [None] * n
    structs = list(structures)
    if len(structs) != n:
        raise ValueError(f"structures must be {n} items, each a Structure or None, got {len(structs)}")
    for i, x in enumerate(structs):
        try:
            structs[i] = None if x is None else canonical_structure(x)
        except ValueError as exc:
            raise ValueError(f"structures[{i}]: {exc}") from None
    return structs
