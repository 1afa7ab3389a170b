"""Dense GIN convolution over padded graphs (paper eq. 1; Xu et al., ICLR 2019).

.. math::
    \\mathbf{x}'_i = h_\\Theta\\Big((1 + \\epsilon)\\,\\mathbf{x}_i + \\sum_{j \\in \\mathcal{N}(i)} \\mathbf{x}_j\\Big)

Inputs follow ``docs/graph-contract.md``: real nodes first, padding rows zero, a symmetric 0/1
adjacency with a zero diagonal.
"""

from __future__ import annotations

import torch
from torch import nn

from vpr.models.padding import on_real_rows


class DenseGINConv(nn.Module):
    """GIN on the dense padded form; padded rows are zero in the output (the MLP would map them to a
    non-zero vector through its biases).

    The aggregation is one batched product over the padded form; the MLP, where nearly all the work is,
    runs on the real rows alone (a batch padded to its largest graph is a third padding: 40.7 real nodes
    per graph against 66 rows in `airsim` training batches). The exported graph (ONNX) multiplies every
    row and masks after: the same numbers up to float rounding (the export's parity check,
    ``tests/export/test_exporter.py``).

    Args:
        in_channels: node feature size F.
        out_channels: output size.
        hidden: size of the MLP's hidden layer (default ``out_channels``).
        eps: initial epsilon; ``train_eps`` makes it learnable.

    Shapes:
        x: [B, K, F], adj: [B, K, K], mask: [B, K] -> [B, K, out_channels]
    """

    def __init__(
        self, in_channels: int, out_channels: int, hidden: int | None = None, eps: float = 0.0, train_eps: bool = True
    ) -> None:
        super().__init__()
        hidden = hidden or out_channels
        self.mlp = nn.Sequential(nn.Linear(in_channels, hidden), nn.ReLU(), nn.Linear(hidden, out_channels))
        self.eps = nn.Parameter(torch.tensor([eps])) if train_eps else None
        if not train_eps:
            self.register_buffer("eps_fixed", torch.tensor([eps]))

    def aggregate(self, x: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        """The MLP's input, (1 + eps) x_i + the sum of the neighbours' x_j: [B, K, F]."""
        eps = self.eps if self.eps is not None else self.eps_fixed
        return (1.0 + eps) * x + torch.bmm(adj, x)

    def forward(self, x: torch.Tensor, adj: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.aggregate(x, adj)
        if torch.onnx.is_in_onnx_export():  # a fixed graph for the runtime: every row, then the mask
            return self.mlp(h) * mask.unsqueeze(-1)
        return on_real_rows(h, mask, self.mlp)
