"""Batch normalisation over the real nodes of padded graphs.

.. math::
    \\hat{\\mathbf{x}}_i = \\gamma \\odot \\frac{\\mathbf{x}_i - \\mu}{\\sqrt{\\sigma^2 + \\varepsilon}} + \\beta,
    \\quad \\mu, \\sigma^2 \\text{ over the real nodes of the batch only}

A plain ``BatchNorm1d`` over padded rows gets the statistics wrong in proportion to the fill (with 49%
real rows its mean is 0.49 of the true one), so padding is excluded; equal to ``BatchNorm1d`` on the
stacked real nodes (what PyTorch Geometric does).
"""

from __future__ import annotations

import torch
from torch import nn


class MaskedBatchNorm(nn.Module):
    """Args:
        channels: feature size C.
        momentum, eps: as ``torch.nn.BatchNorm1d``.

    Shapes:
        x: [B, K, C], mask: [B, K] -> [B, K, C], padded rows zero.
    """

    def __init__(self, channels: int, momentum: float = 0.1, eps: float = 1e-5) -> None:
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        m = mask.unsqueeze(-1)
        if self.training and (n := m.sum()) >= 2:  # BatchNorm1d refuses one value per channel too
            mean = (x * m).sum(dim=(0, 1)) / n
            var = (((x - mean) * m) ** 2).sum(dim=(0, 1)) / n
            with torch.no_grad():
                self.running_mean.lerp_(mean, self.momentum)
                self.running_var.lerp_(var * n / (n - 1), self.momentum)
            return ((x - mean) / torch.sqrt(var + self.eps) * self.weight + self.bias) * m
        # the running statistics as one scale and one shift, which the ONNX exporter folds to constants
        scale = self.weight / torch.sqrt(self.running_var + self.eps)
        return (x * scale + (self.bias - self.running_mean * scale)) * m
