"""The segmenter's metrics (``vpr.models.seg_metrics``): confusion and IoU on literal examples, summaries per
condition, scoring any predict function, and all of it without torch."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vpr.models.seg_metrics import (
    confusion,
    evaluate_segmenter,
    iou_from_confusion,
    mean_iou,
    score_predictions,
    summarise_confusions,
)
from vpr.runtime.classes import CLASS_IDS, NUM_CLASSES, palette
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics


def test_confusion_and_iou_on_a_literal_example():
    gt = np.array([0, 1, 1, 2, 2, 2])
    pred = np.array([0, 1, 2, 2, 2, 1])
    conf = confusion(pred, gt, 4)
    np.testing.assert_array_equal(conf[:3, :3], [[1, 0, 0], [0, 1, 1], [0, 1, 2]])
    iou = iou_from_confusion(conf)
    np.testing.assert_allclose(iou[:3], [1.0, 1 / 3, 0.5])
    assert np.isnan(iou[3])  # class 3 neither present nor predicted: left out of the mean
    assert mean_iou(conf) == pytest.approx((1 + 1 / 3 + 0.5) / 3)
    # void ignored: its pixel leaves the matrix, void leaves the mean
    conf0 = confusion(pred, gt, 4, ignore=(0,))
    assert conf0.sum() == 5 and conf0[0].sum() == 0
    assert mean_iou(conf0, ignore=(0,)) == pytest.approx((1 / 3 + 0.5) / 2)
    # predicting an ignored class on a labelled pixel is an error of the true class
    c = confusion(np.array([0, 1]), np.array([1, 1]), 4, ignore=(0,))
    assert iou_from_confusion(c)[1] == 0.5
    with pytest.raises(ValueError, match=r"outside 0\.\.3"):
        confusion(np.array([4]), np.array([1]), 4)


def test_summaries_per_condition():
    day = confusion(np.array([1, 1, 2, 2]), np.array([1, 1, 2, 2]), 3)
    night = confusion(np.array([1, 1, 1, 2]), np.array([1, 1, 2, 2]), 3)
    s = summarise_confusions({"night": night, "day": day}, ignore=(0,))
    assert s["per_condition"]["day"] == {"miou": 1.0, "pixel_accuracy": 1.0}
    assert s["per_condition"]["night"]["miou"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert s["pixel_accuracy"] == pytest.approx(7 / 8)
    assert s["per_class_iou"] == {"void": None, "sky": pytest.approx(4 / 5), "building": pytest.approx(3 / 4)}
    json.dumps(s, allow_nan=False)  # JSON-ready


def _synthetic_frames() -> list[Frame]:
    """Three frames of labels in random 8x8 blocks, each pixel coloured with its class colour."""
    frames = []
    for k, cond in enumerate(("day", "night", "night")):
        coarse = np.random.default_rng(k).integers(1, NUM_CLASSES, (4, 6)).astype(np.uint8)
        labels = np.kron(coarse, np.ones((8, 8), np.uint8))
        frames.append(
            Frame(
                rgb=palette()[labels],
                depth=np.full(labels.shape, 3.0, np.float32),
                labels=labels,
                intrinsics=Intrinsics(40, 40, 24, 16),
                meta=FrameMeta(condition=cond, index=k),
            )
        )
    return frames


def _decode_colours(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """A perfect 'segmenter' of the synthetic frames: each colour back to its class."""
    lut = {tuple(c): i for i, c in enumerate(palette())}
    return np.array([[lut[tuple(p)] for p in row] for row in rgb], np.uint8)


def test_evaluate_segmenter_scores_any_predict_function():
    frames = _synthetic_frames()
    perfect = evaluate_segmenter(_decode_colours, frames)
    assert perfect["miou"] == 1.0 and perfect["pixel_accuracy"] == 1.0 and perfect["frames"] == 3
    assert perfect["per_condition"]["night"]["frames"] == 2
    road = evaluate_segmenter(lambda rgb, depth: np.full(rgb.shape[:2], CLASS_IDS["road"], np.uint8), frames)
    gt = np.concatenate([f.labels.ravel() for f in frames])
    share = float((gt == CLASS_IDS["road"]).mean())
    assert road["pixel_accuracy"] == pytest.approx(share)
    present = len(set(gt.tolist()) | {CLASS_IDS["road"]})
    assert road["miou"] == pytest.approx(share / present)  # road's IoU is its share; every other class 0
    with pytest.raises(ValueError, match="returned shape"):
        evaluate_segmenter(lambda rgb, depth: np.zeros((2, 2), np.uint8), frames)


def test_score_predictions_sums_each_condition_once():
    gt = np.array([[1, 1], [2, 2]], np.uint8)
    wrong = np.array([[1, 2], [2, 2]], np.uint8)
    s = score_predictions([("day", gt, gt), ("night", wrong, gt), ("day", gt, gt)], ignore=(0,), num_classes=3)
    expected = summarise_confusions({"day": 2 * confusion(gt, gt, 3), "night": confusion(wrong, gt, 3)}, ignore=(0,))
    assert s["miou"] == expected["miou"] and s["per_class_iou"] == expected["per_class_iou"]
    assert s["pixel_accuracy"] == pytest.approx(11 / 12)
    assert s["frames"] == 3 and {k: v["frames"] for k, v in s["per_condition"].items()} == {"day": 2, "night": 1}
    with pytest.raises(ValueError, match="no frames to evaluate"):
        score_predictions([])


#: Imports the segmenter's numpy modules and scores a prediction, torch blocked.
WITHOUT_TORCH = """
import numpy as np
from vpr.models.seg_augment import augment, NO_AUGMENT
from vpr.models.seg_data import validation_split
from vpr.models.seg_input import network_input
from vpr.models.seg_metrics import confusion, evaluate_segmenter, iou_from_confusion, mean_iou, summarise_confusions
gt = np.array([[1, 1], [2, 2]], np.uint8)
c = confusion(np.array([[1, 2], [2, 2]]), gt, 3)
print(round(mean_iou(c), 4), round(summarise_confusions({"day": c})["pixel_accuracy"], 4), "torch" in sys.modules)
"""


def test_the_metrics_and_the_data_side_import_without_torch(without_torch):
    assert without_torch(WITHOUT_TORCH, timeout=120) == f"{round((0.5 + 2 / 3) / 2, 4)} 0.75 False"
