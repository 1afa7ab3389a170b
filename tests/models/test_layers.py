"""Parity of the dense layers with PyTorch Geometric on the same weights, batches of varied sizes."""

import pytest
import torch

from vpr.models.gin import DenseGINConv
from vpr.models.norm import MaskedBatchNorm
from vpr.models.pooling import AddPool, MaxPool, MeanPool, Set2SetPool

pyg = pytest.importorskip("torch_geometric")
from torch_geometric.nn import GINConv, global_add_pool, global_max_pool, global_mean_pool  # noqa: E402
from torch_geometric.nn.aggr import Set2Set  # noqa: E402


def _real(dense: torch.Tensor, sizes: list[int]) -> torch.Tensor:
    return torch.cat([dense[g, :n] for g, n in enumerate(sizes)])


def test_gin_matches_pyg_ginconv(batch):
    torch.manual_seed(0)
    dense = DenseGINConv(6, 8, hidden=10, eps=0.3)
    ref = GINConv(
        torch.nn.Sequential(torch.nn.Linear(6, 10), torch.nn.ReLU(), torch.nn.Linear(10, 8)), eps=0.3, train_eps=True
    )
    ref.nn.load_state_dict(dense.mlp.state_dict())  # GINConv re-initialises the MLP it gets: copy after
    with torch.no_grad():
        ref.eps.copy_(dense.eps)
    out = dense(batch.x, batch.adj, batch.mask)
    torch.testing.assert_close(_real(out, batch.sizes), ref(batch.x_flat, batch.edge_index), rtol=1e-5, atol=1e-6)
    assert not out[batch.mask == 0].any()  # padding re-masked after the MLP


def test_masked_batchnorm_is_batchnorm_over_real_nodes(batch):
    torch.manual_seed(1)
    ours, ref = MaskedBatchNorm(6), torch.nn.BatchNorm1d(6)
    with torch.no_grad():
        ours.weight.uniform_(0.5, 2.0)
        ours.bias.uniform_(-1, 1)
        ref.weight.copy_(ours.weight)
        ref.bias.copy_(ours.bias)
    x = (batch.x * 3.0 + 1.5).requires_grad_()  # statistics far from the defaults
    out = ours(x, batch.mask)  # padding rows of x are not zero here: they must not count
    x_real = _real(x, batch.sizes).detach().requires_grad_()
    want = ref(x_real)
    torch.testing.assert_close(_real(out, batch.sizes), want, rtol=1e-5, atol=1e-5)
    w = torch.randn_like(want)  # and the gradients of a loss on the real rows
    (_real(out, batch.sizes) * w).sum().backward()
    (want * w).sum().backward()
    torch.testing.assert_close(_real(x.grad, batch.sizes), x_real.grad, rtol=1e-4, atol=1e-5)
    assert not x.grad[batch.mask == 0].any()
    torch.testing.assert_close(ours.weight.grad, ref.weight.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(ours.bias.grad, ref.bias.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(ours.running_mean, ref.running_mean)
    torch.testing.assert_close(ours.running_var, ref.running_var)
    assert not out[batch.mask == 0].any()
    ours.eval()
    ref.eval()
    with torch.no_grad():
        torch.testing.assert_close(
            _real(ours(x, batch.mask), batch.sizes), ref(_real(x, batch.sizes)), rtol=1e-5, atol=1e-5
        )


@pytest.mark.parametrize(
    ("pool", "ref"), [(AddPool, global_add_pool), (MeanPool, global_mean_pool), (MaxPool, global_max_pool)]
)
def test_simple_pools_match_pyg(batch, pool, ref):
    out = pool(6)(batch.x, batch.adj, batch.mask)
    torch.testing.assert_close(out, ref(batch.x_flat, batch.batch), rtol=1e-6, atol=1e-6)


def test_set2set_matches_pyg(batch):
    torch.manual_seed(2)
    ours, ref = Set2SetPool(6, steps=3), Set2Set(6, processing_steps=3)
    ours.lstm.load_state_dict(ref.lstm.state_dict())
    torch.testing.assert_close(
        ours(batch.x, batch.adj, batch.mask), ref(batch.x_flat, batch.batch), rtol=1e-5, atol=1e-5
    )


def test_pools_of_an_empty_graph_are_zero():
    x = torch.zeros(1, 4, 3)
    m = torch.zeros(1, 4)
    a = torch.zeros(1, 4, 4)
    for pool in (AddPool(3), MeanPool(3), MaxPool(3), Set2SetPool(3)):
        out = pool(x, a, m)
        assert torch.isfinite(out).all()
        if not isinstance(pool, Set2SetPool):
            assert not out.any()
