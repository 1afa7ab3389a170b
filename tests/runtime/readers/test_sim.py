"""``SimDataset``: our own format, written by hand in the documented layout and read back."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from vpr.runtime.frame import Frame, Intrinsics
from vpr.runtime.readers import FrameRecord, SimDataset


def test_reads_every_field(sim_dataset) -> None:
    ds = SimDataset(sim_dataset.root)
    assert len(ds) == len(sim_dataset.frames) == 3
    assert ds.info["format"] == "graphvpr-sim" and ds.info["preset"] == "tiny"
    assert ds.sequences == ("t00-dawn-spring", "t01-night-winter")
    assert ds.conditions == ("dawn", "night")
    assert ds.cameras == ("forward", "left")
    for i, (record, want) in enumerate(zip(ds.records, sim_dataset.frames, strict=True)):
        assert isinstance(record, FrameRecord)
        frame = ds[i]
        assert isinstance(frame, Frame)
        rgb_path = sim_dataset.root / want.rel("rgb")
        assert record.rgb == rgb_path
        assert record.depth == sim_dataset.root / want.rel("depth")
        assert record.labels == sim_dataset.root / want.rel("labels")
        meta = frame.meta
        assert meta.source == str(rgb_path)
        assert (meta.sequence, meta.condition, meta.camera) == (want.sequence, want.condition, want.camera)
        assert (meta.index, meta.place) == (want.index, want.place)
        assert meta.position == pytest.approx(want.position)
        assert meta.extra == {"season": want.season}
        assert frame.intrinsics == Intrinsics(*want.intrinsics)
        np.testing.assert_array_equal(frame.rgb, want.rgb)
        np.testing.assert_array_equal(frame.labels, want.labels)
        assert frame.depth.dtype == np.float32 and frame.depth.shape == (6, 8)
        holes = want.depth_mm == 0
        np.testing.assert_array_equal(np.isnan(frame.depth), holes)
        np.testing.assert_allclose(frame.depth[~holes], want.depth_mm[~holes] / 1000.0, rtol=1e-6)
        assert frame.pose is not None and frame.pose.dtype == np.float64
        np.testing.assert_allclose(frame.pose, want.pose, atol=1e-6)  # row-major: rotations are not symmetric
        assert frame.size == (8, 6)


def test_iteration_and_negative_index(sim_dataset) -> None:
    ds = SimDataset(sim_dataset.root)
    frames = list(ds)
    assert [f.meta.camera for f in frames] == ["forward", "left", "forward"]
    assert ds[-1].meta.sequence == "t01-night-winter"
    with pytest.raises(IndexError):
        ds[3]


def test_select(sim_dataset) -> None:
    ds = SimDataset(sim_dataset.root)
    fwd = ds.select(cameras=["forward"])
    assert isinstance(fwd, SimDataset) and len(fwd) == 2
    assert {r.meta.camera for r in fwd.records} == {"forward"}
    assert len(ds.select(conditions={"night"})) == 1
    assert len(ds.select(conditions=["dawn"], cameras=["left"], sequences=["t00-dawn-spring"])) == 1
    assert len(ds) == 3  # the original is unchanged


def test_select_unknown_camera_lists_cameras(sim_dataset) -> None:
    ds = SimDataset(sim_dataset.root)
    with pytest.raises(ValueError, match="'rear'") as err:
        ds.select(cameras=["forward", "rear"])
    assert "'forward', 'left'" in str(err.value)
    with pytest.raises(ValueError, match=r"'day'.*'dawn', 'night'"):
        ds.select(conditions=["day"])


def _rewrite_json(root: Path, **changes: object) -> None:
    path = root / "dataset.json"
    info = json.loads(path.read_text())
    info.update(changes)
    path.write_text(json.dumps(info))


def test_wrong_format_name(sim_dataset) -> None:
    _rewrite_json(sim_dataset.root, format="something-else")
    with pytest.raises(ValueError, match=r"dataset\.json.*'something-else'.*'graphvpr-sim'"):
        SimDataset(sim_dataset.root)


def test_incomplete_dataset_is_refused(sim_dataset) -> None:
    _rewrite_json(sim_dataset.root, complete=False)
    with pytest.raises(ValueError, match="incomplete"):
        SimDataset(sim_dataset.root)


def test_unknown_format_version(sim_dataset) -> None:
    _rewrite_json(sim_dataset.root, format_version=2)
    with pytest.raises(ValueError, match="format_version 2"):
        SimDataset(sim_dataset.root)


def _edit_manifest(root: Path, line: int, column: str, value: str) -> None:
    path = root / "manifest.csv"
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    fields[header.index(column)] = value
    lines[line - 1] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")


def test_pose_with_15_numbers(sim_dataset) -> None:
    _edit_manifest(sim_dataset.root, 3, "pose", " ".join(["1"] * 15))
    with pytest.raises(ValueError, match=r"manifest\.csv, line 3, column 'pose'.*16 numbers, found 15"):
        SimDataset(sim_dataset.root)


def test_non_numeric_field(sim_dataset) -> None:
    _edit_manifest(sim_dataset.root, 2, "fx", "wide")
    with pytest.raises(ValueError, match=r"manifest\.csv, line 2, column 'fx'.*'wide'"):
        SimDataset(sim_dataset.root)


def test_missing_column(sim_dataset) -> None:
    path = sim_dataset.root / "manifest.csv"
    lines = [",".join(line.split(",")[:-1]) for line in path.read_text().splitlines()]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"manifest\.csv, line 1.*missing column pose"):
        SimDataset(sim_dataset.root)


def test_missing_image_file(sim_dataset) -> None:
    missing = sim_dataset.root / sim_dataset.frames[1].rel("labels")
    missing.unlink()
    ds = SimDataset(sim_dataset.root)  # listing does not open images
    ds[0]
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        ds[1]


def test_depth_of_wrong_bit_depth(sim_dataset) -> None:
    path = sim_dataset.root / sim_dataset.frames[0].rel("depth")
    cv2.imwrite(str(path), np.full((6, 8), 7, dtype=np.uint8))
    with pytest.raises(ValueError, match=f"wrong bit depth.*{re.escape(str(path))}.*expected 16-bit, found 8-bit"):
        SimDataset(sim_dataset.root)[0]


def test_image_of_wrong_size(sim_dataset) -> None:
    path = sim_dataset.root / sim_dataset.frames[2].rel("rgb")
    cv2.imwrite(str(path), np.zeros((5, 8, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match=f"wrong size.*{re.escape(str(path))}.*expected 8x6.*found 8x5"):
        SimDataset(sim_dataset.root)[2]


def test_missing_manifest(sim_dataset) -> None:
    (sim_dataset.root / "manifest.csv").unlink()
    with pytest.raises(FileNotFoundError, match=r"manifest\.csv"):
        SimDataset(sim_dataset.root)
