"""ONNX export of a ``vpr-train-seg`` checkpoint: the segmenter the lean runtime runs on frames that come
without label images.

    python -m vpr.export.segmenter runs/seg/checkpoint.pt --out segmenter.onnx [--json]

(``vpr-export`` hands a checkpoint whose ``kind`` is ``"segmenter"`` to ``main`` here.) The model takes
``image [B, C, H, W]`` float32, the frame as ``vpr.models.train_seg.network_input`` prepares it, with a
dynamic batch and the checkpoint's fixed ``H`` and ``W``, and gives ``logits [B, K, H, W]`` float32;
channel ``k`` scores our class id ``classes[k]``. Exported with ``torch.onnx.export(dynamo=True)``,
opset 18.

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
import json
import pickle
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

from vpr.export.exporter import _quiet, model_id, write_metadata
from vpr.models.segnet import SegNet
from vpr.models.train_seg import CHECKPOINT_KIND, load_segmenter, network_input
from vpr.runtime import code_version
from vpr.runtime.embedder import open_session
from vpr.runtime.segmenter import SEGMENTER_FORMAT, SEGMENTER_FORMAT_VERSION

INPUT_NAME = "image"
OUTPUT_NAME = "logits"


@dataclass(frozen=True)
class SegExportConfig:
    opset: int = 18
    parity_tolerance: float = 1e-3  # max |torch - onnxruntime| over the logits
    parity_frames: int = 3  # seeded random frames, run as one batch
    parity_seed: int = 0


@dataclass(frozen=True)
class SegExportReport:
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


def is_segmenter_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a ``vpr-train-seg`` checkpoint (a dict with ``kind == "segmenter"``, readable
    with ``weights_only=True``): how ``vpr-export`` tells it from a graph-model checkpoint. ``False``
    for a file torch cannot read that way; ``FileNotFoundError`` for a missing one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError):
        return False
    return isinstance(ckpt, dict) and ckpt.get("kind") == CHECKPOINT_KIND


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
    batch = torch.export.Dim("batch", min=1, max=1024)
    example = (torch.zeros(2, channels, height, width),)
    with _quiet():
        torch.onnx.export(
            net,
            example,
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            opset_version=opset,
            dynamo=True,
            dynamic_shapes=({0: batch},),
            external_data=False,
        )


def _metadata(ckpt: Mapping[str, Any], mid: str, checks: dict[str, float]) -> dict[str, Any]:
    norm = ckpt["input"]
    return {
        "format": SEGMENTER_FORMAT,
        "format_version": SEGMENTER_FORMAT_VERSION,
        "model_id": mid,
        "code_version": code_version(),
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
    out = Path(out)
    if out.suffix != ".onnx":
        raise ValueError(f"the output must be an .onnx file, got {out}")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {out.parent}")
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
    return SegExportReport(
        path=out,
        model_id=mid,
        channels=channels,
        height=h,
        width=w,
        num_classes=net.config.num_classes,
        opset=cfg.opset,
        bytes=out.stat().st_size,
        parity_max_abs=parity,
        label_agreement=agreement,
        seconds=time.perf_counter() - t0,
    )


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
    try:
        report = export_segmenter(args.checkpoint, args.out, SegExportConfig(opset=args.opset))
    except (ValueError, FileNotFoundError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        for k, v in report.to_json().items():
            print(f"{k:<16} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
