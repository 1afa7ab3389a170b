"""``SynthiaDataset``: the real SYNTHIA-SEQS frame (plus a written Depth and pose) and synthetic folders."""

from __future__ import annotations

import re
import shutil

import cv2
import numpy as np
import pytest

from vpr.runtime.classes import SYNTHIA_TO_OURS
from vpr.runtime.frame import Intrinsics
from vpr.runtime.readers import SynthiaDataset
from vpr.runtime.readers.synthia import condition_of, read_pose_file

REAL_LABEL_CLASSES = {0, 1, 2, 3, 5, 6, 7, 8, 9, 12}


# ------------------------------------------------------------------------------------ the real frame
def test_real_frame(real_synthia) -> None:
    ds = SynthiaDataset(real_synthia.root)
    assert len(ds) == 1
    frame = ds[0]
    meta = frame.meta
    assert meta.sequence == "SYNTHIA-SEQS-05-SPRING"
    assert meta.condition == "spring"
    assert meta.camera == "forward"
    assert meta.index == 0 and meta.place == 0
    assert meta.source == str(real_synthia.rgb)

    assert frame.rgb.shape == (760, 1280, 3) and frame.rgb.dtype == np.uint8
    bgr = cv2.imread(str(real_synthia.rgb), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(frame.rgb, bgr[:, :, ::-1])

    raw = cv2.imread(str(real_synthia.labels), cv2.IMREAD_UNCHANGED)
    table = np.zeros(65536, dtype=np.uint8)
    for src, dst in SYNTHIA_TO_OURS.items():
        table[src] = dst
    want = table[raw[:, :, 2]]
    np.testing.assert_array_equal(frame.labels, want)
    assert set(np.unique(frame.labels).tolist()) == {SYNTHIA_TO_OURS[c] for c in REAL_LABEL_CLASSES}

    holes = real_synthia.depth_cm == 0
    np.testing.assert_array_equal(np.isnan(frame.depth), holes)
    np.testing.assert_allclose(frame.depth[~holes], real_synthia.depth_cm[~holes] / 100.0, rtol=1e-6)

    assert not np.allclose(real_synthia.pose, real_synthia.pose.T)
    np.testing.assert_allclose(frame.pose, real_synthia.pose)
    assert meta.position == pytest.approx(tuple(real_synthia.pose[:3, 3]))
    assert frame.intrinsics == Intrinsics(532.740352, 532.740352, 640.0, 380.0)


def test_real_8bit_labels(real_synthia) -> None:
    raw = cv2.imread(str(real_synthia.labels), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(real_synthia.labels), raw.astype(np.uint8))
    with pytest.raises(
        ValueError,
        match=f"wrong bit depth.*{re.escape(str(real_synthia.labels))}.*expected 16-bit, found 8-bit",
    ):
        SynthiaDataset(real_synthia.root)[0]


def test_real_depth_of_another_size(real_synthia) -> None:
    cv2.imwrite(str(real_synthia.depth), np.ones((380, 640, 3), dtype=np.uint16))
    with pytest.raises(ValueError, match="depth and labels of different shapes") as err:
        SynthiaDataset(real_synthia.root)[0]
    assert str(real_synthia.depth) in str(err.value) and str(real_synthia.labels) in str(err.value)


def test_real_pose_with_15_numbers(real_synthia) -> None:
    real_synthia.pose_file.write_text(" ".join(["1.0"] * 15) + "\n")
    with pytest.raises(ValueError, match=f"{re.escape(str(real_synthia.pose_file))}.*expected 16 numbers, found 15"):
        SynthiaDataset(real_synthia.root)


def test_real_missing_depth_folder(real_synthia) -> None:
    shutil.rmtree(real_synthia.root / "Depth")
    with pytest.raises(FileNotFoundError, match=re.escape(str(real_synthia.root / "Depth" / "Stereo_Left" / "Omni_F"))):
        SynthiaDataset(real_synthia.root)


def test_real_missing_depth_file(real_synthia) -> None:
    real_synthia.depth.unlink()
    ds = SynthiaDataset(real_synthia.root)
    with pytest.raises(FileNotFoundError, match=re.escape(str(real_synthia.depth))):
        ds[0]


def test_real_without_pose_still_loads(real_synthia) -> None:
    shutil.rmtree(real_synthia.root / "CameraParams")
    frame = SynthiaDataset(real_synthia.root)[0]
    assert frame.pose is None and frame.meta.place == -1 and frame.meta.position is None


# ------------------------------------------------------------------------------------ synthetic folders
def test_collection_names_conditions_and_places(synthia_collection) -> None:
    ds = SynthiaDataset(synthia_collection)
    assert ds.sequences == ("SYNTHIA-SEQS-01-DAWN", "SYNTHIA-SEQS-02-NIGHT")
    assert ds.conditions == ("dawn", "night")
    assert ds.cameras == ("forward", "right-back")
    assert len(ds) == 12
    dawn = ds.select(sequences=["SYNTHIA-SEQS-01-DAWN"])
    # 15 m per frame horizontally (y is up and ignored), 20 m places; the right camera, 0.5 m aside,
    # takes the same places.
    for cam in ("forward", "right-back"):
        recs = [r for r in dawn.records if r.meta.camera == cam]
        assert [r.meta.index for r in recs] == [0, 1, 2]
        assert [r.meta.place for r in recs] == [0, 0, 1]
    night = ds.select(conditions=["night"])
    assert all(r.meta.place == -1 and r.pose is None for r in night.records)
    frame = night[0]
    assert frame.pose is None and frame.labels is not None
    # Intrinsics scale with the image size (16x10 instead of 1280x760).
    assert frame.intrinsics.as_tuple() == pytest.approx(
        (532.740352 * 16 / 1280, 532.740352 * 10 / 760, 640 * 16 / 1280, 380 * 10 / 760)
    )


def test_camera_filter_keeps_places(synthia_collection) -> None:
    ds = SynthiaDataset(synthia_collection, cameras=["right-back"])
    assert ds.cameras == ("right-back",)
    dawn = [r.meta.place for r in ds.records if r.meta.condition == "dawn"]
    assert dawn == [0, 0, 1]  # still referenced to the forward camera of the first sequence
    with pytest.raises(ValueError, match=r"'left'.*forward, right-back"):
        SynthiaDataset(synthia_collection, cameras=["left"])


def test_place_spacing(synthia_collection) -> None:
    ds = SynthiaDataset(synthia_collection / "SYNTHIA-SEQS-01-DAWN", cameras=["forward"], place_spacing=10.0)
    assert [r.meta.place for r in ds.records] == [0, 1, 3]


def test_pose_file_is_column_major(tmp_path) -> None:
    m = np.arange(16, dtype=np.float64).reshape(4, 4)
    m[3] = [0, 0, 0, 1]
    path = tmp_path / "000000.txt"
    path.write_text(" ".join(str(v) for v in m.ravel(order="F")))
    np.testing.assert_array_equal(read_pose_file(path), m)
    path.write_text(" ".join(str(v) for v in m.ravel(order="C")))  # row-major by mistake
    with pytest.raises(ValueError, match="0 0 0 1"):
        read_pose_file(path)


@pytest.mark.parametrize(
    ("name", "condition"),
    [
        ("SYNTHIA-SEQS-05-SPRING", "spring"),
        ("SYNTHIA-SEQS-01-DAWN", "dawn"),
        ("SYNTHIA-SEQS-02-NIGHT", "night"),
        ("SYNTHIA-SEQS-04-FOG", "fog"),
        ("SYNTHIA-SEQS-06-SOFTRAIN", "softrain"),
        ("my-copy", ""),
    ],
)
def test_condition_of(name: str, condition: str) -> None:
    assert condition_of(name) == condition


def test_empty_folder(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"RGB/Stereo_\*/Omni_\*"):
        SynthiaDataset(tmp_path)
