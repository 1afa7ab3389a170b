"""Segmenter export: the metadata the runtime reads, parity torch vs onnxruntime, dynamic batch, refusals."""

from __future__ import annotations

import contextlib
import io
import json
import re

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from vpr.export.segmenter import (  # noqa: E402
    SegExportConfig,
    export_segmenter,
    main,
    segmenter_id,
)
from vpr.models.checkpoint import checkpoint_format, read_checkpoint  # noqa: E402
from vpr.models.seg_checkpoint import CHECKPOINT_KIND, load_segmenter  # noqa: E402
from vpr.models.seg_config import SegTrainConfig  # noqa: E402
from vpr.models.seg_input import network_input  # noqa: E402
from vpr.models.train_seg import train_segmenter  # noqa: E402
from vpr.runtime.classes import CLASS_NAMES, NUM_CLASSES  # noqa: E402
from vpr.runtime.embedder import METADATA_KEY, open_session  # noqa: E402
from vpr.runtime.readers import open_dataset  # noqa: E402

TOP_KEYS = {
    "format",
    "format_version",
    "model_id",
    "code_version",
    "input",
    "output",
    "classes",
    "class_names",
    "metrics",
    "export_checks",
}
INPUT_KEYS = {"name", "layout", "height", "width", "channels", "scale", "mean", "std", "max_depth"}


@pytest.fixture(scope="module")
def exported(tiny_world, tmp_path_factory):
    """A tiny RGB-D segmenter trained for one epoch, exported through the command line (--json)."""
    root = tmp_path_factory.mktemp("seg-export")
    cfg = SegTrainConfig(
        preset="tiny", input="rgbd", epochs=1, batch_size=4, crop_width=96, crop_height=64, threads=1, val_frames=2
    )
    ckpt = train_segmenter(tiny_world, root / "run", cfg, progress=False)
    out = root / "seg.onnx"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main([str(ckpt), "--out", str(out), "--json"]) == 0
    report = json.loads(buf.getvalue().strip().splitlines()[-1])
    return ckpt, out, report


def _metadata(path) -> dict:
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    meta = json.loads(props[METADATA_KEY])
    assert props["model_id"] == meta["model_id"]
    return meta


def test_metadata_has_the_documented_shape(exported):
    ckpt_path, out, report = exported
    net, ckpt = load_segmenter(ckpt_path)
    meta = _metadata(out)
    assert set(meta) == TOP_KEYS and set(meta["input"]) == INPUT_KEYS
    assert meta["format"] == "graphvpr-segmenter" and meta["format_version"] == 1
    assert re.fullmatch(r"seg-[0-9a-f]{16}", meta["model_id"])
    assert meta["model_id"] == segmenter_id(net.state_dict()) == report["model_id"]
    inp = meta["input"]
    assert (inp["name"], inp["layout"], inp["height"], inp["width"]) == ("image", "NCHW", 240, 320)
    assert inp["channels"] == ["r", "g", "b", "depth"] and inp["max_depth"] == 50.0
    assert inp["scale"] == 1 / 255 == 0.00392156862745098
    assert inp["mean"] == ckpt["input"]["mean"] and inp["std"] == ckpt["input"]["std"] and len(inp["mean"]) == 4
    assert meta["output"] == {"name": "logits", "kind": "logits"}
    assert meta["classes"] == list(range(NUM_CLASSES)) and meta["class_names"] == list(CLASS_NAMES)
    assert meta["metrics"] == ckpt["metrics"] and "val_miou" in meta["metrics"]
    checks = meta["export_checks"]
    assert set(checks) == {"parity_max_abs", "label_agreement"}
    assert checks["parity_max_abs"] < 1e-3 and checks["label_agreement"] > 0.99
    assert report["parity_max_abs"] == checks["parity_max_abs"] and report["bytes"] == out.stat().st_size


def test_onnx_matches_torch_on_real_frames_with_a_dynamic_batch(exported, tiny_world):
    ckpt_path, out, _ = exported
    net, ckpt = load_segmenter(ckpt_path)
    model = onnx.load(str(out))
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert model.graph.input[0].name == "image" and model.graph.output[0].name == "logits"
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [4, 240, 320]
    ds = open_dataset(tiny_world)
    x = np.stack([network_input(ds[i].rgb, ds[i].depth, ckpt["input"]) for i in (0, 9, 20)])
    sess = open_session(out, threads=1)
    got = sess.run(["logits"], {"image": x})[0]
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    assert got.shape == (3, NUM_CLASSES, 240, 320) and got.dtype == np.float32
    assert np.abs(got - ref).max() < 1e-3
    assert (got.argmax(1) == ref.argmax(1)).mean() > 0.999
    one = sess.run(["logits"], {"image": x[1:2]})[0]  # batch 1 equals its row of the batch
    np.testing.assert_allclose(one[0], got[1], atol=1e-5)


def test_other_checkpoints_and_failed_checks_write_nothing(exported, tmp_path):
    ckpt_path, _, _ = exported
    graph_ckpt = tmp_path / "graph.pt"
    torch.save({"format": "graphvpr-checkpoint", "format_version": 1, "state_dict": {}}, graph_ckpt)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    assert checkpoint_format(read_checkpoint(ckpt_path)) == CHECKPOINT_KIND  # what vpr-export dispatches on
    assert checkpoint_format(read_checkpoint(graph_ckpt)) != CHECKPOINT_KIND
    with pytest.raises(ValueError):
        read_checkpoint(garbage)
    with pytest.raises(ValueError, match=r"garbage\.pt is not a segmenter checkpoint"):
        export_segmenter(garbage, tmp_path / "a.onnx")
    with pytest.raises(ValueError, match="is not a segmenter checkpoint \\(kind 'graphvpr-checkpoint'"):
        export_segmenter(graph_ckpt, tmp_path / "a.onnx")
    with pytest.raises(ValueError, match=r"must be an \.onnx file"):
        export_segmenter(ckpt_path, tmp_path / "a.pt")
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        export_segmenter(tmp_path / "none.pt", tmp_path / "a.onnx")
    with pytest.raises(ValueError, match="parity check failed"):
        export_segmenter(ckpt_path, tmp_path / "b.onnx", SegExportConfig(parity_tolerance=1e-12))
    assert not list(tmp_path.glob("*.onnx")) and not list(tmp_path.glob(".vpr-export-*"))


def test_the_command_line_reports_errors(tmp_path, capsys):
    assert main([str(tmp_path / "none.pt"), "--out", str(tmp_path / "a.onnx")]) == 2
    assert "vpr-export: error: checkpoint not found" in capsys.readouterr().err
