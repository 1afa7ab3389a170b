"""The real rows of the padded dense form (``docs/graph-contract.md``): a row-wise function run on them
alone, the padded rows left zero (the GIN's MLP, ``models/gin.py``; BatchNorm's statistics, ``models/norm.py``)."""

from __future__ import annotations

from collections.abc import Callable

import torch


def on_real_rows(x: torch.Tensor, mask: torch.Tensor, fn: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``fn`` of the real rows of ``x`` (``mask > 0``) stacked as one ``[N, C]`` matrix, put back in their
    places.

    Shapes:
        x: [B, K, C], mask: [B, K], fn: [N, C] -> [N, C'] ; returns [B, K, C'], padded rows zero.
    """
    rows = torch.nonzero(mask.reshape(-1) > 0).squeeze(1)
    real = fn(x.reshape(-1, x.shape[-1]).index_select(0, rows))
    out = real.new_zeros(x.shape[0] * x.shape[1], real.shape[-1]).index_copy(0, rows, real)
    return out.view(x.shape[0], x.shape[1], -1)
