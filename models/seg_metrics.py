"""The segmenter's metrics, numpy only (no torch: the runtime's side can score an exported model).

``confusion`` counts one frame; ``score_predictions`` accumulates the counts per condition (the one place
that does) and ``summarise_confusions`` turns them into mIoU (``iou_from_confusion``, ``mean_iou``), pixel
accuracy and per-class IoU; ``evaluate_segmenter`` scores any ``(rgb, depth) -> labels`` function on
labelled frames, for instance the exported ONNX model through the runtime.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Iterable, Mapping
from typing import Any

import numpy as np
from tqdm import tqdm

from vpr.runtime.classes import CLASS_NAMES, NUM_CLASSES
from vpr.runtime.frame import Frame
from vpr.runtime.readers import Dataset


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


def score_predictions(
    predictions: Iterable[tuple[str, np.ndarray, np.ndarray]],
    ignore: Collection[int] = (0,),
    num_classes: int = NUM_CLASSES,
) -> dict[str, Any]:
    """``summarise_confusions`` of ``(condition, predicted labels, ground-truth labels)`` triples, one a
    frame, their confusions summed per condition; plus ``frames`` (the number scored) and per condition
    its ``frames``. Raises ``ValueError`` when there is no frame."""
    confs: dict[str, np.ndarray] = {}
    counts: dict[str, int] = {}
    for cond, pred, gt in predictions:
        c = confusion(pred, gt, num_classes, ignore)
        confs[cond] = confs[cond] + c if cond in confs else c
        counts[cond] = counts.get(cond, 0) + 1
    if not confs:
        raise ValueError("no frames to evaluate")
    out = summarise_confusions(confs, ignore)
    out["frames"] = sum(counts.values())
    for cond, n in counts.items():
        out["per_condition"][cond]["frames"] = n
    return out


def evaluate_segmenter(
    predict_fn: PredictFn,
    frames: Dataset | Iterable[Frame],
    ignore: Collection[int] = (0,),
    num_classes: int = NUM_CLASSES,
    progress: bool = False,
) -> dict[str, Any]:
    """Score ``predict_fn(rgb, depth) -> labels [H, W]`` (class ids of ``vpr.runtime.classes``) on
    labelled frames: ``summarise_confusions`` of the per-condition confusions, plus ``frames`` (the number
    scored) and per condition its ``frames`` (``score_predictions``). Uses numpy only. Raises ``ValueError``
    for a frame without labels or a prediction of the wrong size."""
    total = len(frames) if isinstance(frames, Dataset) else None

    def predictions() -> Iterable[tuple[str, np.ndarray, np.ndarray]]:
        for frame in tqdm(frames, total=total, desc="evaluating", unit="frame", disable=not progress):
            if frame.labels is None:
                raise ValueError(f"frame {frame.meta.source or frame.meta.index} has no labels to score against")
            pred = np.asarray(predict_fn(frame.rgb, frame.depth))
            if pred.shape != frame.labels.shape:
                raise ValueError(f"predict_fn returned shape {pred.shape} for a frame of {frame.labels.shape}")
            yield frame.meta.condition, pred, frame.labels

    return score_predictions(predictions(), ignore, num_classes)
