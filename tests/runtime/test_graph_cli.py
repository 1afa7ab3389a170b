import cv2
import numpy as np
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


# ----------------------------------------------------------------------------------------- where labels come from


def test_viz_of_an_rgbd_only_frame_segments_it(tiny_rgbd_world, tmp_path, capsys):
    png = tmp_path / "sub" / "g.png"
    assert main([str(tiny_rgbd_world), "--viz", "3", "--out", str(png)]) == 0  # --labels auto
    img = cv2.imread(str(png))
    assert img is not None and img.shape == (480, 640, 3)
    assert "labels: segmenter seg-" in capsys.readouterr().out
    # the picture says it too: draw_graph's picture of the segmenter's labels, plus a line of text under
    # its counts
    from dataclasses import replace

    from vpr.runtime.graph import GRAPH_PRESETS, build_graph
    from vpr.runtime.graph_cli import frame_labels
    from vpr.runtime.graph_viz import draw_graph
    from vpr.runtime.readers import open_dataset

    frame = open_dataset(tiny_rgbd_world)[3]
    labels, source = frame_labels(frame, "auto")
    assert source.startswith("segmenter seg-")
    graph = build_graph(labels, frame.depth, frame.intrinsics, GRAPH_PRESETS["default"])
    plain = cv2.cvtColor(draw_graph(replace(frame, labels=labels), graph), cv2.COLOR_RGB2BGR)
    rows = np.flatnonzero((img != plain).any(axis=-1).any(axis=1))
    assert len(rows) > 5 and rows.min() >= 24 and rows.max() <= 50
    # an explicit segmenter, and --labels segmenter, work as well
    from vpr.runtime import default_segmenter_path

    seg = str(default_segmenter_path())
    assert main([str(tiny_rgbd_world), "--viz", "3", "--out", str(png), "--segmenter", seg]) == 0
    assert main([str(tiny_rgbd_world), "--viz", "3", "--out", str(png), "--labels", "segmenter"]) == 0
    assert capsys.readouterr().out.count("labels: segmenter seg-") == 2


def test_labels_frame_on_an_rgbd_only_dataset_is_a_clear_error(tiny_rgbd_world, tmp_path, capsys):
    for args in (["--viz", "3", "--out", str(tmp_path / "g.png")], ["--out", str(tmp_path / "g.npz")]):
        with pytest.raises(SystemExit) as exc:
            main([str(tiny_rgbd_world), *args, "--labels", "frame"])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "no label image" in err and "--labels auto" in err and "Traceback" not in err
    assert not (tmp_path / "g.png").exists()


def test_labels_frame_with_a_segmenter_is_an_error(tiny_world, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([str(tiny_world), "--viz", "3", "--out", str(tmp_path / "g.png"), "--labels", "frame", "--segmenter", "s"])
    assert exc.value.code == 2
    assert "--labels frame uses none" in capsys.readouterr().err


def test_viz_says_where_a_labelled_frames_labels_came_from(tiny_world, tmp_path, capsys):
    png = tmp_path / "g.png"
    assert main([str(tiny_world), "--viz", "3", "--out", str(png)]) == 0
    assert "labels: frame" in capsys.readouterr().out
    assert main([str(tiny_world), "--viz", "3", "--out", str(png), "--labels", "segmenter"]) == 0
    assert "labels: segmenter seg-" in capsys.readouterr().out


def test_graphs_of_an_rgbd_only_dataset_are_built_from_the_segmenters_labels(tiny_rgbd_world, tmp_path, capsys):
    from vpr.runtime.graph_dataset import GraphDataset

    out = tmp_path / "g.npz"
    args = [str(tiny_rgbd_world), "--out", str(out), "--camera", "forward", "--sequence", "t00-day-summer"]
    assert main([*args, "--workers", "1", "--quiet"]) == 0
    assert "number of graphs            8" in capsys.readouterr().out
    assert GraphDataset.load(out).labels.startswith("segmenter seg-")
    # a class map is for --viz only: the build's workers open segmenters that carry their metadata
    with pytest.raises(SystemExit) as exc:
        main([*args, "--class-map", str(tmp_path / "map.json"), "--quiet"])
    assert exc.value.code == 2
    assert "--class-map works with --viz only" in capsys.readouterr().err
