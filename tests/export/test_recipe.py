"""``vpr-recipe`` rebuilds every shipped file from nothing: here with tiny worlds and a few epochs."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("embreex")
pytest.importorskip("onnxscript")

from vpr.export.recipe import Recipe, rebuild_defaults
from vpr.models.seg_config import SegTrainConfig
from vpr.models.train import TrainConfig
from vpr.sim.config import preset


def test_the_recipe_makes_a_working_segmenter_model_and_database(tmp_path):
    from vpr.models.checkpoint import read_checkpoint
    from vpr.models.seg_checkpoint import load_segmenter
    from vpr.runtime.embedder import Embedder
    from vpr.runtime.graph_dataset import GraphDataset
    from vpr.runtime.placedb import PlaceDB
    from vpr.runtime.segmenter import Segmenter

    tiny = dict(conditions=("dawn", "night"))  # 4 places, 8 frames per traversal and camera
    recipe = Recipe(
        train_worlds=(
            preset("tiny", seed=61, cameras=("forward", "yaw30"), **tiny),
            preset("tiny", seed=62, cameras=("forward", "left"), **tiny),
        ),
        calibration_world=preset("tiny", seed=63, **tiny),
        demo_world=preset("tiny", seed=64, labels=False, **tiny),
        demo_condition="night",
        seg_every=2,
        seg=SegTrainConfig(input="rgbd", epochs=1, batch_size=4, val_frames=8, threads=1),
        seg_finetunes=(
            (SegTrainConfig(input="rgbd", epochs=1, batch_size=4, val_frames=8, lr=1e-4, threads=1), 3),
            (SegTrainConfig(input="rgbd", epochs=1, batch_size=4, val_frames=8, lr=5e-5, threads=1), 2),
        ),
        train=TrainConfig(kmax=50, hidden=32, gru_size=8, embedding_dim=32, epochs=2, patience=2, node_drop=0.1),
        # without weight averaging here: on 40 training graphs the averaged model's recomputed BatchNorm
        # statistics give dead channels a variance of 0, and the export's parity check rightly refuses the
        # ill-conditioned model (tests/models/test_swa.py tests the averaging)
        finetune=TrainConfig(kmax=50, hidden=32, gru_size=8, embedding_dim=32, epochs=1, patience=1, lr=3e-4),
        ensemble_labels=(2,),
        finetune_labels=(1, -1, "frame"),  # two segmenters' labels and the worlds' label images
        workers=1,
    )
    files = rebuild_defaults(recipe, tmp_path / "work", tmp_path / "out", progress=False)
    assert sorted(p.name for p in files.values()) == [
        "default.onnx",
        "ensemble-calibrated.onnx",
        "places.npz",
        "segmenter.onnx",
    ]
    seg = Segmenter(files["segmenter.onnx"])
    emb = Embedder(files["default.onnx"])
    assert emb.info.raw.get("verification")  # calibrated on the calibration world
    db = PlaceDB.load(files["places.npz"], model_id=emb.model_id)
    assert len(db) == recipe.demo_world.frames_per_traversal == 8  # the demo world's night/forward frames
    assert seg.segment(np.zeros((240, 320, 3), np.uint8), np.ones((240, 320), np.float32)).shape == (240, 320)
    log = json.loads((tmp_path / "work" / "recipe.json").read_text())
    assert set(log["minutes"]) == {
        "worlds",
        "segmenter",
        "segmenter fine-tune",
        "graphs",
        "model",
        "calibration",
        "demo database",
        "ensemble",
        "ensemble calibration",
    }
    # the second fine-tune, from the first one's weights, is the shipped segmenter
    first = Segmenter(tmp_path / "work" / "segmenter-finetuned.onnx").info.model_id
    assert seg.info.model_id == Segmenter(tmp_path / "work" / "segmenter-finetuned2.onnx").info.model_id != first
    _, tuned2 = load_segmenter(tmp_path / "work" / "seg-finetune2" / "checkpoint.pt")
    assert tuned2["train_config"]["init"] == str(tmp_path / "work" / "seg-finetune" / "checkpoint.pt")
    graphs = sorted((tmp_path / "work" / "graphs").glob("*.npz"))
    # the training graphs are of the first fine-tune's labels (Recipe.graph_labels = 1)
    assert graphs and all(GraphDataset.load(g).labels == f"segmenter {first}" for g in graphs)
    assert [w["seed"] for w in log["recipe"]["train_worlds"]] == [61, 62]
    # with Recipe.finetune set, the shipped model is the first one fine-tuned from its weights
    tuned = read_checkpoint(tmp_path / "work" / "model-finetune" / "checkpoint.pt")
    assert tuned["train_config"]["init"] == str(tmp_path / "work" / "model" / "checkpoint.pt")
    assert tuned["train_config"]["lr"] == 3e-4
    # finetune_labels: the fine-tune learnt on each world's graphs of the three label sources, as one world each
    first_run = read_checkpoint(tmp_path / "work" / "model" / "checkpoint.pt")
    assert tuned["class_to_place"] == first_run["class_to_place"]
    assert sum(tuned["metrics"]["sizes"].values()) == 3 * sum(first_run["metrics"]["sizes"].values())
    exact = sorted((tmp_path / "work" / "graphs-frame").glob("*.npz"))
    assert [g.name for g in exact] == [g.name for g in graphs]
    assert all(GraphDataset.load(g).labels == "frame" for g in exact)
    # the ensemble: the model before its fine-tune and one trained on graphs of the shipped segmenter's labels
    ens = Embedder(files["ensemble.onnx"])
    assert ens.info.embedding_dim == 64 and ens.info.raw.get("verification")
    members = [m["model_id"] for m in ens.info.raw["ensemble"]]
    assert len(members) == 2 and emb.model_id not in members and members[0] != members[1]
    member_graphs = sorted((tmp_path / "work" / "graphs-seg2").glob("*.npz"))
    assert member_graphs and all(GraphDataset.load(g).labels == f"segmenter {seg.info.model_id}" for g in member_graphs)
    # A second run finds every step's output and redoes nothing.
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "work").glob("*.onnx")}
    rebuild_defaults(recipe, tmp_path / "work", progress=False)
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "work").glob("*.onnx")} == before


def test_the_recipe_names_the_segmenters_it_can_label_graphs_with():
    assert Recipe().graph_labels == 1 and len(Recipe().seg_finetunes) == 3
    assert Recipe().finetune is not None and Recipe().finetune.swa_epochs == Recipe().finetune.epochs == 10
    Recipe(graph_labels=-1)
    with pytest.raises(ValueError, match=r"graph_labels must be -1 .* or 0\.\.3"):
        Recipe(graph_labels=4)
    Recipe(ensemble_labels=(2,))
    with pytest.raises(ValueError, match="ensemble_labels must name segmenters other than"):
        Recipe(ensemble_labels=(1,))  # the shipped model's own graphs
    with pytest.raises(ValueError, match="ensemble_labels must name segmenters other than"):
        Recipe(ensemble_labels=(3, -1))  # -1 is 3 here
    assert Recipe().finetune_labels == (1, -1)  # the shipped model's fine-tune: both label sources per world
    with pytest.raises(ValueError, match="finetune_labels must name each label source once"):
        Recipe(finetune_labels=(3, -1))
    with pytest.raises(ValueError, match=r"finetune_labels must be -1 or 0\.\.3"):
        Recipe(finetune_labels=(1, 5))
    Recipe(finetune_labels=(1, -1, "frame"))  # the worlds' label images as a third source
    with pytest.raises(ValueError, match="or 'frame' \\(the label images\\), got 'exact'"):
        Recipe(finetune_labels=(1, "exact"))
    with pytest.raises(ValueError, match="finetune_labels must name each label source once"):
        Recipe(finetune_labels=("frame", 1, "frame"))
    with pytest.raises(ValueError, match="set finetune too"):
        Recipe(finetune=None)
    Recipe(finetune=None, finetune_labels=())


def test_vpr_recipe_names_a_bad_label_index_before_any_work(tmp_path, capsys):
    from vpr.export.recipe import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--work", str(tmp_path / "work"), "--finetune-labels", "1", "7"])
    assert exit_info.value.code == 2
    assert "finetune_labels must be -1 or 0..3, as graph_labels, or 'frame' (the label images), got 7" in (
        capsys.readouterr().err
    )
    with pytest.raises(SystemExit) as exit_info:
        main(["--work", str(tmp_path / "work"), "--finetune-labels", "1", "labels"])
    assert exit_info.value.code == 2
    assert "a label source is a segmenter index (0, 1, ..., -1) or 'frame', got 'labels'" in capsys.readouterr().err
    assert not (tmp_path / "work").exists()
