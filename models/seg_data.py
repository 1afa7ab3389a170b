"""The segmenter's training data: every labelled frame in memory once (``load_frames`` -> ``FrameArrays``:
rgb and labels uint8, depth uint16 millimetres), the validation split (``validation_split``: whole
sequences, one traversal seen by one camera, held out), the frames scored during training (``spread``) and
the cross-entropy's class weights (``class_weights``: inverse-square-root frequency). Numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from vpr.models.seg_input import METRES_PER_MM
from vpr.runtime.classes import NUM_CLASSES
from vpr.runtime.readers import Dataset
from vpr.runtime.readers.base import depth_to_metres


@dataclass(frozen=True, eq=False)
class FrameArrays:
    """Frames held in memory: ``rgb [N, H, W, 3]`` uint8, ``depth_mm [N, H, W]`` uint16 millimetres (0
    where invalid, at most 65535), ``labels [N, H, W]`` uint8, and each frame's sequence, camera,
    condition and index."""

    rgb: np.ndarray
    depth_mm: np.ndarray
    labels: np.ndarray
    sequence: tuple[str, ...]
    camera: tuple[str, ...]
    condition: tuple[str, ...]
    index: tuple[int, ...]

    def __len__(self) -> int:
        return len(self.rgb)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return (self.rgb.shape[2], self.rgb.shape[1])

    def depth(self, i: int) -> np.ndarray:
        """Frame ``i``'s depth as float32 metres, NaN where invalid."""
        return depth_to_metres(self.depth_mm[i], METRES_PER_MM)


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """float32 metres (NaN invalid) -> uint16 millimetres (0 invalid, clipped to 65.535 m)."""
    mm = np.nan_to_num(depth, nan=0.0, posinf=65.535, neginf=0.0) * 1000.0
    return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)


def require_labels(dataset: Dataset) -> None:
    """Raise ``ValueError`` if any frame of ``dataset`` lacks a label image (nothing to learn from)."""
    missing = [r for r in dataset.records if r.labels is None]
    if missing:
        raise ValueError(
            f"{dataset.root}: {len(missing)} of {len(dataset)} frames have no label image (e.g. "
            f"{missing[0].rgb}); a segmenter trains on labelled frames only: use a dataset with label "
            "images (vpr-sim writes them unless told not to), or select its labelled sequences"
        )


def load_frames(dataset: Dataset, progress: bool = True) -> FrameArrays:
    """Read every frame of ``dataset`` once into ``FrameArrays``.

    Raises ``ValueError`` for an empty dataset, a frame without labels, or frames of different sizes.
    """
    if len(dataset) == 0:
        raise ValueError(f"{dataset.root}: no frames to load")
    require_labels(dataset)
    n = len(dataset)
    rgb = depth = labels = None
    for i, frame in enumerate(tqdm(dataset, total=n, desc="loading frames", unit="frame", disable=not progress)):
        if frame.labels is None:
            raise ValueError(f"{frame.meta.source or dataset.root}: frame {i} has no label image")
        if rgb is None:
            h, w = frame.rgb.shape[:2]
            rgb = np.empty((n, h, w, 3), np.uint8)
            depth = np.empty((n, h, w), np.uint16)
            labels = np.empty((n, h, w), np.uint8)
        if frame.rgb.shape != rgb.shape[1:]:
            raise ValueError(
                f"{frame.meta.source or dataset.root}: frame {i} is {frame.size[0]}x{frame.size[1]} but the first "
                f"is {rgb.shape[2]}x{rgb.shape[1]}; a segmenter trains on frames of one size"
            )
        assert depth is not None and labels is not None
        rgb[i], depth[i], labels[i] = frame.rgb, depth_to_mm(frame.depth), frame.labels
    assert rgb is not None and depth is not None and labels is not None
    recs = dataset.records
    return FrameArrays(
        rgb=rgb,
        depth_mm=depth,
        labels=labels,
        sequence=tuple(r.meta.sequence for r in recs),
        camera=tuple(r.meta.camera for r in recs),
        condition=tuple(r.meta.condition for r in recs),
        index=tuple(r.meta.index for r in recs),
    )


# ======================================================================== split
def unit_name(sequence: str, camera: str) -> str:
    """The name of one sequence seen by one camera: ``"<sequence>/<camera>"``."""
    return f"{sequence}/{camera}"


@dataclass(frozen=True)
class Split:
    train: np.ndarray  # frame indices
    val: np.ndarray
    rule: str  # how the validation frames were chosen
    val_units: tuple[str, ...]


def validation_split(
    sequences: Sequence[str],
    cameras: Sequence[str],
    conditions: Sequence[str],
    val_sequences: Collection[str] = (),
    val_fraction: float = 0.2,
    seed: int = 0,
) -> Split:
    """Which frames validate, given each frame's sequence, camera and condition (in dataset order).

    A unit is one sequence seen by one camera (``unit_name``: ``"<sequence>/<camera>"``); validation
    takes whole units, never frames of a unit that also trains:

    - ``val_sequences`` given: those units (a bare sequence name means all of its cameras); an unknown
      name raises ``ValueError`` listing the units.
    - otherwise, for every condition with at least two units, one of them, taking the cameras in turn
      (the k-th condition in sorted order gives up the (k mod n)-th of its n units sorted by sequence
      and camera): validation covers every such condition and training keeps every condition;
    - when no condition has two units but the dataset has several, ``round(val_fraction * units)`` (at
      least 1) units chosen by ``seed``;
    - a dataset of a single unit: its last ``ceil(val_fraction * frames)`` frames in dataset order (a
      stretch of the route at its end: interleaved frames would be near-copies of training frames).

    Raises ``ValueError`` when nothing would be left to train on.
    """
    n = len(sequences)
    assert len(cameras) == n and len(conditions) == n
    units = [unit_name(s, c) for s, c in zip(sequences, cameras, strict=True)]
    distinct = sorted(set(units))
    unit_condition = {u: k for u, k in zip(units, conditions, strict=True)}
    if val_sequences:
        seqs = set(sequences)
        chosen: set[str] = set()
        for name in val_sequences:
            if name in distinct:
                chosen.add(name)
            elif name in seqs:
                chosen |= {u for u in distinct if u.rsplit("/", 1)[0] == name}
            else:
                raise ValueError(
                    f"unknown validation sequence {name!r}; the units (sequence/camera) are: {', '.join(distinct)} "
                    "(a bare sequence name takes all of its cameras)"
                )
        rule = "given sequences"
    elif len(distinct) == 1:
        k = math.ceil(val_fraction * n)
        if k >= n:
            raise ValueError(f"a single sequence of {n} frames cannot give {k} validation frames and still train")
        val = np.arange(n - k, n)
        return Split(np.arange(n - k), val, f"last {k} frames of the only sequence", (distinct[0],))
    else:
        by_condition: dict[str, list[str]] = {}
        for u in distinct:
            by_condition.setdefault(unit_condition[u], []).append(u)
        rich = [c for c in sorted(by_condition) if len(by_condition[c]) >= 2]
        if rich:
            chosen = {by_condition[c][k % len(by_condition[c])] for k, c in enumerate(rich)}
            rule = "one sequence/camera unit per condition"
        else:
            m = min(len(distinct) - 1, max(1, round(val_fraction * len(distinct))))
            rng = np.random.default_rng(seed)
            chosen = {distinct[i] for i in rng.permutation(len(distinct))[:m]}
            rule = f"{m} of {len(distinct)} sequence/camera units (seed {seed})"
    is_val = np.array([u in chosen for u in units], dtype=bool)
    if is_val.all():
        raise ValueError(f"the validation units {', '.join(sorted(chosen))} hold every frame: nothing left to train")
    return Split(np.flatnonzero(~is_val), np.flatnonzero(is_val), rule, tuple(sorted(chosen)))


def class_weights(
    labels: np.ndarray,
    num_classes: int = NUM_CLASSES,
    ignore: Collection[int] = (),
    clip: tuple[float, float] = (0.2, 5.0),
    idx: Sequence[int] | None = None,
) -> np.ndarray:
    """Inverse-square-root frequency weights: ``w_c = sqrt(median_f / f_c)`` clipped to ``clip``, where
    ``f_c`` is class ``c``'s share of the labelled pixels of the frames ``labels[idx]`` (``[N, H, W]``; all
    of them without ``idx``) and ``median_f`` the median share of the classes present. Absent and
    ignored classes get 1 (they never weigh a pixel)."""
    counts = np.zeros(num_classes, np.int64)
    for i in range(len(labels)) if idx is None else idx:  # frame by frame: no copy of the whole set
        counts += np.bincount(labels[i].ravel(), minlength=num_classes)[:num_classes]
    for c in ignore:
        counts[c] = 0
    w = np.ones(num_classes, np.float64)
    present = counts > 0
    if present.any():
        f = counts / counts.sum()
        w[present] = np.clip(np.sqrt(np.median(f[present]) / f[present]), *clip)
    return w.astype(np.float32)


def spread(idx: np.ndarray, conditions: Sequence[str], limit: int, per_condition: int | None = None) -> np.ndarray:
    """At most ``limit`` of the frames ``idx`` (and at most ``per_condition`` of each condition), evenly
    spaced within each condition, every condition represented while ``limit`` allows."""
    groups: dict[str, list[int]] = {}
    for i in idx:
        groups.setdefault(conditions[i], []).append(int(i))
    quota = max(1, limit // max(len(groups), 1))
    if per_condition is not None:
        quota = min(quota, per_condition)
    out: list[int] = []
    for cond in sorted(groups):
        g = groups[cond]
        k = min(quota, len(g))
        out += [g[j] for j in np.linspace(0, len(g) - 1, k).round().astype(int)]
    return np.array(sorted(set(out))[:limit], dtype=np.int64)
