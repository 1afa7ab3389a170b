"""Batch normalisation over the real nodes of padded graphs.

.. math::
    \\hat{\\mathbf{x}}_i = \\gamma \\odot \\frac{\\mathbf{x}_i - \\mu}{\\sqrt{\\sigma^2 + \\varepsilon}} + \\beta,
    \\quad \\mu, \\sigma^2 \\text{ over the real nodes of the batch only}

A plain ``BatchNorm1d`` over padded rows gets the statistics wrong in proportion to the fill (with 49%
real rows its mean is 0.49 of the true one), so padding is excluded: in training the real nodes are
stacked and go through ``F.batch_norm`` (what ``BatchNorm1d`` and PyTorch Geometric do, one fused kernel
each way), whatever the padded rows hold; the output's padded rows are zero.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from vpr.models.padding import on_real_rows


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

    def rows(self, real: torch.Tensor) -> torch.Tensor:
        """The normalisation of the real rows alone, stacked as one ``[N, C]`` matrix (``GraphVPRNet``
        runs it inside its GIN's pass over the real rows): in training PyTorch's own batch norm of them
        (one fused kernel each way, and the running statistics updated as ``BatchNorm1d`` does), else
        ``running``."""
        if self.training and real.shape[0] >= 2:  # BatchNorm1d refuses one value per channel too
            return F.batch_norm(
                real,
                self.running_mean,
                self.running_var,
                self.weight,
                self.bias,
                training=True,
                momentum=self.momentum,
                eps=self.eps,
            )
        return self.running(real)

    def running(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` normalised by the running statistics, as one scale and one shift (which the ONNX
        exporter folds to constants)."""
        scale = self.weight / torch.sqrt(self.running_var + self.eps)
        return x * scale + (self.bias - self.running_mean * scale)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.training:
            return on_real_rows(x, mask, self.rows)  # the real rows, then back in their places
        return self.running(x) * mask.unsqueeze(-1)
