"""``vpr-db build`` / ``eval`` on recordings: poses, no place ids (issue 15, item 4).

A recording here is a tiny TUM RGB-D folder written in the documented layout (``docs/formats.md``): six
64x48 frames of coloured blocks (each frame its own), the camera 12 m further along x at every frame, so
that a frame's own pose is the only one within 5 m of it. The query recordings are copies of the same
images with other ground truth: shifted 3 m along y, some frames turned 30 degrees about the vertical,
the last frame without a pose. The shipped model and segmenter do the work (TUM frames have no labels).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from vpr.runtime import default_model_path
from vpr.runtime.db_cli import build_db, evaluate_db, main, places_from_poses, resolve_truth
from vpr.runtime.frame import Frame, FrameMeta
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.runtime.readers.base import Dataset, FrameRecord

T0 = 1305031100.0
WIDTH, HEIGHT = 64, 48
FRAMES = 6
STEP_M = 12.0
FOLDER = "rgbd_dataset_freiburg1_walk"


def stamp(i: int, dt: float = 0.0) -> str:
    return f"{T0 + i / 30 + dt:.6f}"


def imwrite(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image), path


@dataclass(frozen=True)
class Trajectory:
    """Frame i's ground truth: at (STEP_M * i, shift_y, 0), turned ``yaw_deg[i]`` about z; frames in
    ``missing`` have no ground-truth sample (and so no pose, when they are the last ones)."""

    shift_y: float = 0.0
    yaw_deg: tuple[float, ...] = (0.0,) * FRAMES
    missing: tuple[int, ...] = ()


def write_recording(root: Path, traj: Trajectory = Trajectory(), groundtruth: bool = True) -> Path:
    """A TUM folder of the FRAMES frames (the same images whatever the trajectory)."""
    rng = np.random.default_rng(7)
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(FRAMES):
        bgr = np.full((HEIGHT, WIDTH, 3), 40 * i, np.uint8)
        depth = np.full((HEIGHT, WIDTH), 5000 * (2 + i), np.uint16)  # 2 m + i
        for _ in range(8):
            x, y = int(rng.integers(0, WIDTH - 8)), int(rng.integers(0, HEIGHT - 8))
            w, h = (int(v) for v in rng.integers(6, 30, 2))
            bgr[y : y + h, x : x + w] = rng.integers(0, 256, 3)
            depth[y : y + h, x : x + w] = int(rng.integers(5000, 40000))
        imwrite(root / "rgb" / f"{stamp(i)}.png", bgr)
        imwrite(root / "depth" / f"{stamp(i, 0.001)}.png", depth)
        rgb_lines.append(f"{stamp(i)} rgb/{stamp(i)}.png")
        depth_lines.append(f"{stamp(i, 0.001)} depth/{stamp(i, 0.001)}.png")
        if i not in traj.missing:
            half = math.radians(traj.yaw_deg[i]) / 2
            q = (0.0, 0.0, math.sin(half), math.cos(half))
            gt_lines.append(" ".join([stamp(i), f"{STEP_M * i:.6f}", f"{traj.shift_y:.6f}", "0.0", *map(str, q)]))
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if groundtruth:
        (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return root


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    return write_recording(tmp_path / "map" / FOLDER)


def build(recording: Path, db: Path, *extra: str) -> int:
    return main(["build", str(recording), "--out", str(db), "--quiet", *extra])


def evaluate(queries: Path, db: Path, capsys, *extra: str) -> dict:
    assert main(["eval", str(queries), "--db", str(db), "--json", "--quiet", *extra]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


# ----------------------------------------------------------------------------------------- build
def test_a_recording_is_built_into_places_from_its_poses(recording: Path, tmp_path: Path, capsys) -> None:
    db = tmp_path / "places.npz"
    assert build(recording, db) == 0
    captured = capsys.readouterr()
    assert "6 frames without a place label got places from their poses" in captured.err
    places = PlaceDB.load(db)
    # 12 m apart, a place every 5 m of camera path: arc 0, 12, ..., 60 -> stretches 0, 2, 4, 7, 9, 12 -> 0..5
    assert places.places.tolist() == [0, 1, 2, 3, 4, 5] and places.has_pose.all()
    np.testing.assert_allclose(places.poses[:, 0, 3], STEP_M * np.arange(FRAMES), atol=1e-6)
    meta = places.metadata
    assert all(m["place_from"] == "pose" and m["labels"].startswith("segmenter ") for m in meta)
    assert [m["stamp"] for m in meta] == [stamp(i) for i in range(FRAMES)] and meta[0]["sequence"] == FOLDER
    # a coarser spacing: one place for the whole recording; --append numbers a second one after it
    assert build(recording, db, "--force", "--place-spacing", "100") == 0
    assert PlaceDB.load(db).places.tolist() == [0] * FRAMES
    assert build(recording, db, "--append", "--place-spacing", "100") == 0
    assert PlaceDB.load(db).places.tolist() == [0] * FRAMES + [1] * FRAMES


def test_frames_without_a_pose_are_skipped_and_counted(tmp_path: Path, capsys) -> None:
    rec = write_recording(tmp_path / FOLDER, Trajectory(missing=(5,)))  # the last frame: after the ground truth
    db = tmp_path / "places.npz"
    assert build(rec, db) == 0
    assert "skipped 1 frames with neither a place label nor a pose" in capsys.readouterr().err
    assert len(PlaceDB.load(db)) == FRAMES - 1


def test_places_from_poses_numbers_each_unit_after_the_previous_one() -> None:
    def record(seq: str, x: float | None, place: int = -1) -> FrameRecord:
        pose = None if x is None else _pose_at(x)
        return FrameRecord(
            FrameMeta(sequence=seq, camera="forward", place=place), Path("c.png"), Path("d.png"), pose=pose
        )

    ds = _Listed(
        [
            record("a", 0.0),
            record("a", 3.0),
            record("a", None),
            record("a", 6.5),
            record("b", 0.0, place=3),
            record("b", 1.0),
        ]
    )
    assert places_from_poses(ds, 5.0, first=10).tolist() == [10, 10, -1, 11, -1, 12]
    assert places_from_poses(ds, 2.0).tolist() == [0, 1, -1, 2, -1, 3]  # stretches 0, 1, 3 of "a": 0, 1, 2
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="--place-spacing must be a positive"):
            places_from_poses(ds, bad)


def _pose_at(x: float) -> tuple[float, ...]:
    m = np.eye(4)
    m[0, 3] = x
    return tuple(m.ravel().tolist())


class _Listed(Dataset):
    """Records only (``places_from_poses`` and ``resolve_truth`` never load a frame)."""

    def __init__(self, records: list[FrameRecord]) -> None:
        super().__init__(".", records)

    def load(self, record: FrameRecord) -> Frame:  # pragma: no cover - not called
        raise AssertionError("no frame is loaded")


class _Labelled(Dataset):
    """A recording with place ids given to some of its frames (-1: none)."""

    def __init__(self, inner: Dataset, places: list[int]) -> None:
        records = [replace(r, meta=replace(r.meta, place=p)) for r, p in zip(inner.records, places, strict=True)]
        super().__init__(inner.root, records)
        self.inner = inner

    def load(self, record: FrameRecord) -> Frame:
        return self.inner.load(record)


def test_place_ids_are_kept_and_compared_where_frames_have_them(recording: Path, tmp_path: Path, capsys) -> None:
    model, db = default_model_path(), tmp_path / "places.npz"
    labelled = _Labelled(open_dataset(recording), [0, 0, 1, 1, 2, 2])
    build_db(labelled, db, model, progress=False)
    places = PlaceDB.load(db)
    assert places.places.tolist() == [0, 0, 1, 1, 2, 2] and not any("place_from" in m for m in places.metadata)
    m = evaluate_db(labelled, db, model, progress=False)
    assert m["truth"] == "place" and m["tolerance_m"] is None and m["recall@1"] == 1.0 and m["queries"] == 6
    # half the frames without place ids: theirs are made from the poses, after the dataset's own ids
    mixed = _Labelled(open_dataset(recording), [0, 0, 1, -1, -1, -1])
    build_db(mixed, db, model, progress=False, force=True)
    places = PlaceDB.load(db)
    assert places.places.tolist() == [0, 0, 1, 2, 3, 4]
    assert ["place_from" in m for m in places.metadata] == [False] * 3 + [True] * 3
    capsys.readouterr()
    # auto: the database's ids were partly made up from poses, so the queries are judged by pose
    assert evaluate_db(mixed, db, model, progress=False)["truth"] == "pose"
    m = evaluate_db(mixed, db, model, progress=False, truth="place")
    assert m["truth"] == "place" and m["queries"] == 3 and m["queries_left_out"] == 3 and m["recall@1"] == 1.0


def test_a_recording_without_poses_is_refused(tmp_path: Path, capsys) -> None:
    rec = write_recording(tmp_path / FOLDER, groundtruth=False)
    out = tmp_path / "places.npz"
    assert build(rec, out) == 2
    err = capsys.readouterr().err
    assert "none of the 6 frames has a place label or a pose; nothing to enroll" in err and not out.exists()
    assert build(rec, out, "--place-spacing", "0") == 2
    assert "--place-spacing must be a positive" in capsys.readouterr().err
    with pytest.raises(ValueError, match="place label or a pose"):
        build_db(rec, out, default_model_path(), progress=False)


# ----------------------------------------------------------------------------------------- eval
def test_eval_of_a_recording_counts_matches_by_pose(recording: Path, tmp_path: Path, capsys) -> None:
    db = tmp_path / "places.npz"
    assert build(recording, db) == 0
    capsys.readouterr()
    # the map's own frames: each finds itself, and only its own pose is within 5 m (the others are 12 m away)
    m = evaluate(recording, db, capsys)
    assert m["truth"] == "pose" and m["tolerance_m"] == 5.0 and m["tolerance_deg"] is None
    assert m["recall@1"] == 1.0 and m["queries"] == FRAMES and m["queries_left_out"] == 0
    assert m["queries_with_place_in_db"] == FRAMES and m["pr_auc"] == pytest.approx(1.0)
    assert m["recall@100%precision"] == 1.0
    # the same in place ids would need --truth place, which a recording cannot give
    assert main(["eval", str(recording), "--db", str(db), "--quiet", "--truth", "place"]) == 2
    assert "none of the 6 query frames has a place label; 6 of them have poses: use --truth pose" in (
        capsys.readouterr().err
    )

    # another recording of the same images: 3 m to the side, frames 1 and 3 turned 30 degrees, the last one
    # after the end of the ground truth (no pose: left out and counted)
    yaw = (0.0, 30.0, 0.0, 30.0, 0.0, 0.0)
    shifted = write_recording(tmp_path / "query" / FOLDER, Trajectory(shift_y=3.0, yaw_deg=yaw, missing=(5,)))
    m = evaluate(shifted, db, capsys)
    assert m["truth"] == "pose" and m["queries"] == FRAMES - 1 and m["queries_left_out"] == 1
    assert m["recall@1"] == 1.0 and m["queries_with_place_in_db"] == FRAMES - 1
    # 3 m is beyond a 2 m tolerance for every query: no query has a match in the map, which is an error
    assert main(["eval", str(shifted), "--db", str(db), "--quiet", "--tolerance-m", "2"]) == 2
    assert "no database entry is within 2 m of any of the 5 queries' poses" in capsys.readouterr().err
    # rotations checked: the two turned frames have no entry within 20 degrees, so their top-1 is wrong and
    # they are not positives of the PR curve either
    m = evaluate(shifted, db, capsys, "--tolerance-deg", "20")
    assert (
        m["tolerance_deg"] == 20.0 and m["recall@1"] == pytest.approx(3 / 5) and m["recall@10"] == pytest.approx(3 / 5)
    )
    assert m["queries_with_place_in_db"] == 3
    # within 40 degrees they are right again; and the embedding alone (no verification) agrees
    assert evaluate(shifted, db, capsys, "--tolerance-deg", "40")["recall@1"] == 1.0
    off = evaluate(shifted, db, capsys, "--tolerance-deg", "20", "--no-verify")
    assert off["verification"] is False and off["recall@1"] == pytest.approx(3 / 5)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--tolerance-m", "0"], "the pose tolerance must be a positive number of metres, got 0.0"),
        (["--tolerance-m", "-3"], "the pose tolerance must be a positive number of metres"),
        (["--tolerance-deg", "0"], "the rotation tolerance must be degrees in (0, 180]"),
        (["--tolerance-deg", "270"], "the rotation tolerance must be degrees in (0, 180]"),
    ],
)
def test_bad_tolerances_are_cli_errors(recording: Path, tmp_path: Path, capsys, extra, message) -> None:
    assert main(["eval", str(recording), "--db", str(tmp_path / "never-read.npz"), "--quiet", *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vpr-db: error: ") and message in err


def test_auto_truth_picks_pose_where_place_ids_cannot_be_compared() -> None:
    with_place_and_pose = _Listed([FrameRecord(FrameMeta(place=2), Path("c"), Path("d"), pose=_pose_at(0.0))])
    pose_only = _Listed([FrameRecord(FrameMeta(), Path("c"), Path("d"), pose=_pose_at(0.0))])
    place_only = _Listed([FrameRecord(FrameMeta(place=2), Path("c"), Path("d"))])
    neither = _Listed([FrameRecord(FrameMeta(), Path("c"), Path("d"))])
    labelled, from_poses = PlaceDB(2, "m"), PlaceDB(2, "m")
    labelled.add([[1.0, 0.0]], [2], metadata=[{"index": 0}])
    from_poses.add([[1.0, 0.0]], [0], metadata=[{"index": 0, "place_from": "pose"}])
    assert resolve_truth("auto", with_place_and_pose, labelled) == "place"  # our simulator's data: unchanged
    assert resolve_truth("auto", with_place_and_pose, from_poses) == "pose"  # ids made up by build: not comparable
    assert resolve_truth("auto", pose_only, labelled) == "pose"
    assert resolve_truth("auto", place_only, from_poses) == "place"
    assert resolve_truth("place", with_place_and_pose, from_poses) == "place"  # asked for explicitly
    with pytest.raises(ValueError, match="none of the 1 query frames has a place label; nothing to evaluate"):
        resolve_truth("auto", neither, labelled)
    with pytest.raises(ValueError, match="none of the 1 query frames has a pose, which --truth pose needs"):
        resolve_truth("pose", place_only, labelled)
    with pytest.raises(ValueError, match="unknown ground truth 'gps'; valid: auto, place, pose"):
        resolve_truth("gps", pose_only, labelled)
