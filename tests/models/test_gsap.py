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


def test_sort_permutation_is_a_permutation_with_real_nodes_first(make_batch):
    b = make_batch(6, [5, 11, 1], kmax=12, f=4)
    pool = GSAP(4, gru_size=3, kmax=12, order="score")
    p = pool.sort_permutation(b.x, b.adj, b.mask)
    eye = torch.eye(12).expand(3, -1, -1)
    torch.testing.assert_close(p.sum(1), torch.ones(3, 12))
    torch.testing.assert_close(p @ p.transpose(1, 2), eye)  # orthogonal one-hot: a permutation
    # the sorted order puts nodes with edges first, by descending log-score
    s = pool.node_scores(b.x, b.adj) * b.mask
    sorted_s = (p @ s.unsqueeze(-1)).squeeze(-1)
    assert (sorted_s[:, :-1] >= sorted_s[:, 1:] - 1e-6).all()


def test_paper_order_is_order_sensitive(make_batch, permute_nodes):
    b = make_batch(4, [10, 12], kmax=12, f=5, p_edge=0.5)
    torch.manual_seed(0)
    pool = GSAP(5, gru_size=4, kmax=12, order="paper", scores="raw")
    x, adj = permute_nodes(b, 1)
    assert not torch.allclose(pool(x, adj, b.mask), pool(b.x, b.adj, b.mask), atol=1e-4)


def test_bounded_scores_stay_below_one_raw_do_not(make_batch):
    b = make_batch(5, [20, 20], kmax=20, f=5, p_edge=0.8)
    torch.manual_seed(0)
    raw = GSAP(5, 4, 20, scores="raw")
    with torch.no_grad():
        raw.edge.weight.mul_(8.0)
    bounded = GSAP(5, 4, 20, scores="bounded")
    bounded.load_state_dict(raw.state_dict())
    assert raw.node_scores(b.x, b.adj).max() > 10
    s = bounded.node_scores(b.x, b.adj)
    assert ((s >= 0) & (s < 1)).all()


def test_bad_options_are_named():
    with pytest.raises(ValueError, match="valid: score, paper"):
        GSAP(3, 2, 4, order="random")
    with pytest.raises(ValueError, match="valid: bounded, raw"):
        GSAP(3, 2, 4, scores="softmax")
