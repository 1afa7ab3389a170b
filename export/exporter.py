"""``vpr-export``: a ``vpr-train`` checkpoint to an ONNX model that the lean runtime runs.

    vpr-export runs/gsap/checkpoint.pt --out model.onnx [--graphs graphs.npz] [--int8] [--json]

The model keeps the checkpoint's fixed ``kmax`` and takes a dynamic batch; its inputs and outputs follow
``docs/graph-contract.md`` (``features [B, kmax, F]``, ``mask [B, kmax]``, ``adjacency [B, kmax, kmax]``
-> ``embedding [B, D]`` unit length, and with ``--log-probs`` also ``log_probs [B, C]``). It is exported
with ``torch.onnx.export(dynamo=True)`` (the current exporter; the TorchScript one is deprecated), opset
18; the GRU stays a native ONNX ``GRU`` op.

Everything the runtime needs rides in the file's metadata (one JSON document under the key
``graphvpr``, see ``METADATA_KEY``): kmax, the feature layout (column names, the graph config that
normalises them), the class table and class -> place map, the embedding size, the model id (a hash of
the weights), the code version, the match-score calibration and the export's own checks.

At export: ``onnx.checker``, then a parity check of torch against onnxruntime on graphs of every size
1..kmax (and, with ``--graphs``, on real graphs of the checkpoint's test split); the export fails if
the embeddings differ by more than ``ExportConfig.parity_tolerance``. ``--int8`` quantises the weights
dynamically (onnxruntime, per tensor) and refuses to write the file if the embedding cosine to fp32
falls below ``ExportConfig.min_int8_cosine`` on any parity graph.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import logging
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vpr.runtime import code_version
from vpr.runtime.embedder import METADATA_KEY, MODEL_FORMAT, MODEL_FORMAT_VERSION, open_session
from vpr.runtime.metrics import fit_match_calibration

INPUT_NAMES = ("features", "mask", "adjacency")


@dataclass(frozen=True)
class ExportConfig:
    opset: int = 18
    log_probs: bool = False  # also output the class log-probabilities
    int8: bool = False
    parity_tolerance: float = 1e-4  # max |torch - onnxruntime| over the embeddings
    min_int8_cosine: float = 0.99  # refuse an int8 model whose embeddings drift further
    parity_seed: int = 0


@dataclass(frozen=True)
class ExportReport:
    path: Path
    model_id: str
    kmax: int
    embedding_dim: int
    opset: int
    bytes: int
    parity_max_abs: float  # torch vs onnxruntime (fp32), synthetic graphs of 1..kmax nodes
    parity_real_max_abs: float | None  # same on real test graphs (with ``graphs``)
    int8: bool
    int8_min_cosine: float | None
    int8_mean_cosine: float | None
    calibration: dict | None
    seconds: float

    def to_json(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}


class _Exported(nn.Module):
    def __init__(self, net: nn.Module, log_probs: bool) -> None:
        super().__init__()
        self.net, self.log_probs = net, log_probs

    def forward(self, features: torch.Tensor, mask: torch.Tensor, adjacency: torch.Tensor):
        embedding, log_probs = self.net(features, mask, adjacency)
        return (embedding, log_probs) if self.log_probs else embedding


def model_id(state_dict: dict[str, torch.Tensor]) -> str:
    """A short hash of the weights (names, dtypes, shapes and values): two exports of one checkpoint
    share it, any retraining changes it."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.numpy().tobytes())
    return "gvpr-" + h.hexdigest()[:16]


def parity_graphs(kmax: int, in_channels: int, seed: int = 0) -> dict[str, np.ndarray]:
    """One random graph of every size 1..kmax, padded (``docs/graph-contract.md``): one-hot-like and
    unit-range features, random symmetric adjacency with a ring so every node has an edge."""
    rng = np.random.default_rng(seed)
    feats = np.zeros((kmax, kmax, in_channels), np.float32)
    mask = np.zeros((kmax, kmax), np.float32)
    adj = np.zeros((kmax, kmax, kmax), np.float32)
    for b, n in enumerate(range(1, kmax + 1)):
        feats[b, :n] = rng.uniform(-1.0, 1.0, (n, in_channels)) * (rng.random((n, in_channels)) < 0.5)
        mask[b, :n] = 1.0
        a = np.triu(rng.random((n, n)) < min(1.0, 3.0 / n), 1)
        if n > 1:
            a[np.arange(n - 1), np.arange(1, n)] = True
        a = a | a.T
        adj[b, :n, :n] = a
    return {"features": feats, "mask": mask, "adjacency": adj}


def _run_ort(sess, inputs: dict[str, np.ndarray], batch: int = 64) -> np.ndarray:
    out = []
    for s in range(0, len(inputs["mask"]), batch):
        out.append(sess.run(["embedding"], {k: v[s : s + batch] for k, v in inputs.items()})[0])
    return np.concatenate(out)


@torch.no_grad()
def _run_torch(net: nn.Module, inputs: dict[str, np.ndarray]) -> np.ndarray:
    t = [torch.from_numpy(np.ascontiguousarray(inputs[k])) for k in INPUT_NAMES]
    return net(*t)[0].numpy()


def _real_graphs(
    ckpt: dict, graphs: str | Path | list[str | Path], limit: int = 512
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Padded test graphs of the checkpoint's split (parity on real data), and the calibration data:
    validation queries against the training part."""
    from vpr.models.data import SplitConfig, feature_columns, pad, split
    from vpr.runtime.graph_dataset import GraphDataset

    gd = GraphDataset.load_many(graphs)
    parts = split(gd, SplitConfig.from_json(ckpt["split_config"]))
    columns, _ = feature_columns(gd.config, ckpt["train_config"]["features"])
    place_to_class = {p: c for c, p in enumerate(ckpt["class_to_place"])}
    sets = {k: pad(gd, v, ckpt["kmax"], columns, place_to_class) for k, v in parts.items()}
    test = sets["test"]
    real = {"features": test.features[:limit], "mask": test.mask[:limit], "adjacency": test.adjacency[:limit]}
    real["adjacency"] = real["adjacency"].astype(np.float32)
    return real, {"val": sets["val"], "train": sets["train"]}


def _calibrate(net: nn.Module, sets: dict) -> dict | None:
    """Platt scaling of the top-1 similarity (None when the validation matches cannot support one)."""
    from vpr.models.train import predict
    from vpr.runtime.metrics import top_k

    db, _ = predict(net, sets["train"])
    q, _ = predict(net, sets["val"])
    idx, sims = top_k(q, db, 1)
    correct = sets["train"].place[idx[:, 0]] == sets["val"].place
    if correct.all() or not correct.any():
        return None  # nothing to tell right from wrong matches by
    a, b = fit_match_calibration(sims[:, 0], correct)
    if a <= 0:  # too few or too mixed validation matches for a score that rises with similarity
        return None
    return {"a": a, "b": b, "fitted_on": "validation queries against the training part", "queries": len(q)}


def _metadata(ckpt: dict, mid: str, cfg: ExportConfig, extra: dict) -> dict:
    mc = ckpt["model_config"]
    return {
        "format": MODEL_FORMAT,
        "format_version": MODEL_FORMAT_VERSION,
        "model_id": mid,
        "code_version": code_version(),
        "checkpoint_code_version": ckpt.get("code_version"),
        "kmax": ckpt["kmax"],
        "feature_names": list(ckpt["feature_names"]),
        "graph_config": ckpt["graph_config"],
        "embedding_dim": mc["embedding_dim"],
        "outputs": ["embedding", "log_probs"] if cfg.log_probs else ["embedding"],
        "model_config": mc,
        "classes": ckpt["classes"],
        "class_to_place": list(ckpt["class_to_place"]),
        "quantization": "int8-dynamic-per-tensor" if cfg.int8 else "fp32",
        "opset": cfg.opset,
        "train_metrics": {k: v for k, v in ckpt.get("metrics", {}).items() if isinstance(v, int | float)},
    } | extra


def write_metadata(src: Path, dst: Path, meta: dict) -> None:
    """Write the ONNX model ``src`` to ``dst`` (atomically; ``dst`` may be ``src``) with ``meta`` as its
    graphvpr metadata."""
    import onnx

    model = onnx.load(str(src))
    del model.metadata_props[:]
    for k, v in {METADATA_KEY: json.dumps(meta), "model_id": meta["model_id"]}.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(model)
    tmp = dst.with_name(dst.name + ".tmp")
    onnx.save(model, str(tmp))
    os.replace(tmp, dst)


def export_model(
    checkpoint: str | Path,
    out: str | Path,
    cfg: ExportConfig | None = None,
    graphs: str | Path | list[str | Path] | None = None,
) -> ExportReport:
    """Export ``checkpoint`` to ``out`` (written only once every check passed); returns the report."""
    from vpr.models.evaluate import load_checkpoint

    cfg = cfg or ExportConfig()
    t0 = time.perf_counter()
    out = Path(out)
    if out.suffix != ".onnx":
        raise ValueError(f"the output must be an .onnx file, got {out}")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {out.parent}")
    net, ckpt = load_checkpoint(checkpoint)
    kmax, in_ch = ckpt["kmax"], net.config.in_channels
    mid = model_id(net.state_dict()) + ("-int8" if cfg.int8 else "")
    wrapped = _Exported(net, cfg.log_probs).eval()
    real, cal_sets = _real_graphs(ckpt, graphs) if graphs is not None else (None, None)
    calibration = _calibrate(net, cal_sets) if cal_sets is not None else None
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".vpr-export-") as tmp_dir:
        raw = Path(tmp_dir) / "raw.onnx"
        _torch_export(wrapped, raw, kmax, in_ch, cfg)
        import onnx

        onnx.checker.check_model(onnx.load(str(raw)))
        synthetic = parity_graphs(kmax, in_ch, cfg.parity_seed)
        ref = _run_torch(net, synthetic)
        fp32 = open_session(raw, threads=1)
        got = _run_ort(fp32, synthetic)
        parity = float(np.abs(got - ref).max())
        parity_real = None
        if real is not None:
            parity_real = float(np.abs(_run_ort(fp32, real) - _run_torch(net, real)).max())
        worst = max(parity, parity_real or 0.0)
        if not worst <= cfg.parity_tolerance:
            raise ValueError(
                f"export parity check failed: torch and onnxruntime embeddings differ by {worst:.2e} "
                f"(> {cfg.parity_tolerance:.0e}); nothing written"
            )
        final, cos_min, cos_mean = raw, None, None
        if cfg.int8:
            final = Path(tmp_dir) / "int8.onnx"
            _quantize(raw, final)
            q = open_session(final, threads=1)
            cos = []
            for inputs in [synthetic] + ([real] if real is not None else []):
                a, b = _run_ort(q, inputs), _run_ort(fp32, inputs)
                cos.append(np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)))
            c = np.concatenate(cos)
            cos_min, cos_mean = float(c.min()), float(c.mean())
            if not cos_min >= cfg.min_int8_cosine:
                raise ValueError(
                    f"int8 model refused: embedding cosine to fp32 is {cos_min:.4f} on its worst parity graph "
                    f"(< {cfg.min_int8_cosine}); nothing written. Export without --int8."
                )
        checks = {
            "parity_max_abs": parity,
            "parity_real_max_abs": parity_real,
            "int8_min_cosine": cos_min,
            "int8_mean_cosine": cos_mean,
        }
        meta = _metadata(ckpt, mid, cfg, {"calibration": calibration, "export_checks": checks})
        write_metadata(final, out, meta)
    return ExportReport(
        path=out,
        model_id=mid,
        kmax=kmax,
        embedding_dim=net.config.embedding_dim,
        opset=cfg.opset,
        bytes=out.stat().st_size,
        parity_max_abs=parity,
        parity_real_max_abs=parity_real,
        int8=cfg.int8,
        int8_min_cosine=cos_min,
        int8_mean_cosine=cos_mean,
        calibration=calibration,
        seconds=time.perf_counter() - t0,
    )


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence the exporter's and the quantiser's own chatter (progress lines on stdout, "torchvision is
    not installed" and pre-processing hints through logging, deprecation warnings): not ours to fix, and
    vpr-export prints its own report."""
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logging.disable(previous)


def _torch_export(wrapped: nn.Module, path: Path, kmax: int, in_ch: int, cfg: ExportConfig) -> None:

    batch = torch.export.Dim("batch", min=1, max=65536)
    example = (torch.zeros(2, kmax, in_ch), torch.zeros(2, kmax), torch.zeros(2, kmax, kmax))
    outputs = ["embedding", "log_probs"] if cfg.log_probs else ["embedding"]
    with _quiet():
        torch.onnx.export(
            wrapped,
            example,
            str(path),
            input_names=list(INPUT_NAMES),
            output_names=outputs,
            opset_version=cfg.opset,
            dynamo=True,
            dynamic_shapes=({0: batch}, {0: batch}, {0: batch}),
            external_data=False,
        )


def _quantize(src: Path, dst: Path) -> None:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    # per tensor: per_channel=True produced a model onnxruntime would not load (notes/trials.md)
    with _quiet():
        quantize_dynamic(str(src), str(dst), per_channel=False, weight_type=QuantType.QInt8)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from vpr.export.segmenter import is_segmenter_checkpoint
    from vpr.export.segmenter import main as export_segmenter_main

    if any(is_segmenter_checkpoint(a) for a in argv if not a.startswith("-") and Path(a).is_file()):
        return export_segmenter_main(argv)  # a vpr-train-seg checkpoint: its own exporter and flags
    p = argparse.ArgumentParser(
        prog="vpr-export",
        description="Export a vpr-train checkpoint to ONNX (fixed kmax, dynamic batch) with the metadata the "
        "runtime reads; checks parity torch vs onnxruntime before writing.",
    )
    p.add_argument(
        "checkpoint", type=Path, help="checkpoint.pt from vpr-train (or from vpr-train-seg: exports the segmenter)"
    )
    p.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    p.add_argument(
        "--graphs",
        type=Path,
        nargs="+",
        help="the graph dataset(s) the checkpoint was trained on, in vpr-train's order: adds a parity check on "
        "real test graphs and calibrates the match score on the validation part",
    )
    p.add_argument("--int8", action="store_true", help="dynamic int8 quantisation (refused below cosine 0.99)")
    p.add_argument("--log-probs", action="store_true", help="also output the class log-probabilities")
    p.add_argument("--opset", type=int, default=ExportConfig.opset, help="ONNX opset (17 or newer)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    args = p.parse_args(argv)
    if args.opset < 17:
        p.error(f"--opset must be 17 or newer, got {args.opset}")
    cfg = ExportConfig(opset=args.opset, log_probs=args.log_probs, int8=args.int8)
    try:
        report = export_model(args.checkpoint, args.out, cfg, args.graphs)
    except (ValueError, FileNotFoundError) as exc:
        print(f"vpr-export: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        for k, v in report.to_json().items():
            print(f"{k:<22} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
