"""EnsembleNet: the members' embeddings side by side, similarity the mean of theirs."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from vpr.models.ensemble import EnsembleNet  # noqa: E402
from vpr.models.net import GraphVPRNet, ModelConfig  # noqa: E402


def _net(seed: int) -> GraphVPRNet:
    torch.manual_seed(seed)
    cfg = ModelConfig(in_channels=9, num_classes=4, kmax=12, hidden=16, gru_size=4, embedding_dim=8, dropout=0.0)
    return GraphVPRNet(cfg).eval()


def _graphs(seed: int, b: int = 5, k: int = 12):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, k, 9, generator=g)
    mask = (torch.arange(k)[None] < torch.randint(2, k + 1, (b, 1), generator=g)).float()
    adj = (torch.rand(b, k, k, generator=g) < 0.3).float()
    adj = ((adj + adj.transpose(1, 2)) > 0).float() * mask[:, :, None] * mask[:, None, :]
    return x * mask[..., None], mask, adj


@torch.no_grad()
def test_the_ensemble_similarity_is_the_mean_of_the_members():
    a, b = _net(0), _net(1)
    ens = EnsembleNet([a, b])
    x, m, adj = _graphs(0)
    y, my, adjy = _graphs(1)
    e, lp = ens(x, m, adj)
    f, _ = ens(y, my, adjy)
    assert e.shape == (5, 16) and ens.embedding_dim == 16
    torch.testing.assert_close(e.norm(dim=1), torch.ones(5))
    ea, la = a(x, m, adj)
    eb, lb = b(x, m, adj)
    fa, fb = a(y, my, adjy)[0], b(y, my, adjy)[0]
    torch.testing.assert_close(e @ f.T, (ea @ fa.T + eb @ fb.T) / 2, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(e[:, :8], ea / math.sqrt(2))
    # the class probabilities are the members' mean
    torch.testing.assert_close(lp.exp(), (la.exp() + lb.exp()) / 2, atol=1e-6, rtol=1e-5)
    assert len(ens.pools) == 6 and ens.pools[3] is b.pools[0]


def test_an_ensemble_needs_two_members():
    with pytest.raises(ValueError, match="at least two members"):
        EnsembleNet([_net(0)])
