from __future__ import annotations

import pytest
import torch

from vpr.models.net import GraphVPRNet, ModelConfig


@pytest.mark.parametrize("pooling", ["gsap", "add", "mean", "max", "set2set"])
def test_shapes_unit_embeddings_and_permutation_invariance(make_batch, permute_nodes, pooling):
    b = make_batch(7, [4, 11, 16, 0, 2], kmax=16, f=9)
    torch.manual_seed(0)
    net = GraphVPRNet(ModelConfig(in_channels=9, num_classes=5, kmax=16, hidden=16, gru_size=4, pooling=pooling))
    net.train()
    net(b.x, b.mask, b.adj)  # one step of batch statistics, then evaluate with running stats
    net.eval()
    emb, logp = net(b.x, b.mask, b.adj)
    assert emb.shape == (5, 256) and logp.shape == (5, 5)
    torch.testing.assert_close(emb.norm(dim=-1), torch.ones(5))
    torch.testing.assert_close(logp.exp().sum(-1), torch.ones(5))
    assert torch.isfinite(emb).all()  # the empty graph (size 0) too
    x, adj = permute_nodes(b, 3)
    emb2, _ = net(x, b.mask, adj)
    torch.testing.assert_close(emb2, emb, rtol=1e-4, atol=1e-5)


def test_the_paper_order_gsap_is_not_invariant(make_batch, permute_nodes):
    b = make_batch(8, [14, 16], kmax=16, f=9, p_edge=0.5)
    torch.manual_seed(0)
    cfg = ModelConfig(
        in_channels=9, num_classes=3, kmax=16, hidden=16, gru_size=4, gsap_order="paper", gsap_scores="raw"
    )
    net = GraphVPRNet(cfg).eval()
    x, adj = permute_nodes(b, 1)
    assert not torch.allclose(net(x, b.mask, adj)[0], net(b.x, b.mask, b.adj)[0], atol=1e-4)


def test_bad_config_names_the_valid_values():
    with pytest.raises(ValueError, match="valid: gsap, add, mean, max, set2set"):
        ModelConfig(in_channels=3, num_classes=2, pooling="sort")


def _loss_and_grads(net, x, mask, adj):
    """A training step's loss (both heads), and the gradients of every weight and of the features."""
    x = x.clone().requires_grad_()
    emb, logp = net(x, mask, adj)
    loss = (emb * torch.linspace(-1, 1, emb.shape[1], dtype=emb.dtype)).sum() + logp[:, 0].sum()
    net.zero_grad()
    loss.backward()
    return emb.detach(), logp.detach(), [p.grad.clone() for p in net.parameters()], x.grad


def test_the_stacked_gsap_grus_train_as_each_pool_alone(make_batch, monkeypatch):
    """Training runs GSAP's three GRUs side by side (models/stacked_gru.py), the export each pool's own
    forward: the same outputs and gradients. In float64: in float32 on one thread the per-pool path's
    gradient of the first GIN's eps is 20% off the float64 value (0.28 against 0.35; the stacked path's
    is right), a sum that cancels, which is no property of the stacked GRU."""
    b = make_batch(9, [4, 11, 16, 0, 2, 9], kmax=16, f=9, p_edge=0.4)
    x, mask, adj = b.x.double(), b.mask.double(), b.adj.double()
    torch.manual_seed(0)
    net = GraphVPRNet(ModelConfig(in_channels=9, num_classes=4, kmax=16, hidden=16, gru_size=4, dropout=0.0))
    net = net.double().train()
    stacked = _loss_and_grads(net, x, mask, adj)
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)  # the path the export traces
    alone = _loss_and_grads(net, x, mask, adj)
    for got, want in zip([*stacked[:2], *stacked[2], stacked[3]], [*alone[:2], *alone[2], alone[3]], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("pooling", ["gsap", "add", "mean", "max", "set2set"])
def test_a_batch_cut_to_its_largest_graph_gives_the_same_outputs(make_batch, pooling):
    """Training and evaluation pad each batch to its largest graph (models/train.py, ``batch_tensors``),
    the exported model to kmax: the outputs and gradients agree."""
    b = make_batch(10, [4, 11, 3, 0, 2], kmax=20, f=9)
    torch.manual_seed(0)
    cfg = ModelConfig(in_channels=9, num_classes=4, kmax=20, hidden=16, gru_size=4, pooling=pooling, dropout=0.0)
    net = GraphVPRNet(cfg).train()
    full = _loss_and_grads(net, b.x, b.mask, b.adj)
    cut = _loss_and_grads(net, b.x[:, :11], b.mask[:, :11], b.adj[:, :11, :11])
    for got, want in zip(cut[:2], full[:2], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    for got, want in zip(cut[2], full[2], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(cut[3], full[3][:, :11], rtol=1e-4, atol=1e-5)
    assert not full[3][:, 11:].any()  # nothing flows to the padding that was cut


@pytest.mark.parametrize("training", [True, False])
def test_the_units_in_one_pass_over_the_real_rows_are_the_layers_one_by_one(make_batch, monkeypatch, training):
    """Training and evaluation run each unit's GIN MLP, ReLU and BatchNorm in one pass over the real rows,
    the export runs the layers one by one over every row: the same node states, gradients and BatchNorm
    running statistics."""
    b = make_batch(12, [5, 13, 1, 0, 8], kmax=16, f=9, p_edge=0.4)
    torch.manual_seed(0)
    net = GraphVPRNet(ModelConfig(in_channels=9, num_classes=4, kmax=16, hidden=16, pooling="max", dropout=0.0))
    net.train(training)
    start = {k: v.clone() for k, v in net.state_dict().items()}

    def states_and_grads() -> tuple[list[torch.Tensor], list[torch.Tensor], dict[str, torch.Tensor]]:
        net.load_state_dict(start)
        net.zero_grad()
        states = net.node_states(b.x, b.mask, b.adj)
        sum((s * torch.linspace(-1, 1, s.numel()).view_as(s)).sum() for s in states).backward()
        return (
            [s.detach() for s in states],
            [p.grad.clone() for p in net.parameters() if p.grad is not None],
            {k: v.clone() for k, v in net.state_dict().items() if "running" in k},
        )

    fused = states_and_grads()
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)  # the path the export traces
    layers = states_and_grads()
    for got, want in zip([*fused[0], *fused[1]], [*layers[0], *layers[1]], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    for name, want in layers[2].items():
        torch.testing.assert_close(fused[2][name], want, rtol=1e-6, atol=1e-7)
    assert not any(s[b.mask == 0].any() for s in fused[0])  # padded rows stay zero
    if training:
        assert not torch.equal(layers[2]["norms.0.running_mean"], start["norms.0.running_mean"])
