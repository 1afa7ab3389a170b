"""What the two exporters (``exporter``: graph models, ``segmenter``: segmenters) share: the torch to ONNX
export, the weights' hash, the metadata writer, the output path check and the command line's report.

Each exporter runs its parity check on onnxruntime through the runtime's own session
(``vpr.runtime.embedder.open_session``: the threads and the denormal setting the runtime runs with).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vpr.runtime import code_version
from vpr.runtime.embedder import METADATA_KEY
from vpr.runtime.files import atomic_path

if TYPE_CHECKING:  # torch only where a model is exported: vpr-calibrate writes metadata without it
    import torch
    from torch import nn


def model_id(state_dict: Mapping[str, torch.Tensor]) -> str:
    """A short hash of the weights (names, dtypes, shapes and values): two exports of one checkpoint
    share it, any retraining changes it."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.numpy().tobytes())
    return "gvpr-" + h.hexdigest()[:16]


def check_output(out: str | Path) -> Path:
    """``out`` as a path an exporter may write: ``ValueError`` unless it ends in ``.onnx``,
    ``FileNotFoundError`` if its folder does not exist."""
    out = Path(out)
    if out.suffix != ".onnx":
        raise ValueError(f"the output must be an .onnx file, got {out}")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"output folder does not exist: {out.parent}")
    return out


@contextlib.contextmanager
def quiet() -> Iterator[None]:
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


def torch_export(
    module: nn.Module,
    path: Path,
    example: tuple[torch.Tensor, ...],
    names: tuple[Sequence[str], Sequence[str]],
    opset: int,
    max_batch: int,
) -> None:
    """``module`` to the ONNX file ``path`` with ``torch.onnx.export(dynamo=True)``: inputs shaped like
    ``example`` but for a dynamic first (batch) dimension of up to ``max_batch``; ``names`` are the
    input and the output names."""
    import torch

    batch = torch.export.Dim("batch", min=1, max=max_batch)
    with quiet():
        torch.onnx.export(
            module,
            example,
            str(path),
            input_names=list(names[0]),
            output_names=list(names[1]),
            opset_version=opset,
            dynamo=True,
            dynamic_shapes=tuple({0: batch} for _ in example),
            external_data=False,
        )


def metadata_head(fmt: str, version: int, mid: str) -> dict[str, Any]:
    """The fields every exported file's metadata begins with: its format and version, the model id and
    the code version that exported it."""
    return {"format": fmt, "format_version": version, "model_id": mid, "code_version": code_version()}


def written(out: Path, mid: str, opset: int, t0: float) -> dict[str, Any]:
    """The report fields every export shares, once ``out`` is written: its path, model id, opset, size in
    bytes and the seconds since ``t0`` (``time.perf_counter``)."""
    return {
        "path": out,
        "model_id": mid,
        "opset": opset,
        "bytes": out.stat().st_size,
        "seconds": time.perf_counter() - t0,
    }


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
    with atomic_path(dst) as tmp:
        onnx.save(model, str(tmp))


def report_cli(prog: str, export: Callable[[], Any], as_json: bool, width: int) -> int:
    """Run ``export`` for a command line: print its report (``to_json()``) as one JSON line or as a table
    of ``width``-wide names, and return 0; or print ``<prog>: error: <message>`` and return 2."""
    try:
        report = export()
    except (ValueError, FileNotFoundError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    if as_json:
        print(json.dumps(report.to_json()))
    else:
        for k, v in report.to_json().items():
            print(f"{k:<{width}} {v}")
    return 0
