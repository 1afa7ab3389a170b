"""Global Structure Attention Pooling (paper section 3.3, eqs. 4-9), dense and padded to ``kmax``.

.. math::
    \\alpha_{ij} = \\mathrm{LeakyReLU}\\big(\\mathbf{w}^\\top (\\mathbf{x}_i \\,\\|\\, \\mathbf{x}_j) + b\\big),
    \\qquad s_i = \\sum_{j \\in \\mathcal{N}(i)} e^{\\alpha_{ij}}

.. math::
    \\mathbf{x}_s = (s_1 \\mathbf{x}_1, \\dots, s_k \\mathbf{x}_k, \\mathbf{0}, \\dots), \\quad
    \\mathbf{x}_g = \\mathrm{GRU}(\\mathbf{x}_s) \\in \\mathbb{R}^{p \\times k_{max}}, \\quad
    \\mathbf{x}'_g = \\mathrm{reshape}(\\mathbf{x}_g) \\in \\mathbb{R}^{p\\,k_{max}}

Two weaknesses of the paper's design are fixed by options (defaults: both fixed):

- ``order="paper"`` feeds the GRU the nodes in the order they are listed, so the output depends on
  that order. ``order="score"`` sorts the real nodes by their score before the GRU, largest first:
  the pooling is then invariant to any permutation of the real nodes. The sort key is
  ``log s_i = logsumexp_j alpha_ij`` (same order as ``s_i`` and as the bounded score, but it does not
  saturate: ``s / (1 + s)`` rounds to 1.0 in float32 once ``s > 1.7e7``, which a trained model
  reaches, and would then tie distinct nodes); ties go to a fixed random projection of the node's
  features, then to the listing order (only nodes with equal features and scores get there, and those
  give equal GRU inputs). The sort is a rank count over node pairs and a one-hot permutation matrix,
  so torch and ONNX (Greater/Equal/ReduceSum/MatMul) order the nodes identically.
- ``scores="raw"`` leaves ``s_i`` unbounded (1,300 was seen with random weights). ``scores="bounded"``
  uses ``s_i / (1 + s_i)`` in [0, 1): same order, GRU inputs bounded by the node features.

.. warning::
    With ``order="paper"`` the result is **order-sensitive**: the same graph listed in another node
    order gives another embedding (a trial: accuracy 1.000 in training order, 0.715 shuffled).
    A node without edges has ``s_i = 0`` and so contributes a zero vector, as in the paper.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

ORDERS = ("score", "paper")
SCORES = ("bounded", "raw")


class GSAP(nn.Module):
    """Args:
        channels: node feature size n.
        gru_size: GRU hidden size p (the output has ``p * kmax`` values).
        kmax: padded sequence length.
        order: ``"score"`` (permutation-invariant) or ``"paper"``.
        scores: ``"bounded"`` or ``"raw"``.

    Shapes:
        x: [B, kmax, n], adj: [B, kmax, kmax], mask: [B, kmax] -> [B, kmax * p]
    """

    def __init__(
        self,
        channels: int,
        gru_size: int,
        kmax: int,
        order: str = "score",
        scores: str = "bounded",
        negative_slope: float = 0.2,
    ) -> None:
        super().__init__()
        if order not in ORDERS:
            raise ValueError(f"unknown GSAP order {order!r}; valid: {', '.join(ORDERS)}")
        if scores not in SCORES:
            raise ValueError(f"unknown GSAP scores {scores!r}; valid: {', '.join(SCORES)}")
        self.kmax, self.order, self.scores, self.negative_slope = kmax, order, scores, negative_slope
        self.edge = nn.Linear(2 * channels, 1)  # w^T (x_i || x_j) + b
        self.gru = nn.GRU(channels, gru_size, batch_first=True)
        g = torch.Generator().manual_seed(0)
        self.register_buffer("tiebreak", torch.randn(channels, generator=g))

    @property
    def out_channels(self) -> int:
        return self.kmax * self.gru.hidden_size

    def _alpha(self, x: torch.Tensor) -> torch.Tensor:
        """LeakyReLU(w^T (x_i || x_j) + b) of eq. (4) for every pair: [B, K, K]."""
        n = x.shape[-1]
        w_i, w_j = self.edge.weight[0, :n], self.edge.weight[0, n:]
        # w^T (x_i || x_j) + b = w_i . x_i + w_j . x_j + b, for every pair at once
        a = (x @ w_i).unsqueeze(2) + (x @ w_j).unsqueeze(1) + self.edge.bias
        return F.leaky_relu(a, self.negative_slope)

    def node_scores(self, x: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        """s_i of eq. (5) (or its bounded form): [B, K]."""
        s = (adj * torch.exp(self._alpha(x))).sum(dim=2)
        return s / (1.0 + s) if self.scores == "bounded" else s

    @torch.no_grad()
    def sort_permutation(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """One-hot matrix P [B, K, K] with ``P @ rows`` the rows in score order: real nodes with edges by
        ``log s_i`` descending, ties by the projection ``x . tiebreak`` descending, then by position;
        nodes without edges and padding (zero GRU inputs either way) after them."""
        alpha = self._alpha(x)
        fill = torch.full_like(alpha, -1e30)
        lr = torch.where(adj > 0, alpha, fill)
        top = lr.amax(dim=2, keepdim=True)
        key = (top + torch.log(torch.exp(lr - top).sum(dim=2, keepdim=True))).squeeze(2)  # log s_i
        key = torch.where(mask > 0, key, torch.full_like(key, -2e30))
        tb = x @ self.tiebreak
        k = x.shape[1]
        pos = torch.arange(k, device=x.device)
        ki, kj = key.unsqueeze(2), key.unsqueeze(1)
        ti, tj = tb.unsqueeze(2), tb.unsqueeze(1)
        earlier = (pos.unsqueeze(0) < pos.unsqueeze(1)).unsqueeze(0)  # [1, i, j]: j listed before i
        before = (kj > ki) | ((kj == ki) & ((tj > ti) | ((tj == ti) & earlier)))  # j goes before i
        rank = before.to(x.dtype).sum(dim=2)  # [B, K]: how many nodes go before node i
        return (rank.unsqueeze(1) == pos.to(x.dtype).view(1, k, 1)).to(x.dtype)  # P[b, r, i] = rank_i == r

    def forward(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        s = self.node_scores(x, adj) * mask
        xs = x * s.unsqueeze(-1)  # eq. (6); padding rows stay 0
        if self.order == "score":
            xs = self.sort_permutation(x, adj, mask) @ xs  # exact: one 1.0 per row
        out, _ = self.gru(xs)  # eq. (8): every step's output kept
        return out.reshape(out.shape[0], -1)  # eq. (9)
