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
  the pooling is then invariant to any permutation of the real nodes. The sort key is the raw
  ``s_i`` (same order as the bounded score, but it does not saturate: ``s / (1 + s)`` rounds to 1.0
  in float32 once ``s > 1.7e7``, which a trained model reaches, and would then tie distinct nodes);
  ties go to a fixed random projection of the node's features, then to the listing order (only nodes
  with equal features and scores get there, and those give equal GRU inputs). The lexicographic
  order is two stable descending sorts (projection, then score): ``torch.sort(stable=True)`` in
  PyTorch, and in the exported graph ONNX ``TopK``, whose specification breaks ties by the lower
  index, which is the same stable order (``torch.sort(stable=True)`` itself does not export).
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
#: The largest ``alpha`` the exponential of eq. (5) sees: ``kmax`` (100) edges of ``exp(80)`` still sum to a
#: finite float32 (5.5e36 < 3.4e38).
MAX_ALPHA = 80.0


class GSAP(nn.Module):
    """Args:
        channels: node feature size n.
        gru_size: GRU hidden size p (the output has ``p * kmax`` values).
        kmax: padded sequence length.
        order: ``"score"`` (permutation-invariant) or ``"paper"``.
        scores: ``"bounded"`` or ``"raw"``.

    Shapes:
        x: [B, K, n], adj: [B, K, K], mask: [B, K] -> [B, kmax * p], for any ``K <= kmax`` (a batch
        padded to its largest graph gives the same result as one padded to ``kmax``)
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

    def raw_scores(self, x: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        """s_i of eq. (5), unbounded: [B, K].

        .. warning::
            ``alpha`` is clamped at ``MAX_ALPHA`` before the exponential: float32 ``exp`` overflows to
            ``inf`` above 88, and ``0 * inf`` (a pair that is no edge) is NaN, which would make the whole
            graph's embedding NaN. Below the clamp nothing changes.
        """
        return (adj * torch.exp(self._alpha(x).clamp(max=MAX_ALPHA))).sum(dim=2)

    def bound(self, raw: torch.Tensor) -> torch.Tensor:
        """The configured score from the raw ``s_i``: ``s / (1 + s)`` when bounded, else ``s``."""
        return raw / (1.0 + raw) if self.scores == "bounded" else raw

    def node_scores(self, x: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        """s_i of eq. (5) (or its bounded form): [B, K]."""
        return self.bound(self.raw_scores(x, adj))

    @torch.no_grad()
    def sort_order(self, x: torch.Tensor, raw: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Node indices [B, K] in score order: real nodes by raw ``s_i`` descending (nodes without
        edges have 0), ties by the projection ``x . tiebreak`` descending, then by position;
        padding after them. ``rows.gather(1, order)`` lists the rows in that order."""
        key = torch.where(mask > 0, raw, torch.full_like(raw, -1.0))
        tb = x @ self.tiebreak
        if torch.onnx.is_in_onnx_export():  # ONNX TopK: ties to the lower index, i.e. a stable sort
            first = torch.topk(tb, tb.shape[1], dim=1).indices
            second = torch.topk(key.gather(1, first), tb.shape[1], dim=1).indices
        else:
            first = torch.sort(tb, dim=1, descending=True, stable=True).indices
            second = torch.sort(key.gather(1, first), dim=1, descending=True, stable=True).indices
        return first.gather(1, second)

    def sequence(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The GRU's input before its zero padding to ``kmax`` (eqs. 6-7): every node scaled by its
        score, in score order (``order="score"``) or as listed: [B, K, n]."""
        raw = self.raw_scores(x, adj) * mask
        xs = x * self.bound(raw).unsqueeze(-1)  # eq. (6); padding rows stay 0
        if self.order == "score":
            order = self.sort_order(x, raw, mask)
            if torch.onnx.is_in_onnx_export():
                return xs.gather(1, order.unsqueeze(-1).expand_as(xs))
            # the same rows picked whole by their flat index: a copy per row, where ``gather`` reads an
            # index per value and its gradient is scattered value by value
            b, k, c = xs.shape
            rows = (order + torch.arange(b, device=order.device).unsqueeze(1) * k).reshape(-1)
            xs = xs.reshape(b * k, c).index_select(0, rows).view(b, k, c)
        return xs

    def forward(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        xs = self.sequence(x, adj, mask)
        if xs.shape[1] < self.kmax:  # a batch padded to fewer than kmax nodes: the rest are zero rows
            xs = F.pad(xs, (0, 0, 0, self.kmax - xs.shape[1]))
        out, _ = self.gru(xs)  # eq. (8): every step's output kept
        return out.reshape(out.shape[0], -1)  # eq. (9)
