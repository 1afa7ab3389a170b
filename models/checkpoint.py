"""The checkpoint convention: what ``vpr-train`` writes and ``vpr-eval`` and ``vpr-export`` read.

A checkpoint is one ``torch.save``'d dict of tensors and plain Python values (str, int, float, bool, None,
lists, tuples, dicts), so ``torch.load(..., weights_only=True)`` reads it and a file can run no code. Its
``format`` field says what it holds: ``graphvpr-checkpoint`` (a graph model, ``CHECKPOINT_FORMAT``,
version ``CHECKPOINT_VERSION``) or a segmenter (``vpr.models.train_seg``, whose older checkpoints name
it in a ``kind`` field instead); ``checkpoint_format`` reads either.

A graph-model checkpoint holds ``state_dict``, ``model_config``, ``train_config``, ``split_config``,
``graph_config``, ``feature_names``, ``kmax``, ``classes``, ``class_to_place``, ``metrics`` and
``code_version`` (``vpr.models.train``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from vpr.models.net import GraphVPRNet, ModelConfig
from vpr.runtime.files import atomic_path, check_format

CHECKPOINT_FORMAT = "graphvpr-checkpoint"
CHECKPOINT_VERSION = 1


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The dict of any checkpoint file, read with ``weights_only=True``. ``FileNotFoundError`` for a
    missing file, ``ValueError`` for one that is not a checkpoint dict."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch.load fails in many ways on other files (unpickling, zip, struct errors)
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"{path} is not a checkpoint torch reads with weights_only=True ({reason})") from None
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path} is not a checkpoint: it holds a {type(ckpt).__name__}, not a dict")
    return ckpt


def checkpoint_format(ckpt: Mapping[str, Any]) -> str | None:
    """What a checkpoint holds: its ``format``, or the ``kind`` of an older segmenter checkpoint."""
    return ckpt.get("format", ckpt.get("kind"))


def save_checkpoint(ckpt: Mapping[str, Any], path: Path) -> Path:
    """Write ``ckpt`` to ``path`` (atomically: a reader sees the old file or the whole new one)."""
    with atomic_path(path) as tmp:
        torch.save(dict(ckpt), tmp)
    return path


def load_checkpoint(path: str | Path) -> tuple[GraphVPRNet, dict[str, Any]]:
    """The network (eval mode) and the dict of a ``vpr-train`` checkpoint. ``FileNotFoundError`` for a
    missing file, ``ValueError`` for another kind of file or checkpoint."""
    ckpt = read_checkpoint(path)
    check_format(ckpt, path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "a vpr-train checkpoint")
    net = GraphVPRNet(ModelConfig(**ckpt["model_config"]))
    net.load_state_dict(ckpt["state_dict"])
    return net.eval(), ckpt
