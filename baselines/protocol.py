"""Which frames do what in a comparison: traversals (a condition seen from a camera), the paper's query
settings, and the splits of ``bench/vpr_compare.py`` (its docstring has the protocol).

``cut_positions`` is the 6:2:2 cut of route positions that ``vpr.models.data.split`` makes for
``vpr-train`` (``tests/bench/test_protocol.py`` checks that the two agree).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, overload

import numpy as np

from vpr.runtime.frame import Frame
from vpr.runtime.readers import Dataset

SPLITS = ("positions", "alternate", "all")
SPLIT_NOTES = {
    "positions": "no method trained on a database or query frame (the CNNs pick their epoch by the loss on the "
    "database's validation-part frames), and no training frame is at a query's position",
    "alternate": "the database holds the traversal's other frames, none of which any method learnt from",
    "all": "the database holds the training frames themselves",
}


class Traversal(NamedTuple):
    """One condition seen from one camera (a ``(condition, camera)`` pair)."""

    condition: str
    camera: str

    @classmethod
    def parse(cls, text: str) -> Traversal:
        parts = text.strip().split("/")
        if len(parts) != 2 or not all(parts):
            raise ValueError(f"a traversal is CONDITION/CAMERA (e.g. night/forward), got {text!r}")
        return cls(parts[0], parts[1])

    def __str__(self) -> str:
        return f"{self.condition}/{self.camera}"

    def select(self, ds: Dataset) -> Dataset:
        """The dataset's frames of this traversal (``ValueError`` naming the values it has)."""
        out = ds.select(conditions=[self.condition], cameras=[self.camera])
        if len(out) == 0:
            raise ValueError(f"no frames of {self} in {ds.root}")
        return out

    def kind(self, database: Traversal) -> str:
        """cross-condition, cross-camera, both, or same."""
        cond, cam = self.condition != database.condition, self.camera != database.camera
        return {(True, False): "cross-condition", (False, True): "cross-camera", (True, True): "both"}.get(
            (cond, cam), "same"
        )

    @property
    def slug(self) -> str:
        return f"{self.condition}-{self.camera}"


#: The paper's database traversal and its query settings (sections 4.4-4.5) by short name: the other
#: conditions from the forward camera (cross-condition), the left camera (cross-camera), and both.
PAPER_DATABASE = Traversal("dawn", "forward")
PAPER_SETTINGS = {
    "night": Traversal("night", "forward"),
    "day": Traversal("day", "forward"),
    "fog": Traversal("fog", "forward"),
    "left": Traversal("dawn", "left"),
    "night + left": Traversal("night", "left"),
}


class FrameList(Sequence[Frame]):
    """Frames ``rows`` of a dataset, read from disk on access."""

    def __init__(self, ds: Dataset, rows: Sequence[int]) -> None:
        self.ds, self.rows = ds, [int(r) for r in rows]

    def __len__(self) -> int:
        return len(self.rows)

    @overload
    def __getitem__(self, i: int) -> Frame: ...

    @overload
    def __getitem__(self, i: slice) -> FrameList: ...

    def __getitem__(self, i: int | slice) -> Frame | FrameList:
        if isinstance(i, slice):
            return FrameList(self.ds, self.rows[i])
        return self.ds[self.rows[i]]

    def __iter__(self) -> Iterator[Frame]:
        for r in self.rows:
            yield self.ds[r]

    def places(self) -> np.ndarray:
        return np.array([self.ds.records[r].meta.place for r in self.rows], np.int64)

    def ids(self) -> list[tuple[str, str, int]]:
        """(sequence, camera, frame index) of each frame: what the cache key is made of."""
        return [(m.sequence, m.camera, m.index) for m in (self.ds.records[r].meta for r in self.rows)]


def cut_positions(positions: Iterable[int], seed: int) -> tuple[set[int], set[int], set[int]]:
    """The route positions of the train, validation and test parts: the distinct ``positions`` permuted
    with ``seed`` and cut by ``SplitConfig.ratios``, as ``vpr.models.data.split`` cuts them (in its
    ``mixed`` setting every traversal is cut the same)."""
    from vpr.models.data import SplitConfig

    ratios = SplitConfig(seed=seed).ratios
    perm = np.random.default_rng(seed).permutation(np.unique(np.fromiter(positions, np.int64)))
    n_train, n_val = round(ratios[0] * len(perm)), round(ratios[1] * len(perm))
    parts = perm[:n_train], perm[n_train : n_train + n_val], perm[n_train + n_val :]
    train, val, test = ({int(p) for p in part} for part in parts)
    return train, val, test


def position_parts(ds: Dataset, seed: int) -> tuple[set[int], set[int], set[int]]:
    """``cut_positions`` of the positions of the dataset's frames that have a place id."""
    positions = [r.meta.index for r in ds.records if r.meta.place >= 0]
    if not positions:
        raise ValueError(f"no frame of {ds.root} has a place id")
    return cut_positions(positions, seed)


@dataclass(frozen=True)
class Split:
    """Rows of the database traversal for training, validation and the database, and which query
    positions are used (None: all)."""

    kind: str
    train: list[int]
    val: list[int]
    database: list[int]
    query_positions: frozenset[int] | None = field(default=None)

    def queries(self, qds: Dataset) -> list[int]:
        return [
            i
            for i, r in enumerate(qds.records)
            if r.meta.place >= 0 and (self.query_positions is None or r.meta.index in self.query_positions)
        ]


def make_split(ds: Dataset, db_ds: Dataset, kind: str, seed: int) -> Split:
    """The frames of each role (``bench/vpr_compare.py``'s docstring). ``ds`` is the whole dataset (for
    the position cut), ``db_ds`` the database traversal."""
    rows = [i for i, r in enumerate(db_ds.records) if r.meta.place >= 0]
    if not rows:
        raise ValueError(f"no frame of the database traversal in {ds.root} has a place id")
    index = {i: db_ds.records[i].meta.index for i in rows}
    if kind == "positions":
        train, val, test = position_parts(ds, seed)
        return Split(
            kind,
            [i for i in rows if index[i] in train],
            [i for i in rows if index[i] in val],
            [i for i in rows if index[i] in val | test],
            frozenset(test),
        )
    if kind == "alternate":
        return Split(kind, rows[0::2], [], rows[1::2])
    if kind == "all":
        return Split(kind, rows, [], rows)
    raise ValueError(f"unknown split {kind!r}; valid: {', '.join(SPLITS)}")


def first_places(ds: Dataset, rows: list[int], places: set[int] | None) -> list[int]:
    """The rows whose place is in ``places`` (all when it is None)."""
    if places is None:
        return rows
    return [r for r in rows if ds.records[r].meta.place in places]
