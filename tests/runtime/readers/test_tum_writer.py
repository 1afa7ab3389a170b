"""``write_tum`` / ``vpr-data convert --to tum`` and the reader options of the command lines (issue 15,
items 3 and 5): a traversal of ours written as a TUM RGB-D folder reads back with the same colour, depth
to 1/5000 m and the same poses; ``--intrinsics`` and ``--sync-ms`` reach the TUM reader and are an error,
naming the format, for a format that does not take them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.runtime.readers import open_dataset, open_frames, reader_kwargs
from vpr.runtime.readers.cli import main
from vpr.runtime.readers.tum import (
    MAX_DEPTH_M,
    WRITE_START,
    TumDataset,
    rotation_to_quaternion,
    tum_pose,
    write_tum,
)

TINY_INTRINSICS = "160,160,159.5,119.5"


def _frame(k: int, size: tuple[int, int] = (8, 6), fx: float = 10.0, pose: bool = True) -> Frame:
    w, h = size
    rng = np.random.default_rng(k)
    depth = rng.uniform(0.5, 12.0, (h, w)).astype(np.float32)
    depth[0, 0] = np.nan
    m = np.eye(4)
    m[:3, 3] = (k, 0.5 * k, 0.0)
    return Frame(
        rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        depth,
        None,
        Intrinsics(fx, fx, w / 2, h / 2),
        pose=m if pose else None,
        meta=FrameMeta(source=f"frame-{k}.png"),
    )


def test_a_traversal_of_ours_reads_back_the_same(tiny_world: Path, tmp_path: Path) -> None:
    ours = open_dataset(tiny_world).select(conditions={"day"}, cameras={"forward"})
    out = write_tum(ours, tmp_path / "tum-day")
    assert out == tmp_path / "tum-day"
    assert sorted(p.name for p in out.iterdir()) == ["depth", "depth.txt", "groundtruth.txt", "rgb", "rgb.txt"]
    back = open_frames(out, options={"intrinsics": TINY_INTRINSICS})  # as --intrinsics gives them
    assert isinstance(back, TumDataset) and len(back) == len(ours) == 8 and back.unpaired == 0
    for k, (a, b) in enumerate(zip(ours, back, strict=True)):
        assert np.array_equal(a.rgb, b.rgb)
        assert b.labels is None and b.intrinsics == a.intrinsics
        held = np.isfinite(a.depth) & (a.depth * 5000.0 < 65535.5)  # the most a TUM depth PNG holds
        assert np.all(np.abs(b.depth[held] - a.depth[held]) <= 1 / 5000 + 1e-6)
        assert np.all(np.isnan(b.depth[~held]))
        assert np.allclose(b.pose, a.pose, atol=1e-6)
        assert b.meta.stamp == pytest.approx(WRITE_START + k / 10.0, abs=1e-6)  # 10 Hz
        assert b.meta.frame_id is None and b.meta.place == -1 and b.meta.condition == ""
        assert b.meta.extra["stamp"] == f"{b.meta.stamp:.6f}"
    assert (~np.isfinite(back[0].depth)).mean() > (~np.isfinite(ours[0].depth)).mean()  # far depth dropped


def test_frame_meta_has_no_stamp_or_frame_id_by_default() -> None:
    assert FrameMeta().stamp is None and FrameMeta().frame_id is None
    assert FrameMeta(stamp=1.5, frame_id="camera_color_optical_frame").stamp == 1.5


def test_stamps_rate_and_depth_offset(tmp_path: Path) -> None:
    out = write_tum([_frame(k) for k in range(3)], tmp_path / "rec", start=100.0, rate_hz=4.0, depth_offset=0.005)
    assert [line for line in (out / "depth.txt").read_text().splitlines() if not line.startswith("#")] == [
        "100.005000 depth/100.005000.png",
        "100.255000 depth/100.255000.png",
        "100.505000 depth/100.505000.png",
    ]
    ds = TumDataset(out, intrinsics=(10, 10, 4, 3))
    assert ds.stamps == (100.0, 100.25, 100.5)
    assert "intrinsics fx,fy,cx,cy at 8x6: 10,10,4,3" in (out / "rgb.txt").read_text()
    assert len(TumDataset(out, intrinsics=(10, 10, 4, 3), max_difference=0.004)) == 0


def test_depth_beyond_the_format_is_no_reading(tmp_path: Path) -> None:
    f = _frame(0)
    depth = f.depth.copy()
    depth[1, :4] = (MAX_DEPTH_M, 13.2, 0.0, -1.0)
    f = Frame(f.rgb, depth, None, f.intrinsics, f.pose, f.meta)
    back = TumDataset(write_tum([f], tmp_path / "rec"), intrinsics=(10, 10, 4, 3))[0].depth
    assert back[1, 0] == pytest.approx(MAX_DEPTH_M) and np.isnan(back[1, 1:4]).all() and np.isnan(back[0, 0])


def test_frames_without_a_pose_have_no_groundtruth_line(tmp_path: Path) -> None:
    out = write_tum([_frame(0), _frame(1, pose=False), _frame(2)], tmp_path / "some")
    gt = [line for line in (out / "groundtruth.txt").read_text().splitlines() if not line.startswith("#")]
    assert [line.split()[0] for line in gt] == ["1000000000.000000", "1000000000.200000"]
    out = write_tum([_frame(0, pose=False)], tmp_path / "none")
    assert not (out / "groundtruth.txt").exists()
    assert TumDataset(out, intrinsics=(10, 10, 4, 3))[0].pose is None


def test_an_error_leaves_nothing_half_written(tmp_path: Path) -> None:
    def frames():
        yield _frame(0)
        yield _frame(1)
        yield _frame(2, fx=11.0)  # another camera

    with pytest.raises(ValueError, match=r"frame 2 \(frame-2.png\).*one camera"):
        write_tum(frames(), tmp_path / "rec")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match=r"frame 1.*differs"):
        write_tum([_frame(0), _frame(1, size=(6, 4))], tmp_path / "rec")
    with pytest.raises(ValueError, match="no frames"):
        write_tum([], tmp_path / "rec")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    with pytest.raises(ValueError, match="not an empty folder"):
        write_tum([_frame(0)], tmp_path / "full")
    (tmp_path / "empty").mkdir()
    assert write_tum([_frame(0)], tmp_path / "empty") == tmp_path / "empty"
    with pytest.raises(ValueError, match="rate_hz must be positive"):
        write_tum([_frame(0)], tmp_path / "r", rate_hz=0)


def test_rotation_to_quaternion_inverts_tum_pose() -> None:
    rng = np.random.default_rng(3)
    cases = [rng.normal(size=4) for _ in range(200)]
    cases += [np.eye(4)[i] for i in range(4)] + [np.array([1.0, 1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0, 1e-9])]
    for q in cases:
        r = tum_pose((0, 0, 0, *(q / np.linalg.norm(q))))[:3, :3]
        q2 = rotation_to_quaternion(r)
        assert math.isclose(float(np.linalg.norm(q2)), 1.0) and q2[3] >= 0
        assert np.allclose(tum_pose((0, 0, 0, *q2))[:3, :3], r, atol=1e-12)


# ------------------------------------------------------------------------------------ vpr-data and options
def test_vpr_data_convert_and_info_with_intrinsics(tiny_world: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "tum-night"
    argv = ["convert", str(tiny_world), "--to", "tum", str(out), "--condition", "night", "--camera", "forward"]
    assert main([*argv, "--quiet"]) == 0
    assert f"read it with --intrinsics {TINY_INTRINSICS}" in capsys.readouterr().out
    assert main(["info", str(out), "--intrinsics", TINY_INTRINSICS]) == 0
    text = capsys.readouterr().out
    assert "tum-rgbd (TumDataset)" in text and "frames:      8" in text and "320x240" in text
    assert main(["info", str(out), "--intrinsics", "freiburg1"]) == 0  # a TUM camera by name
    with pytest.raises(SystemExit) as e:
        main(["info", str(out)])  # a folder name without freiburgN: the intrinsics must be given
    assert e.value.code == 2 and "--intrinsics" in capsys.readouterr().err


def test_convert_needs_one_traversal_of_one_camera(tiny_world: Path, tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["convert", str(tiny_world), "--to", "tum", str(tmp_path / "x"), "--condition", "day"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "2 cameras (forward, left)" in err and "--camera" in err
    assert not (tmp_path / "x").exists()


def test_sync_ms_reaches_the_tum_reader(tmp_path: Path, capsys) -> None:
    out = write_tum([_frame(k) for k in range(4)], tmp_path / "rec", depth_offset=0.005)
    for sync, frames in (("2", 0), ("10", 4), (None, 4)):
        extra = [] if sync is None else ["--sync-ms", sync]
        assert main(["info", str(out), "--intrinsics", "10,10,4,3", *extra]) == 0
        assert f"frames:      {frames}\n" in capsys.readouterr().out
    for bad in ("0", "-3", "soon", "inf"):
        with pytest.raises(SystemExit) as e:
            main(["info", str(out), "--intrinsics", "10,10,4,3", "--sync-ms", bad])
        assert e.value.code == 2 and "--sync-ms takes a positive number of milliseconds" in capsys.readouterr().err


def test_reader_options_are_refused_where_the_format_takes_none(tiny_world: Path, capsys) -> None:
    for flag, value in (("--intrinsics", TINY_INTRINSICS), ("--sync-ms", "20")):
        with pytest.raises(SystemExit) as e:
            main(["info", str(tiny_world), flag, value])
        err = capsys.readouterr().err
        assert e.value.code == 2
        assert f"{flag} does not apply to {tiny_world}, a graphvpr-sim (SimDataset) folder" in err
        assert "it applies to rosbag, tum-rgbd folders" in err


def test_reader_kwargs_translates_for_the_format(tmp_path: Path) -> None:
    out = write_tum([_frame(0)], tmp_path / "rec")
    assert reader_kwargs(tmp_path / "missing", None) == {}  # no options: the folder is not looked at
    assert reader_kwargs(tmp_path / "missing", {"intrinsics": None, "sync_ms": None}) == {}
    assert reader_kwargs(out, {"intrinsics": "freiburg2", "sync_ms": 10}) == {
        "intrinsics": "freiburg2",
        "max_difference": 0.01,
    }
    with pytest.raises(ValueError, match="unknown reader options"):
        reader_kwargs(out, {"colour_space": "srgb"})
    with pytest.raises(ValueError, match=r"--rgb-topic does not apply to .* a tum-rgbd"):
        reader_kwargs(out, {"rgb_topic": "/camera/color/image_raw"})
    ds = open_frames(out, options={"intrinsics": "10,10,4,3"})
    with pytest.raises(ValueError, match="already open"):
        open_frames(ds, options={"sync_ms": 10})
    assert open_frames(ds, options={"sync_ms": None}) is ds


def test_millimetre_depth_holds_an_outdoor_range(tmp_path: Path, capsys) -> None:
    f = _frame(0)
    depth = f.depth.copy()
    depth[1, :3] = (30.0, 65.535, 70.0)
    f = Frame(f.rgb, depth, None, f.intrinsics, f.pose, f.meta)
    out = write_tum([f], tmp_path / "mm", depth_scale=1000)
    back = TumDataset(out, intrinsics=(10, 10, 4, 3), depth_scale=1000)[0].depth
    held = np.isfinite(depth) & (depth <= 65.535)
    assert np.all(np.abs(back[held] - depth[held]) <= 1 / 1000 + 1e-6) and np.isnan(back[1, 2])
    # read at TUM's scale, the same PNGs are 5 times too near: the scale is the reader's to be told
    assert TumDataset(out, intrinsics=(10, 10, 4, 3))[0].depth[1, 0] == pytest.approx(6.0)
    assert reader_kwargs(out, {"depth_scale": "1000"}) == {"depth_scale": 1000.0}
    with pytest.raises(ValueError, match="--depth-scale takes a positive number of depth units per metre"):
        reader_kwargs(out, {"depth_scale": "0"})
    with pytest.raises(ValueError, match="depth_scale must be a positive number"):
        write_tum([f], tmp_path / "bad", depth_scale=-1)
    assert not (tmp_path / "bad").exists()


def test_convert_with_millimetre_depth_says_how_to_read_it(tiny_world: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "tum-mm"
    argv = ["convert", str(tiny_world), "--to", "tum", str(out), "--condition", "day", "--camera", "forward"]
    assert main([*argv, "--tum-depth-scale", "1000", "--quiet"]) == 0
    assert f"read it with --intrinsics {TINY_INTRINSICS} --depth-scale 1000" in capsys.readouterr().out
    ours = open_dataset(tiny_world).select(conditions={"day"}, cameras={"forward"})[0].depth
    back = open_frames(out, options={"intrinsics": TINY_INTRINSICS, "depth_scale": "1000"})[0].depth
    held = np.isfinite(ours) & (ours <= 65.535)
    assert held.any() and np.nanmax(ours) > 13.2  # deeper than TUM's scale holds, all kept
    assert np.all(np.abs(back[held] - ours[held]) <= 1 / 1000 + 1e-6)
