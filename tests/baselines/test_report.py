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


def test_a_name_keeps_its_colour_in_a_figure_of_fewer_names(tmp_path):
    # matplotlib's C3 is (214, 39, 40): "max" drawn in it though it is the second curve (C1 is orange)
    curves = {"gsap": [10.0, 50.0, 90.0], "max": [5.0, 30.0, 80.0]}
    img = cv2.imread(str(plot_per_epoch(curves, tmp_path / "f.png", "%", colors={"gsap": "C0", "max": "C3"})))
    plain = cv2.imread(str(plot_per_epoch(curves, tmp_path / "g.png", "%")))

    def has(image, bgr):
        return bool((abs(image.astype(int) - bgr).sum(axis=-1) < 30).any())

    red, orange = (40, 39, 214), (14, 127, 255)
    assert has(img, red) and not has(img, orange)
    assert has(plain, orange) and not has(plain, red)
