from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from vpr.models.norm import MaskedBatchNorm
from vpr.models.swa import average_states, recompute_batchnorm


def test_average_states_is_the_mean_of_floats_and_keeps_the_last_counter():
    states = [
        {"w": torch.tensor([1.0, 2.0]), "n": torch.tensor(3)},
        {"w": torch.tensor([3.0, 6.0]), "n": torch.tensor(5)},
    ]
    out = average_states(states)
    torch.testing.assert_close(out["w"], torch.tensor([2.0, 4.0]))
    assert int(out["n"]) == 5
    with pytest.raises(ValueError, match="no weights"):
        average_states([])


class _Norms(nn.Module):
    """Two BatchNorms in a row, called as the graph network is: ``(features, mask, adjacency)``."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.a, self.b = MaskedBatchNorm(c), MaskedBatchNorm(c)

    def forward(self, x, mask, adjacency):
        return self.b(self.a(x, mask) * 2.0 + 1.0, mask)


def test_recomputed_statistics_are_the_mean_over_batches_of_the_real_rows():
    rng = np.random.default_rng(0)
    net = _Norms(3)
    net.a.running_mean.fill_(7.0)  # stale statistics of other weights, to be replaced
    batches = []
    for n in (5, 9, 2):
        x = torch.from_numpy(rng.normal(4.0, 2.0, (2, 6, 3)).astype(np.float32))
        mask = torch.zeros(2, 6)
        mask[0, : min(n, 6)] = 1
        mask[1, : max(n - 6, 1)] = 1
        x = x * mask[..., None] + (1 - mask[..., None]) * 100.0  # padded rows hold junk the norm must skip
        batches.append((x, mask, torch.zeros(2, 6, 6)))
    one_row = torch.tensor([[1.0, 0, 0, 0, 0, 0]])
    batches.append((torch.ones(1, 6, 3), one_row, torch.zeros(1, 6, 6)))  # one real row: no statistics, skipped
    assert recompute_batchnorm(net, batches) == 3
    # the slow reference: each batch's real rows, the first norm with its batch statistics
    means_a, vars_a, means_b, vars_b = [], [], [], []
    for x, mask, _ in batches[:3]:
        rows = x[mask > 0]
        means_a.append(rows.mean(0))
        vars_a.append(rows.var(0, unbiased=True))
        normed = (rows - rows.mean(0)) / torch.sqrt(rows.var(0, unbiased=False) + net.a.eps) * 2.0 + 1.0
        means_b.append(normed.mean(0))
        vars_b.append(normed.var(0, unbiased=True))
    torch.testing.assert_close(net.a.running_mean, torch.stack(means_a).mean(0))
    torch.testing.assert_close(net.a.running_var, torch.stack(vars_a).mean(0))
    torch.testing.assert_close(net.b.running_mean, torch.stack(means_b).mean(0), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(net.b.running_var, torch.stack(vars_b).mean(0), atol=1e-5, rtol=1e-5)
    assert net.a.momentum == 0.1 and not net.training


def test_a_run_with_weight_averaging_keeps_the_averaged_weights(tiny_dense_graphs, tmp_path):
    from vpr.models.checkpoint import read_checkpoint
    from vpr.models.data import GraphSplit, SplitConfig
    from vpr.models.net import GraphVPRNet, ModelConfig
    from vpr.models.train import TrainConfig, predict, train
    from vpr.runtime.graph_dataset import GraphDataset

    base = TrainConfig(kmax=50, hidden=32, gru_size=8, embedding_dim=32, epochs=4, patience=4)
    swa = read_checkpoint(train(tiny_dense_graphs, tmp_path / "swa", replace(base, swa_epochs=3), progress=False))
    plain = read_checkpoint(train(tiny_dense_graphs, tmp_path / "plain", base, progress=False))
    m = swa["metrics"]
    assert m["swa_epochs"] == 3 and m["epochs_run"] == 4
    history = json.loads((tmp_path / "swa" / "metrics.json").read_text())["history"]
    assert history[-1] == {"swa_epochs": 3, "val_accuracy": m["swa_val_accuracy"], "seconds": history[-1]["seconds"]}
    assert history[-1]["seconds"] > history[-2]["seconds"]  # training's time so far, the averaging's included
    assert "swa_epochs" not in plain["metrics"]
    # the same batches up to the end, so the difference is the averaging of the last three epochs
    assert not torch.allclose(swa["state_dict"]["embed.weight"], plain["state_dict"]["embed.weight"])
    # what was written is what was scored: the checkpoint's weights give the recorded validation accuracy
    net = GraphVPRNet(ModelConfig(**swa["model_config"]))
    net.load_state_dict(swa["state_dict"])
    data = GraphSplit.of(GraphDataset.load(tiny_dense_graphs), SplitConfig(), "full", 50)
    val = data.padded_parts()["val"]
    _, logp = predict(net, val)
    assert float((logp.argmax(1) == val.target).mean()) == pytest.approx(m["swa_val_accuracy"])
    assert (tmp_path / "swa" / "curves.png").is_file()
