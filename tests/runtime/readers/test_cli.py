"""``vpr-data info``."""

from __future__ import annotations

import pytest

from vpr.runtime.readers.cli import main


def test_info_sim(sim_dataset, capsys) -> None:
    assert main(["info", str(sim_dataset.root)]) == 0
    out = capsys.readouterr().out
    assert "format:      graphvpr-sim (SimDataset)" in out
    assert "frames:      3\n" in out
    assert "sequences:   2 (t00-dawn-spring, t01-night-winter)" in out
    assert "cameras:     forward, left" in out
    assert "places:      2" in out
    assert "image size:  8x6" in out
    assert "forward  night      1" in out


def test_info_with_selection(sim_dataset, capsys) -> None:
    assert main(["info", str(sim_dataset.root), "--camera", "forward", "--condition", "dawn,night"]) == 0
    out = capsys.readouterr().out
    assert "frames:      2\n" in out and "cameras:     forward\n" in out


def test_info_airsim_and_synthia(airsim_dataset, synthia_collection, capsys) -> None:
    main(["info", str(airsim_dataset.root)])
    out = capsys.readouterr().out
    assert "xview-airsim" in out and "frames:      22" in out and "places:      5" in out
    main(["info", str(synthia_collection)])
    out = capsys.readouterr().out
    assert "synthia-seqs" in out and "frames:      12" in out and "(6 frames without a place)" in out


def test_bad_path_exits_2(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["info", str(tmp_path / "nowhere")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("vpr-data: error: ") and "nowhere" in err and "Traceback" not in err


def test_unknown_camera_exits_2(sim_dataset, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["info", str(sim_dataset.root), "--camera", "rear"])
    assert exit_info.value.code == 2
    assert "'forward', 'left'" in capsys.readouterr().err


def test_help_mentions_formats(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["info", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "--condition" in out and "comma-separated" in out
