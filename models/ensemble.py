"""Several graph models of one graph contract as one network: their embeddings side by side.

.. math::
    \\mathbf{e} = \\frac{1}{\\sqrt{n}} \\big(\\mathbf{e}_1 \\,\\|\\, \\dots \\,\\|\\, \\mathbf{e}_n\\big),
    \\qquad \\mathbf{e} \\cdot \\mathbf{e}' = \\frac{1}{n} \\sum_{i=1}^{n} \\mathbf{e}_i \\cdot \\mathbf{e}'_i,
    \\qquad \\log p = \\log \\frac{1}{n} \\sum_{i=1}^{n} p_i

Each member's embedding ``e_i`` is unit length, so ``e`` is too, and the cosine similarity of two
ensemble embeddings is the mean of the members' cosine similarities: the place database, its search and
the verification take it as any other embedding (``vpr-export --ensemble``; ``docs/graph-contract.md``:
the inputs are the members' own, the embedding is ``n * D`` long). The class probabilities are the
members' mean. Members trained alike on the same graphs (another seed, or graphs of another segmenter's
labels) make errors that are partly independent, which the mean similarity averages out; the price is
one forward pass per member.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


class EnsembleNet(nn.Module):
    """Args:
        members: graph models (``GraphVPRNet``) that take the same padded inputs (the same ``kmax`` and
            feature columns) and predict the same classes.

    Shapes:
        features: [B, K, F], mask: [B, K], adjacency: [B, K, K] -> embedding [B, n * D] (unit length),
        log_probs [B, C]
    """

    def __init__(self, members: Sequence[nn.Module]) -> None:
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two members, got {len(members)}")
        self.members = nn.ModuleList(members)

    @property
    def pools(self) -> list[nn.Module]:
        """Every member's pooling layers, in member order (the export's near-tie check reads them)."""
        return [p for m in self.members for p in getattr(m, "pools", [])]

    @property
    def embedding_dim(self) -> int:
        return sum(m.config.embedding_dim for m in self.members)

    def forward(
        self, features: torch.Tensor, mask: torch.Tensor, adjacency: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        outs = [m(features, mask, adjacency) for m in self.members]
        embedding = torch.cat([e for e, _ in outs], dim=-1) / math.sqrt(len(outs))  # members' are unit length
        log_probs = torch.logsumexp(torch.stack([lp for _, lp in outs]), dim=0) - math.log(len(outs))
        return embedding, log_probs
