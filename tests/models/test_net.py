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
