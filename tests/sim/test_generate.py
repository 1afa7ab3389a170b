import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from vpr.runtime.readers import SimDataset, open_dataset
from vpr.sim.config import Variety, preset
from vpr.sim.contact import contact_sheet
from vpr.sim.generate import generate_dataset

pytest.importorskip("embreex")


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "ds"
    return generate_dataset(preset("tiny", seed=1), out, workers=2, progress=False)


def test_same_seed_same_bytes_whatever_the_worker_count(tiny, tmp_path):
    again = generate_dataset(preset("tiny", seed=1), tmp_path / "again", workers=1, progress=False)
    assert _digest(again) == _digest(tiny)
    other = generate_dataset(preset("tiny", seed=2), tmp_path / "other", workers=1, progress=False)
    assert _digest(other)["manifest.csv"] != _digest(tiny)["manifest.csv"]


def test_turned_cameras_and_another_lane_are_written_deterministically(tiny, tmp_path):
    cfg = preset("tiny", seed=1, cameras=("forward", "yaw30", "yaw-30"), conditions=("day", "day"), lanes=(0.0, 3.0))
    out = generate_dataset(cfg, tmp_path / "turned", workers=2, progress=False)
    again = generate_dataset(cfg, tmp_path / "again", workers=1, progress=False)
    assert _digest(again) == _digest(out)
    ds = open_dataset(out)
    assert set(ds.cameras) == {"forward", "yaw30", "yaw-30"}
    assert set(ds.sequences) == {"t00-day-summer", "t01-day-autumn-lane+3"}
    # The forward camera of the unchanged traversal writes the bytes it always wrote.
    old = _digest(tiny)
    new = _digest(out)
    for name, digest in new.items():
        if name.startswith("t00-day-summer/forward/"):
            assert old[name] == digest, name
    by_key = {(r.meta.sequence, r.meta.camera, r.meta.index): r for r in ds.records}
    for (seq, _cam, idx), r in by_key.items():
        fwd = by_key[(seq, "forward", idx)]
        assert r.meta.place == fwd.meta.place  # place labels do not depend on the camera
        np.testing.assert_allclose(r.pose_matrix()[:3, 3], fwd.pose_matrix()[:3, 3])
    meta = json.loads((out / "dataset.json").read_text())
    assert [s.get("lane_m", 0.0) for s in meta["sequences"]] == [0.0, 3.0]


def test_the_dataset_reads_back_with_ground_truth_places(tiny):
    ds = open_dataset(tiny)
    assert isinstance(ds, SimDataset)
    cfg = preset("tiny", seed=1)
    assert len(ds) == cfg.num_frames
    assert set(ds.conditions) == {"day", "night"}
    assert set(ds.cameras) == {"forward", "left"}
    # Same frame index -> same place, for every sequence and camera; every place seen by all of them.
    by_index: dict[int, set[int]] = {}
    for r in ds.records:
        by_index.setdefault(r.meta.index, set()).add(r.meta.place)
    assert all(len(p) == 1 for p in by_index.values())
    for seq in ds.sequences:
        for cam in ds.cameras:
            places = {r.meta.place for r in ds.records if r.meta.sequence == seq and r.meta.camera == cam}
            assert places == set(range(cfg.num_places))
    frame = ds[0]
    assert frame.rgb.shape == (240, 320, 3)
    assert frame.labels is not None and frame.labels.max() < 18
    valid = np.isfinite(frame.depth)
    assert 0.3 < valid.mean() < 1.0  # sky and holes are invalid, most of the rest reads
    assert np.nanmax(frame.depth) <= cfg.depth.max_range + 1.0
    assert len(np.unique(frame.labels)) >= 5  # a street scene, not a blank image


def test_night_is_darker_than_day_at_the_same_place(tiny):
    ds = open_dataset(tiny)
    day = [i for i, r in enumerate(ds.records) if r.meta.condition == "day" and r.meta.camera == "forward"]
    night = [i for i, r in enumerate(ds.records) if r.meta.condition == "night" and r.meta.camera == "forward"]
    assert np.mean([ds[i].rgb.mean() for i in night]) < 0.6 * np.mean([ds[i].rgb.mean() for i in day])


def test_dataset_json_records_the_full_config(tiny):
    meta = json.loads((tiny / "dataset.json").read_text())
    assert meta["format"] == "graphvpr-sim" and meta["complete"] is True
    assert meta["config"]["seed"] == 1
    assert [s["name"] for s in meta["sequences"]] == ["t00-day-summer", "t01-night-autumn"]
    assert len(meta["classes"]) == 18


def test_refuses_to_write_into_a_foreign_folder(tmp_path):
    (tmp_path / "precious.txt").write_text("keep me")
    with pytest.raises(ValueError, match="refusing to write"):
        generate_dataset(preset("tiny"), tmp_path, workers=1, progress=False)
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def test_contact_sheet_draws_a_place(tiny, tmp_path):
    out = contact_sheet(tiny, tmp_path / "sheet.png", place=1)
    import cv2

    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 600
    with pytest.raises(ValueError, match=r"places run 0\.\.3"):
        contact_sheet(tiny, tmp_path / "x.png", place=99)


def test_an_rgbd_only_dataset_has_the_same_images_and_no_labels(tiny, tmp_path):
    out = generate_dataset(
        preset("tiny", seed=1, labels=False, cameras=("forward",)), tmp_path / "rgbd", workers=1, progress=False
    )
    assert not list(out.rglob("labels"))  # no label folders at all
    ds, full = open_dataset(out), open_dataset(tiny).select(cameras={"forward"})
    assert not ds.has_labels and full.has_labels and len(ds) == len(full)
    a, b = ds[3], full[3]
    assert a.labels is None and b.labels is not None
    np.testing.assert_array_equal(a.rgb, b.rgb)  # the same rendering, only the label images left out
    np.testing.assert_array_equal(np.isnan(a.depth), np.isnan(b.depth))
    assert a.meta.place == b.meta.place
    assert contact_sheet(out, tmp_path / "sheet.png").stat().st_size > 0


def test_a_world_with_variety_is_written_deterministically_and_differs(tiny, tmp_path):
    cfg = preset("tiny", seed=1, variety=Variety())
    out = generate_dataset(cfg, tmp_path / "varied", workers=2, progress=False)
    again = generate_dataset(cfg, tmp_path / "again", workers=1, progress=False)
    assert _digest(again) == _digest(out)
    old, new = _digest(tiny), _digest(out)
    images = [name for name in new if name.endswith(".png") and "contact" not in name]
    assert images and all(new[name] != old[name] for name in images)
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["config"]["world"]["block"] == cfg.world.block != preset("tiny").world.block
    assert SimDataset(out).records[0].meta.place == SimDataset(tiny).records[0].meta.place
