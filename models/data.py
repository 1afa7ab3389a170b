"""Graph datasets as padded tensors, feature selection, and the paper's splits (section 4.3).

Splits are over **route positions** (the frame index, which every sequence and camera of our world
shares): positions are shuffled with the seed and cut 6:2:2, and the same cut applies to every
sequence and camera, so a test frame's exact place was never seen in training, from any view or under
any condition (the paper's "same random seed ... no geographical overlap"). Place classes stay shared:
each 10 m place holds several positions. Settings:

- ``mixed``: every sequence and camera in all three parts (the paper's section 5, AirSim).
- ``cross-view``: train and validate on ``train_cameras``, test on ``test_cameras``.
- ``cross-condition``: train and validate on ``train_conditions``, test on ``test_conditions``.
- ``open-set``: places never seen in training. Place ids are shuffled with the seed and 20% are held
  out; training and validation use the others (split by position as above); the test part is every
  graph of the held-out places, to be searched against the frames of the first sequence (the
  reference drive) of those same places (``open_set_database``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpr.runtime.graph import GraphConfig, feature_names, pad_batch
from vpr.runtime.graph_dataset import GraphDataset

SETTINGS = ("mixed", "cross-view", "cross-condition", "open-set")


@dataclass
class PaddedSet:
    """Padded model inputs (``docs/graph-contract.md``) and labels of a set of graphs."""

    features: np.ndarray  # [G, kmax, F] float32
    mask: np.ndarray  # [G, kmax] float32
    adjacency: np.ndarray  # [G, kmax, kmax] uint8 (0/1), float32 per batch
    target: np.ndarray  # [G] int64 class index (see ``Classes``)
    place: np.ndarray  # [G] int64 place id
    index: np.ndarray  # [G] indices into the graph file

    def __len__(self) -> int:
        return len(self.target)


def feature_columns(file_config: GraphConfig, features: str) -> tuple[list[int], list[str]]:
    """Which columns of a graph file's features make the ``features`` variant (full files hold all)."""
    have = feature_names(file_config)
    want = feature_names(GraphConfig(features=features, no_depth=file_config.no_depth))
    missing = [n for n in want if n not in have]
    if missing:
        raise ValueError(
            f"the graph file has {file_config.features!r} features, which lack {', '.join(missing)} "
            f"needed for {features!r}; build the graphs with --features "
            f"{'full' if set(want) <= set(feature_names(GraphConfig(no_depth=file_config.no_depth))) else features}"
        )
    return [have.index(n) for n in want], want


def pad(
    gd: GraphDataset,
    indices: np.ndarray,
    kmax: int,
    columns: list[int],
    place_to_class: dict[int, int],
    shuffle: np.random.Generator | None = None,
) -> PaddedSet:
    """Padded inputs of the graphs ``indices``, by the runtime's own padding (``pad_batch``: the tensors
    the exported model gets for the same graphs); ``shuffle`` lists each graph's real nodes in a random
    order instead of the documented one (to measure order sensitivity)."""
    inputs = pad_batch([gd[int(i)] for i in indices], kmax, columns, adjacency_dtype=np.uint8)
    if shuffle is not None:
        shuffle_nodes(inputs, shuffle)
    places = gd.place[indices].astype(np.int64)
    target = np.array([place_to_class.get(int(p), -1) for p in places], dtype=np.int64)
    return PaddedSet(inputs["features"], inputs["mask"], inputs["adjacency"], target, places, np.asarray(indices))


def shuffle_nodes(inputs: dict[str, np.ndarray], rng: np.random.Generator) -> None:
    """List the real nodes of every padded graph of ``inputs`` in a random order, in place (the graphs
    stay the same; only the documented node order is lost)."""
    feats, adj = inputs["features"], inputs["adjacency"]
    for row, n in enumerate(inputs["mask"].sum(axis=1).astype(int)):
        perm = rng.permutation(n)  # node perm[k] goes to row k
        feats[row, :n] = feats[row, perm]
        adj[row, :n, :n] = adj[row][np.ix_(perm, perm)]


@dataclass(frozen=True)
class SplitConfig:
    setting: str = "mixed"
    seed: int = 0
    train_cameras: tuple[str, ...] = ("forward",)
    test_cameras: tuple[str, ...] = ("left",)
    train_conditions: tuple[str, ...] = ("dawn",)
    test_conditions: tuple[str, ...] = ("night", "day", "fog")
    ratios: tuple[float, float, float] = (0.6, 0.2, 0.2)

    def __post_init__(self) -> None:
        if self.setting not in SETTINGS:
            raise ValueError(f"unknown setting {self.setting!r}; valid: {', '.join(SETTINGS)}")

    @classmethod
    def from_json(cls, obj: dict) -> SplitConfig:
        """The config as stored in a checkpoint (JSON lists back to tuples)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in obj.items()})


def split(gd: GraphDataset, cfg: SplitConfig) -> dict[str, np.ndarray]:
    """Graph indices of ``train``, ``val`` and ``test`` (see the module docstring)."""
    if (gd.place < 0).any():
        raise ValueError(f"{gd.path}: some graphs have no place id (-1); place labels are needed to train")
    positions = np.unique(gd.frame_index)
    rng = np.random.default_rng(cfg.seed)
    perm = rng.permutation(positions)
    n_train = round(cfg.ratios[0] * len(perm))
    n_val = round(cfg.ratios[1] * len(perm))
    part = {p: 0 for p in perm[:n_train]} | {p: 1 for p in perm[n_train : n_train + n_val]}
    part |= {p: 2 for p in perm[n_train + n_val :]}
    which = np.array([part[int(p)] for p in gd.frame_index])
    cams, conds = gd.camera.astype(str), gd.condition.astype(str)
    if cfg.setting == "open-set":
        places = np.unique(gd.place)
        held = set(rng.permutation(places)[: max(1, round(0.2 * len(places)))].tolist())
        unseen = np.isin(gd.place, list(held))
        out = {
            "train": np.flatnonzero(~unseen & (which == 0)),
            "val": np.flatnonzero(~unseen & (which == 1)),
            "test": np.flatnonzero(unseen),
        }
        for name, idx in out.items():
            if len(idx) == 0:
                raise ValueError(f"the {name} split of {gd.path} is empty for setting 'open-set'")
        return out
    if cfg.setting == "mixed":
        fit = test = np.ones(len(gd), bool)
    elif cfg.setting == "cross-view":
        _check(cams, cfg.train_cameras + cfg.test_cameras, "camera")
        fit, test = np.isin(cams, cfg.train_cameras), np.isin(cams, cfg.test_cameras)
    else:
        _check(conds, cfg.train_conditions + cfg.test_conditions, "condition")
        fit, test = np.isin(conds, cfg.train_conditions), np.isin(conds, cfg.test_conditions)
    out = {
        "train": np.flatnonzero(fit & (which == 0)),
        "val": np.flatnonzero(fit & (which == 1)),
        "test": np.flatnonzero(test & (which == 2)),
    }
    for name, idx in out.items():
        if len(idx) == 0:
            raise ValueError(f"the {name} split of {gd.path} is empty for setting {cfg.setting!r}")
    return out


@dataclass(frozen=True)
class GraphSplit:
    """A graph dataset cut into parts (``split``), with the model's feature columns, ``kmax`` and classes:
    how training, evaluation and export make their padded sets."""

    gd: GraphDataset
    setting: str
    parts: dict[str, np.ndarray]  # graph indices of "train", "val", "test"
    columns: list[int]  # the model's feature columns among the file's (``feature_columns``)
    names: list[str]  # their names
    kmax: int
    class_to_place: list[int]  # class index -> place id

    @classmethod
    def of(
        cls, gd: GraphDataset, cfg: SplitConfig, features: str, kmax: int, class_to_place: list[int] | None = None
    ) -> GraphSplit:
        """``gd`` split by ``cfg`` for a model of ``features`` and ``kmax``; ``class_to_place`` defaults to
        the training part's places, sorted (a new model's classes)."""
        parts = split(gd, cfg)
        columns, names = feature_columns(gd.config, features)
        if class_to_place is None:
            class_to_place = sorted({int(p) for p in gd.place[parts["train"]]})
        return cls(gd, cfg.setting, parts, columns, names, kmax, list(class_to_place))

    @classmethod
    def of_checkpoint(cls, gd: GraphDataset, ckpt: dict, cfg: SplitConfig | None = None) -> GraphSplit:
        """``gd`` split as the checkpoint ``ckpt`` was trained (or by ``cfg``), for its model."""
        cfg = cfg or SplitConfig.from_json(ckpt["split_config"])
        return cls.of(gd, cfg, ckpt["train_config"]["features"], ckpt["kmax"], ckpt["class_to_place"])

    def pad(self, indices: np.ndarray, shuffle: np.random.Generator | None = None) -> PaddedSet:
        """The padded set of the graphs ``indices`` (``pad``)."""
        place_to_class = {p: c for c, p in enumerate(self.class_to_place)}
        return pad(self.gd, indices, self.kmax, self.columns, place_to_class, shuffle)

    def padded_parts(self) -> dict[str, PaddedSet]:
        return {k: self.pad(v) for k, v in self.parts.items()}

    def retrieval_parts(self) -> tuple[np.ndarray, np.ndarray]:
        """Database and query graphs: the training part against the test part, or, in the open-set
        setting, the held-out places' reference drive against their other drives."""
        if self.setting == "open-set":
            return open_set_database(self.gd, self.parts["test"])
        return self.parts["train"], self.parts["test"]


def _check(values: np.ndarray, wanted: tuple[str, ...], what: str) -> None:
    have = sorted(set(values.tolist()))
    bad = [w for w in wanted if w not in have]
    if bad:
        raise ValueError(f"no graphs with {what} {', '.join(bad)}; the file has: {', '.join(have)}")


def open_set_database(gd: GraphDataset, test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Of the open-set test graphs, the reference drive's (first sequence by name) as the database
    and the other sequences' as queries."""
    seqs = gd.sequence[test].astype(str)
    ref = sorted(set(seqs.tolist()))[0]
    db, queries = test[seqs == ref], test[seqs != ref]
    if len(queries) == 0:
        raise ValueError("open-set retrieval needs at least two sequences (a reference drive and another)")
    return db, queries
