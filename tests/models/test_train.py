from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from vpr.models import train as train_module
from vpr.models.checkpoint import read_checkpoint
from vpr.models.data import SplitConfig, split
from vpr.models.train import TRAINING_STATE, TrainConfig, augment, main, train
from vpr.runtime.graph_dataset import GraphDataset

FAST = TrainConfig(kmax=50, hidden=64, epochs=40, patience=10)


def test_a_tiny_run_learns_places(tiny_dense_graphs, tmp_path):
    ckpt = train(tiny_dense_graphs, tmp_path / "run", FAST, progress=False)
    c = torch.load(ckpt, weights_only=True)
    m = c["metrics"]
    assert m["chance"] == 0.25
    assert m["test_accuracy"] > 2 * m["chance"]  # far above chance on positions never seen in training
    assert m["recall@1"] > 2 * m["chance"]
    assert m["seconds"] > 0  # recorded; speed is measured in bench/, not asserted here (a shared machine)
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
    history = json.loads((tmp_path / "run" / "metrics.json").read_text())["history"]
    assert history and all(0.0 <= h["train_accuracy"] <= 1.0 for h in history)
    assert max(h["train_accuracy"] for h in history) > 2 * m["chance"]  # the paper's Figure 8 reads this


def test_runs_are_reproducible(tiny_dense_graphs, tmp_path):
    cfg = TrainConfig(kmax=50, hidden=32, epochs=3, patience=3, pooling="mean")
    a = torch.load(train(tiny_dense_graphs, tmp_path / "a", cfg, progress=False), weights_only=True)
    b = torch.load(train(tiny_dense_graphs, tmp_path / "b", cfg, progress=False), weights_only=True)
    for k, v in a["state_dict"].items():
        torch.testing.assert_close(v, b["state_dict"][k])


def test_an_interrupted_run_goes_on_from_its_last_epoch_to_the_result_of_one_never_interrupted(
    tiny_dense_graphs, tmp_path, monkeypatch, capsys
):
    # GSAP with augmentation and dropout: every random generator the resumed run must restore is drawn from
    cfg = TrainConfig(kmax=50, hidden=32, gru_size=8, embedding_dim=32, epochs=4, patience=4, node_drop=0.1)
    cfg = replace(cfg, scale_jitter=0.05)
    whole = read_checkpoint(train(tiny_dense_graphs, tmp_path / "whole", cfg, progress=False))
    assert not (tmp_path / "whole" / TRAINING_STATE).exists()  # a finished run leaves nothing to resume

    validate = train_module._accuracy
    calls = []

    def killed_in_epoch_2(net, data):  # the third validation pass: epochs 0 and 1 are done
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return validate(net, data)

    monkeypatch.setattr(train_module, "_accuracy", killed_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_dense_graphs, tmp_path / "cut", cfg, progress=False)
    monkeypatch.setattr(train_module, "_accuracy", validate)
    state = tmp_path / "cut" / TRAINING_STATE
    assert not (tmp_path / "cut" / "checkpoint.pt").exists()
    earlier = read_checkpoint(state)["history"]
    assert [h["epoch"] for h in earlier] == [0, 1]

    (tmp_path / "other").mkdir()  # a state of other options is not gone on from
    shutil.copy(state, tmp_path / "other" / TRAINING_STATE)
    capsys.readouterr()
    other = read_checkpoint(train(tiny_dense_graphs, tmp_path / "other", replace(cfg, epochs=1), progress=False))
    assert "not resuming" in capsys.readouterr().err and other["metrics"]["epochs_run"] == 1

    resumed = read_checkpoint(train(tiny_dense_graphs, tmp_path / "cut", cfg, progress=False))
    assert "after epoch 1" in capsys.readouterr().err and not state.exists()
    for k, v in whole["state_dict"].items():
        torch.testing.assert_close(resumed["state_dict"][k], v, rtol=0, atol=0)
    whole_history, cut_history = (
        json.loads((tmp_path / r / "metrics.json").read_text())["history"] for r in ("whole", "cut")
    )
    assert [{k: v for k, v in h.items() if k != "seconds"} for h in cut_history] == [
        {k: v for k, v in h.items() if k != "seconds"} for h in whole_history
    ]
    # the seconds of training count the interrupted process's: cumulative over the epochs of both
    assert cut_history[:2] == earlier and cut_history[2]["seconds"] > earlier[1]["seconds"]
    assert resumed["metrics"]["test_accuracy"] == whole["metrics"]["test_accuracy"]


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
    saved = torch.load(ckpt, weights_only=True)["metrics"]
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
        results[order] = [evaluate_checkpoint(ckpt, tiny_dense_graphs, shuffle_nodes=s) for s in (None, 1)]
    # the queries' best-match similarities (the PR curve's thresholds): the same with the nodes shuffled
    # for the score order, other ones for the paper's (its embeddings follow the listing order)
    (plain, plain_pr), (shuffled, shuffled_pr) = results["score"]
    assert shuffled["accuracy"] == pytest.approx(plain["accuracy"]) and shuffled["recall@1"] == pytest.approx(
        plain["recall@1"]
    )

    def same(a, b, rtol):
        return a.shape == b.shape and np.allclose(a, b, rtol=rtol, atol=rtol / 10)

    assert same(shuffled_pr.thresholds, plain_pr.thresholds, 1e-5)
    assert plain["gsap_score_max"] < 1.0  # bounded scores
    (_, plain_pr), (_, shuffled_pr) = results["paper"]
    assert not same(shuffled_pr.thresholds, plain_pr.thresholds, 1e-3)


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
    m = torch.load(ckpt, weights_only=True)["metrics"]
    assert np.isnan(m["test_accuracy"]) and m["test_graphs_with_unseen_place"] == len(parts["test"])
    assert 0.0 <= m["recall@1"] <= 1.0


def test_augmentation_drops_nodes_with_their_edges_and_scales_metric_columns():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(4, 10, 5) + 0.5
    m = torch.ones(4, 10)
    m[3, 2:] = 0  # a graph of two nodes
    x = x * m[..., None]
    a = (torch.rand(4, 10, 10) > 0.5).float()
    a = torch.triu(a, 1)
    a = (a + a.transpose(1, 2)) * m[:, :, None] * m[:, None, :]
    cfg = TrainConfig(node_drop=0.3, scale_jitter=0.1)
    x2, m2, a2 = augment(x, m, a, cfg, [1, 2], gen)
    gone = (m == 1) & (m2 == 0)
    assert 0.15 < gone.sum() / m.sum() < 0.45
    assert (m2 <= m).all() and (m2.sum(1) >= 1).all()
    assert not x2[gone].any() and not a2[gone].any() and not a2.transpose(1, 2)[gone].any()
    kept = m2 == 1
    torch.testing.assert_close(x2[kept][:, [0, 3, 4]], x[kept][:, [0, 3, 4]])  # other columns untouched
    ratio = x2[kept][:, 1] / x[kept][:, 1]
    torch.testing.assert_close(ratio, x2[kept][:, 2] / x[kept][:, 2])  # one factor per node
    assert 0.03 < float(ratio.log().std()) < 0.2
    same = augment(x, m, a, TrainConfig(), [1, 2], gen)
    assert all(torch.equal(u, v) for u, v in zip(same, (x, m, a), strict=True))  # off by default
    with pytest.raises(ValueError, match="node_drop"):
        TrainConfig(node_drop=1.0)


def test_training_on_two_worlds_keeps_their_places_apart(tiny_dense_graphs, tmp_path):
    cfg = TrainConfig(kmax=50, hidden=32, epochs=2, patience=2, node_drop=0.1, scale_jitter=0.05)
    c = torch.load(
        train([tiny_dense_graphs, tiny_dense_graphs], tmp_path / "two", cfg, progress=False), weights_only=True
    )
    assert c["model_config"]["num_classes"] == 8 and c["class_to_place"] == list(range(8))


def _contract_graphs(config):
    """A tiny literal scene, an empty graph (all sky) and seeded random scenes of many blobs."""
    from vpr.runtime.classes import CLASS_IDS, NUM_CLASSES
    from vpr.runtime.graph import build_graph

    k = (10.0, 10.0, 3.5, 2.5)
    b, r, s, c = CLASS_IDS["building"], CLASS_IDS["road"], CLASS_IDS["sky"], CLASS_IDS["car"]
    scene = np.array([[s] * 8, [b, b, b, s, s, s, s, s], [b, b, b, c, c, s, s, s], [r] * 8], dtype=np.uint8)
    graphs = [
        build_graph(scene, np.full(scene.shape, 5.0, np.float32), k, config),
        build_graph(np.full((4, 4), s, np.uint8), np.ones((4, 4), np.float32), k, config),
    ]
    for seed in range(6):
        rng = np.random.default_rng(seed)
        labels = np.kron(rng.integers(0, NUM_CLASSES, (6, 8)), np.ones((3, 3), np.int64)).astype(np.uint8)
        depth = rng.uniform(1.0, 30.0, labels.shape).astype(np.float32)
        depth[rng.random(labels.shape) < 0.1] = np.nan
        graphs.append(build_graph(labels, depth, (20.0, 20.0, 11.5, 8.5), config))
    return graphs


def test_training_pads_the_graphs_exactly_as_the_runtime_does(tmp_path):
    from vpr.models.data import feature_columns, pad
    from vpr.models.train import batches
    from vpr.runtime.graph import GraphConfig, feature_names
    from vpr.runtime.graph_dataset import GraphRecord, write_graphs

    config = GraphConfig(min_blob_area=1, kmax=None)
    graphs = _contract_graphs(config)
    records = [GraphRecord(i, "s", "day", "forward", i, f"f{i}") for i in range(len(graphs))]
    gd = GraphDataset.load(write_graphs(tmp_path / "g.npz", graphs, records, config, "test", "test"))
    kmax = 6
    assert graphs[1].num_nodes == 0 and max(g.num_nodes for g in graphs) > kmax  # padding and truncation
    for features in ("full", "semantic", "geometric"):  # all of the file's columns, or some of them
        columns, names = feature_columns(gd.config, features)
        # each batch is cut to its largest graph: padded back to kmax with zeros, it is the runtime's input
        xs, ms, adjs, cuts = [], [], [], []
        for xb, mb, ab, _ in batches(pad(gd, np.arange(len(gd)), kmax, columns, {}), 1):
            more = kmax - xb.shape[1]
            xs.append(F.pad(xb, (0, 0, 0, more)))
            ms.append(F.pad(mb, (0, more)))
            adjs.append(F.pad(ab, (0, more, 0, more)))
            cuts.append(xb.shape[1])
        x, m, a = (torch.cat(t).numpy() for t in (xs, ms, adjs))
        # the runtime: each graph's padded form, the model's columns picked by name (as the Embedder does)
        padded = [g.to_padded(kmax) for g in graphs]
        pick = [feature_names(config).index(n) for n in names]
        for mine, theirs in ((x, [p.features[:, pick] for p in padded]), (m, [p.mask for p in padded])):
            assert mine.dtype == np.float32 and np.array_equal(mine, np.stack(theirs))
        assert a.dtype == np.float32 and np.array_equal(a, np.stack([p.adjacency for p in padded]))
        assert min(cuts) < kmax  # some batch was cut


def test_batches_hold_every_graph_once_and_buckets_hold_similar_sizes():
    from vpr.models.train import batch_indices

    nodes = np.random.default_rng(0).integers(1, 80, 1000)
    plain = batch_indices(nodes, 32, np.random.default_rng(5))
    assert np.array_equal(np.concatenate(plain), np.random.default_rng(5).permutation(1000))  # as before
    bucketed = batch_indices(nodes, 32, np.random.default_rng(5), bucket=8)
    assert sorted(np.concatenate(bucketed).tolist()) == list(range(1000))
    assert [len(b) for b in bucketed].count(32) == len(bucketed) - 1  # one short batch, as without buckets

    def padding(cuts):  # padded node slots when each batch is cut to its largest graph
        return sum(int(nodes[c].max()) * len(c) - int(nodes[c].sum()) for c in cuts)

    assert padding(bucketed) < 0.3 * padding(plain)
    again = batch_indices(nodes, 32, np.random.default_rng(5), bucket=8)
    assert all(np.array_equal(p, q) for p, q in zip(bucketed, again, strict=True))  # seeded
    in_order = batch_indices(nodes, 32, bucket=1000)
    assert np.array_equal(np.concatenate(in_order), np.argsort(nodes, kind="stable"))


def test_predict_returns_each_graph_in_its_own_row(tiny_dense_graphs):
    """``predict`` embeds batches of similar sizes: its rows still follow the set's order."""
    from vpr.models.data import GraphSplit
    from vpr.models.net import GraphVPRNet, ModelConfig
    from vpr.models.train import predict

    gd = GraphDataset.load(tiny_dense_graphs)
    data = GraphSplit.of(gd, SplitConfig(), "full", 50)
    padded = data.pad(np.arange(len(gd)))
    assert len(set(padded.mask.sum(axis=1).tolist())) > 3  # graphs of several sizes, so batches reorder them
    torch.manual_seed(0)
    net = GraphVPRNet(ModelConfig(in_channels=len(data.columns), num_classes=3, kmax=50, hidden=8, gru_size=2))
    emb, logp = predict(net, padded, batch_size=4)
    for i in range(len(gd)):
        one, one_logp = predict(net, data.pad(np.array([i])))
        np.testing.assert_allclose(emb[i], one[0], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(logp[i], one_logp[0], rtol=1e-4, atol=1e-5)


def test_a_fine_tune_starts_from_the_checkpoint_and_refuses_another_network(
    tiny_dense_graphs, tiny_checkpoint, tmp_path
):
    from dataclasses import replace

    from vpr.models.checkpoint import read_checkpoint
    from vpr.models.train import TrainConfig, train

    start = read_checkpoint(tiny_checkpoint)
    base = TrainConfig(kmax=50, hidden=32, gru_size=8, embedding_dim=32, epochs=1, patience=1, lr=1e-9)
    tuned = read_checkpoint(
        train(tiny_dense_graphs, tmp_path / "ft", replace(base, init=str(tiny_checkpoint)), progress=False)
    )
    fresh = read_checkpoint(train(tiny_dense_graphs, tmp_path / "fresh", base, progress=False))
    weights = [k for k, v in start["state_dict"].items() if v.dtype.is_floating_point and "running" not in k]
    # an almost-zero learning rate: the fine-tune keeps the starting weights; a fresh run has its own
    assert all(torch.allclose(tuned["state_dict"][k], start["state_dict"][k], atol=1e-6) for k in weights)
    assert not all(torch.allclose(fresh["state_dict"][k], start["state_dict"][k], atol=1e-3) for k in weights)
    # it starts where the checkpoint was, not at chance: its test accuracy is the checkpoint's, within two
    # test graphs (the epoch moves BatchNorm's running statistics, whatever the learning rate; a graph near
    # a decision boundary may flip, as one did in CI: 14 of 32 right against 13)
    two_graphs = 2.01 / tuned["metrics"]["sizes"]["test"]
    assert tuned["metrics"]["test_accuracy"] == pytest.approx(start["metrics"]["test_accuracy"], abs=two_graphs)
    assert tuned["train_config"]["init"] == str(tiny_checkpoint)
    with pytest.raises(ValueError, match=r"another network.*hidden"):
        train(tiny_dense_graphs, tmp_path / "bad", replace(base, hidden=64, init=str(tiny_checkpoint)), progress=False)
    with pytest.raises(ValueError, match="other feature columns"):
        cfg = replace(base, features="geometric", init=str(tiny_checkpoint))
        train(tiny_dense_graphs, tmp_path / "bad2", cfg, progress=False)


def test_cli_trains_on_one_world_of_two_label_sources(tiny_dense_graphs, tmp_path, capsys):
    # The same frames "from another segmenter": a union shares its places, where two files would not.
    arrays = dict(np.load(tiny_dense_graphs, allow_pickle=False))
    arrays["labels"] = np.array("segmenter other")
    other = tmp_path / "other.npz"
    np.savez(other, **arrays)
    args = ["--out", str(tmp_path / "u"), "--kmax", "50", "--hidden", "32", "--epochs", "1", "--quiet"]
    assert main([f"{tiny_dense_graphs}+{other}", *args]) == 0
    c = torch.load(tmp_path / "u" / "checkpoint.pt", weights_only=True)
    assert c["model_config"]["num_classes"] == 4 and c["metrics"]["sizes"]["train"] % 2 == 0
    gd = GraphDataset.load(tiny_dense_graphs)
    assert sum(c["metrics"]["sizes"].values()) == 2 * len(gd)


def _diverging_at(monkeypatch, epoch: int) -> None:
    """``train_epoch`` as it is until ``epoch``, then a divergence: the weights NaN and the loss with them."""
    original = train_module._Run.train_epoch

    def train_epoch(self, *args):
        loss, accuracy = original(self, *args)
        if len(self.history) == epoch:
            with torch.no_grad():
                for p in self.net.parameters():
                    p.fill_(float("nan"))
            return float("nan"), accuracy
        return loss, accuracy

    monkeypatch.setattr(train_module._Run, "train_epoch", train_epoch)


@pytest.mark.parametrize("swa", [[], ["--swa-epochs", "2"]], ids=["best", "swa"])
@pytest.mark.parametrize("epoch", [0, 2])
def test_a_run_that_diverges_stops_there_keeps_finite_weights_and_says_so(
    tiny_dense_graphs, tmp_path, monkeypatch, capsys, epoch, swa
):
    # with averaging too: the best epoch's weights, not a mean (none at all when epoch 0 diverged)
    cfg = ["--kmax", "50", "--hidden", "32", "--epochs", "6", *swa]
    _diverging_at(monkeypatch, epoch)
    assert main([str(tiny_dense_graphs), "--out", str(tmp_path / "r"), *cfg, "--patience", "6", "--quiet"]) == 1
    out, err = capsys.readouterr()
    assert f"diverged in epoch {epoch}" in err and "--lr" in err
    assert json.loads(out)["diverged"] is True
    c = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=True)
    m = c["metrics"]
    assert m["epochs_run"] == epoch + 1  # no epoch after the divergence
    assert 0 <= m["best_epoch"] < epoch if epoch else m["best_epoch"] == -1  # the best epoch before it, or none
    assert all(torch.isfinite(v).all() for v in c["state_dict"].values())
    history = json.loads((tmp_path / "r" / "metrics.json").read_text())["history"]
    assert history[-1]["diverged"] and not any(h.get("diverged") for h in history[:-1])
    assert "swa_epochs" not in m and not any("swa_epochs" in h for h in history)


def test_a_run_that_does_not_diverge_says_so(tiny_dense_graphs, tmp_path):
    cfg = TrainConfig(kmax=50, hidden=32, epochs=2, patience=2, pooling="mean")
    ckpt = train(tiny_dense_graphs, tmp_path / "r", cfg, progress=False)
    assert read_checkpoint(ckpt)["metrics"]["diverged"] is False
