"""Turning the camera about the vertical axis, on graphs: a training augmentation for heading changes.

The geometry (positions rotated, boxes moved through the pinhole, nodes that leave the view dropped) is
``vpr.runtime.turn`` (its docstring has the equations), shared with the place database's turned views so
that training and the map turn graphs the same way; this wraps it for torch batches. What the turned
camera would newly see on the other side is not invented; node dropout stands in for it.
"""

from __future__ import annotations

import torch

from vpr.runtime.turn import Lens, TurnColumns
from vpr.runtime.turn import turn_graphs as _turn_numpy

__all__ = ["TurnColumns", "turn_graphs"]


def turn_graphs(
    x: torch.Tensor,
    m: torch.Tensor,
    a: torch.Tensor,
    theta: torch.Tensor,
    cols: TurnColumns,
    hfov_deg: float = 90.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The batch seen from centred cameras of field of view ``hfov_deg`` turned by ``theta`` radians
    (left positive), one angle per graph (``vpr.runtime.turn.turn_graphs``).

    Args:
        x: node features, padded.
        m: node mask, 1 for real nodes.
        a: dense adjacency.
        theta: the turn of each graph.
        cols: where ``X, Z, x, y, w, h, a`` sit (``TurnColumns.of``).
        hfov_deg: horizontal field of view of the camera the graphs came from (``vpr-sim``'s: 90).

    Shapes:
        x: [B, K, F]; m: [B, K]; a: [B, K, K]; theta: [B]. Returns tensors of the same shapes; a graph
        whose every node would leave the view is returned unturned.
    """
    lens = Lens.of_fov(hfov_deg)
    out = _turn_numpy(x.numpy(), m.numpy(), a.numpy(), theta.double().numpy(), cols, lens)
    return tuple(torch.from_numpy(v) for v in out)  # type: ignore[return-value]
