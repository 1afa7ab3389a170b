"""What the runtime's ONNX model wrappers (``Embedder``, ``Segmenter``) share: how a session is opened, how
the ``graphvpr`` metadata document is read from it, and ``InfoField``, the wrapper's read-only view of a
field of its ``info`` record.

Imports onnxruntime only (when a session is opened).

.. warning::
    Floating-point mode. Sessions are created with ``session.set_denormal_as_zero``: onnxruntime then
    sets flush-to-zero and denormals-are-zero on the thread that creates **the process's first** session,
    for good (the CPU's per-thread mode, which threads started from that thread afterwards inherit; with
    onnxruntime 1.32 there is no way back from Python). A one-thread session computes on the caller's
    thread, so create the model on the thread that will call it, or before starting the threads that will
    (as ``vpr-serve`` does): only such threads run at the flushed speed (``bench/runtime.py`` measures it).
    Numbers below 1.2e-38 then become 0 in everything those threads compute.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

#: The key of the model's custom metadata that holds graphvpr's JSON document.
METADATA_KEY = "graphvpr"


def open_session(path: Path, threads: int | None):
    """An onnxruntime CPU session the way the runtime runs every model (the embedder, the segmenter):
    ``threads`` intra-op threads (``None``: onnxruntime's default), one operator at a time, warnings
    only, and denormal floats flushed to zero (GRU gates and exp() of very negative scores underflow
    into them, and they make x86 arithmetic many times slower; ``bench/runtime.py`` measures the
    difference; see this module's warning for what it does to the calling thread).
    ``ValueError`` naming ``path`` for a file onnxruntime cannot read."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    opts.add_session_config_entry("session.set_denormal_as_zero", "1")
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for unreadable files
        raise ValueError(f"{path} is not a readable ONNX model: {exc}") from exc


def read_metadata(session, path: Path) -> dict | None:
    """The JSON document under ``METADATA_KEY`` in a session's model, or ``None`` if it has none;
    ``ValueError`` naming ``path`` if it is not a JSON object."""
    custom = session.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in custom:
        return None
    try:
        meta = json.loads(custom[METADATA_KEY])
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} has unreadable graphvpr metadata: {exc}") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: graphvpr metadata is not a JSON object")
    return meta


class InfoField:
    """A read-only attribute of a model wrapper that reads a field of its ``info`` record:
    ``dim = InfoField("embedding_dim")`` makes ``embedder.dim`` ``embedder.info.embedding_dim``
    (without a name: the field of the attribute's own name)."""

    def __init__(self, field: str | None = None, doc: str | None = None) -> None:
        self.field = field
        self.__doc__ = doc

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name
        if self.field is None:
            self.field = name

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        return getattr(obj.info, self.field)

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"{type(obj).__name__}.{self.name} is read-only (it is info.{self.field})")
