r"""The place-recognition network: three units of GIN -> BatchNorm -> global pooling, concatenated (eq. 10),
then an MLP classifier (log-softmax) and a compact L2-normalised embedding head.

.. math::
    \mathbf{X}_l = \mathrm{BN}_l(\mathrm{ReLU}(\mathrm{GIN}_l(\mathbf{X}_{l-1}, A))), \quad
    \mathbf{x}_{gd} = \big\|_{l=1}^{3} \mathrm{Pool}_l(\mathbf{X}_l)

.. math::
    \log p = \mathrm{LogSoftmax}(\mathrm{MLP}(\mathbf{x}_{gd})), \quad
    \mathbf{e} = W \mathbf{x}_{gd} / \lVert W \mathbf{x}_{gd} \rVert

Inputs are the padded dense form of ``docs/graph-contract.md``: ``features [B, kmax, F]``,
``mask [B, kmax]``, ``adjacency [B, kmax, kmax]``; training and evaluation may pad a batch to its largest
graph instead (``K <= kmax`` nodes), which gives the same outputs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from vpr.models.gin import DenseGINConv
from vpr.models.gsap import GSAP, ORDERS, SCORES
from vpr.models.norm import MaskedBatchNorm
from vpr.models.padding import on_real_rows
from vpr.models.pooling import POOLINGS, AddPool, MaxPool, MeanPool, Set2SetPool
from vpr.models.stacked_gru import stacked_gru


@dataclass(frozen=True)
class ModelConfig:
    """The network's sizes and pooling (stored in checkpoints and in the ONNX metadata)."""

    in_channels: int
    num_classes: int
    kmax: int = 100
    hidden: int = 128
    gru_size: int = 32
    pooling: str = "gsap"
    gsap_order: str = "score"
    gsap_scores: str = "bounded"
    embedding_dim: int = 256
    dropout: float = 0.2

    def __post_init__(self) -> None:
        for what, value, valid in (
            ("pooling", self.pooling, POOLINGS),
            ("GSAP order", self.gsap_order, ORDERS),
            ("GSAP scores", self.gsap_scores, SCORES),
        ):
            if value not in valid:
                raise ValueError(f"unknown {what} {value!r}; valid: {', '.join(valid)}")
        if self.in_channels < 1 or self.num_classes < 1 or self.kmax < 1:
            raise ValueError("in_channels, num_classes and kmax must be positive")

    def to_json(self) -> dict:
        return asdict(self)


def make_pool(config: ModelConfig, channels: int) -> nn.Module:
    if config.pooling == "gsap":
        return GSAP(channels, config.gru_size, config.kmax, config.gsap_order, config.gsap_scores)
    return {"add": AddPool, "mean": MeanPool, "max": MaxPool, "set2set": Set2SetPool}[config.pooling](channels)


class GraphVPRNet(nn.Module):
    """Shapes: features [B, K, F], mask [B, K], adjacency [B, K, K] ->
    (embedding [B, embedding_dim] unit length, log_probs [B, num_classes])."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden
        self.convs = nn.ModuleList([DenseGINConv(config.in_channels if i == 0 else h, h) for i in range(3)])
        self.norms = nn.ModuleList([MaskedBatchNorm(h) for _ in range(3)])
        self.pools = nn.ModuleList([make_pool(config, h) for _ in range(3)])
        gd = sum(p.out_channels for p in self.pools)
        self.classifier = nn.Sequential(
            nn.Linear(gd, h), nn.ReLU(), nn.Dropout(config.dropout), nn.Linear(h, config.num_classes)
        )
        self.embed = nn.Linear(gd, config.embedding_dim)

    def node_states(self, features: torch.Tensor, mask: torch.Tensor, adjacency: torch.Tensor) -> list[torch.Tensor]:
        """Node features after each unit's GIN -> ReLU -> BatchNorm: three [B, K, hidden] tensors."""
        x, states = features, []
        for conv, norm in zip(self.convs, self.norms, strict=True):
            if torch.onnx.is_in_onnx_export():  # a fixed graph for the runtime: each layer over every row
                x = norm(F.relu(conv(x, adjacency, mask)), mask)
            else:  # GIN's MLP, the ReLU and BatchNorm in one pass over the real rows: the same numbers
                x = on_real_rows(conv.aggregate(x, adjacency), mask, lambda r, c=conv, n=norm: n.rows(F.relu(c.mlp(r))))
            states.append(x)
        return states

    def descriptor(self, features: torch.Tensor, mask: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
        """The paper's graph global descriptor x_gd (eq. 10): [B, sum of pooled sizes]."""
        states = self.node_states(features, mask, adjacency)
        if self.config.pooling == "gsap" and not torch.onnx.is_in_onnx_export():
            # the three GRUs side by side (models/stacked_gru.py): the same numbers as each pool's own
            # forward, which the ONNX export keeps (a parity test compares them)
            seqs = [pool.sequence(x, adjacency, mask) for x, pool in zip(states, self.pools, strict=True)]
            return stacked_gru([pool.gru for pool in self.pools], seqs, self.config.kmax)
        return torch.cat([pool(x, adjacency, mask) for x, pool in zip(states, self.pools, strict=True)], dim=-1)

    def forward(
        self, features: torch.Tensor, mask: torch.Tensor, adjacency: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        gd = self.descriptor(features, mask, adjacency)
        embedding = F.normalize(self.embed(gd), dim=-1)
        return embedding, F.log_softmax(self.classifier(gd), dim=-1)
