"""Baseline global poolings of the paper's ablation (section 4.4), over the real nodes of padded graphs.

.. math::
    \\mathrm{add}: \\sum_i \\mathbf{x}_i, \\quad \\mathrm{mean}: \\tfrac{1}{k}\\sum_i \\mathbf{x}_i, \\quad
    \\mathrm{max}: \\max_i \\mathbf{x}_i

Set2Set (Vinyals et al., 2016) runs ``steps`` rounds of content attention with an LSTM:

.. math::
    \\mathbf{q}_t = \\mathrm{LSTM}(\\mathbf{q}^*_{t-1}), \\quad
    a_{i,t} = \\mathrm{softmax}_i(\\mathbf{x}_i \\cdot \\mathbf{q}_t), \\quad
    \\mathbf{r}_t = \\sum_i a_{i,t} \\mathbf{x}_i, \\quad \\mathbf{q}^*_t = \\mathbf{q}_t \\| \\mathbf{r}_t

All are invariant to the order of the real nodes. An empty graph (no real node) pools to zeros.

Shapes (every class): x: [B, K, C], mask: [B, K] -> [B, out_channels]
"""

from __future__ import annotations

import torch
from torch import nn

POOLINGS = ("gsap", "add", "mean", "max", "set2set")


class AddPool(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.out_channels = channels

    def forward(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return (x * mask.unsqueeze(-1)).sum(dim=1)


class MeanPool(AddPool):
    def forward(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        n = mask.sum(dim=1, keepdim=True).clamp(min=1.0)
        return (x * mask.unsqueeze(-1)).sum(dim=1) / n


class MaxPool(AddPool):
    def forward(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        filled = torch.where(mask.unsqueeze(-1) > 0, x, torch.full_like(x, -torch.inf))
        out = filled.max(dim=1).values
        return torch.where(torch.isinf(out), torch.zeros_like(out), out)


class Set2SetPool(nn.Module):
    """Args: channels C, steps (processing rounds). Output ``2 * C``."""

    def __init__(self, channels: int, steps: int = 3) -> None:
        super().__init__()
        self.channels, self.steps = channels, steps
        self.out_channels = 2 * channels
        self.lstm = nn.LSTM(2 * channels, channels, batch_first=True)

    def forward(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        h = (x.new_zeros(1, b, self.channels), x.new_zeros(1, b, self.channels))
        q_star = x.new_zeros(b, 2 * self.channels)
        real = mask > 0
        for _ in range(self.steps):
            q, h = self.lstm(q_star.unsqueeze(1), h)
            q = q.squeeze(1)
            e = (x * q.unsqueeze(1)).sum(dim=-1)
            e = torch.where(real, e, torch.full_like(e, -torch.inf))
            a = torch.softmax(e, dim=1)
            a = torch.where(real, a, torch.zeros_like(a))  # an empty graph: all -inf -> NaN -> 0
            r = (a.unsqueeze(-1) * x).sum(dim=1)
            q_star = torch.cat([q, r], dim=-1)
        return q_star
