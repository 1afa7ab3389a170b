import pytest

from vpr.sim.cli import main

pytest.importorskip("embreex")


def test_vpr_sim_writes_and_summarises(tmp_path, capsys):
    out = tmp_path / "ds"
    assert (
        main(
            [
                "--preset",
                "tiny",
                "--out",
                str(out),
                "--conditions",
                "fog",
                "--cameras",
                "down",
                "--workers",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "frames    8 in" in text
    assert "t00-fog-summer (8 frames)" in text
    assert (out / "contact_sheet.png").is_file()
    assert main(["contact", str(out), "--place", "0", "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").is_file()


def test_bad_arguments_exit_2_with_a_message(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--preset", "tiny", "--out", str(tmp_path / "x"), "--conditions", "rain"])
    assert exc.value.code == 2
    assert "unknown condition 'rain'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--preset", "enormous", "--out", str(tmp_path / "y")])


def test_variety_flag_draws_the_seeds_world():
    from vpr.sim.cli import _generate_parser, config_from_args
    from vpr.sim.config import Variety, preset

    args = _generate_parser().parse_args(["--preset", "small", "--seed", "4", "--out", "x", "--variety"])
    assert config_from_args(args) == preset("small", seed=4, variety=Variety())
    plain = _generate_parser().parse_args(["--preset", "small", "--seed", "4", "--out", "x"])
    assert config_from_args(plain).variety is None
