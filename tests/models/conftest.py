"""Random graph batches in both forms: dense padded (docs/graph-contract.md) and PyG's sparse batch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

torch = pytest.importorskip("torch")


@dataclass
class Batch:
    x: torch.Tensor  # [B, K, F]
    mask: torch.Tensor  # [B, K]
    adj: torch.Tensor  # [B, K, K]
    sizes: list[int]
    # PyG form
    x_flat: torch.Tensor  # [N, F]
    edge_index: torch.Tensor  # [2, E] both directions
    batch: torch.Tensor  # [N]


def random_batch(seed: int, sizes: list[int], kmax: int, f: int, p_edge: float = 0.3) -> Batch:
    rng = np.random.default_rng(seed)
    b = len(sizes)
    x = np.zeros((b, kmax, f), np.float32)
    mask = np.zeros((b, kmax), np.float32)
    adj = np.zeros((b, kmax, kmax), np.float32)
    flat, edges, batch = [], [], []
    offset = 0
    for g, n in enumerate(sizes):
        feats = rng.standard_normal((n, f)).astype(np.float32)
        x[g, :n] = feats
        mask[g, :n] = 1
        a = np.triu((rng.random((n, n)) < p_edge).astype(np.float32), 1)
        a = a + a.T
        adj[g, :n, :n] = a
        flat.append(feats)
        i, j = np.nonzero(a)
        edges.append(np.stack([i, j]) + offset)
        batch.append(np.full(n, g))
        offset += n
    t = torch.from_numpy
    return Batch(
        t(x),
        t(mask),
        t(adj),
        sizes,
        t(np.concatenate(flat)),
        t(np.concatenate(edges, axis=1).astype(np.int64)),
        t(np.concatenate(batch).astype(np.int64)),
    )


@pytest.fixture
def batch() -> Batch:
    return random_batch(0, [1, 5, 12, 7, 20], kmax=24, f=6)


@pytest.fixture
def make_batch():
    """``make_batch(seed, sizes, kmax, f, p_edge=0.3)``: a random batch in both forms."""
    return random_batch


@pytest.fixture
def permute_nodes():
    """``permute_nodes(batch, seed) -> (x, adj)``: the same graphs, real nodes listed in another order."""

    def permute(b: Batch, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        g = torch.Generator().manual_seed(seed)
        x, adj = b.x.clone(), b.adj.clone()
        for i, n in enumerate(b.sizes):
            p = torch.randperm(n, generator=g)
            x[i, :n] = b.x[i, :n][p]
            adj[i, :n, :n] = b.adj[i, :n, :n][p][:, p]
        return x, adj

    return permute
