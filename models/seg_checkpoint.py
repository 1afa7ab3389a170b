"""The segmenter's checkpoint: ``save_segmenter`` writes it (a plain dict that ``torch.load(...,
weights_only=True)`` reads; the convention of ``vpr.models.checkpoint``), ``load_segmenter`` reads it back
as the network and the dict, and ``torch_predictor`` turns the network into the ``(rgb, depth) -> labels``
function the metrics score.

The dict's ``format`` is ``CHECKPOINT_KIND`` (``"segmenter"``) and ``format_version``
``CHECKPOINT_FORMAT_VERSION``; it also carries ``kind`` (the same value), the field that checkpoints
written before ``format`` have instead, and that readers of those still look for.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vpr.models.checkpoint import checkpoint_format, read_checkpoint, save_checkpoint
from vpr.models.seg_config import SegTrainConfig
from vpr.models.seg_input import network_input
from vpr.models.seg_metrics import PredictFn
from vpr.models.segnet import SegConfig, SegNet
from vpr.runtime import code_version
from vpr.runtime.classes import CLASS_NAMES, NUM_CLASSES
from vpr.runtime.files import check_format

CHECKPOINT_KIND = "segmenter"
CHECKPOINT_FORMAT_VERSION = 1


def save_segmenter(
    path: Path, net: SegNet, cfg: SegTrainConfig, norm: Mapping[str, Any], metrics: Mapping[str, Any]
) -> Path:
    """Write ``net``'s weights with its architecture, the training config, the input record ``norm``
    (``vpr.models.seg_input.network_input``), the classes and ``metrics`` (plain types) to ``path``,
    replacing the file atomically (``vpr.models.checkpoint.save_checkpoint``); return ``path``."""
    ckpt = {
        "format": CHECKPOINT_KIND,
        "kind": CHECKPOINT_KIND,
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "config": net.config.to_dict(),
        "train_config": cfg.to_dict(),
        "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "input": dict(norm),
        "classes": list(range(NUM_CLASSES)),
        "class_names": list(CLASS_NAMES),
        "metrics": dict(metrics),
        "code_version": code_version(),
    }
    return save_checkpoint(ckpt, path)


def load_segmenter(path: str | Path) -> tuple[SegNet, dict[str, Any]]:
    """The network (eval mode) and the checkpoint dict of a ``vpr-train-seg`` checkpoint (read with
    ``weights_only=True``), one with ``format`` or, written before it, with ``kind`` only. Raises
    ``FileNotFoundError`` / ``ValueError`` for a missing file or another kind of checkpoint."""
    try:
        ckpt = read_checkpoint(path)
    except ValueError as exc:
        raise ValueError(f"{path} is not a segmenter checkpoint (vpr-train-seg writes them; {exc})") from None
    kind = checkpoint_format(ckpt)
    if kind != CHECKPOINT_KIND:  # said as before check_format: tests/export quote "(kind ..."
        raise ValueError(f"{path} is not a segmenter checkpoint (kind {kind!r}, expected {CHECKPOINT_KIND!r})")
    meta = {"format": kind, "format_version": ckpt.get("format_version")}
    check_format(meta, path, CHECKPOINT_KIND, CHECKPOINT_FORMAT_VERSION, "a segmenter checkpoint")
    net = SegNet(SegConfig.from_dict(ckpt["config"]))
    net.load_state_dict(ckpt["state_dict"])
    return net.eval(), ckpt


def torch_predictor(net: SegNet, norm: Mapping[str, Any]) -> PredictFn:
    """``(rgb, depth) -> labels`` of ``net`` in eval mode (for ``evaluate_segmenter``); output channel k
    is class id k."""

    @torch.no_grad()
    def predict(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        net.eval()
        x = torch.from_numpy(network_input(rgb, depth, norm))[None]
        return net(x)[0].argmax(0).numpy().astype(np.uint8)

    return predict
