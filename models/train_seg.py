"""``vpr-train-seg``: train the semantic segmenter (``vpr.models.segnet``) on labelled RGB-D frames, so
that the runtime can label frames that come as RGB-D only.

    vpr-train-seg /tmp/segworld --out runs/seg --preset small --input rgb --epochs 18 --crop 256x192

``train_segmenter(dataset, out, config)`` writes ``OUT/checkpoint.pt`` (the best validation mIoU; a plain
dict that ``torch.load(..., weights_only=True)`` reads), ``OUT/metrics.json`` and ``OUT/predictions.png``
and returns the checkpoint's path. Its steps are functions of their own:

- ``load_frames``: every frame into memory once (rgb and labels uint8, depth uint16 millimetres);
- ``validation_split``: whole sequences (one traversal seen by one camera) held out;
- ``input_statistics`` and ``network_input``: the input transform, stored in the checkpoint; the runtime
  re-implements ``network_input`` from the checkpoint's (and the ONNX file's) ``input`` metadata;
- ``class_weights``: inverse-square-root frequency weights of the cross-entropy;
- ``augment``: crop, scale, flip and appearance change (colour jitter, strong darkening, fog from
  depth, noise, blur), so that the segmenter holds up at night and in fog;
- ``confusion``, ``iou_from_confusion``, ``summarise_confusions`` and ``evaluate_segmenter``: the
  metrics, numpy only; ``evaluate_segmenter`` scores any ``(rgb, depth) -> labels`` function, for
  instance the exported ONNX model through the runtime.

``void`` (class 0) is left out of the loss and of the metrics by default (``SegTrainConfig.ignore_void``):
it marks unlabelled pixels (SYNTHIA's void and reserved ids, AirSim's misc); our simulator labels every
pixel and never writes it.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import pickle
import sys
import time
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from vpr.models.segnet import SEG_PRESETS, STRIDE, SegConfig, SegNet, count_macs, count_parameters, seg_preset
from vpr.runtime import code_version
from vpr.runtime.classes import CLASS_IDS, CLASS_NAMES, NUM_CLASSES, colorize
from vpr.runtime.frame import Frame
from vpr.runtime.readers import Dataset, open_frames
from vpr.runtime.readers.cli import add_filter_arguments, comma_values, filter_values

PROG = "vpr-train-seg"
CHECKPOINT_KIND = "segmenter"
CHECKPOINT_FORMAT_VERSION = 1
#: Input modes: the channels the network sees.
INPUTS: dict[str, tuple[str, ...]] = {"rgb": ("r", "g", "b"), "rgbd": ("r", "g", "b", "depth")}
#: Depth is clipped to this many metres and divided by it before its mean and std (``network_input``).
MAX_DEPTH = 50.0
RGB_SCALE = 1.0 / 255.0
#: Target value of pixels left out of the loss.
IGNORE_INDEX = 255
CLASS_WEIGHTINGS = ("inverse-sqrt", "none")
#: Distance, metres, given to sky pixels (and so to no-reading pixels labelled sky) by the fog.
SKY_DISTANCE = 1.0e4


# ======================================================================== configuration
@dataclass(frozen=True)
class AugmentConfig:
    """Random training transforms (``augment``). Probabilities are per sample; ``(lo, hi)`` pairs are
    uniform ranges.

    Geometric (image, depth and labels alike): scale by ``scale``, crop, mirror with probability ``flip``.
    Appearance, in this order: fog with probability ``fog`` (transmission ``exp(-beta * depth)``,
    ``beta`` in ``fog_beta`` per metre, grey airlight in ``fog_airlight``); brightness, contrast and
    saturation factors in ``1 +- brightness`` (etc.), per-channel gains in ``1 +- white_balance``, a hue
    rotation of up to ``hue`` of the colour circle; strong darkening with probability ``dark``
    (``gain * x ** gamma``, ``gain`` in ``dark_gain``, ``gamma`` in ``dark_gamma``), else a mild gamma
    ``exp(U(-gamma, gamma))``; Gaussian blur with probability ``blur`` (sigma in ``blur_sigma`` pixels);
    Gaussian noise with probability ``noise`` (sigma in ``noise_sigma``, on the 0..1 scale).
    """

    scale: tuple[float, float] = (0.75, 1.5)
    flip: float = 0.5
    fog: float = 0.3
    fog_beta: tuple[float, float] = (0.015, 0.12)
    fog_airlight: tuple[float, float] = (0.45, 0.95)
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.4
    white_balance: float = 0.08
    hue: float = 0.03
    dark: float = 0.3
    dark_gain: tuple[float, float] = (0.15, 0.6)
    dark_gamma: tuple[float, float] = (1.2, 2.2)
    gamma: float = 0.25
    blur: float = 0.25
    blur_sigma: tuple[float, float] = (0.4, 1.4)
    noise: float = 0.5
    noise_sigma: tuple[float, float] = (0.005, 0.04)

    def __post_init__(self) -> None:
        for name in ("flip", "fog", "dark", "blur", "noise"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"augmentation probability {name} must be in [0, 1], got {p}")
        for name in ("brightness", "contrast", "saturation", "white_balance"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"augmentation strength {name} must be in [0, 1), got {v}")
        if not 0.0 <= self.hue <= 0.5 or self.gamma < 0:
            raise ValueError(f"hue must be in [0, 0.5] and gamma >= 0, got {self.hue} and {self.gamma}")
        for name in ("scale", "fog_beta", "fog_airlight", "dark_gain", "dark_gamma", "blur_sigma", "noise_sigma"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ValueError(f"augmentation range {name} must be 0 <= lo <= hi, got {(lo, hi)}")
        if self.scale[0] <= 0 or (self.blur > 0 and self.blur_sigma[0] <= 0):
            raise ValueError(f"scale and blur_sigma must be positive, got {self.scale} and {self.blur_sigma}")


#: Every transform off: ``augment`` only crops (at scale 1) and never mirrors.
NO_AUGMENT = AugmentConfig(
    scale=(1.0, 1.0),
    flip=0.0,
    fog=0.0,
    brightness=0.0,
    contrast=0.0,
    saturation=0.0,
    white_balance=0.0,
    hue=0.0,
    dark=0.0,
    gamma=0.0,
    blur=0.0,
    noise=0.0,
)


@dataclass(frozen=True)
class SegTrainConfig:
    """How ``train_segmenter`` trains.

    ``preset`` names the architecture (``SEG_PRESETS``); ``input`` the channels (``INPUTS``). Every epoch
    shows each training frame once, as a random ``crop_width x crop_height`` crop (multiples of 16, at
    most the frame size). AdamW with linear warm-up over the first ``warmup`` fraction of the steps,
    then a cosine decay to 0. Validation (``validation_split``): ``val_sequences`` or the automatic
    choice; during training every ``eval_every`` epochs on at most ``val_frames`` validation frames
    (spread evenly over each condition), at the end on all of them with the best weights. ``patience``
    > 0 stops after that many evaluations without a better mIoU. ``threads`` is torch's thread count.
    """

    preset: str = "small"
    input: str = "rgb"
    epochs: int = 18
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: float = 0.03
    crop_width: int = 256
    crop_height: int = 192
    seed: int = 0
    val_sequences: tuple[str, ...] = ()
    val_fraction: float = 0.2
    val_frames: int = 200
    eval_every: int = 1
    patience: int = 0
    threads: int = 2
    ignore_void: bool = True
    class_weighting: str = "inverse-sqrt"
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    # Fine-tuning: start from this vpr-train-seg checkpoint's weights and keep its input normalisation;
    # its architecture and input must be this config's.
    init: str | None = None

    def __post_init__(self) -> None:
        if self.preset not in SEG_PRESETS:
            raise ValueError(f"unknown segmenter preset {self.preset!r}; valid: {', '.join(SEG_PRESETS)}")
        if self.input not in INPUTS:
            raise ValueError(f"unknown input {self.input!r}; valid: {', '.join(INPUTS)}")
        if self.class_weighting not in CLASS_WEIGHTINGS:
            raise ValueError(f"unknown class weighting {self.class_weighting!r}; valid: {', '.join(CLASS_WEIGHTINGS)}")
        for name in ("epochs", "batch_size", "val_frames", "eval_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be at least 2 (BatchNorm), got {self.batch_size}")
        if self.patience < 0:
            raise ValueError(f"patience must be >= 0 (0: no early stop), got {self.patience}")
        if not (self.lr > 0 and self.weight_decay >= 0 and 0 <= self.warmup < 1):
            raise ValueError("lr must be positive, weight_decay >= 0 and warmup in [0, 1)")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("crop_width", "crop_height"):
            v = getattr(self, name)
            if v < STRIDE or v % STRIDE:
                raise ValueError(f"{name} must be a positive multiple of {STRIDE}, got {v}")

    @property
    def channels(self) -> tuple[str, ...]:
        return INPUTS[self.input]

    def model_config(self) -> SegConfig:
        return seg_preset(self.preset, in_channels=len(self.channels), num_classes=NUM_CLASSES)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (tuples as lists), as stored in the checkpoint."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SegTrainConfig:
        """The inverse of ``to_dict``; unknown keys raise ``ValueError`` naming the known ones."""
        known = {f.name for f in fields(cls)} | {f.name for f in fields(AugmentConfig)}
        unknown = sorted((set(d) | set(d.get("augment", {}))) - known)
        if unknown:
            raise ValueError(f"unknown training config fields {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        d = dict(d)
        aug = d.pop("augment", {})
        d["val_sequences"] = tuple(d.get("val_sequences", ()))
        return cls(**d, augment=AugmentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in aug.items()}))


# ======================================================================== input transform
def network_input(rgb: np.ndarray, depth: np.ndarray | None, norm: Mapping[str, Any]) -> np.ndarray:
    """One frame as the network's input: float32 ``[C, H, W]``.

    ``norm`` is the checkpoint's ``input`` record (``channels``, ``mean``, ``std``, ``scale``,
    ``max_depth``). In float32, for the colour channels ``c = 0, 1, 2`` (r, g, b of an RGB uint8 image)::

        x[c] = (rgb[:, :, c] * scale - mean[c]) / std[c]            # scale = 1/255

    and, when ``channels`` has a fourth entry ``"depth"`` (``depth`` in metres, NaN where invalid)::

        d    = clip(nan_to_0(depth), 0, max_depth) / max_depth      # max_depth = 50 m; +inf -> 1
        x[3] = (d - mean[3]) / std[3]

    ``depth`` is required for such an input and ignored otherwise. Raises ``ValueError`` for an image
    that is not HxWx3 uint8 or a depth of another size.
    """
    if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3):
        got = f"shape {getattr(rgb, 'shape', None)} and dtype {getattr(rgb, 'dtype', type(rgb).__name__)}"
        raise ValueError(f"rgb must be an HxWx3 uint8 array, got {got}")
    channels = list(norm["channels"])
    if channels not in [list(v) for v in INPUTS.values()]:
        valid = " or ".join(str(list(v)) for v in INPUTS.values())
        raise ValueError(f"input channels must be {valid}, got {channels}")
    mean = np.asarray(norm["mean"], np.float32)
    std = np.asarray(norm["std"], np.float32)
    if len(mean) != len(channels) or len(std) != len(channels):
        raise ValueError(f"norm has {len(channels)} channels but {len(mean)} means and {len(std)} stds")
    scale = np.float32(norm["scale"])
    x = np.empty((len(channels), *rgb.shape[:2]), np.float32)
    for c in range(3):
        x[c] = (rgb[:, :, c].astype(np.float32) * scale - mean[c]) / std[c]
    if len(channels) == 4:
        if depth is None:
            raise ValueError("this input has a depth channel: pass the frame's depth (metres, NaN invalid)")
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"depth {depth.shape} and rgb {rgb.shape[:2]} differ in size")
        max_depth = np.float32(norm["max_depth"])
        d = np.clip(np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=max_depth), 0.0, max_depth)
        x[3] = (d / max_depth - mean[3]) / std[3]
    return x


def input_statistics(
    rgb: np.ndarray,
    depth_mm: np.ndarray | None,
    idx: Sequence[int] | None = None,
    max_depth: float = MAX_DEPTH,
) -> tuple[list[float], list[float]]:
    """Per-channel mean and std of ``rgb * scale`` over the frames ``rgb[idx]`` (``[N, H, W, 3]``; all of
    them without ``idx``) and, with ``depth_mm`` (``[N, H, W]`` uint16 millimetres, 0 = invalid), of the
    depth channel as ``network_input`` forms it. A std below 1e-3 (a constant channel) is raised to 1e-3."""
    frames = range(len(rgb)) if idx is None else idx
    n = len(frames)
    assert n > 0
    sums = np.zeros(4, np.float64)
    squares = np.zeros(4, np.float64)
    for i in frames:
        x = rgb[i].reshape(-1, 3).astype(np.float32) * np.float32(RGB_SCALE)
        sums[:3] += x.sum(0, dtype=np.float64)
        squares[:3] += np.einsum("ij,ij->j", x, x, dtype=np.float64)
        if depth_mm is not None:
            d = np.minimum(depth_mm[i].astype(np.float32) * np.float32(0.001), np.float32(max_depth)) / max_depth
            sums[3] += d.sum(dtype=np.float64)
            squares[3] += np.dot(d.ravel(), d.ravel())
    count = n * rgb.shape[1] * rgb.shape[2]
    mean = sums / count
    std = np.sqrt(np.maximum(squares / count - mean**2, 0.0))
    std = np.maximum(std, 1e-3)  # a constant channel (an empty depth) must not divide by zero
    k = 4 if depth_mm is not None else 3
    return [float(v) for v in mean[:k]], [float(v) for v in std[:k]]


# ======================================================================== frames in memory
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
        return depth_from_mm(self.depth_mm[i])


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """float32 metres (NaN invalid) -> uint16 millimetres (0 invalid, clipped to 65.535 m)."""
    mm = np.nan_to_num(depth, nan=0.0, posinf=65.535, neginf=0.0) * 1000.0
    return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)


def depth_from_mm(mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres (0 invalid) -> float32 metres with NaN where invalid."""
    d = mm.astype(np.float32) * np.float32(0.001)
    d[mm == 0] = np.nan
    return d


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


# ======================================================================== augmentation
def _uniform(rng: np.random.Generator, pair: tuple[float, float]) -> float:
    return float(rng.uniform(pair[0], pair[1]))


def crop_transform(
    src_size: tuple[int, int], out_size: tuple[int, int], scale: float, x0: float, y0: float, flip: bool
) -> np.ndarray:
    """The 2x3 affine map from output pixels to source pixels (``cv2.WARP_INVERSE_MAP``) of: scale the
    ``src_size`` (width, height) image by ``scale``, cut the ``out_size`` window at ``(x0, y0)`` of the
    scaled image, mirror it when ``flip``. Pixel centres map to pixel centres."""
    w_out = out_size[0]
    a = 1.0 / scale
    if flip:  # output column u shows window column w_out - 1 - u
        return np.array([[-a, 0.0, (w_out - 1 + x0 + 0.5) * a - 0.5], [0.0, a, (y0 + 0.5) * a - 0.5]])
    return np.array([[a, 0.0, (x0 + 0.5) * a - 0.5], [0.0, a, (y0 + 0.5) * a - 0.5]])


def geometric(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    labels: np.ndarray,
    out_size: tuple[int, int],
    rng: np.random.Generator,
    cfg: AugmentConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random scale, crop to ``out_size`` (width, height) and mirror, the same map for all three images:
    bilinear for ``rgb``, nearest for ``depth_mm`` and ``labels`` (no blended depths or class ids). The
    scale is raised where needed so that the window lies inside the image."""
    h, w = rgb.shape[:2]
    cw, ch = out_size
    if cw > w or ch > h:
        raise ValueError(f"crop {cw}x{ch} is larger than the frame {w}x{h} (width x height)")
    s = max(_uniform(rng, cfg.scale), cw / w, ch / h)
    x0 = float(rng.uniform(0.0, max(w * s - cw, 0.0)))
    y0 = float(rng.uniform(0.0, max(h * s - ch, 0.0)))
    m = crop_transform((w, h), out_size, s, x0, y0, bool(rng.random() < cfg.flip))
    flags = cv2.WARP_INVERSE_MAP
    border = cv2.BORDER_REPLICATE
    out_rgb = cv2.warpAffine(rgb, m, out_size, flags=flags | cv2.INTER_LINEAR, borderMode=border)
    out_depth = cv2.warpAffine(depth_mm, m, out_size, flags=flags | cv2.INTER_NEAREST, borderMode=border)
    out_labels = cv2.warpAffine(labels, m, out_size, flags=flags | cv2.INTER_NEAREST, borderMode=border)
    return out_rgb, out_depth, out_labels


def fog_distance(depth: np.ndarray, labels: np.ndarray | None = None, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """A finite distance (metres) at every pixel for the fog: valid depth as is; sky pixels (by
    ``labels``) ``SKY_DISTANCE``; other invalid pixels (sensor holes, beyond range) the mean valid depth
    of their 15x15 neighbourhood, or ``max_depth`` where it has none."""
    valid = np.isfinite(depth)
    d = np.where(valid, depth, 0.0).astype(np.float32)
    vf = valid.astype(np.float32)
    num = cv2.blur(d, (15, 15), borderType=cv2.BORDER_REPLICATE)
    den = cv2.blur(vf, (15, 15), borderType=cv2.BORDER_REPLICATE)
    filled = np.where(den > 1e-3, num / np.maximum(den, 1e-3), np.float32(max_depth))
    out = np.where(valid, d, filled).astype(np.float32)
    if labels is not None:
        out[labels == CLASS_IDS["sky"]] = SKY_DISTANCE
    return out


def add_fog(image: np.ndarray, distance: np.ndarray, beta: float, airlight: float, gamma: float = 2.2) -> np.ndarray:
    """Koschmieder's fog on an image of 0..1 values ``[H, W, 3]``: in linear light (``x ** gamma``),
    ``I = J t + A (1 - t)`` with transmission ``t = exp(-beta * distance)`` and a grey airlight
    ``A = airlight ** gamma``, then back to the image's encoding. ``beta == 0`` leaves it unchanged."""
    t = np.exp(-np.float32(beta) * distance.astype(np.float32))[:, :, None]
    lin = np.power(np.clip(image, 0.0, 1.0), np.float32(gamma))
    a = np.float32(airlight) ** np.float32(gamma)
    return np.power(lin * t + a * (1.0 - t), np.float32(1.0 / gamma)).astype(np.float32)


def photometric(
    rgb: np.ndarray,
    depth: np.ndarray,
    labels: np.ndarray,
    rng: np.random.Generator,
    cfg: AugmentConfig,
) -> np.ndarray:
    """The appearance transforms of ``AugmentConfig`` (in its order) on an RGB uint8 image; ``depth``
    (metres, NaN invalid) and ``labels`` place the fog. Returns RGB uint8 of the same size."""
    x = rgb.astype(np.float32) * np.float32(RGB_SCALE)
    if rng.random() < cfg.fog:
        x = add_fog(x, fog_distance(depth, labels), _uniform(rng, cfg.fog_beta), _uniform(rng, cfg.fog_airlight))
    b = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    gains = rng.uniform(1 - cfg.white_balance, 1 + cfg.white_balance, 3)
    x = x * (b * gains).astype(np.float32)
    gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
    c = np.float32(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast))
    x = (x - gray.mean()) * c + gray.mean()
    s = np.float32(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation))
    gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = np.clip(gray[:, :, None] + (x - gray[:, :, None]) * s, 0.0, 1.0)
    if cfg.hue > 0:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)  # float input: H in degrees
        hsv[:, :, 0] = np.mod(hsv[:, :, 0] + np.float32(rng.uniform(-cfg.hue, cfg.hue) * 360.0), 360.0)
        x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if rng.random() < cfg.dark:
        x = np.float32(_uniform(rng, cfg.dark_gain)) * np.power(x, np.float32(_uniform(rng, cfg.dark_gamma)))
    elif cfg.gamma > 0:
        x = np.power(x, np.float32(math.exp(rng.uniform(-cfg.gamma, cfg.gamma))))
    if rng.random() < cfg.blur:
        x = cv2.GaussianBlur(x, (0, 0), _uniform(rng, cfg.blur_sigma))
    if rng.random() < cfg.noise:
        x = x + np.float32(_uniform(rng, cfg.noise_sigma)) * rng.standard_normal(x.shape, dtype=np.float32)
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


def augment(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    labels: np.ndarray,
    out_size: tuple[int, int],
    rng: np.random.Generator,
    cfg: AugmentConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One training sample: ``geometric`` then ``photometric``. Returns ``(rgb uint8, depth float32
    metres with NaN invalid, labels uint8)``, all ``out_size`` (width, height)."""
    rgb, depth_mm, labels = geometric(rgb, depth_mm, labels, out_size, rng, cfg)
    depth = depth_from_mm(depth_mm)
    return photometric(rgb, depth, labels, rng, cfg), depth, labels


# ======================================================================== metrics (numpy only)
def confusion(
    pred: np.ndarray, gt: np.ndarray, num_classes: int = NUM_CLASSES, ignore: Collection[int] = ()
) -> np.ndarray:
    """``[K, K]`` int64 counts, row = ground-truth class, column = predicted class, over the pixels whose
    ground truth is not in ``ignore`` (predictions of an ignored class still count, as errors)."""
    pred = np.asarray(pred).ravel().astype(np.int64)
    gt = np.asarray(gt).ravel().astype(np.int64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction and ground truth differ in size: {pred.size} and {gt.size} pixels")
    keep = np.ones(gt.shape, bool)
    for c in ignore:
        keep &= gt != c
    for name, v in (("ground truth", gt), ("prediction", pred)):
        if v.size and (v.min() < 0 or v.max() >= num_classes):
            raise ValueError(f"{name} holds class ids outside 0..{num_classes - 1}")
    return np.bincount(gt[keep] * num_classes + pred[keep], minlength=num_classes**2).reshape(num_classes, num_classes)


def iou_from_confusion(conf: np.ndarray) -> np.ndarray:
    """Per-class intersection over union ``TP / (TP + FP + FN)``, float64; NaN where the union is 0
    (the class neither present nor predicted)."""
    conf = np.asarray(conf, np.float64)
    tp = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / np.where(union > 0, union, 1.0), np.nan)


def mean_iou(conf: np.ndarray, ignore: Collection[int] = ()) -> float:
    """Mean IoU over the classes not in ``ignore`` whose union is > 0 (NaN if there is none)."""
    iou = iou_from_confusion(conf)
    keep = np.array([c not in ignore for c in range(len(iou))]) & np.isfinite(iou)
    return float(iou[keep].mean()) if keep.any() else float("nan")


def _number(v: float) -> float | None:
    return None if not math.isfinite(v) else float(v)


def summarise_confusions(confusions: Mapping[str, np.ndarray], ignore: Collection[int] = (0,)) -> dict[str, Any]:
    """Metrics from per-condition confusion matrices: over all of them ``miou`` (``mean_iou``),
    ``pixel_accuracy`` (correct / counted pixels) and ``per_class_iou`` (class name -> IoU, ``None`` for
    an ignored class or one with union 0), and ``per_condition`` (condition -> ``miou``,
    ``pixel_accuracy``). JSON-ready (no NaN)."""
    assert confusions
    total = sum(confusions.values())
    iou = iou_from_confusion(total)

    def accuracy(c: np.ndarray) -> float | None:
        return _number(np.trace(c) / c.sum()) if c.sum() else None

    return {
        "miou": _number(mean_iou(total, ignore)),
        "pixel_accuracy": accuracy(total),
        "per_class_iou": {
            CLASS_NAMES[k] if k < len(CLASS_NAMES) else str(k): (None if k in ignore else _number(iou[k]))
            for k in range(len(iou))
        },
        "per_condition": {
            cond: {"miou": _number(mean_iou(c, ignore)), "pixel_accuracy": accuracy(c)}
            for cond, c in sorted(confusions.items())
        },
    }


PredictFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def evaluate_segmenter(
    predict_fn: PredictFn,
    frames: Dataset | Iterable[Frame],
    ignore: Collection[int] = (0,),
    num_classes: int = NUM_CLASSES,
    progress: bool = False,
) -> dict[str, Any]:
    """Score ``predict_fn(rgb, depth) -> labels [H, W]`` (class ids of ``vpr.runtime.classes``) on
    labelled frames: ``summarise_confusions`` of the per-condition confusions, plus ``frames`` (the
    number scored) and per condition its ``frames``. Uses numpy only. Raises ``ValueError`` for a frame
    without labels or a prediction of the wrong size."""
    confs: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    total = len(frames) if isinstance(frames, Dataset) else None
    for frame in tqdm(frames, total=total, desc="evaluating", unit="frame", disable=not progress):
        if frame.labels is None:
            raise ValueError(f"frame {frame.meta.source or frame.meta.index} has no labels to score against")
        pred = np.asarray(predict_fn(frame.rgb, frame.depth))
        if pred.shape != frame.labels.shape:
            raise ValueError(f"predict_fn returned shape {pred.shape} for a frame of {frame.labels.shape}")
        cond = frame.meta.condition
        c = confusion(pred, frame.labels, num_classes, ignore)
        confs[cond] = confs[cond] + c if cond in confs else c
        counts[cond] = counts.get(cond, 0) + 1
    if not confs:
        raise ValueError("no frames to evaluate")
    out = summarise_confusions(confs, ignore)
    out["frames"] = sum(counts.values())
    for cond, n in counts.items():
        out["per_condition"][cond]["frames"] = n
    return out


def _initial_weights(cfg: SegTrainConfig) -> dict[str, Any] | None:
    """The checkpoint ``cfg.init`` names (None without one), checked against the config's network."""
    if cfg.init is None:
        return None
    net, ckpt = load_segmenter(cfg.init)
    if net.config.to_dict() != cfg.model_config().to_dict() or ckpt["input"]["channels"] != list(cfg.channels):
        raise ValueError(
            f"{cfg.init} is a {ckpt['train_config'].get('preset')!r} segmenter on {ckpt['input']['channels']} "
            f"input; this run trains {cfg.preset!r} on {list(cfg.channels)}: give the same --preset and --input"
        )
    return ckpt


# ======================================================================== model, checkpoint
def load_segmenter(path: str | Path) -> tuple[SegNet, dict[str, Any]]:
    """The network (eval mode) and the checkpoint dict of a ``vpr-train-seg`` checkpoint (read with
    ``weights_only=True``). Raises ``FileNotFoundError`` / ``ValueError`` for a missing file or another
    kind of checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:
        raise ValueError(
            f"{path} is not a segmenter checkpoint (vpr-train-seg writes them; it could not be read with "
            f"weights_only=True: {str(exc).splitlines()[0]})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("kind") != CHECKPOINT_KIND:
        kind = ckpt.get("kind", ckpt.get("format")) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a segmenter checkpoint (kind {kind!r}, expected {CHECKPOINT_KIND!r})")
    if ckpt.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise ValueError(
            f"{path}: segmenter checkpoint format_version {ckpt.get('format_version')!r}; this code reads "
            f"{CHECKPOINT_FORMAT_VERSION}"
        )
    net = SegNet(SegConfig.from_dict(ckpt["config"]))
    net.load_state_dict(ckpt["state_dict"])
    return net.eval(), ckpt


def torch_predictor(net: SegNet, norm: Mapping[str, Any]) -> PredictFn:
    """``(rgb, depth) -> labels`` of ``net`` in eval mode (for ``evaluate_segmenter``); output channel k
    is class id k."""

    @torch.no_grad()
    def predict(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        net.eval()
        x = torch.from_numpy(network_input(rgb, depth, norm))[None]
        return net(x)[0].argmax(0).numpy().astype(np.uint8)

    return predict


@torch.no_grad()
def _predict_arrays(net: SegNet, data: FrameArrays, idx: np.ndarray, norm: Mapping[str, Any], batch: int = 8):
    """Yield ``(frame index, predicted labels)`` over ``idx``, in eval mode."""
    net.eval()
    depth_needed = len(norm["channels"]) == 4
    for s in range(0, len(idx), batch):
        part = idx[s : s + batch]
        x = np.stack([network_input(data.rgb[i], data.depth(i) if depth_needed else None, norm) for i in part])
        pred = net(torch.from_numpy(x)).argmax(1).numpy().astype(np.uint8)
        yield from zip(part, pred, strict=True)


def _evaluate_arrays(
    net: SegNet, data: FrameArrays, idx: np.ndarray, norm: Mapping[str, Any], ignore: Collection[int]
) -> dict[str, Any]:
    confs: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    for i, pred in _predict_arrays(net, data, idx, norm):
        cond = data.condition[i]
        c = confusion(pred, data.labels[i], NUM_CLASSES, ignore)
        confs[cond] = confs[cond] + c if cond in confs else c
        counts[cond] = counts.get(cond, 0) + 1
    out = summarise_confusions(confs, ignore)
    out["frames"] = len(idx)
    for cond, n in counts.items():
        out["per_condition"][cond]["frames"] = n
    return out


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


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(total - warmup, 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def _batch(
    data: FrameArrays,
    idx: np.ndarray,
    cfg: SegTrainConfig,
    norm: Mapping[str, Any],
    ignore: Collection[int],
    rng: np.random.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    xs, ys = [], []
    size = (cfg.crop_width, cfg.crop_height)
    with_depth = len(cfg.channels) == 4
    for i in idx:
        rgb, depth, labels = augment(data.rgb[i], data.depth_mm[i], data.labels[i], size, rng, cfg.augment)
        xs.append(network_input(rgb, depth if with_depth else None, norm))
        y = labels.astype(np.int64)
        for c in ignore:
            y[labels == c] = IGNORE_INDEX
        ys.append(y)
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))


# ======================================================================== training
def train_segmenter(
    dataset: str | Path | Dataset | Sequence[str | Path | Dataset],
    out: str | Path,
    config: SegTrainConfig | None = None,
    conditions: Collection[str] | None = None,
    cameras: Collection[str] | None = None,
    sequences: Collection[str] | None = None,
    progress: bool = True,
    every: int = 1,
) -> Path:
    """Train a segmenter on the labelled frames of ``dataset`` (a folder any reader knows, or a
    ``Dataset``; several are joined as worlds of their own, their sequences named ``w0/...``, ``w1/...``),
    optionally narrowed by condition, camera and sequence and thinned to every ``every``-th frame of
    each sequence and camera (frames are held in memory: 0.46 MB each at 320x240); write ``out/checkpoint.pt``,
    ``out/metrics.json`` and ``out/predictions.png``; return the checkpoint's path.

    Raises ``ValueError`` for a dataset without label images, frames whose size is not a multiple of 16
    or smaller than the crop, and a split that leaves nothing to train or validate.
    """
    cfg = config or SegTrainConfig()
    t0 = time.perf_counter()
    out = Path(out)
    ds = open_frames(dataset, conditions, cameras, sequences)
    if every > 1:
        ds = ds.every(every, stagger=True)
    require_labels(ds)
    w, h = ds.records[0].size or (None, None)
    if w is not None and h is not None:
        _check_size(w, h, cfg, ds.root)
    split = validation_split(
        [r.meta.sequence for r in ds.records],
        [r.meta.camera for r in ds.records],
        [r.meta.condition for r in ds.records],
        cfg.val_sequences,
        cfg.val_fraction,
        cfg.seed,
    )
    if len(split.train) < 2:
        raise ValueError(f"only {len(split.train)} training frame(s) after the split ({split.rule}); need 2 or more")
    data = load_frames(ds, progress=progress)
    w, h = data.size
    _check_size(w, h, cfg, ds.root)
    ignore = (CLASS_IDS["void"],) if cfg.ignore_void else ()
    with_depth = cfg.input == "rgbd"
    start = _initial_weights(cfg)
    if start is not None:  # the weights were learnt on inputs normalised this way
        norm = dict(start["input"]) | {"height": h, "width": w}
    else:
        mean, std = input_statistics(data.rgb, data.depth_mm if with_depth else None, split.train)
        norm = {
            "channels": list(cfg.channels),
            "mean": mean,
            "std": std,
            "scale": RGB_SCALE,
            "max_depth": MAX_DEPTH,
            "height": h,
            "width": w,
        }
    weights = (
        class_weights(data.labels, NUM_CLASSES, ignore, idx=split.train)
        if cfg.class_weighting == "inverse-sqrt"
        else np.ones(NUM_CLASSES, np.float32)
    )
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        net, history, best_epoch, seconds = _fit(data, split, cfg, norm, ignore, weights, progress, start)
        val = _evaluate_arrays(net, data, split.val, norm, ignore)
        macs = count_macs(net, h, w)
        out.mkdir(parents=True, exist_ok=True)
        shown = spread(split.val, data.condition, 8, per_condition=2)
        plot_predictions(net, data, shown, norm, out / "predictions.png", ignore)
    finally:
        torch.set_num_threads(previous_threads)
    metrics: dict[str, Any] = {
        "val_miou": val["miou"],
        "val_pixel_accuracy": val["pixel_accuracy"],
        "per_class_iou": val["per_class_iou"],
        "per_condition": val["per_condition"],
        "ignored_classes": [CLASS_NAMES[c] for c in ignore],
        "val_frames": len(split.val),
        "train_frames": len(split.train),
        "val_rule": split.rule,
        "val_units": list(split.val_units),
        "best_epoch": best_epoch,
        "epochs_run": len(history),
        "seconds": seconds,
        "total_seconds": time.perf_counter() - t0,
        "parameters": count_parameters(net),
        "macs": macs,
        "class_weights": [float(v) for v in weights],
    }
    metrics = json.loads(json.dumps(metrics))  # plain types only (weights_only loading)
    ckpt_path = out / "checkpoint.pt"
    ckpt = {
        "kind": CHECKPOINT_KIND,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "config": net.config.to_dict(),
        "train_config": cfg.to_dict(),
        "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "input": norm,
        "classes": list(range(NUM_CLASSES)),
        "class_names": list(CLASS_NAMES),
        "metrics": metrics,
        "code_version": code_version(),
    }
    tmp = ckpt_path.with_name(ckpt_path.name + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(ckpt_path)
    (out / "metrics.json").write_text(
        json.dumps({"metrics": metrics, "history": history, "train_config": cfg.to_dict()}, indent=2) + "\n"
    )
    return ckpt_path


def _check_size(w: int, h: int, cfg: SegTrainConfig, root: Path) -> None:
    if w % STRIDE or h % STRIDE:
        raise ValueError(
            f"{root}: frames are {w}x{h}; the segmenter needs a width and height that are multiples of {STRIDE}"
        )
    if cfg.crop_width > w or cfg.crop_height > h:
        raise ValueError(
            f"crop {cfg.crop_width}x{cfg.crop_height} is larger than the frames of {root} ({w}x{h}, width x height)"
        )


def _fit(
    data: FrameArrays,
    split: Split,
    cfg: SegTrainConfig,
    norm: Mapping[str, Any],
    ignore: Collection[int],
    weights: np.ndarray,
    progress: bool,
    start: Mapping[str, Any] | None = None,
) -> tuple[SegNet, list[dict[str, Any]], int, float]:
    """The training loop (from the weights of the checkpoint ``start`` if given); returns the network
    with the best validation mIoU loaded, the history, the best epoch and the seconds it took."""
    torch.manual_seed(cfg.seed)
    net = SegNet(cfg.model_config())
    if start is not None:
        net.load_state_dict(start["state_dict"])
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    batch = min(cfg.batch_size, len(split.train))
    steps_per_epoch = len(split.train) // batch
    total = steps_per_epoch * cfg.epochs
    warmup = max(1, round(cfg.warmup * total))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: _lr_factor(step, total, warmup))
    w = torch.from_numpy(weights)
    probe = spread(split.val, data.condition, cfg.val_frames)
    history: list[dict[str, Any]] = []
    best, best_state, best_epoch, stale = -1.0, None, -1, 0
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc="training", unit="step", disable=not progress)
    for epoch in range(cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(split.train)
        net.train()
        loss_sum = 0.0
        for s in range(steps_per_epoch):
            x, y = _batch(data, order[s * batch : (s + 1) * batch], cfg, norm, ignore, rng)
            bar.update(1)
            if not (y != IGNORE_INDEX).any():  # every pixel ignored: no loss to take
                continue
            loss = F.cross_entropy(net(x), y, weight=w, ignore_index=IGNORE_INDEX)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            loss_sum += float(loss.detach())
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}", best=f"{max(best, 0.0):.3f}")
        record: dict[str, Any] = {"epoch": epoch, "loss": loss_sum / max(steps_per_epoch, 1)}
        history.append(record)
        if (epoch + 1) % cfg.eval_every == 0 or epoch == cfg.epochs - 1:
            m = _evaluate_arrays(net, data, probe, norm, ignore)
            record["val_miou"] = m["miou"]
            record["val_pixel_accuracy"] = m["pixel_accuracy"]
            record["val_miou_per_condition"] = {k: v["miou"] for k, v in m["per_condition"].items()}
            miou = m["miou"] if m["miou"] is not None else 0.0
            if miou > best:
                best, best_epoch, stale = miou, epoch, 0
                best_state = copy.deepcopy(net.state_dict())
            else:
                stale += 1
            if cfg.patience and stale >= cfg.patience:
                break
    bar.close()
    assert best_state is not None
    net.load_state_dict(best_state)
    return net.eval(), history, best_epoch, time.perf_counter() - t0


def plot_predictions(
    net: SegNet,
    data: FrameArrays,
    idx: np.ndarray,
    norm: Mapping[str, Any],
    path: str | Path,
    ignore: Collection[int] = (0,),
) -> Path:
    """A PNG with one row per frame of ``idx``: RGB | ground truth | prediction (class colours), each
    prediction titled with its frame's mIoU (``ignore`` left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    rows = list(_predict_arrays(net, data, idx, norm))
    fig, axes = plt.subplots(len(rows), 3, figsize=(9, 2.3 * len(rows)), squeeze=False)
    for r, (i, pred) in enumerate(rows):
        gt = data.labels[i]
        miou = mean_iou(confusion(pred, gt, NUM_CLASSES, ignore), ignore)
        images = (data.rgb[i], colorize(gt), colorize(pred))
        titles = (
            f"{data.condition[i]}  {data.camera[i]}  #{data.index[i]}",
            "ground truth",
            f"prediction (mIoU {miou:.2f})",
        )
        for ax, image, title in zip(axes[r], images, titles, strict=True):
            ax.imshow(image, interpolation="nearest")
            ax.set_title(title, fontsize=8)
            ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return path


# ======================================================================== CLI
def _crop(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 256x192, got {text!r}") from None
    return w, h


def build_parser() -> argparse.ArgumentParser:
    d = SegTrainConfig()
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Train the semantic segmenter (RGB or RGB-D in, our 18 classes out) on a labelled dataset; "
        "writes OUT/checkpoint.pt (best validation mIoU), metrics.json and predictions.png. Export it with "
        "vpr-export.",
    )
    p.add_argument(
        "dataset",
        type=Path,
        nargs="+",
        help="dataset folder with label images (any format the readers know); several folders train on "
        "several worlds (their sequences named w0/..., w1/...)",
    )
    p.add_argument(
        "--every", type=int, default=1, help="train on every N-th frame of each sequence and camera (memory)"
    )
    p.add_argument("--out", type=Path, required=True, help="run folder to write")
    p.add_argument("--preset", choices=tuple(SEG_PRESETS), default=d.preset, help="network size (small is shipped)")
    p.add_argument("--input", choices=tuple(INPUTS), default=d.input, help="rgb, or rgbd (RGB + depth channel)")
    p.add_argument("--epochs", type=int, default=d.epochs, help="passes over the training frames")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="crops per step")
    p.add_argument("--lr", type=float, default=d.lr, help="peak AdamW learning rate (cosine decay)")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="AdamW weight decay")
    p.add_argument(
        "--crop",
        type=_crop,
        default=(d.crop_width, d.crop_height),
        metavar="WxH",
        help=f"training crop, width x height, multiples of 16 (default {d.crop_width}x{d.crop_height})",
    )
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the weights, batches and augmentation")
    p.add_argument(
        "--init",
        type=Path,
        help="fine-tune: start from this vpr-train-seg checkpoint (same --preset and --input; keeps its normalisation)",
    )
    p.add_argument(
        "--val-sequences",
        action="append",
        metavar="A,B",
        help="hold out these sequence/camera units (or whole sequences) for validation; default: one unit "
        "per condition",
    )
    p.add_argument(
        "--val-fraction",
        type=float,
        default=d.val_fraction,
        help="share held out when no condition has two sequence/camera units (units, or the last frames "
        "of a single one)",
    )
    p.add_argument(
        "--val-frames",
        type=int,
        default=d.val_frames,
        help="validation frames scored at each evaluation during training (the final score uses all)",
    )
    p.add_argument("--eval-every", type=int, default=d.eval_every, help="evaluate every this many epochs")
    p.add_argument("--patience", type=int, default=d.patience, help="stop after this many evaluations without gain")
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads")
    p.add_argument("--keep-void", action="store_true", help="train and score class 0 (void) like any other class")
    p.add_argument("--no-class-weights", action="store_true", help="plain cross-entropy (no frequency weights)")
    p.add_argument("--no-augment", action="store_true", help="crops only: no scaling, mirroring or appearance change")
    add_filter_arguments(p, lead="train on these")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vpr-train-seg``: prints one JSON line (checkpoint, mIoU, per condition); returns 0,
    or 2 after printing ``vpr-train-seg: error: <message>``."""
    p = build_parser()
    args = p.parse_args(sys.argv[1:] if argv is None else list(argv))
    try:
        cfg = SegTrainConfig(
            preset=args.preset,
            input=args.input,
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            weight_decay=args.weight_decay,
            crop_width=args.crop[0],
            crop_height=args.crop[1],
            seed=args.seed,
            val_sequences=tuple(comma_values(args.val_sequences) or ()),
            val_fraction=args.val_fraction,
            val_frames=args.val_frames,
            eval_every=args.eval_every,
            patience=args.patience,
            threads=args.threads,
            ignore_void=not args.keep_void,
            class_weighting="none" if args.no_class_weights else "inverse-sqrt",
            init=None if args.init is None else str(args.init),
        )
        if args.no_augment:
            cfg = replace(cfg, augment=NO_AUGMENT)
        if args.every < 1:
            raise ValueError(f"--every must be at least 1, got {args.every}")
        ckpt = train_segmenter(
            args.dataset,
            args.out,
            cfg,
            *filter_values(args),
            progress=not args.quiet,
            every=args.every,
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    m = json.loads((ckpt.parent / "metrics.json").read_text())["metrics"]
    summary = {
        "checkpoint": str(ckpt),
        "val_miou": m["val_miou"],
        "val_pixel_accuracy": m["val_pixel_accuracy"],
        "val_miou_per_condition": {k: v["miou"] for k, v in m["per_condition"].items()},
        "best_epoch": m["best_epoch"],
        "seconds": round(m["seconds"], 1),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
