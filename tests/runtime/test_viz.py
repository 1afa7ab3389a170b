"""vpr.runtime.viz: the picture of a match (pixels checked where the layout puts them), its caption, and
finding an entry's frame in a dataset."""

from __future__ import annotations

import gc
import weakref

import cv2
import numpy as np
import pytest

from vpr.runtime import viz
from vpr.runtime.classes import CLASS_IDS, palette
from vpr.runtime.viz import GAP, draw_match, find_frame, title_for

GREY = 128
CAR, POLE, SIGN = CLASS_IDS["car"], CLASS_IDS["pole"], CLASS_IDS["traffic_sign"]


def _image(h: int, w: int) -> np.ndarray:
    img = np.full((h, w, 3), GREY, np.uint8)
    return img


def _details() -> dict:
    """Three blobs seen in both views (the match frame is 3/4 the query's size); nodes 0 and 1 agree,
    node 2 does not."""
    return {
        "query": {"labels": [CAR, POLE, SIGN], "boxes": [[10, 20, 30, 20], [100, 10, 8, 60], [60, 80, 20, 20]]},
        "match": {"labels": [CAR, POLE, SIGN], "boxes": [[20, 15, 24, 15], [80, 10, 6, 45], [10, 60, 15, 15]]},
        "inlier_pairs": [[0, 0], [1, 1]],
        "outlier_pairs": [[2, 2]],
    }


def _read(path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _near(img: np.ndarray, x: float, y: float, colour, r: int = 2, tol: int = 40) -> bool:
    """Whether a pixel within ``r`` of (x, y) has ``colour`` (anti-aliased lines blend at their edges)."""
    x, y = round(x), round(y)
    patch = img[y - r : y + r + 1, x - r : x + r + 1].astype(int)
    return bool((np.abs(patch - np.array(colour)).max(axis=-1) <= tol).any())


def test_a_match_is_drawn_side_by_side_with_boxes_and_lines(tmp_path):
    q, m = _image(120, 160), _image(90, 120)  # the match is scaled to the query's height
    out = draw_match(tmp_path / "sub" / "m.png", q, _details(), m, "VERIFIED place 3 (pose)\nsecond line")
    assert out == tmp_path / "sub" / "m.png" and out.is_file()
    img = _read(out)
    s = int(viz.display_scale(120))  # 120 px frames are enlarged 3x; the match (90 px) 4x
    assert s == 3
    ph, sm = 360, 4
    band = img.shape[0] - ph
    assert img.shape[1] == 160 * s + GAP + 120 * sm
    assert band > 60  # two title lines, the legend and the class swatches
    # the caption band: dark, with white text in it
    assert np.median(img[:band]) < 40 and (img[:band] > 220).all(axis=-1).any()
    # a box outline in its class colour: the top edge of the query's car box
    pal = palette()
    assert tuple(img[band + 20 * s, 15 * s]) == tuple(pal[CAR])
    # and of the match's pole box, in the right panel
    x0 = 160 * s + GAP
    assert tuple(img[band + 30 * sm, x0 + 80 * sm]) == tuple(pal[POLE])
    # the inlier line joining the cars' centres is green half way
    qc = np.array([(10 + 15) * s, band + (20 + 10) * s])
    mc = np.array([x0 + (20 + 12) * sm, band + (15 + 7.5) * sm])
    mid = (qc + mc) / 2
    assert _near(img, *mid, viz.INLIER_RGB)
    # the outlier line joining the signs is red
    qc = np.array([(60 + 10) * s, band + (80 + 10) * s])
    mc = np.array([x0 + (10 + 7.5) * sm, band + (60 + 7.5) * sm])
    assert _near(img, *((qc + mc) / 2), viz.OUTLIER_RGB)
    # untouched image pixels stay the image's
    assert tuple(img[-2, 2]) == (GREY, GREY, GREY)


def test_without_the_entrys_image_the_right_panel_is_a_schematic(tmp_path):
    img = _read(draw_match(tmp_path / "s.png", _image(120, 160), _details(), None, "title"))
    band = img.shape[0] - 360
    x0 = 160 * 3 + GAP
    assert img.shape[1] == x0 + 160 * 3  # the query's size
    pal = palette()
    # the inside of the match's sign box is filled with its class colour
    assert tuple(img[band + (60 + 4) * 3, x0 + (10 + 4) * 3]) == tuple(pal[SIGN])
    # away from the boxes, the dark canvas
    assert tuple(img[band + 110 * 3, x0 + 150 * 3]) == viz.CANVAS_RGB


def test_without_details_the_images_are_drawn_bare(tmp_path):
    q, m = _image(120, 160), _image(120, 160)
    img = _read(draw_match(tmp_path / "b.png", q, None, m, "NOT VERIFIED (verification off)"))
    band = img.shape[0] - 360
    panels = img[band:].astype(int)
    green = (panels[..., 1] > 200) & (panels[..., 0] < 80) & (panels[..., 2] < 80)
    assert not green.any()
    # an entry without structure (details["match"] None) draws no query boxes either
    d = _details() | {"match": None}
    img = _read(draw_match(tmp_path / "n.png", q, d, m, "t"))
    assert tuple(img[img.shape[0] - 360 + 20 * 3, 15 * 3]) == (GREY, GREY, GREY)
    # no image and no details: a blank schematic
    img = _read(draw_match(tmp_path / "e.png", q, None, None, "t"))
    assert tuple(img[-5, -5]) == viz.CANVAS_RGB


def test_out_of_range_pairs_are_skipped(tmp_path):
    d = _details() | {"inlier_pairs": [[0, 0], [7, 1], [1, -1]], "outlier_pairs": []}
    assert draw_match(tmp_path / "r.png", _image(120, 160), d, _image(90, 120), "t").is_file()


@pytest.mark.parametrize(
    ("query", "match", "name"),
    [
        (np.zeros((20, 30), np.uint8), None, "query_rgb"),
        (np.zeros((20, 30, 3), np.float32), None, "query_rgb"),
        (np.zeros((20, 30, 3), np.uint8), np.zeros((20, 30, 4), np.uint8), "match_rgb"),
        ([[1, 2, 3]], None, "query_rgb"),
    ],
)
def test_a_bad_image_is_a_value_error_naming_it(tmp_path, query, match, name):
    with pytest.raises(ValueError, match=f"{name} must be an HxWx3 uint8"):
        draw_match(tmp_path / "x.png", query, None, match, "t")
    assert not (tmp_path / "x.png").exists()


def _reply(**kw) -> dict:
    yaw = np.radians(3.1)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
    pose[:3, 3] = [0.31, 0.02, -1.2]
    reply = {
        "matches": [{"entry_id": 4, "place": 12, "similarity": 0.91, "score": 0.88}],
        "verified": True,
        "reason": None,
        "inliers": 18,
        "relative_pose": pose.tolist(),
        "place": 12,
        "place_from": "pose",
        "confidence": 0.97,
        "labels_from": "frame",
    }
    return reply | kw


def test_title_of_a_verified_reply():
    assert title_for(_reply()) == (
        "VERIFIED place 12 (pose) conf 0.97 | 18 inliers | t = (0.31, 0.02, -1.20) m yaw 3.1 deg | sim 0.91"
    )


def test_title_of_a_reply_that_is_not_verified():
    r = _reply(verified=False, reason="too_few_inliers", inliers=2, relative_pose=None, place=7)
    r["place_from"], r["confidence"] = "match", 0.12
    assert title_for(r).startswith("NOT VERIFIED (too_few_inliers) place 7 (match) conf 0.12 | 2 inliers | sim 0.91")
    # verification off, no calibration: the match's score, and the segmented query is said
    off = {"matches": [{"place": 5, "score": 0.6}], "verified": False, "reason": "off", "place": 5}
    assert title_for(off | {"labels_from": "segmenter"}) == (
        "NOT VERIFIED (verification off) place 5 score 0.60 | query segmented"
    )


def test_title_tolerates_missing_keys_and_nones():
    assert title_for({}) == "NOT VERIFIED"
    assert title_for({"verified": None, "place": None, "confidence": None, "relative_pose": [[1, 2]]}) == (
        "NOT VERIFIED"
    )
    assert title_for({"matches": [], "place": -1, "inliers": None}) == "NOT VERIFIED place -1"


def test_find_frame_by_an_entrys_metadata(tiny_world):
    from vpr.runtime.db_cli import _entry_metadata
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(tiny_world)
    want = ds[5]
    meta = _entry_metadata(want, None, "frame")  # what vpr-db build stores with the entry
    got = find_frame(ds, meta)
    assert got is not None and got.meta == want.meta and np.array_equal(got.rgb, want.rgb)
    index = viz._INDEX[ds][1]
    assert find_frame(ds, meta | {"source": "/elsewhere/rgb/000002.png"}).meta == want.meta  # built elsewhere
    assert viz._INDEX[ds][1] is index  # indexed once per dataset
    # a selection is a dataset of its own
    night = ds.select(conditions=["night"])
    assert find_frame(night, meta) is None
    assert len(viz._INDEX) >= 2
    # metadata without the keys, or of no frame
    assert find_frame(ds, {}) is None
    assert find_frame(ds, None) is None
    assert find_frame(ds, {"sequence": want.meta.sequence, "camera": want.meta.camera}) is None
    assert find_frame(ds, meta | {"index": 9999}) is None
    assert find_frame(ds, meta | {"index": "x"}) is None
    assert find_frame(ds, meta | {"index": str(want.meta.index)}).meta == want.meta
    alive = weakref.ref(ds)
    del ds, night, got
    gc.collect()
    assert alive() is None  # the index keeps no dataset alive
