"""``AirsimDataset``: a small X-View AirSim folder (cameras forward, downward) in the documented layout."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from vpr.runtime.classes import CLASS_IDS
from vpr.runtime.frame import Intrinsics
from vpr.runtime.readers import AirsimDataset
from vpr.runtime.readers.airsim import waypoint_pose


def test_listing_and_places(airsim_dataset) -> None:
    ds = AirsimDataset(airsim_dataset.root)
    assert len(ds) == 2 * airsim_dataset.frames
    assert ds.cameras == ("downward", "forward")
    assert ds.conditions == ("",)
    assert ds.sequences == ("airsim_flight",)
    # 4 m steps, 10 m places; frames sorted numerically (rgb_10 last, not after rgb_1).
    want = [0, 0, 0, 1, 1, 2, 2, 2, 3, 3, 4]
    for cam in ("forward", "downward"):
        recs = [r for r in ds.records if r.meta.camera == cam]
        assert [r.meta.index for r in recs] == list(range(11))
        assert [r.meta.place for r in recs] == want  # downward, 30 m higher, gets the same places
    fwd = ds.select(cameras=["forward"])
    assert fwd.records[10].rgb.name == "rgb_10.png"
    assert fwd.records[10].meta.position == (40.0, 0.0, 2.0)


def test_place_spacing(airsim_dataset) -> None:
    ds = AirsimDataset(airsim_dataset.root, place_spacing=20.0)
    assert [r.meta.place for r in ds.records if r.meta.camera == "forward"] == [
        0,
        0,
        0,
        0,
        0,
        1,
        1,
        1,
        1,
        1,
        2,
    ]


def test_pixels(airsim_dataset) -> None:
    ds = AirsimDataset(airsim_dataset.root).select(cameras=["forward"])
    frame = ds[3]
    np.testing.assert_array_equal(frame.rgb, airsim_dataset.rgb["forward"][3])
    raw = airsim_dataset.depth["forward"][3].astype(np.float64)
    holes = raw == 0
    np.testing.assert_array_equal(np.isnan(frame.depth), holes)
    np.testing.assert_allclose(frame.depth[~holes], raw[~holes] * 100.0 / 256.0, rtol=1e-6)
    ids = airsim_dataset.labels["forward"][3]
    assert frame.labels is not None
    assert np.all(frame.labels[ids == 7] == CLASS_IDS["vegetation"])
    assert np.all(frame.labels[ids == 1] == CLASS_IDS["road"])
    assert np.all(frame.labels[ids == 3] == CLASS_IDS["car"])
    assert np.all(frame.labels[ids == 10] == CLASS_IDS["void"])
    # 64x36 is 1/16 of 1024x576: the intrinsics scale with it.
    assert frame.intrinsics == Intrinsics(32.0, 32.0, 32.0, 18.0)


def test_single_channel_labels(airsim_dataset) -> None:
    path = airsim_dataset.root / "GT" / "LABELS" / "forward" / "segmentation_label_0.png"
    ids = np.full((36, 64), 7, dtype=np.uint8)
    ids[:, :10] = 1
    cv2.imwrite(str(path), ids)
    frame = AirsimDataset(airsim_dataset.root).select(cameras=["forward"])[0]
    assert set(np.unique(frame.labels).tolist()) == {CLASS_IDS["vegetation"], CLASS_IDS["road"]}


def test_full_size_intrinsics(tmp_path) -> None:
    root = tmp_path / "big"
    (root / "RGB" / "forward").mkdir(parents=True)
    (root / "Depth" / "forward").mkdir(parents=True)
    (root / "GT" / "LABELS" / "forward").mkdir(parents=True)
    cv2.imwrite(str(root / "RGB" / "forward" / "rgb_0.png"), np.zeros((576, 1024, 3), dtype=np.uint8))
    cv2.imwrite(str(root / "Depth" / "forward" / "depth_0.png"), np.full((576, 1024), 9, dtype=np.uint8))
    cv2.imwrite(str(root / "GT" / "LABELS" / "forward" / "segmentation_label_0.png"), np.zeros((576, 1024), np.uint8))
    (root / "waypoints.csv").write_text("1,2,3,1,0,0,0\n")  # the single shared file
    frame = AirsimDataset(root)[0]
    assert frame.intrinsics == Intrinsics(512.0, 512.0, 512.0, 288.0)
    assert frame.depth[0, 0] == pytest.approx(9 * 100 / 256)


def test_identity_quaternion_pose(airsim_dataset) -> None:
    pose = AirsimDataset(airsim_dataset.root).select(cameras=["forward"])[2].pose
    assert pose is not None
    np.testing.assert_allclose(pose[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)  # optical axis: world +x
    np.testing.assert_allclose(pose[:3, 0], [0.0, -1.0, 0.0], atol=1e-12)  # image x (right): world -y
    np.testing.assert_allclose(pose[:3, 1], [0.0, 0.0, -1.0], atol=1e-12)  # image y (down): world -z
    np.testing.assert_allclose(pose[:3, 3], [8.0, 0.0, 2.0])
    np.testing.assert_allclose(pose[3], [0, 0, 0, 1])


def test_downward_camera_looks_down(airsim_dataset) -> None:
    pose = AirsimDataset(airsim_dataset.root).select(cameras=["downward"])[0].pose
    assert pose is not None
    np.testing.assert_allclose(pose[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)


def test_yaw_turns_the_optical_axis() -> None:
    # yaw 90 degrees left (about world z): body forward -> world +y.
    c = np.cos(np.pi / 4)
    pose = waypoint_pose((0.0, 0.0, 0.0, c, 0.0, 0.0, c))
    np.testing.assert_allclose(pose[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)


def test_row_with_six_numbers(airsim_dataset) -> None:
    path = airsim_dataset.root / "waypoints_forward.csv"
    lines = path.read_text().splitlines()
    lines[4] = "12.0,0.0,2.0,1.0,0.0,0.0"  # line 5 of the file (line 1 is the header)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=re.escape(str(path)) + r", line 5.*expected 7 numbers, found 6"):
        AirsimDataset(airsim_dataset.root)


def test_16bit_depth(airsim_dataset) -> None:
    path = airsim_dataset.root / "Depth" / "forward" / "depth_1.png"
    cv2.imwrite(str(path), np.full((36, 64), 1000, dtype=np.uint16))
    ds = AirsimDataset(airsim_dataset.root).select(cameras=["forward"])
    with pytest.raises(ValueError, match=f"wrong bit depth.*{re.escape(str(path))}.*expected 8-bit, found 16-bit"):
        ds[1]


def test_depth_and_labels_of_different_shapes(airsim_dataset) -> None:
    path = airsim_dataset.root / "Depth" / "forward" / "depth_0.png"
    cv2.imwrite(str(path), np.full((18, 32), 5, dtype=np.uint8))
    with pytest.raises(ValueError, match="depth and labels of different shapes"):
        AirsimDataset(airsim_dataset.root).select(cameras=["forward"])[0]


def test_too_few_waypoints(airsim_dataset) -> None:
    path = airsim_dataset.root / "waypoints_downward.csv"
    path.write_text("\n".join(path.read_text().splitlines()[:5]) + "\n")
    with pytest.raises(ValueError, match=r"5 rows.*rgb_10\.png"):
        AirsimDataset(airsim_dataset.root)


def test_several_waypoints_files_without_a_match(airsim_dataset) -> None:
    root = airsim_dataset.root
    (root / "waypoints_downward.csv").rename(root / "waypoints_a.csv")
    (root / "waypoints_b.csv").write_text("0,0,0,1,0,0,0\n")
    with pytest.raises(ValueError, match=r"waypoints_a\.csv, waypoints_b\.csv"):
        AirsimDataset(root)


def test_shared_waypoints_file_fallback(airsim_dataset) -> None:
    root = airsim_dataset.root
    (root / "waypoints_downward.csv").rename(root / "waypoints.csv")
    ds = AirsimDataset(root)
    down = [r for r in ds.records if r.meta.camera == "downward"]
    assert down[1].meta.position == (4.0, 0.0, 32.0)


def test_missing_waypoints(airsim_dataset) -> None:
    for p in airsim_dataset.root.glob("waypoints*.csv"):
        p.unlink()
    with pytest.raises(FileNotFoundError, match=r"waypoints_downward\.csv"):
        AirsimDataset(airsim_dataset.root)


def test_zero_padded_frame_numbers(airsim_dataset) -> None:
    root = airsim_dataset.root
    for folder, prefix in (
        ("RGB/forward", "rgb_"),
        ("Depth/forward", "depth_"),
        ("GT/LABELS/forward", "segmentation_label_"),
    ):
        (root / folder / f"{prefix}7.png").rename(root / folder / f"{prefix}07.png")
    ds = AirsimDataset(root).select(cameras=["forward"])
    record = ds.records[7]
    assert record.meta.index == 7 and record.rgb.name == "rgb_07.png"
    assert record.meta.position == (28.0, 0.0, 2.0)
    np.testing.assert_array_equal(ds[7].rgb, airsim_dataset.rgb["forward"][7])
