"""``vpr-db build`` + ``vpr-db eval --truth pose`` on TUM RGB-D folders converted from the tiny world
(``vpr-data convert --to tum``; issue 15, items 3 and 5): ``--intrinsics`` and ``--sync-ms`` reach the
TUM reader, and are an error naming the format for our simulator's folders. The shipped model and
segmenter do the work (a TUM folder has no labels)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vpr.runtime.db_cli import main as db_main
from vpr.runtime.placedb import PlaceDB

INTRINSICS = "160,160,159.5,119.5"


@pytest.fixture(scope="module")
def recordings(tiny_recordings) -> dict[str, Path]:
    return tiny_recordings("tum")


def test_a_night_recording_is_found_against_a_day_recordings_map(recordings, tmp_path: Path, capsys) -> None:
    db = tmp_path / "map.npz"
    argv = ["build", str(recordings["day"]), "--intrinsics", INTRINSICS, "--sync-ms", "20", "--out", str(db)]
    assert db_main([*argv, "--quiet"]) == 0
    assert "8 entries" in capsys.readouterr().out
    entries = PlaceDB.load(db).metadata
    assert all(m["place_from"] == "pose" and "stamp" in m for m in entries)
    argv = ["eval", str(recordings["night"]), "--db", str(db), "--intrinsics", INTRINSICS, "--truth", "pose"]
    assert db_main([*argv, "--json", "--quiet"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["truth"] == "pose" and m["queries"] == 8 and m["queries_left_out"] == 0
    # 8 queries of 4 places (chance 0.25), depth cut at 13.1 m by TUM's units: 0.875 with gvpr-00ad2bc4c117e14a,
    # 0.625 with gvpr-88246d26c950f0eb, which is better on the 400 queries of bench/recordings.md (0.54 vs 0.50);
    # 0.75 with that model and seg-13553aa399d7accc
    assert m["recall@1"] >= 0.5


def test_build_without_intrinsics_names_the_flag(recordings, tmp_path: Path, capsys) -> None:
    assert db_main(["build", str(recordings["day"]), "--out", str(tmp_path / "m.npz"), "--quiet"]) == 2
    assert "--intrinsics" in capsys.readouterr().err
    assert not (tmp_path / "m.npz").exists()


@pytest.mark.parametrize("command", ["build", "eval"])
def test_reader_options_are_refused_for_our_format(command: str, tiny_world: Path, tmp_path: Path, capsys) -> None:
    tail = ["--out", str(tmp_path / "m.npz")] if command == "build" else []
    assert db_main([command, str(tiny_world), "--sync-ms", "20", *tail, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--sync-ms does not apply to" in err and "graphvpr-sim (SimDataset)" in err
