"""vpr.baselines.report's per-epoch figure: one panel, or the curves beside an enlargement of their tails."""

from __future__ import annotations

import cv2

from vpr.baselines.report import plot_per_epoch


def test_an_enlarged_tail_is_a_second_panel_and_curves_too_short_for_it_keep_one(tmp_path):
    curves = {"gsap": [10.0, 60.0, 90.0, 97.0, 98.0, 98.5], "max": [5.0, 40.0, 85.0, 95.0, 96.0]}
    one = cv2.imread(str(plot_per_epoch(curves, tmp_path / "one.png", "accuracy %")))
    two = cv2.imread(str(plot_per_epoch(curves, tmp_path / "two.png", "accuracy %", zoom_from=4)))
    short = cv2.imread(str(plot_per_epoch(curves, tmp_path / "short.png", "accuracy %", zoom_from=7)))
    assert one is not None and two is not None and short is not None
    assert one.shape[:2] == short.shape[:2] == (400, 600)
    assert two.shape[:2] == (400, 1100)
    # the enlarged panel's value axis is fitted to the tails (95-98.5 %): its curves span most of its
    # height, where on the whole range they would be a band near the top
    right = two[:, 600:].astype(int)
    rows = (abs(right[..., 0] - right[..., 2]) > 60).any(axis=1).nonzero()[0]
    assert rows.max() - rows.min() > 0.5 * two.shape[0]
