import cv2
import pytest

from vpr.runtime.graph_cli import main


def test_build_summarise_and_draw(tiny_world, tmp_path, capsys):
    out = tmp_path / "graphs.npz"
    assert main([str(tiny_world), "--out", str(out), "--camera", "forward", "--workers", "1", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "number of graphs            16" in text and "average edges per graph" in text
    assert main([str(out)]) == 0
    assert "number of graphs            16" in capsys.readouterr().out
    png = tmp_path / "g.png"
    assert main([str(tiny_world), "--viz", "3", "--out", str(png), "--kmax", "0"]) == 0
    img = cv2.imread(str(png))
    assert img is not None and img.shape == (480, 640, 3)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--viz", "999", "--out", "x.png"], "frames 0..31"),
        (["--camera", "rear", "--out", "x.npz"], "rear"),
        (["--out", "x.txt"], "must end in .npz"),
        ([], "--out is required"),
    ],
)
def test_errors_exit_2_with_a_message(tiny_world, tmp_path, capsys, args, message):
    args = [a if not a.startswith("x.") else str(tmp_path / a) for a in args]
    with pytest.raises(SystemExit) as exc:
        main([str(tiny_world), *args])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
