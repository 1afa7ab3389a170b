import json

import numpy as np
import pytest
import torch

from vpr.models.data import SplitConfig, split
from vpr.models.train import TrainConfig, main, train
from vpr.runtime.graph_dataset import GraphDataset

FAST = TrainConfig(kmax=50, hidden=64, epochs=40, patience=10)


def test_a_tiny_run_learns_places_in_seconds(tiny_dense_graphs, tmp_path):
    ckpt = train(tiny_dense_graphs, tmp_path / "run", FAST, progress=False)
    c = torch.load(ckpt, weights_only=False)
    m = c["metrics"]
    assert m["chance"] == 0.25
    assert m["test_accuracy"] > 2 * m["chance"]  # far above chance on positions never seen in training
    assert m["recall@1"] > 2 * m["chance"]
    assert m["seconds"] < 60
    for key in (
        "state_dict",
        "model_config",
        "graph_config",
        "feature_names",
        "kmax",
        "classes",
        "class_to_place",
        "code_version",
    ):
        assert key in c
    assert c["kmax"] == 50 and len(c["feature_names"]) == c["model_config"]["in_channels"] == 26
    assert (tmp_path / "run" / "curves.png").is_file()
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["history"]


def test_runs_are_reproducible(tiny_dense_graphs, tmp_path):
    cfg = TrainConfig(kmax=50, hidden=32, epochs=3, patience=3, pooling="mean")
    a = torch.load(train(tiny_dense_graphs, tmp_path / "a", cfg, progress=False), weights_only=False)
    b = torch.load(train(tiny_dense_graphs, tmp_path / "b", cfg, progress=False), weights_only=False)
    for k, v in a["state_dict"].items():
        torch.testing.assert_close(v, b["state_dict"][k])


def test_splits_have_no_geographic_overlap(tiny_dense_graphs):
    gd = GraphDataset.load(tiny_dense_graphs)
    for setting in ("mixed", "cross-view", "cross-condition"):
        cfg = SplitConfig(setting=setting, train_conditions=("day",), test_conditions=("night",))
        parts = split(gd, cfg)
        pos = {k: set(gd.frame_index[v].tolist()) for k, v in parts.items()}
        assert not (pos["train"] & pos["test"]) and not (pos["train"] & pos["val"]) and not (pos["val"] & pos["test"])
        n = sum(len(v) for v in pos.values())
        assert abs(len(pos["train"]) / n - 0.6) < 0.1
    cv = split(gd, SplitConfig(setting="cross-view"))
    assert set(gd.camera[cv["train"]]) == {"forward"} and set(gd.camera[cv["test"]]) == {"left"}
    cc = split(gd, SplitConfig(setting="cross-condition", train_conditions=("day",), test_conditions=("night",)))
    assert set(gd.condition[cc["train"]]) == {"day"} and set(gd.condition[cc["test"]]) == {"night"}
    assert np.isin(gd.place[cc["test"]], gd.place[cc["train"]]).all()


def test_cli_trains_and_reports_json(tiny_dense_graphs, tmp_path, capsys):
    assert (
        main(
            [
                str(tiny_dense_graphs),
                "--out",
                str(tmp_path / "r"),
                "--kmax",
                "50",
                "--hidden",
                "32",
                "--epochs",
                "2",
                "--setting",
                "cross-view",
                "--features",
                "geometric",
                "--quiet",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert 0.0 <= report["test_accuracy"] <= 1.0 and "recall@1" in report


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--setting", "cross-condition", "--train-conditions", "dawn"], "no graphs with condition dawn"),
        (["--setting", "cross-view", "--test-cameras", "down"], "no graphs with camera down"),
    ],
)
def test_cli_errors_name_the_problem(tiny_dense_graphs, tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exc:
        main([str(tiny_dense_graphs), "--out", str(tmp_path / "r"), "--epochs", "1", "--quiet", *args])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_vpr_eval_reports_retrieval_and_draws_the_pr_curve(tiny_dense_graphs, tmp_path, capsys):
    import cv2

    from vpr.models.evaluate import main as eval_main

    ckpt = train(tiny_dense_graphs, tmp_path / "run", FAST, progress=False)
    assert eval_main([str(ckpt), str(tiny_dense_graphs), "--json"]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    saved = torch.load(ckpt, weights_only=False)["metrics"]
    assert m["accuracy"] == pytest.approx(saved["test_accuracy"])
    assert m["recall@1"] == pytest.approx(saved["recall@1"])
    assert 0.0 < m["pr_auc"] <= 1.0 and 0.0 <= m["recall@100%precision"] <= 1.0
    img = cv2.imread(m["pr_curve_png"])
    assert img is not None
    assert eval_main([str(ckpt), str(tiny_dense_graphs), "--embedding", "x_gd", "--json"]) == 0
    x_gd = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert x_gd["embedding"] == "x_gd" and x_gd["accuracy"] == pytest.approx(m["accuracy"])
    assert x_gd["recall@1"] != pytest.approx(m["recall@1"], abs=1e-9) or x_gd["pr_auc"] != pytest.approx(m["pr_auc"])
    assert eval_main([str(ckpt), str(tiny_dense_graphs), "--setting", "cross-view", "--json"]) == 0
    with pytest.raises(SystemExit):
        eval_main([str(tmp_path / "missing.pt"), str(tiny_dense_graphs)])


def test_node_order_matters_only_for_the_paper_order(tiny_dense_graphs, tmp_path):
    from vpr.models.evaluate import evaluate_checkpoint

    results = {}
    for order, scores in (("score", "bounded"), ("paper", "raw")):
        cfg = TrainConfig(kmax=50, hidden=32, gru_size=8, epochs=6, patience=6, gsap_order=order, gsap_scores=scores)
        ckpt = train(tiny_dense_graphs, tmp_path / order, cfg, progress=False)
        plain, _ = evaluate_checkpoint(ckpt, tiny_dense_graphs)
        shuffled, _ = evaluate_checkpoint(ckpt, tiny_dense_graphs, shuffle_nodes=1)
        results[order] = (plain, shuffled)
    plain, shuffled = results["score"]
    assert shuffled["accuracy"] == pytest.approx(plain["accuracy"]) and shuffled["recall@1"] == pytest.approx(
        plain["recall@1"]
    )
    assert plain["gsap_score_max"] < 1.0  # bounded scores
    plain, shuffled = results["paper"]
    assert (shuffled["accuracy"], shuffled["recall@1"]) != (plain["accuracy"], plain["recall@1"])


def test_open_set_trains_without_the_held_out_places(tiny_dense_graphs, tmp_path):
    gd = GraphDataset.load(tiny_dense_graphs)
    parts = split(gd, SplitConfig(setting="open-set"))
    assert not set(gd.place[parts["test"]].tolist()) & set(gd.place[parts["train"]].tolist())
    ckpt = train(
        tiny_dense_graphs,
        tmp_path / "open",
        TrainConfig(kmax=50, hidden=32, epochs=4, patience=4),
        SplitConfig(setting="open-set"),
        progress=False,
    )
    m = torch.load(ckpt, weights_only=False)["metrics"]
    assert np.isnan(m["test_accuracy"]) and m["test_graphs_with_unseen_place"] == len(parts["test"])
    assert 0.0 <= m["recall@1"] <= 1.0
