"""``write_rosbag2`` / ``write_rosbag1`` and ``vpr-data convert --to rosbag2|rosbag1`` (issue 15, item 5): a
traversal of ours written as a ROS bag with realsense2_camera's topics reads back through ``RosbagDataset``
with the same colour, depth within 1 mm, the same intrinsics and poses (1e-6), stamped at 10 Hz."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.runtime.readers import detect_format, open_dataset
from vpr.runtime.readers.cli import main
from vpr.runtime.readers.rosbag import RosbagDataset
from vpr.runtime.readers.rosbag_write import WRITE_TOPICS, write_rosbag1, write_rosbag2

START = 1_000_000_000.0


def _same(ours, back) -> None:
    assert isinstance(back, RosbagDataset) and len(back) == len(ours) == 8 and back.unpaired == 0
    assert back.topics.rgb == WRITE_TOPICS["rgb"] and back.topics.depth == WRITE_TOPICS["depth"]
    assert back.topics.info == WRITE_TOPICS["info"] and back.topics.pose == WRITE_TOPICS["pose"]
    for k, (a, b) in enumerate(zip(ours, back, strict=True)):
        assert np.array_equal(a.rgb, b.rgb)
        assert b.labels is None and b.intrinsics == a.intrinsics
        held = np.isfinite(a.depth) & (a.depth > 0) & (a.depth * 1000.0 < 65535.5)  # the most 16UC1 mm holds
        assert held.any()
        assert np.all(np.abs(b.depth[held] - a.depth[held]) <= 1e-3)
        assert np.all(np.isnan(b.depth[~held]))
        assert np.allclose(b.pose, a.pose, atol=1e-6)
        assert b.meta.stamp == pytest.approx(START + k / 10.0, abs=1e-6)  # 10 Hz
        assert b.meta.frame_id == "camera_color_optical_frame" and b.meta.place == -1


def test_a_traversal_of_ours_reads_back_the_same_from_a_ros2_bag(tiny_world: Path, tmp_path: Path) -> None:
    ours = open_dataset(tiny_world).select(conditions={"day"}, cameras={"forward"})
    out = write_rosbag2(ours, tmp_path / "day")
    assert out == tmp_path / "day" and (out / "metadata.yaml").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["day"]  # nothing left beside it
    assert detect_format(out) is RosbagDataset
    _same(ours, open_dataset(out, progress=False))


def test_a_traversal_of_ours_reads_back_the_same_from_a_ros1_bag(tiny_world: Path, tmp_path: Path) -> None:
    ours = open_dataset(tiny_world).select(conditions={"night"}, cameras={"forward"})
    out = write_rosbag1(ours, tmp_path / "night.bag")
    assert out.is_file() and [p.name for p in tmp_path.iterdir()] == ["night.bag"]
    _same(ours, open_dataset(out, progress=False))


def test_mcap_storage(tiny_world: Path, tmp_path: Path) -> None:
    ours = open_dataset(tiny_world).select(conditions={"day"}, cameras={"forward"})
    out = write_rosbag2(ours, tmp_path / "day", storage="mcap")
    assert any(p.suffix == ".mcap" for p in out.iterdir())
    _same(ours, open_dataset(out, progress=False))


@pytest.mark.parametrize("to", ["rosbag2", "rosbag1"])
def test_convert_writes_a_bag(to: str, tiny_world: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / ("rec.bag" if to == "rosbag1" else "rec")
    argv = ["convert", str(tiny_world), "--to", to, str(out), "--condition", "day", "--camera", "forward"]
    assert main([*argv, "--quiet"]) == 0
    said = capsys.readouterr().out
    assert f"wrote {out}: 8 frames, a ROS {to[-1]} bag" in said
    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "format:      rosbag (RosbagDataset)" in info and "frames:      8\n" in info


def _frame(k: int, fx: float = 10.0, pose: np.ndarray | None = None) -> Frame:
    rng = np.random.default_rng(k)
    depth = rng.uniform(0.5, 70.0, (6, 8)).astype(np.float32)
    depth[0, 0] = np.nan
    return Frame(
        rng.integers(0, 256, (6, 8, 3), dtype=np.uint8),
        depth,
        None,
        Intrinsics(fx, fx, 4, 3),
        pose=pose,
        meta=FrameMeta(source=f"frame-{k}.png"),
    )


def test_frames_without_poses_give_a_bag_without_a_pose_topic(tmp_path: Path) -> None:
    out = write_rosbag2([_frame(k) for k in range(3)], tmp_path / "rec", rate_hz=5.0, start=10.0)
    back = open_dataset(out, progress=False)
    assert len(back) == 3 and back.topics.pose is None and back[0].pose is None
    assert back.stamps == pytest.approx((10.0, 10.2, 10.4))
    far = back[1].depth[~np.isnan(back[1].depth)]
    assert far.size and far.max() <= 65.535  # deeper readings are no reading


def test_bad_input_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"frame 1 .*differs from frame 0"):
        write_rosbag2([_frame(0), _frame(1, fx=12.0)], tmp_path / "rec")
    with pytest.raises(ValueError, match="not a rotation matrix"):
        write_rosbag2([_frame(0, pose=np.diag([2.0, 1.0, 1.0, 1.0]))], tmp_path / "rec")
    with pytest.raises(ValueError, match="no frames"):
        write_rosbag2([], tmp_path / "rec")
    with pytest.raises(ValueError, match=r"\.bag file"):
        write_rosbag1([_frame(0)], tmp_path / "rec.db3")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "rec").mkdir()
    with pytest.raises(ValueError, match="exists"):
        write_rosbag2([_frame(0)], tmp_path / "rec")
