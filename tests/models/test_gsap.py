import numpy as np
import pytest
import torch

from vpr.models.gsap import GSAP


def test_equations_4_to_9_on_a_literal_graph():
    torch.manual_seed(0)
    pool = GSAP(2, gru_size=3, kmax=4, order="paper", scores="raw")
    x = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [0.0, 0.0]]])
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    adj = torch.zeros(1, 4, 4)
    adj[0, 0, 1] = adj[0, 1, 0] = adj[0, 1, 2] = adj[0, 2, 1] = 1.0  # a path 0 - 1 - 2
    w, b = pool.edge.weight[0], pool.edge.bias[0]

    def alpha(i, j):
        return torch.nn.functional.leaky_relu(w @ torch.cat([x[0, i], x[0, j]]) + b, 0.2)

    s = torch.stack([alpha(0, 1).exp(), alpha(1, 0).exp() + alpha(1, 2).exp(), alpha(2, 1).exp(), torch.tensor(0.0)])
    torch.testing.assert_close(pool.node_scores(x, adj)[0] * mask[0], s)
    seq = x * s.view(1, 4, 1)
    want, _ = pool.gru(seq)
    torch.testing.assert_close(pool(x, adj, mask), want.reshape(1, -1))


def test_score_order_makes_gsap_permutation_invariant(make_batch, permute_nodes):
    b = make_batch(3, [3, 9, 16, 1], kmax=16, f=5)
    torch.manual_seed(0)
    pool = GSAP(5, gru_size=4, kmax=16, order="score")
    ref = pool(b.x, b.adj, b.mask)
    for seed in range(5):
        x, adj = permute_nodes(b, seed)
        torch.testing.assert_close(pool(x, adj, b.mask), ref, rtol=1e-5, atol=1e-6)


def test_score_order_stays_invariant_when_bounded_scores_saturate(make_batch, permute_nodes):
    # a trained model drove s_i past 1.7e7, where s / (1 + s) rounds to 1.0 in float32: a sort key on the
    # bounded score then tied distinct nodes and the listing order decided (torch and ONNX disagreed)
    b = make_batch(5, [12, 16, 7], kmax=16, f=5, p_edge=0.4)
    torch.manual_seed(0)
    pool = GSAP(5, gru_size=4, kmax=16, order="score", scores="bounded")
    with torch.no_grad():
        pool.edge.bias.fill_(40.0)  # every exp(alpha) > 1e17
    assert (pool.node_scores(b.x, b.adj)[b.adj.sum(2) > 0] == 1.0).all()  # saturated: all equal
    ref = pool(b.x, b.adj, b.mask)
    for seed in range(5):
        x, adj = permute_nodes(b, seed)
        torch.testing.assert_close(pool(x, adj, b.mask), ref, rtol=1e-5, atol=1e-6)


def test_sort_order_is_a_permutation_with_real_nodes_first(make_batch):
    b = make_batch(6, [5, 11, 1], kmax=12, f=4)
    pool = GSAP(4, gru_size=3, kmax=12, order="score")
    raw = pool.raw_scores(b.x, b.adj) * b.mask
    order = pool.sort_order(b.x, raw, b.mask)
    assert (order.sort(dim=1).values == torch.arange(12)).all()  # a permutation of every row
    for i, n in enumerate(b.sizes):
        assert set(order[i, :n].tolist()) == set(range(n))  # real nodes before padding
    sorted_s = raw.gather(1, order)
    assert (sorted_s[:, :-1] >= sorted_s[:, 1:]).all()  # descending raw score


def test_sort_ties_go_to_the_projection_then_the_listing_order():
    pool = GSAP(2, gru_size=3, kmax=5, order="score")
    pool.tiebreak.copy_(torch.tensor([1.0, 0.0]))
    x = torch.tensor([[[0.0, 1.0], [2.0, 0.0], [0.0, 3.0], [5.0, 5.0], [0.0, 0.0]]])
    mask = torch.tensor([[1.0, 1.0, 1.0, 1.0, 0.0]])
    raw = torch.tensor([[7.0, 7.0, 7.0, 9.0, 0.0]])  # nodes 0-2 tie on the score
    # 3 by score; 1 by projection (2 > 0); 0 and 2 tie on both: listing order
    assert pool.sort_order(x, raw, mask).tolist() == [[3, 1, 0, 2, 4]]


def test_exported_sort_is_the_eager_sort_on_ties(make_batch, tmp_path):
    """The ONNX graph sorts with TopK, PyTorch with a stable sort: the same order, ties included."""
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    b = make_batch(8, [12, 16, 7, 3], kmax=16, f=5, p_edge=0.4)
    x = b.x.clone()
    x[0, 1] = x[0, 0]  # a duplicated node: equal score candidates and equal projections
    x[1, :6] = x[1, 0]
    torch.manual_seed(0)
    pool = GSAP(5, gru_size=4, kmax=16, order="score").eval()

    class Order(torch.nn.Module):
        def forward(self, x, adj, mask):
            raw = pool.raw_scores(x, adj).round() * mask  # rounded: many exact ties on the score
            return pool.sort_order(x, raw, mask)

    path = tmp_path / "order.onnx"
    batch = torch.export.Dim("batch", min=1)
    torch.onnx.export(
        Order().eval(), (x, b.adj, b.mask), str(path), dynamo=True, dynamic_shapes=({0: batch}, {0: batch}, {0: batch})
    )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    got = session.run(None, dict(zip(names, (x.numpy(), b.adj.numpy(), b.mask.numpy()), strict=True)))[0]
    want = Order()(x, b.adj, b.mask).numpy()
    raw = (pool.raw_scores(x, b.adj).round() * b.mask).detach()
    assert len(torch.unique(raw[0])) < 10  # the test does exercise ties
    np.testing.assert_array_equal(got, want)


def test_paper_order_is_order_sensitive(make_batch, permute_nodes):
    b = make_batch(4, [10, 12], kmax=12, f=5, p_edge=0.5)
    torch.manual_seed(0)
    pool = GSAP(5, gru_size=4, kmax=12, order="paper", scores="raw")
    x, adj = permute_nodes(b, 1)
    assert not torch.allclose(pool(x, adj, b.mask), pool(b.x, b.adj, b.mask), atol=1e-4)


def _strong_edges(scores: str, gain: float) -> GSAP:
    """A seeded ``GSAP(5, 4, 20)`` with its edge-score weights multiplied by ``gain``: some edges dominate."""
    torch.manual_seed(0)
    pool = GSAP(5, 4, 20, scores=scores)
    with torch.no_grad():
        pool.edge.weight.mul_(gain)
    return pool


def test_bounded_scores_stay_below_one_raw_do_not(make_batch):
    b = make_batch(5, [20, 20], kmax=20, f=5, p_edge=0.8)
    raw = _strong_edges("raw", 8.0)
    bounded = GSAP(5, 4, 20, scores="bounded")
    bounded.load_state_dict(raw.state_dict())
    assert raw.node_scores(b.x, b.adj).max() > 10
    s = bounded.node_scores(b.x, b.adj)
    assert ((s >= 0) & (s < 1)).all()


def test_bounded_scores_stay_finite_where_the_edge_exponential_overflows(make_batch):
    b = make_batch(6, [20, 12], kmax=20, f=5, p_edge=0.8)
    pool = _strong_edges("bounded", 1e3)
    assert pool._alpha(b.x).max() > 89  # float32 exp overflows there: inf, and 0 * inf = NaN off the edges
    assert torch.isfinite(pool.raw_scores(b.x, b.adj)).all()
    s = pool.node_scores(b.x, b.adj)
    assert torch.isfinite(s).all() and ((s >= 0) & (s <= 1)).all()
    assert torch.isfinite(pool(b.x, b.adj, b.mask)).all()


def test_bad_options_are_named():
    with pytest.raises(ValueError, match="valid: score, paper"):
        GSAP(3, 2, 4, order="random")
    with pytest.raises(ValueError, match="valid: bounded, raw"):
        GSAP(3, 2, 4, scores="softmax")
