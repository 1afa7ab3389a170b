"""``vpr-db build`` + ``vpr-db eval --truth pose`` on ROS 2 bags converted from the tiny world
(``vpr-data convert --to rosbag2``; issue 15, items 1, 3 and 5): the bags' topic flags reach the reader,
and are an error naming the format for our simulator's folders. The shipped model and segmenter do the
work (a bag has no labels)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("rosbags")

from vpr.runtime.db_cli import main as db_main
from vpr.runtime.placedb import PlaceDB

TOPICS = [
    "--rgb-topic",
    "/camera/color/image_raw",
    "--depth-topic",
    "/camera/aligned_depth_to_color/image_raw",
    "--info-topic",
    "/camera/color/camera_info",
    "--pose-topic",
    "/camera/pose",
]


@pytest.fixture(scope="module")
def bags(tiny_recordings) -> dict[str, Path]:
    return tiny_recordings("rosbag2")


def test_a_night_bag_is_found_against_a_day_bags_map(bags, tmp_path: Path, capsys) -> None:
    db = tmp_path / "map.npz"
    argv = ["build", str(bags["day"]), *TOPICS, "--sync-ms", "20", "--out", str(db)]
    assert db_main([*argv, "--quiet"]) == 0
    assert "8 entries" in capsys.readouterr().out
    entries = PlaceDB.load(db).metadata
    assert all(m["place_from"] == "pose" and "stamp" in m for m in entries)
    argv = ["eval", str(bags["night"]), "--db", str(db), *TOPICS, "--truth", "pose"]
    assert db_main([*argv, "--json", "--quiet"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["truth"] == "pose" and m["queries"] == 8 and m["queries_left_out"] == 0
    assert m["recall@1"] >= 0.75


def test_without_flags_the_topics_are_found_by_type(bags, tmp_path: Path, capsys) -> None:
    db = tmp_path / "map.npz"
    assert db_main(["build", str(bags["day"]), "--out", str(db), "--quiet"]) == 0
    assert "8 entries" in capsys.readouterr().out


def test_a_missing_topic_is_an_error_naming_it(bags, tmp_path: Path, capsys) -> None:
    argv = ["build", str(bags["day"]), "--rgb-topic", "/nope", "--out", str(tmp_path / "m.npz"), "--quiet"]
    assert db_main(argv) == 2
    assert "/nope" in capsys.readouterr().err
    assert not (tmp_path / "m.npz").exists()


def test_a_bag_flag_on_our_format_names_the_format(tiny_world: Path, tmp_path: Path, capsys) -> None:
    argv = ["build", str(tiny_world), "--pose-topic", "/camera/pose", "--out", str(tmp_path / "m.npz"), "--quiet"]
    assert db_main(argv) == 2
    err = capsys.readouterr().err
    assert "--pose-topic does not apply to" in err and "graphvpr-sim (SimDataset)" in err
