"""The segmenter's training data (``vpr.models.seg_data``): depth in millimetres, the validation split, the
class weights."""

from __future__ import annotations

import numpy as np
import pytest

from vpr.models.seg_data import class_weights, depth_to_mm, unit_name, validation_split
from vpr.models.seg_input import METRES_PER_MM
from vpr.runtime.classes import NUM_CLASSES
from vpr.runtime.readers.base import depth_to_metres


def test_depth_survives_millimetres():
    d = np.array([[np.nan, 0.0004, 1.2345, 80.0]], np.float32)
    mm = depth_to_mm(d)
    assert mm.tolist() == [[0, 0, 1234, 65535]] or mm.tolist() == [[0, 0, 1235, 65535]]
    back = depth_to_metres(mm, METRES_PER_MM)
    assert np.isnan(back[0, :2]).all() and abs(back[0, 2] - 1.2345) < 1e-3


def test_validation_takes_one_unit_per_condition_in_camera_turns():
    seqs = ["t00-dawn"] * 4 + ["t01-day"] * 4 + ["t02-night"] * 4
    cams = ["forward", "forward", "left", "left"] * 3
    conds = [s.split("-")[1] for s in seqs]
    split = validation_split(seqs, cams, conds)
    assert split.val_units == ("t00-dawn/forward", "t01-day/left", "t02-night/forward")
    assert len(split.train) + len(split.val) == 12 and not set(split.train) & set(split.val)
    units = {unit_name(seqs[i], cams[i]) for i in split.val}
    assert units == set(split.val_units)
    given = validation_split(seqs, cams, conds, val_sequences=("t01-day",))
    assert given.val.tolist() == [4, 5, 6, 7]
    with pytest.raises(ValueError, match=r"unknown validation sequence 't09'; the units .* t00-dawn/forward"):
        validation_split(seqs, cams, conds, val_sequences=("t09",))
    with pytest.raises(ValueError, match="nothing left to train"):
        validation_split(seqs, cams, conds, val_sequences=("t00-dawn", "t01-day", "t02-night"))
    # one unit per condition: whole units chosen by the seed; a single unit: its last frames
    one_cam = validation_split(seqs, ["forward"] * 12, conds, val_fraction=0.34, seed=1)
    assert len(one_cam.val_units) == 1 and len(one_cam.val) == 4
    single = validation_split(["s"] * 10, ["c"] * 10, ["day"] * 10, val_fraction=0.25)
    assert single.val.tolist() == [7, 8, 9] and single.train.tolist() == list(range(7))


def test_class_weights_favour_rare_classes():
    labels = np.zeros((1, 10, 10), np.uint8)
    labels[0, :8] = 3  # 80 road pixels
    labels[0, 8, :5] = 7  # 5 pole pixels
    labels[0, 9] = 1  # 10 sky pixels, 5 void
    w = class_weights(labels, NUM_CLASSES, ignore=(0,))
    f = {3: 80 / 95, 7: 5 / 95, 1: 10 / 95}
    median = f[1]
    for c, share in f.items():
        assert w[c] == pytest.approx(np.clip(np.sqrt(median / share), 0.2, 5.0))
    assert w[7] > w[1] > w[3] and w[0] == 1.0 and w[12] == 1.0
