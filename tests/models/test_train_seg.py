"""vpr-train-seg: the checkpoint (written, read, older ones), and short runs on the tiny world."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import replace

import pytest

torch = pytest.importorskip("torch")

import cv2  # noqa: E402

from vpr.models.seg_checkpoint import CHECKPOINT_KIND, load_segmenter, save_segmenter, torch_predictor  # noqa: E402
from vpr.models.seg_config import SegTrainConfig  # noqa: E402
from vpr.models.seg_data import unit_name  # noqa: E402
from vpr.models.seg_metrics import evaluate_segmenter  # noqa: E402
from vpr.models.segnet import SegNet  # noqa: E402
from vpr.models.train_seg import main, train_segmenter  # noqa: E402
from vpr.runtime.classes import CLASS_NAMES, NUM_CLASSES  # noqa: E402
from vpr.runtime.readers import Dataset, open_dataset  # noqa: E402

#: A run of a few steps: the tiny network, small crops, 4 frames scored per evaluation.
QUICK = SegTrainConfig(preset="tiny", epochs=1, batch_size=4, crop_width=128, crop_height=96, threads=1, val_frames=4)
NORM = {"channels": ["r", "g", "b"], "mean": [0.5] * 3, "std": [0.25] * 3, "scale": 1 / 255, "max_depth": 50.0}


# ------------------------------------------------------------------ checkpoint
def test_a_checkpoint_round_trips_and_older_ones_with_kind_only_still_load(tmp_path):
    torch.manual_seed(0)
    net = SegNet(QUICK.model_config()).eval()
    path = save_segmenter(tmp_path / "checkpoint.pt", net, QUICK, NORM, {"val_miou": 0.5})
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["format"] == ckpt["kind"] == CHECKPOINT_KIND == "segmenter" and ckpt["format_version"] == 1
    assert not list(tmp_path.glob(".*.tmp"))  # replaced atomically: no temporary file left
    loaded, again = load_segmenter(path)
    assert again["input"] == NORM and again["metrics"] == {"val_miou": 0.5}
    for key, value in net.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value)
    older = {k: v for k, v in ckpt.items() if k != "format"}  # written before checkpoints had format
    torch.save(older, tmp_path / "older.pt")
    assert load_segmenter(tmp_path / "older.pt")[1]["kind"] == "segmenter"
    torch.save(ckpt | {"format_version": 2}, tmp_path / "v2.pt")
    with pytest.raises(ValueError, match="segmenter format_version 2; this code reads version 1"):
        load_segmenter(tmp_path / "v2.pt")
    torch.save({"format": "graphvpr-checkpoint", "format_version": 1}, tmp_path / "graph.pt")
    with pytest.raises(ValueError, match=r"graph\.pt is not a segmenter checkpoint \(kind 'graphvpr-checkpoint'"):
        load_segmenter(tmp_path / "graph.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(
        ValueError, match=r"garbage\.pt is not a segmenter checkpoint \(vpr-train-seg writes them; .*weights_only=True"
    ):
        load_segmenter(tmp_path / "garbage.pt")
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_segmenter(tmp_path / "none.pt")


# ------------------------------------------------------------------ training on the tiny world
def test_a_short_run_writes_a_checkpoint_metrics_and_predictions(tiny_world, tmp_path):
    ckpt_path = train_segmenter(tiny_world, tmp_path / "run", QUICK, progress=False)
    assert ckpt_path == tmp_path / "run" / "checkpoint.pt"
    ckpt = torch.load(ckpt_path, weights_only=True)  # plain types and tensors only
    assert ckpt["format"] == ckpt["kind"] == "segmenter" and ckpt["format_version"] == 1
    for key in ("config", "train_config", "state_dict", "input", "classes", "class_names", "metrics", "code_version"):
        assert key in ckpt
    norm = ckpt["input"]
    assert norm["channels"] == ["r", "g", "b"] and len(norm["mean"]) == len(norm["std"]) == 3
    assert norm["scale"] == 1 / 255 and norm["max_depth"] == 50.0 and (norm["height"], norm["width"]) == (240, 320)
    assert all(0 < m < 1 for m in norm["mean"]) and all(s > 0 for s in norm["std"])
    assert ckpt["classes"] == list(range(NUM_CLASSES)) and ckpt["class_names"] == list(CLASS_NAMES)
    m = ckpt["metrics"]
    assert m["val_rule"] == "one sequence/camera unit per condition" and m["train_frames"] == m["val_frames"] == 16
    assert set(m["per_condition"]) == {"day", "night"} and 0 <= m["val_miou"] <= 1
    assert m["per_class_iou"]["void"] is None  # ignored by default
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["metrics"] == m and len(saved["history"]) == 1
    png = cv2.imread(str(tmp_path / "run" / "predictions.png"))
    assert png is not None and png.shape[0] > png.shape[1]  # one row per shown frame (4), three columns
    # the stored metrics are what evaluate_segmenter gives the loaded model on the validation frames
    net, loaded = load_segmenter(ckpt_path)
    ds = open_dataset(tiny_world)
    val = [ds[i] for i, r in enumerate(ds.records) if unit_name(r.meta.sequence, r.meta.camera) in m["val_units"]]
    again = evaluate_segmenter(torch_predictor(net, loaded["input"]), val)
    assert again["miou"] == pytest.approx(m["val_miou"], abs=1e-9)
    assert again["per_class_iou"] == pytest.approx(m["per_class_iou"])


def test_the_cli_trains_with_filters_and_reports_json(tiny_world, tmp_path, capsys):
    quick = ["--preset", "tiny", "--epochs", "1", "--batch-size", "4", "--crop", "96x64", "--threads", "1", "--quiet"]
    rc = main([str(tiny_world), "--out", str(tmp_path / "r"), *quick, "--val-frames", "2", "--camera", "forward"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["checkpoint"] == str(tmp_path / "r" / "checkpoint.pt")
    m = torch.load(report["checkpoint"], weights_only=True)["metrics"]
    # forward only: each condition has one unit, so one whole unit validates
    assert m["val_units"] in (["t00-day-summer/forward"], ["t01-night-autumn/forward"])
    assert m["train_frames"] == m["val_frames"] == 8
    assert main([str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert "vpr-train-seg: error: dataset folder not found" in capsys.readouterr().err
    assert main([str(tiny_world), "--out", str(tmp_path / "x"), "--camera", "up"]) == 2
    assert "unknown camera 'up'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(tiny_world), "--out", str(tmp_path / "x"), "--crop", "256"])


class _Unlabelled(Dataset):
    """The tiny world's records without their label images."""

    def __init__(self, base: Dataset) -> None:
        super().__init__(base.root, [replace(r, labels=None) for r in base.records])

    def load(self, record):
        raise AssertionError("a dataset without labels must be refused before any frame is read")


def test_fine_tuning_starts_from_the_given_weights_and_keeps_their_normalisation(tiny_world, tmp_path):
    base = train_segmenter(tiny_world, tmp_path / "base", QUICK, progress=False)
    before = torch.load(base, weights_only=True)
    still = replace(QUICK, init=str(base), lr=1e-12)
    tuned = torch.load(
        train_segmenter(tiny_world, tmp_path / "tuned", still, conditions=["day"], progress=False), weights_only=True
    )
    assert tuned["input"]["mean"] == before["input"]["mean"] and tuned["input"]["std"] == before["input"]["std"]
    for key, value in before["state_dict"].items():  # a learning rate of ~0 leaves the start where it was
        if value.is_floating_point() and "running" not in key:
            torch.testing.assert_close(tuned["state_dict"][key], value, atol=1e-6, rtol=0)
    assert tuned["train_config"]["init"] == str(base)
    with pytest.raises(ValueError, match="give the same --preset and --input"):
        train_segmenter(tiny_world, tmp_path / "other", replace(QUICK, init=str(base), input="rgbd"), progress=False)


def test_a_dataset_without_labels_is_refused(tiny_world, tmp_path):
    with pytest.raises(ValueError, match=r"32 of 32 frames have no label image .* trains on labelled frames"):
        train_segmenter(_Unlabelled(open_dataset(tiny_world)), tmp_path / "run", QUICK, progress=False)


def test_an_rgbd_only_folder_is_refused(tiny_world, tmp_path):
    root = tmp_path / "nolabels"
    root.mkdir()
    shutil.copy(tiny_world / "dataset.json", root / "dataset.json")
    for seq in {p.parent.parent.name for p in tiny_world.glob("*/*/rgb")}:
        (root / seq).symlink_to(tiny_world / seq)
    with (tiny_world / "manifest.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    col = rows[0].index("labels")
    for row in rows[1:]:
        row[col] = ""
    with (root / "manifest.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    try:
        ds = open_dataset(root)
    except ValueError as exc:
        pytest.skip(f"the reader does not read RGB-D-only datasets yet: {exc}")
    assert all(r.labels is None for r in ds.records)
    with pytest.raises(ValueError, match="have no label image"):
        train_segmenter(root, tmp_path / "run", QUICK, progress=False)
