"""Stochastic weight averaging (Izmailov et al., "Averaging weights leads to wider optima and better
generalization", UAI 2018): the mean of the weights at the end of the last epochs of a run at a
constant learning rate, then the BatchNorm statistics recomputed for those weights.

.. math::
    \\bar{\\theta} = \\frac{1}{n} \\sum_{i=1}^{n} \\theta_{T - n + i}

``vpr-train --swa-epochs N`` (``TrainConfig.swa_epochs``). The training's learning rate is constant, so
the last epochs are SWA's sampling phase as they are. Averaged weights have no running statistics of
their own (each epoch's are of its weights), so ``recompute_batchnorm`` runs the training batches
through the network once in training mode with a cumulative mean (``torch.optim.swa_utils.update_bn``
does that for ``nn.BatchNorm`` layers; ``MaskedBatchNorm`` is not one).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch

from vpr.models.norm import MaskedBatchNorm


def average_states(states: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The mean of ``states`` (state dicts of one network) for every floating-point tensor; the others
    (counters) from the last state."""
    if not states:
        raise ValueError("no weights to average")
    out = {}
    for key, last in states[-1].items():
        if last.is_floating_point():
            out[key] = torch.stack([s[key] for s in states]).mean(0)
        else:
            out[key] = last.clone()
    return out


@torch.no_grad()
def recompute_batchnorm(
    net: torch.nn.Module, batches: Iterable[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
) -> int:
    """Reset every ``MaskedBatchNorm`` of ``net`` and set its running mean and variance to the mean over
    ``batches`` (``(features, mask, adjacency)``) of each batch's statistics, as computed in training
    mode. Returns the number of batches used; ``net`` is left in eval mode with its other state as it was."""
    norms = [m for m in net.modules() if isinstance(m, MaskedBatchNorm)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.running_mean.zero_()
        m.running_var.fill_(1.0)
    net.train()
    used = 0
    try:
        for x, mask, adjacency in batches:
            if int((mask > 0).sum()) < 2:
                continue
            used += 1
            for m in norms:
                m.momentum = 1.0 / used  # cumulative mean: batch b weighs 1/b
            net(x, mask, adjacency)
    finally:
        for m, momentum in zip(norms, momenta, strict=True):
            m.momentum = momentum
        net.eval()
    if norms and not used:
        raise ValueError("no batch with two real nodes to recompute the BatchNorm statistics from")
    return used
