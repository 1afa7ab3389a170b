"""ONNX export of a ``vpr-train-seg`` checkpoint: the segmenter the lean runtime runs on frames that come
without label images.

    python -m vpr.export.segmenter runs/seg/checkpoint.pt --out segmenter.onnx [--json]

(``vpr-export`` hands a checkpoint whose ``format``, or ``kind`` in older ones, is ``"segmenter"`` to
``main`` here.) The model takes ``image [B, C, H, W]`` float32, the frame as
``vpr.models.seg_input.network_input`` prepares it, with a dynamic batch and the checkpoint's fixed ``H``
and ``W``, and gives ``logits [B, K, H, W]`` float32; channel ``k`` scores our class id ``classes[k]``.
Exported with ``torch.onnx.export(dynamo=True)``, opset 18.

The file's metadata holds one JSON document under the key ``graphvpr`` (``METADATA_KEY``, as for the
embedder) with ``format == "graphvpr-segmenter"``: the model id (a hash of the weights), the code
version, the input (name, layout, size, channels, ``scale``, ``mean``, ``std``, ``max_depth``: all that
``network_input`` needs), the output, the class ids and names of the output channels, the checkpoint's
metrics and the export's own checks.

At export, ``onnx.checker`` and a parity check of torch against onnxruntime on seeded random frames:
the export fails if the logits differ by more than ``SegExportConfig.parity_tolerance``; the share of
pixels whose arg-max class agrees is reported.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from vpr.export.onnx_file import (
    check_output,
    metadata_head,
    model_id,
    report_cli,
    torch_export,
    write_metadata,
    written,
)
from vpr.models.seg_checkpoint import load_segmenter
from vpr.models.seg_input import network_input
from vpr.models.segnet import SegNet
from vpr.runtime.embedder import open_session
from vpr.runtime.segmenter import SEGMENTER_FORMAT, SEGMENTER_FORMAT_VERSION

INPUT_NAME = "image"
OUTPUT_NAME = "logits"


@dataclass(frozen=True)
class SegExportConfig:
    """How ``export_segmenter`` exports and what its parity check accepts."""

    opset: int = 18
    parity_tolerance: float = 1e-3  # max |torch - onnxruntime| over the logits
    parity_frames: int = 3  # seeded random frames, run as one batch
    parity_seed: int = 0


@dataclass(frozen=True)
class SegExportReport:
    """What ``export_segmenter`` wrote and what its checks measured (``vpr-export --json`` prints it)."""

    path: Path
    model_id: str
    channels: tuple[str, ...]
    height: int
    width: int
    num_classes: int
    opset: int
    bytes: int
    parity_max_abs: float  # torch vs onnxruntime logits
    label_agreement: float  # share of pixels with the same arg-max class
    seconds: float

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["path"] = str(self.path)
        d["channels"] = list(self.channels)
        return d


def segmenter_id(state_dict: Mapping[str, torch.Tensor]) -> str:
    """``"seg-"`` and 16 hex digits of the SHA-256 of the weights (the embedder's ``model_id`` hash)."""
    return "seg-" + model_id(dict(state_dict)).removeprefix("gvpr-")


def parity_frames(norm: Mapping[str, Any], count: int, seed: int = 0) -> np.ndarray:
    """``count`` seeded random frames of the checkpoint's size, normalised like real ones: smooth colour
    fields with pixel noise, and (for an RGB-D input) smooth depth in 0.5..60 m with 5% holes (NaN)."""
    rng = np.random.default_rng(seed)
    h, w = int(norm["height"]), int(norm["width"])
    out = []
    for _ in range(count):
        coarse = rng.uniform(0, 255, (max(h // 16, 1), max(w // 16, 1), 3)).astype(np.float32)
        field = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR) + rng.normal(0, 20, (h, w, 3))
        rgb = np.clip(field, 0, 255).astype(np.uint8)
        depth = None
        if len(norm["channels"]) == 4:
            coarse_d = rng.uniform(0.5, 60.0, (max(h // 16, 1), max(w // 16, 1))).astype(np.float32)
            depth = cv2.resize(coarse_d, (w, h), interpolation=cv2.INTER_LINEAR)
            depth[rng.random((h, w)) < 0.05] = np.nan
        out.append(network_input(rgb, depth, norm))
    return np.stack(out)


def _torch_export(net: SegNet, path: Path, channels: int, height: int, width: int, opset: int) -> None:
    example = (torch.zeros(2, channels, height, width),)
    torch_export(net, path, example, ([INPUT_NAME], [OUTPUT_NAME]), opset, max_batch=1024)


def _metadata(ckpt: Mapping[str, Any], mid: str, checks: dict[str, float]) -> dict[str, Any]:
    norm = ckpt["input"]
    return metadata_head(SEGMENTER_FORMAT, SEGMENTER_FORMAT_VERSION, mid) | {
        "input": {
            "name": INPUT_NAME,
            "layout": "NCHW",
            "height": int(norm["height"]),
            "width": int(norm["width"]),
            "channels": list(norm["channels"]),
            "scale": float(norm["scale"]),
            "mean": [float(v) for v in norm["mean"]],
            "std": [float(v) for v in norm["std"]],
            "max_depth": float(norm["max_depth"]),
        },
        "output": {"name": OUTPUT_NAME, "kind": "logits"},
        "classes": [int(c) for c in ckpt["classes"]],
        "class_names": list(ckpt["class_names"]),
        "metrics": ckpt.get("metrics", {}),
        "export_checks": checks,
    }


def export_segmenter(
    checkpoint: str | Path, out: str | Path, config: SegExportConfig = SegExportConfig()
) -> SegExportReport:
    """Export the segmenter ``checkpoint`` to ``out`` (an ``.onnx`` path, written only once every check
    passed); returns the report. Raises ``ValueError`` for a checkpoint of
    another kind, a failed parity check or a bad output path, ``FileNotFoundError`` for a missing
    checkpoint or output folder."""
    cfg = config
    t0 = time.perf_counter()
    out = check_output(out)
    if cfg.opset < 18:
        raise ValueError(f"opset must be 18 or newer, got {cfg.opset}")
    net, ckpt = load_segmenter(checkpoint)
    norm = ckpt["input"]
    channels = tuple(norm["channels"])
    if len(channels) != net.config.in_channels:
        raise ValueError(
            f"{checkpoint}: the input lists {len(channels)} channels {channels} but the network takes "
            f"{net.config.in_channels}"
        )
    if len(ckpt["classes"]) != net.config.num_classes:
        raise ValueError(
            f"{checkpoint}: {len(ckpt['classes'])} class ids for a network of {net.config.num_classes} outputs"
        )
    h, w = int(norm["height"]), int(norm["width"])
    mid = segmenter_id(net.state_dict())
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".vpr-export-") as tmp_dir:
        raw = Path(tmp_dir) / "raw.onnx"
        _torch_export(net, raw, len(channels), h, w, cfg.opset)
        frames = parity_frames(norm, cfg.parity_frames, cfg.parity_seed)
        with torch.no_grad():
            ref = net(torch.from_numpy(frames)).numpy()
        got = open_session(raw, threads=1).run([OUTPUT_NAME], {INPUT_NAME: frames})[0]
        if got.shape != ref.shape:
            raise ValueError(f"export check failed: onnxruntime gave logits {got.shape}, torch {ref.shape}")
        parity = float(np.abs(got - ref).max())
        agreement = float((got.argmax(1) == ref.argmax(1)).mean())
        if not parity <= cfg.parity_tolerance:
            raise ValueError(
                f"export parity check failed: torch and onnxruntime logits differ by {parity:.2e} "
                f"(> {cfg.parity_tolerance:.0e}); nothing written"
            )
        checks = {"parity_max_abs": parity, "label_agreement": agreement}
        write_metadata(raw, out, _metadata(ckpt, mid, checks))
    facts = written(out, mid, cfg.opset, t0)
    return SegExportReport(channels=channels, height=h, width=w, num_classes=net.config.num_classes, **checks, **facts)


def build_parser(prog: str = "vpr-export") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Export a vpr-train-seg checkpoint to an ONNX segmenter (dynamic batch, the checkpoint's "
        "frame size) with the metadata the runtime reads; checks parity torch vs onnxruntime before writing.",
    )
    p.add_argument("checkpoint", type=Path, help="checkpoint.pt from vpr-train-seg")
    p.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    p.add_argument("--opset", type=int, default=SegExportConfig.opset, help="ONNX opset (18 or newer)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    return p


def main(argv: Sequence[str] | None = None, prog: str = "vpr-export") -> int:
    """Export from the command line; returns 0, or 2 after printing ``<prog>: error: <message>``."""
    p = build_parser(prog)
    args = p.parse_args(sys.argv[1:] if argv is None else list(argv))
    if args.opset < 18:
        p.error(f"--opset must be 18 or newer, got {args.opset}")
    config = SegExportConfig(opset=args.opset)
    return report_cli(prog, lambda: export_segmenter(args.checkpoint, args.out, config), args.json, 16)


if __name__ == "__main__":
    raise SystemExit(main())
