"""The interface every image baseline implements (``ImageDescriptor``) and the helpers they share.

A baseline is fitted on training frames and their place ids, then turns frames into global descriptors:
``describe(frames)`` returns ``[N, D]`` float32 rows of unit L2 norm (all zero for a frame the method
finds nothing in). ``similarity(query, db)`` scores queries against database rows, higher is more
similar: the cosine for the CNN baselines (``metric = "cosine"``), DBoW2's L1 score for the bag of words
(``metric = "dbow-l1"``, ``bow.py``). ``index(db)`` prepares the database rows for search once
(``CosineIndex``; the bag of words builds an inverted file, as DBoW2's database does), and
``index(db).scores(query)`` equals ``similarity(query, db)``. ``descriptor_bytes(descriptors)`` is the
mean number of bytes one descriptor takes in the method's own storage form (dense float32, or sparse
word id and weight pairs).

Frames are ``vpr.runtime.frame.Frame``: the baselines read ``rgb`` only (never depth or labels).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from vpr.runtime.frame import Frame

METRICS = ("cosine", "dbow-l1")


@runtime_checkable
class ImageDescriptor(Protocol):
    """What ``bench/vpr_compare.py`` needs of a method."""

    name: str
    metric: str  # one of METRICS

    @property
    def dim(self) -> int:
        """Length of the rows ``describe`` returns."""
        ...

    def fit(self, frames: Sequence[Frame], places: Sequence[int]) -> ImageDescriptor:
        """Train on ``frames`` (their place ids in ``places``); returns self."""
        ...

    def describe(self, frames: Sequence[Frame]) -> np.ndarray:
        """``[N, D]`` float32 descriptors of unit L2 norm (or all zero), one per frame."""
        ...

    def similarity(self, query: np.ndarray, db: np.ndarray) -> np.ndarray:
        """``[Q, N]`` scores of query descriptors against database descriptors (higher: more alike)."""
        ...

    def index(self, db: np.ndarray) -> SearchIndex:
        """The database descriptors prepared for search (built once, queried many times)."""
        ...

    def descriptor_bytes(self, descriptors: np.ndarray) -> float:
        """Mean bytes one of ``descriptors`` takes in the method's storage form."""
        ...

    def save(self, path: str | Path) -> Path:
        """Write the fitted method to ``path``; returns it."""
        ...


class SearchIndex(Protocol):
    """A database prepared for search: ``scores(query)`` is ``similarity(query, db)``."""

    def scores(self, query: np.ndarray) -> np.ndarray: ...


class CosineIndex:
    """Unit-length database rows searched by the cosine (a matrix product)."""

    def __init__(self, db: np.ndarray) -> None:
        db = np.asarray(db, np.float32)
        if db.ndim != 2:
            raise ValueError(f"the database must be (N, D), got {db.shape}")
        self.db = np.ascontiguousarray(db)

    def __len__(self) -> int:
        return len(self.db)

    def scores(self, query: np.ndarray) -> np.ndarray:
        return cosine_similarity(np.asarray(query, np.float32), self.db)


class DenseCosine:
    """The search half of ``ImageDescriptor`` for dense unit-length float32 descriptors ranked by the
    cosine: a base for such methods."""

    metric = "cosine"

    def similarity(self, query: np.ndarray, db: np.ndarray) -> np.ndarray:
        return cosine_similarity(query, db)

    def index(self, db: np.ndarray) -> CosineIndex:
        return CosineIndex(db)

    def descriptor_bytes(self, descriptors: np.ndarray) -> float:
        """Dense float32: 4 bytes per dimension."""
        return float(4 * descriptors.shape[1])


def check_training_set(frames: Sequence[Frame], places: Sequence[int]) -> np.ndarray:
    """The place ids as an int64 array, after checking they match the frames (``ValueError`` if not)."""
    p = np.asarray(places)
    if p.ndim != 1 or len(p) != len(frames):
        raise ValueError(f"need one place id per training frame, got {p.shape} ids for {len(frames)} frames")
    if len(p) == 0:
        raise ValueError("the training set is empty")
    if not np.issubdtype(p.dtype, np.integer):
        raise ValueError(f"place ids must be integers, got dtype {p.dtype}")
    if (p < 0).any():
        raise ValueError("every training frame needs a place id (>= 0); some have -1 (unknown)")
    return p.astype(np.int64)


def l2_normalise(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm (float32); all-zero rows stay zero."""
    x = np.asarray(x, np.float32)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


def cosine_similarity(query: np.ndarray, db: np.ndarray) -> np.ndarray:
    """``query @ db.T`` of unit-length rows (``ValueError`` unless both are ``(N, D)`` with one D)."""
    if query.ndim != 2 or db.ndim != 2 or query.shape[1] != db.shape[1]:
        raise ValueError(f"query {query.shape} and database {db.shape} must be (N, D) with the same D")
    return query @ db.T


def as_frames(frames: Sequence[Frame] | Frame) -> Sequence[Frame]:
    """A single frame as a one-frame list, any other sequence as it is (``rgb_of`` checks the items)."""
    if isinstance(frames, Frame):
        return [frames]
    return frames


def rgb_of(frame: Frame) -> np.ndarray:
    """The frame's ``(H, W, 3)`` uint8 RGB image (``ValueError`` for anything but a ``Frame``)."""
    if not isinstance(frame, Frame):
        raise ValueError(f"expected a vpr.runtime.frame.Frame, got {type(frame).__name__}")
    return frame.rgb
