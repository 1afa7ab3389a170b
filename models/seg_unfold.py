"""A trainable segmenter from an exported one: fine-tune a segmenter whose checkpoint you do not have.

The runtime ships ``segmenter.onnx`` only (``vpr.runtime.default_segmenter_path()``), and ``vpr-export``
folds every BatchNorm into the convolution before it, so the file holds, for each ``Conv -> BatchNorm``
pair of ``vpr.models.segnet``, one convolution of weight :math:`W'` and bias :math:`b'`:

.. math::
    W' = \\frac{\\gamma}{\\sqrt{\\sigma^2 + \\epsilon}} W, \\qquad
    b' = \\beta - \\frac{\\gamma \\mu}{\\sqrt{\\sigma^2 + \\epsilon}}

where :math:`\\mu, \\sigma^2` are the running statistics. The split of :math:`W'` into :math:`W` and a
scale cannot be recovered, but any split gives the same network in eval mode. ``unfold_segmenter``
chooses the one a fine-tune can start from: the convolution keeps :math:`W'`, and each BatchNorm gets the
statistics its input really has on the given frames (:math:`\\mu_d, \\sigma_d^2`, per channel over the
frames' pixels), :math:`\\gamma = \\sqrt{\\sigma_d^2 + \\epsilon}` and :math:`\\beta = \\mu_d + b'`. Eval mode
then computes exactly the exported network, and training mode (batch statistics) starts close to it,
because a batch of those frames has about those statistics. Without that, a BatchNorm set to the
identity would normalise by batch statistics the network was never trained with, and the first steps of
the fine-tune would undo the segmenter.

The architecture is found by matching the file's convolution weights (names and shapes) against each
preset of ``SEG_PRESETS``; the input normalisation is the file's ``input`` metadata; the result is
checked against onnxruntime on the given frames before it is handed out.

.. warning::
    The convolution names are those ``torch.onnx.export(dynamo=True)`` writes (the module path; the
    folded bias ``<conv>.weight_bias``). Another exporter may name them otherwise: the preset match or
    the parity check then refuses the file, naming the problem.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from vpr.models.seg_input import network_input
from vpr.models.segnet import SEG_PRESETS, SegNet, seg_preset
from vpr.runtime.classes import NUM_CLASSES
from vpr.runtime.segmenter import Segmenter

#: The keys of a checkpoint's ``input`` record (``vpr.models.seg_input.network_input``'s ``norm``).
INPUT_KEYS = ("channels", "mean", "std", "scale", "max_depth", "height", "width")
#: Largest |torch - onnxruntime| logit difference accepted, relative to the largest |logit|.
PARITY_TOLERANCE = 1e-3


def _initializers(path: Path) -> dict[str, np.ndarray]:
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    return {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}


def _conv_bn_pairs(net: nn.Module) -> list[tuple[str, nn.Conv2d, nn.BatchNorm2d | None]]:
    """Every convolution of ``net`` with the BatchNorm that follows it (None for one with a bias)."""
    pairs: list[tuple[str, nn.Conv2d, nn.BatchNorm2d | None]] = []
    pending: tuple[str, nn.Conv2d] | None = None
    for name, m in net.named_modules():
        if isinstance(m, nn.Conv2d):
            if pending is not None:
                raise AssertionError(f"convolution {pending[0]} has neither a bias nor a BatchNorm after it")
            if m.bias is not None:
                pairs.append((name, m, None))
            else:
                pending = (name, m)
        elif isinstance(m, nn.BatchNorm2d):
            assert pending is not None and pending[1].out_channels == m.num_features, name
            pairs.append((pending[0], pending[1], m))
            pending = None
    assert pending is None, pending
    return pairs


def _bias_key(name: str, bn: nn.BatchNorm2d | None) -> str:
    """The file's name of convolution ``name``'s bias: its own, or the one folded from ``bn``."""
    return f"{name}.bias" if bn is None else f"{name}.weight_bias"


def _matches(net: SegNet, inits: Mapping[str, np.ndarray]) -> bool:
    for name, conv, bn in _conv_bn_pairs(net):
        w, b = inits.get(f"{name}.weight"), inits.get(_bias_key(name, bn))
        if w is None or b is None or tuple(w.shape) != tuple(conv.weight.shape) or b.shape != (conv.out_channels,):
            return False
    return True


def _load_folded(net: SegNet, inits: Mapping[str, np.ndarray]) -> None:
    """The folded weights into ``net``, each BatchNorm the identity plus the folded bias (eval mode)."""
    with torch.no_grad():
        for name, conv, bn in _conv_bn_pairs(net):
            conv.weight.copy_(torch.tensor(inits[f"{name}.weight"]))
            bias = torch.tensor(inits[_bias_key(name, bn)])
            if bn is None:
                conv.bias.copy_(bias)
                continue
            bn.weight.fill_(1.0)
            bn.bias.copy_(bias)
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)  # 1 / sqrt(var + eps) = 1


@torch.no_grad()
def _input_statistics(net: SegNet, frames: torch.Tensor, batch: int) -> dict[nn.BatchNorm2d, tuple[Any, Any]]:
    """Per BatchNorm, the mean and (biased) variance of its input over ``frames``' pixels, in eval mode."""
    sums: dict[nn.Module, tuple[Any, Any, int]] = {}  # per channel: sum, sum of squares; pixels

    def hook(module: nn.Module, args: tuple[torch.Tensor, ...]) -> None:
        x = args[0].double()
        total, squares, count = sums.get(module, (0.0, 0.0, 0))
        sums[module] = (total + x.sum((0, 2, 3)), squares + (x * x).sum((0, 2, 3)), count + x.numel() // x.shape[1])

    handles = [m.register_forward_pre_hook(hook) for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    try:
        net.eval()
        for s in range(0, len(frames), batch):
            net(frames[s : s + batch])
    finally:
        for h in handles:
            h.remove()
    out = {}
    for m, (total, squares, count) in sums.items():
        mean = total / count
        out[m] = (mean, (squares / count - mean * mean).clamp_min(0.0))
    return out


def _parity(net: SegNet, seg: Segmenter, frames: torch.Tensor) -> float:
    """Largest |torch - onnxruntime| logit difference over ``frames`` relative to the largest |logit|."""
    with torch.no_grad():
        ours = net.eval()(frames).numpy()
    theirs = seg.session.run(None, {seg.info.input.name: frames.numpy()})[0]  # vpr-export: a dynamic batch
    return float(np.abs(ours - theirs).max() / max(float(np.abs(theirs).max()), 1.0))


def unfold_segmenter(
    path: str | Path, frames: Sequence[tuple[np.ndarray, np.ndarray | None]], batch: int = 8
) -> tuple[SegNet, dict[str, Any]]:
    """The exported segmenter at ``path`` as a trainable ``SegNet`` (module docstring), its BatchNorm
    statistics taken on ``frames``, and a checkpoint-like dict (``state_dict``, ``config``, ``input``,
    ``train_config`` with the matched ``preset``, ``model_id``) for ``vpr-train-seg --init``.

    Args:
        path: a ``vpr-export``-ed segmenter (``.onnx`` with graphvpr metadata).
        frames: ``(rgb, depth)`` pairs at the file's input size, normalised here with its ``input``
            metadata (``vpr.models.seg_input.network_input``); the BatchNorm statistics are theirs, so
            give frames like those the fine-tune trains on (a few dozen, every condition).
        batch: frames per forward pass.

    Shapes:
        frames: rgb ``(H, W, 3)`` uint8, depth ``(H, W)`` float32 metres (NaN: no reading; None for an
        RGB segmenter), ``H, W`` the file's input size.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` for a file without graphvpr
    segmenter metadata, one whose weights match no preset, frames of the wrong shape, or a result that
    does not compute what the file computes.
    """
    path = Path(path)
    seg = Segmenter(path, threads=1)
    raw = seg.info.raw
    if raw is None or "input" not in raw:
        raise ValueError(f"{path} has no graphvpr segmenter metadata (vpr-export writes it): its input is unknown")
    norm = {k: raw["input"][k] for k in INPUT_KEYS}
    want = (norm["height"], norm["width"])
    if not frames:
        raise ValueError("no frames to take the BatchNorm statistics on")
    sizes = sorted({tuple(rgb.shape[:2]) for rgb, _ in frames})
    if sizes != [want]:
        raise ValueError(
            f"{path} takes {want[1]}x{want[0]} frames; these are {', '.join(f'{w}x{h}' for h, w in sizes)}"
        )
    uses_depth = len(norm["channels"]) == 4
    inits = _initializers(path)
    found = None
    for preset in SEG_PRESETS:
        net = SegNet(seg_preset(preset, in_channels=len(norm["channels"]), num_classes=NUM_CLASSES))
        if _matches(net, inits):
            found = preset
            break
    if found is None:
        raise ValueError(
            f"{path}: its convolutions match no segmenter preset ({', '.join(SEG_PRESETS)}); is it a vpr-export "
            "of a vpr-train-seg checkpoint?"
        )
    _load_folded(net, inits)
    x = torch.from_numpy(np.stack([network_input(rgb, depth if uses_depth else None, norm) for rgb, depth in frames]))
    with torch.no_grad():
        for bn, (mean, var) in _input_statistics(net, x, batch).items():
            bias = bn.bias.double()
            bn.running_mean.copy_(mean)
            bn.running_var.copy_(var)
            bn.weight.copy_(torch.sqrt(var + bn.eps))
            bn.bias.copy_(mean + bias)
    gap = _parity(net, seg, x[: min(len(x), 4)])
    if not gap <= PARITY_TOLERANCE:
        raise ValueError(
            f"{path}: the unfolded network differs from the file by {gap:.2e} of its largest logit (more than "
            f"{PARITY_TOLERANCE:g}); its weights are not laid out as vpr-export writes them"
        )
    ckpt = {
        "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "config": net.config.to_dict(),
        "input": norm,
        "train_config": {"preset": found},
        "model_id": seg.info.model_id,
    }
    return net.eval(), ckpt
