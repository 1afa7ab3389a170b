"""The ONNX segmenter of the lean runtime: RGB(-D) frames in, label images in our class table out.

Frames from a source without label images (a robot, ``vpr-sim --no-labels``) get their labels here.
Any ONNX segmentation model runs: our own (from ``vpr-export``) carries everything the runtime needs in
its metadata; any other model takes a class-map file that says how to feed it and what its outputs mean.
``docs/segmenter.md`` is the contract: the model's input and output, the metadata document, the
class-map format, and how frames of another size are resized.

    seg = Segmenter("seg.onnx", threads=1)                         # our model: metadata inside
    seg = Segmenter("cityscapes.onnx", class_map="cityscapes.json")  # anyone's model
    labels = seg.segment(frame.rgb, frame.depth)   # (H, W) uint8 class ids, the frame's size
    graph = build_graph(labels, frame.depth, frame.intrinsics, embedder.graph_config)

Imports numpy, OpenCV and onnxruntime only.
"""

from __future__ import annotations

import difflib
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vpr.runtime.classes import CLASS_IDS, CLASS_NAMES, NUM_CLASSES
from vpr.runtime.embedder import open_session, read_metadata

SEGMENTER_FORMAT = "graphvpr-segmenter"
SEGMENTER_FORMAT_VERSION = 1
KNOWN_SEGMENTER_VERSIONS = (1,)
CLASS_MAP_FORMAT = "graphvpr-segmenter-map"
CLASS_MAP_FORMAT_VERSION = 1
KNOWN_CLASS_MAP_VERSIONS = (1,)

LAYOUTS = ("NCHW", "NHWC")
CHANNELS = ("r", "g", "b", "depth")
INPUT_DTYPES = ("float32", "uint8")
OUTPUT_KINDS = ("logits", "labels")
#: Output indices a class map may list (label outputs are looked up in a table this long at most).
MAX_OUTPUT_INDEX = 65535
DOCS = "docs/segmenter.md"

_COLOUR = {"r": 0, "g": 1, "b": 2}  # channel name -> its index in an RGB frame
_ORT_INPUT_TYPES = {"tensor(float)": "float32", "tensor(uint8)": "uint8"}
_ORT_FLOAT = ("tensor(float)", "tensor(float16)", "tensor(double)")
_ORT_INT = tuple(f"tensor({t})" for t in ("int64", "int32", "int16", "int8", "uint8", "uint16", "uint32"))
_MAP_KEYS = {"format", "format_version", "description", "input", "output", "classes"}
_MAP_INPUT_KEYS = {"name", "layout", "height", "width", "channels", "dtype", "scale", "mean", "std", "max_depth"}
_MAP_OUTPUT_KEYS = {"name", "kind", "layout"}


@dataclass(frozen=True)
class InputSpec:
    """How a frame becomes the model's input tensor (``docs/segmenter.md``)."""

    name: str
    layout: str  # "NCHW" or "NHWC"
    height: int
    width: int
    channels: tuple[str, ...]  # the model's channel order: r, g, b (any order), optionally depth
    dtype: str  # "float32" (normalised) or "uint8" (raw colour bytes; the model normalises)
    scale: float | None  # float32 only: x_c = (pixel * scale - mean[c]) / std[c]
    mean: tuple[float, ...] | None  # float32 only, one per channel in ``channels`` order
    std: tuple[float, ...] | None
    max_depth: float | None  # metres; depth is clipped to [0, max_depth] and divided by it
    batch: int | None  # the model's fixed batch size, None when the batch axis is dynamic

    @property
    def uses_depth(self) -> bool:
        return "depth" in self.channels

    def shape(self, batch: int) -> tuple[int, int, int, int]:
        c, h, w = len(self.channels), self.height, self.width
        return (batch, c, h, w) if self.layout == "NCHW" else (batch, h, w, c)


@dataclass(frozen=True)
class OutputSpec:
    """What the model's output tensor holds."""

    name: str
    kind: str  # "logits" ([B, K, H, W] or [B, H, W, K] scores) or "labels" ([B, H, W] output indices)
    layout: str | None  # logits only: "NCHW" or "NHWC"
    num_outputs: int | None  # K of logits when the model's shape fixes it, else None


@dataclass(frozen=True, eq=False)
class SegmenterInfo:
    """Everything the runtime knows about a segmenter: from its metadata or from a class-map file."""

    model_id: str
    input: InputSpec
    output: OutputSpec
    lookup: np.ndarray  # (n,) uint8: model output index -> our class id (read-only)
    source: str  # "metadata" or "class map <file>"
    code_version: str
    raw: dict | None  # the model's graphvpr metadata document, None when it has none
    class_map: dict | None  # the class-map document in effect, None when the metadata is

    @property
    def uses_depth(self) -> bool:
        return self.input.uses_depth

    @property
    def class_names(self) -> tuple[str, ...]:
        """Our class name of each output index (``void`` for indices the class map leaves out)."""
        return tuple(CLASS_NAMES[c] for c in self.lookup)


@dataclass(frozen=True)
class _Port:
    """One input or output of the ONNX session: name, shape (ints for fixed axes), element type."""

    name: str
    shape: tuple[int | None, ...] | None  # None when onnxruntime does not know the rank
    type: str

    @classmethod
    def of(cls, arg: Any) -> _Port:
        shape = arg.shape
        if shape is not None:
            shape = tuple(d if isinstance(d, int) and d > 0 else None for d in shape)
        return cls(str(arg.name), shape, str(arg.type))


# ---------------------------------------------------------------------------------------------------
# Field validation. ``where`` names the file, ``path`` the field (``input.mean``).


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _section(doc: Mapping, key: str, where: str, allowed: set[str] | None) -> dict:
    sec = doc.get(key)
    if not isinstance(sec, dict):
        raise ValueError(f"{where}: {key!r} must be a JSON object, got {_show(sec)}")
    if allowed is not None:
        unknown = sorted(k for k in sec if k not in allowed and not k.startswith("_"))
        if unknown:
            raise ValueError(
                f"{where}: unknown field(s) {', '.join(f'{key}.{k}' for k in unknown)}; "
                f"{key} takes {', '.join(sorted(allowed))} ({DOCS})"
            )
    return sec


def _show(v: object) -> str:
    text = json.dumps(v) if isinstance(v, (dict, list, str, int, float, bool, type(None))) else repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _choice(sec: Mapping, key: str, options: Sequence[str], where: str, path: str, default: str | None) -> str:
    if key not in sec:
        if default is None:
            raise ValueError(f"{where}: {path}.{key} is missing; it is one of {', '.join(map(repr, options))}")
        return default
    v = sec[key]
    if v not in options:
        raise ValueError(f"{where}: {path}.{key} is {_show(v)}; valid: {', '.join(map(repr, options))}")
    return v


def _positive_int(sec: Mapping, key: str, where: str, path: str) -> int | None:
    if key not in sec:
        return None
    v = sec[key]
    if not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
        raise ValueError(f"{where}: {path}.{key} must be a positive integer, got {_show(v)}")
    return v


def _number(sec: Mapping, key: str, where: str, path: str, *, positive: bool) -> float | None:
    if key not in sec:
        return None
    v = sec[key]
    if not (_is_number(v) and np.isfinite(v) and (v > 0 or not positive)):
        kind = "a positive number" if positive else "a finite number"
        raise ValueError(f"{where}: {path}.{key} must be {kind}, got {_show(v)}")
    return float(v)


def _numbers(sec: Mapping, key: str, n: int, where: str, path: str, *, positive: bool) -> tuple[float, ...] | None:
    if key not in sec:
        return None
    v = sec[key]
    ok = isinstance(v, list) and len(v) == n and all(_is_number(x) and np.isfinite(x) for x in v)
    if not ok or (positive and any(x <= 0 for x in v)):
        kind = "positive numbers" if positive else "numbers"
        raise ValueError(f"{where}: {path}.{key} must be a list of {n} {kind} (one per channel), got {_show(v)}")
    return tuple(float(x) for x in v)


def _our_class(v: object, where: str, path: str) -> int:
    """Our class id of a class-map value: a class name or an id."""
    if isinstance(v, str):
        if v in CLASS_IDS:
            return CLASS_IDS[v]
        close = difflib.get_close_matches(v, CLASS_NAMES, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(
            f"{where}: {path} is {v!r}, not one of our class names{hint}; valid: {', '.join(CLASS_NAMES)} "
            "(docs/classes.md)"
        )
    if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < NUM_CLASSES:
        return v
    raise ValueError(
        f"{where}: {path} must be one of our class names or ids 0..{NUM_CLASSES - 1}, got {_show(v)}; "
        f"valid names: {', '.join(CLASS_NAMES)}"
    )


# ---------------------------------------------------------------------------------------------------
# The class-map file.


def load_class_map(source: str | Path | Mapping) -> tuple[dict, str]:
    """Read a class-map file (or take an already parsed document) and check its outer form.

    Returns the document and a name for messages (the file name). The sections are checked against the
    model when a ``Segmenter`` loads it; ``docs/segmenter.md`` describes the format.
    """
    if isinstance(source, Mapping):
        doc, where = dict(source), "class map"
    else:
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"class-map file not found: {path}")
        where = str(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{where} is not a valid JSON class-map file: {exc} ({DOCS})") from exc
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: a class-map file holds a JSON object, got {_show(doc)} ({DOCS})")
    if doc.get("format") != CLASS_MAP_FORMAT:
        raise ValueError(
            f"{where}: format is {_show(doc.get('format'))}, expected {CLASS_MAP_FORMAT!r}: "
            f"not a graphvpr class-map file ({DOCS})"
        )
    if doc.get("format_version") not in KNOWN_CLASS_MAP_VERSIONS:
        raise ValueError(
            f"{where}: format_version is {_show(doc.get('format_version'))}; this runtime reads "
            f"{', '.join(map(str, KNOWN_CLASS_MAP_VERSIONS))}"
        )
    unknown = sorted(k for k in doc if k not in _MAP_KEYS and not k.startswith("_"))
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)}; valid: {', '.join(sorted(_MAP_KEYS))}")
    if "description" in doc and not isinstance(doc["description"], str):
        raise ValueError(f"{where}: description must be a string, got {_show(doc['description'])}")
    _map_classes(doc, where)  # the class table does not depend on the model: fail early
    return doc, where


def _map_classes(doc: Mapping, where: str) -> dict[int, int]:
    """A class map's ``classes``: ``{"<output index>": <our class name or id>}``."""
    sec = _section(doc, "classes", where, None)
    if not any(not k.startswith("_") for k in sec):
        raise ValueError(f"{where}: classes is empty; map at least one output index to one of our classes")
    out: dict[int, int] = {}
    for key, value in sec.items():
        if key.startswith("_"):  # a comment
            continue
        if not (key.isdigit() and key.isascii() and int(key) <= MAX_OUTPUT_INDEX):
            raise ValueError(
                f"{where}: classes key {key!r} is not a model output index (a whole number 0..{MAX_OUTPUT_INDEX} "
                'written as a string, e.g. "0")'
            )
        index = int(key)
        if index in out:
            raise ValueError(f"{where}: classes lists output index {index} twice")
        out[index] = _our_class(value, where, f"classes[{key!r}]")
    return out


# ---------------------------------------------------------------------------------------------------
# Resolving a specification against the model's real input and output.


def _model_input(ports: Sequence[_Port], name: str | None, where: str, model: str) -> _Port:
    names = [p.name for p in ports]
    if name is not None:
        if not isinstance(name, str) or name not in names:
            raise ValueError(f"{where}: input.name is {_show(name)}, but {model} has inputs {names}")
    if len(ports) != 1:
        raise ValueError(f"{model} has {len(ports)} inputs {names}; a segmenter takes exactly one (the image) ({DOCS})")
    return ports[0]


def _parse_input(sec: Mapping, where: str, port: _Port, model: str, *, from_map: bool) -> InputSpec:
    path = "input"
    channels = sec.get("channels")
    if not (
        isinstance(channels, list)
        and all(isinstance(c, str) for c in channels)
        and len(set(channels)) == len(channels)
        and {"r", "g", "b"} <= set(channels) <= set(CHANNELS)
    ):
        raise ValueError(
            f"{where}: input.channels is {_show(channels)}; it lists the model's input channels in order: "
            'r, g and b once each in any order (e.g. ["r", "g", "b"] or ["b", "g", "r"]), optionally "depth"'
        )
    channels = tuple(channels)
    layout = _choice(sec, "layout", LAYOUTS, where, path, None)
    model_dtype = _ORT_INPUT_TYPES.get(port.type)
    if model_dtype is None:
        raise ValueError(
            f"{model}: input {port.name!r} is {port.type}; a segmenter feeds {' or '.join(_ORT_INPUT_TYPES)} ({DOCS})"
        )
    dtype = _choice(sec, "dtype", INPUT_DTYPES, where, path, model_dtype if from_map else "float32")
    if dtype != model_dtype:
        raise ValueError(f"{where}: input.dtype is {dtype!r}, but {model}'s input {port.name!r} is {port.type}")
    n = len(channels)
    scale = _number(sec, "scale", where, path, positive=True)
    mean = _numbers(sec, "mean", n, where, path, positive=False)
    std = _numbers(sec, "std", n, where, path, positive=True)
    max_depth = _number(sec, "max_depth", where, path, positive=True)
    if dtype == "float32":
        missing = [k for k, v in (("scale", scale), ("mean", mean), ("std", std)) if v is None]
        if missing:
            raise ValueError(
                f"{where}: input.{', input.'.join(missing)} missing: a float32 input is normalised as "
                f"(pixel * scale - mean[c]) / std[c] ({DOCS})"
            )
    else:
        given = [k for k in ("scale", "mean", "std") if k in sec]
        if given:
            raise ValueError(
                f"{where}: input.{', input.'.join(given)} given for a uint8 input, which takes the raw colour "
                "bytes (the model normalises them itself); leave them out or use a float32 model"
            )
        if "depth" in channels:
            raise ValueError(f"{where}: a uint8 input cannot carry depth (metres); depth needs a float32 input")
    if "depth" in channels and max_depth is None:
        raise ValueError(f"{where}: input.max_depth (metres) is missing; the depth channel needs it")

    shape = port.shape
    if shape is None or len(shape) != 4:
        raise ValueError(
            f"{model}: input {port.name!r} has shape {_dims(shape)}; a segmenter feeds images as "
            f"[batch, channels, height, width] (NCHW) or [batch, height, width, channels] (NHWC)"
        )
    batch, c_dim, h_dim, w_dim = (shape[0], shape[1], shape[2], shape[3])
    if layout == "NHWC":
        h_dim, w_dim, c_dim = shape[1], shape[2], shape[3]
    if c_dim is not None and c_dim != n:
        raise ValueError(
            f"{where}: input.channels lists {n} channels {list(channels)}, but {model}'s input "
            f"{port.name!r} is {_dims(shape)}, with {c_dim} channels in {layout} layout"
        )
    sizes = {}
    for key, model_size in (("height", h_dim), ("width", w_dim)):
        size = _positive_int(sec, key, where, path)
        if size is None:
            if model_size is None:
                raise ValueError(
                    f"{where}: input.{key} is missing and {model}'s input {port.name!r} {_dims(shape)} does not fix "
                    f"it: give input.height and input.width"
                )
            if not from_map:
                raise ValueError(f"{where}: input.{key} is missing")
            size = model_size
        elif model_size is not None and size != model_size:
            raise ValueError(
                f"{where}: input.{key} is {size}, but {model}'s input {port.name!r} is {_dims(shape)} "
                f"({layout}: {key} {model_size})"
            )
        sizes[key] = size
    return InputSpec(
        name=port.name,
        layout=layout,
        height=sizes["height"],
        width=sizes["width"],
        channels=channels,
        dtype=dtype,
        scale=scale if dtype == "float32" else None,
        mean=mean if dtype == "float32" else None,
        std=std if dtype == "float32" else None,
        max_depth=max_depth,
        batch=batch,
    )


def _dims(shape: tuple[int | None, ...] | None) -> str:
    if shape is None:
        return "[unknown rank]"
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def _parse_output(
    sec: Mapping, where: str, ports: Sequence[_Port], model: str, input_layout: str, *, from_map: bool
) -> OutputSpec:
    names = [p.name for p in ports]
    name = sec.get("name")
    if name is None:
        if not from_map:
            raise ValueError(f"{where}: output.name is missing")
        port = ports[0]
    else:
        if not isinstance(name, str) or name not in names:
            raise ValueError(f"{where}: output.name is {_show(name)}, but {model} has outputs {names}")
        port = ports[names.index(name)]
    if port.type in _ORT_FLOAT:
        natural = "logits"
    elif port.type in _ORT_INT:
        natural = "labels"
    else:
        raise ValueError(
            f"{model}: output {port.name!r} is {port.type}; a segmenter reads float scores (logits) or integer "
            f"labels ({DOCS})"
        )
    kind = _choice(sec, "kind", OUTPUT_KINDS, where, "output", natural if from_map else None)
    if kind != natural:
        need = "a float" if kind == "logits" else "an integer"
        raise ValueError(
            f"{where}: output.kind is {kind!r}, which needs {need} output, but {model}'s output {port.name!r} "
            f"is {port.type}: use kind {natural!r}"
        )
    shape = port.shape
    if kind == "labels":
        if "layout" in sec:
            raise ValueError(f"{where}: output.layout applies to logits only; a labels output is [batch, H, W]")
        if shape is not None and not (len(shape) == 3 or (len(shape) == 4 and 1 in (shape[1], shape[3]))):
            raise ValueError(
                f"{model}: labels output {port.name!r} is {_dims(shape)}; expected [batch, H, W] "
                "(or with a channel axis of size 1)"
            )
        return OutputSpec(name=port.name, kind=kind, layout=None, num_outputs=None)
    layout = _choice(sec, "layout", LAYOUTS, where, "output", input_layout if from_map else "NCHW")
    if shape is None or len(shape) != 4:
        raise ValueError(
            f"{model}: logits output {port.name!r} is {_dims(shape)}; expected [batch, K, H, W] (NCHW) or "
            "[batch, H, W, K] (NHWC)"
        )
    k = shape[1] if layout == "NCHW" else shape[3]
    return OutputSpec(name=port.name, kind=kind, layout=layout, num_outputs=k)


def _metadata_info(meta: dict, where: str, inputs: Sequence[_Port], outputs: Sequence[_Port]) -> SegmenterInfo:
    if meta.get("format") != SEGMENTER_FORMAT:
        raise ValueError(
            f"{where} is not a graphvpr segmenter (metadata format {_show(meta.get('format'))}, expected "
            f"{SEGMENTER_FORMAT!r}); an embedder model goes to vpr.runtime.embedder.Embedder"
        )
    if meta.get("format_version") not in KNOWN_SEGMENTER_VERSIONS:
        raise ValueError(
            f"{where} has segmenter format version {_show(meta.get('format_version'))}; this runtime reads "
            f"{', '.join(map(str, KNOWN_SEGMENTER_VERSIONS))}: upgrade graphvpr"
        )
    model_id = meta.get("model_id")
    if not (isinstance(model_id, str) and model_id):
        raise ValueError(f"{where}: graphvpr metadata has no model_id; export the model again with vpr-export")
    sec_in = _section(meta, "input", where, None)
    if "name" not in sec_in:
        raise ValueError(f"{where}: graphvpr metadata has no input.name; export the model again with vpr-export")
    port_in = _model_input(inputs, sec_in["name"], where, where)
    spec_in = _parse_input(sec_in, where, port_in, where, from_map=False)
    spec_out = _parse_output(_section(meta, "output", where, None), where, outputs, where, "NCHW", from_map=False)
    if spec_out.kind != "logits":
        raise ValueError(f"{where}: our segmenters give logits; the metadata says output.kind {spec_out.kind!r}")
    classes = meta.get("classes")
    if not (
        isinstance(classes, list)
        and classes
        and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c < NUM_CLASSES for c in classes)
    ):
        raise ValueError(
            f"{where}: metadata classes must list our class id (0..{NUM_CLASSES - 1}) of each output channel, "
            f"got {_show(classes)}"
        )
    k = spec_out.num_outputs
    if k is not None and len(classes) != k:
        raise ValueError(
            f"{where}: metadata classes lists {len(classes)} output channels, but output {spec_out.name!r} has {k}"
        )
    names = meta.get("class_names")
    if names is not None and list(names) != [CLASS_NAMES[c] for c in classes]:
        raise ValueError(
            f"{where}: metadata class_names {_show(names)} disagree with this runtime's class table for ids "
            f"{classes} (docs/classes.md): the model was made for another class table"
        )
    lookup = np.array(classes, dtype=np.uint8)
    lookup.setflags(write=False)
    return SegmenterInfo(
        model_id=model_id,
        input=spec_in,
        output=spec_out,
        lookup=lookup,
        source="metadata",
        code_version=str(meta.get("code_version", "unknown")),
        raw=meta,
        class_map=None,
    )


def _map_info(
    doc: dict, where: str, model: Path, meta: dict | None, inputs: Sequence[_Port], outputs: Sequence[_Port]
) -> SegmenterInfo:
    sec_in = _section(doc, "input", where, _MAP_INPUT_KEYS)
    port_in = _model_input(inputs, sec_in.get("name"), where, str(model))
    spec_in = _parse_input(sec_in, where, port_in, str(model), from_map=True)
    sec_out = _section(doc, "output", where, _MAP_OUTPUT_KEYS) if "output" in doc else {}
    spec_out = _parse_output(sec_out, where, outputs, str(model), spec_in.layout, from_map=True)
    classes = _map_classes(doc, where)
    k = spec_out.num_outputs
    top = max(classes)
    if k is not None and top >= k:
        raise ValueError(
            f"{where}: classes lists output index {top}, but {model}'s output {spec_out.name!r} has {k} channels "
            f"(indices 0..{k - 1})"
        )
    lookup = np.zeros(k if k is not None else top + 1, dtype=np.uint8)  # unlisted indices -> void (0)
    for index, ours in classes.items():
        lookup[index] = ours
    lookup.setflags(write=False)
    digest = hashlib.sha256()
    with model.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    digest.update(json.dumps(doc, sort_keys=True, default=str).encode())
    return SegmenterInfo(
        model_id=f"map-{digest.hexdigest()[:16]}",
        input=spec_in,
        output=spec_out,
        lookup=lookup,
        source=f"class map {where}",
        code_version=str(meta.get("code_version", "unknown")) if meta else "unknown",
        raw=meta,
        class_map=doc,
    )


# ---------------------------------------------------------------------------------------------------
# The numpy hot path.


def _argmax_lookup(scores: np.ndarray, lookup: np.ndarray) -> np.ndarray:
    """``lookup[argmax(scores, axis=0)]`` as uint8 for ``(K, H, W)`` scores; the first maximum wins, as
    ``np.argmax``'s. One pass per class over contiguous planes: several times faster than ``np.argmax``
    over a non-last axis (which transposes a copy first)."""
    k_count = scores.shape[0]
    index_type = np.uint8 if k_count <= 256 else np.uint16
    best = scores[0].copy()
    index = np.zeros(best.shape, index_type)
    better = np.empty(best.shape, bool)
    step = np.empty(best.shape, index_type)
    for k in range(1, k_count):
        plane = scores[k]
        np.greater(plane, best, out=better)
        np.maximum(best, plane, out=best)
        # k exceeds every index so far, so max(index, better * k) sets k exactly where plane won.
        np.multiply(better, index_type(k), out=step)
        np.maximum(index, step, out=index)
    return _lookup(index, lookup)


def _lookup(index: np.ndarray, lookup: np.ndarray) -> np.ndarray:
    """``lookup[index]`` as uint8; indices outside the table (or negative) map to void."""
    n = len(lookup)
    if index.dtype == np.uint8 and n <= 256:
        table = np.zeros(256, np.uint8)
        table[:n] = lookup
        return cv2.LUT(np.ascontiguousarray(index), table)
    if index.size and (index.min() < 0 or index.max() >= n):
        table = np.append(lookup, np.uint8(0))  # one more entry, void, for every out-of-table index
        index = np.where((index >= 0) & (index < n), index, n)
        return table[index]
    return lookup[index]


class Segmenter:
    """An ONNX segmentation model on onnxruntime's CPU provider.

    Args:
        model: the ``.onnx`` file.
        class_map: a class-map file (or its parsed document) for a model without graphvpr metadata; given
            for a model with metadata, it overrides the metadata entirely (``docs/segmenter.md``).
        threads: onnxruntime intra-op threads (None: onnxruntime's default, every core).
    """

    def __init__(
        self, model: str | Path, class_map: str | Path | Mapping | None = None, threads: int | None = None
    ) -> None:

        path = Path(model)
        if not path.is_file():
            raise FileNotFoundError(f"segmenter model file not found: {path}")
        if threads is not None and not (isinstance(threads, int) and not isinstance(threads, bool) and threads >= 1):
            raise ValueError(f"threads must be None (onnxruntime's default) or an integer >= 1, got {threads!r}")
        mapping = load_class_map(class_map) if class_map is not None else None
        self.session = open_session(path, threads)
        self.path = path
        self.threads = threads
        meta = read_metadata(self.session, path)
        inputs = [_Port.of(a) for a in self.session.get_inputs()]
        outputs = [_Port.of(a) for a in self.session.get_outputs()]
        if mapping is not None:
            self.info = _map_info(mapping[0], mapping[1], path, meta, inputs, outputs)
        elif meta is not None:
            self.info = _metadata_info(meta, str(path), inputs, outputs)
        else:
            raise ValueError(
                f"{path} has no graphvpr segmenter metadata, so the runtime cannot tell how to feed it or what "
                f"its outputs mean: write a class-map file for it and pass it as class_map ({DOCS})"
            )
        self._colour_luts = self._make_colour_luts()

    def _make_colour_luts(self) -> dict[int, np.ndarray]:
        """Model channel -> 256-entry float32 table of ``(v * scale - mean) / std``, computed in float32
        in that order, so a table entry is bit-identical to the formula applied to a float32 pixel."""
        spec = self.info.input
        if spec.dtype != "float32":
            return {}
        assert spec.scale is not None and spec.mean is not None and spec.std is not None
        values = np.arange(256, dtype=np.float32)
        return {
            j: (values * np.float32(spec.scale) - np.float32(spec.mean[j])) / np.float32(spec.std[j])
            for j, name in enumerate(spec.channels)
            if name in _COLOUR
        }

    @property
    def model_id(self) -> str:
        return self.info.model_id

    @property
    def uses_depth(self) -> bool:
        return self.info.uses_depth

    @property
    def size(self) -> tuple[int, int]:
        """The model's input size ``(width, height)``; frames of another size are resized to it."""
        return (self.info.input.width, self.info.input.height)

    # -- input ---------------------------------------------------------------------------------------

    def _check(self, rgb: object, depth: object, frame: str) -> None:
        if not (isinstance(rgb, np.ndarray) and rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3):
            raise ValueError(f"{frame}rgb must be an (H, W, 3) uint8 array in RGB order, got {_describe(rgb)}")
        if rgb.shape[0] == 0 or rgb.shape[1] == 0:
            raise ValueError(f"{frame}rgb is empty: {rgb.shape}")
        if depth is None:
            if self.uses_depth:
                raise ValueError(
                    f"{frame}no depth given, but the model needs depth (its input channels are "
                    f"{list(self.info.input.channels)}): pass the frame's (H, W) float32 depth in metres"
                )
            return
        if not (isinstance(depth, np.ndarray) and depth.dtype == np.float32 and depth.ndim == 2):
            raise ValueError(f"{frame}depth must be an (H, W) float32 array in metres, got {_describe(depth)}")
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"{frame}depth {depth.shape} and rgb {rgb.shape[:2]} differ in size")

    def _fill(self, out: np.ndarray, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """Write one frame's model input into ``out`` (``(C, H, W)`` or ``(H, W, C)``)."""
        spec = self.info.input
        h, w = spec.height, spec.width
        rgb = np.ascontiguousarray(rgb)  # OpenCV takes no negative or element strides (rgb[..., ::-1])
        if depth is not None:
            depth = np.ascontiguousarray(depth)
        if rgb.shape[:2] != (h, w):
            shrink = rgb.shape[0] >= h and rgb.shape[1] >= w
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            if depth is not None:
                depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        planes = cv2.split(rgb)
        nchw = spec.layout == "NCHW"
        for j, name in enumerate(spec.channels):
            dst = out[j] if nchw else out[..., j]
            if name == "depth":
                assert depth is not None and spec.mean is not None and spec.std is not None
                assert spec.max_depth is not None
                d = dst if nchw else np.empty((h, w), np.float32)
                np.fmax(depth, np.float32(0.0), out=d)  # NaN and negative -> 0 (fmax ignores NaN)
                np.minimum(d, np.float32(spec.max_depth), out=d)
                d /= np.float32(spec.max_depth)
                d -= np.float32(spec.mean[j])
                d /= np.float32(spec.std[j])
                if not nchw:
                    dst[...] = d
            elif spec.dtype == "uint8":
                dst[...] = planes[_COLOUR[name]]
            elif nchw:
                res = cv2.LUT(planes[_COLOUR[name]], self._colour_luts[j], dst=dst)
                if not np.may_share_memory(res, dst):  # OpenCV made a new array instead of filling dst
                    dst[...] = res
            else:
                dst[...] = cv2.LUT(planes[_COLOUR[name]], self._colour_luts[j])

    def preprocess(self, rgbs: Sequence[np.ndarray], depths: Sequence[np.ndarray | None] | None = None) -> np.ndarray:
        """The model's input tensor for ``rgbs`` (and ``depths``): resized, channels ordered, normalised.

        What the network sees; ``segment_batch`` runs it. ``docs/segmenter.md`` gives the formula.
        """
        rgbs = list(rgbs)
        return self._input(rgbs, self._depths(rgbs, depths))

    def _input(self, rgbs: list[np.ndarray], depths: list[np.ndarray | None]) -> np.ndarray:
        spec = self.info.input
        x = np.empty(spec.shape(len(rgbs)), np.float32 if spec.dtype == "float32" else np.uint8)
        for b, (rgb, depth) in enumerate(zip(rgbs, depths, strict=True)):
            self._fill(x[b], rgb, depth if self.uses_depth else None)
        return x

    def _depths(self, rgbs: list[np.ndarray], depths: Sequence[np.ndarray | None] | None) -> list[np.ndarray | None]:
        """``depths`` as a list beside ``rgbs``, every frame checked."""
        if depths is None:
            depths = [None] * len(rgbs)
        else:
            depths = list(depths)
            if len(depths) != len(rgbs):
                raise ValueError(f"{len(rgbs)} rgb images but {len(depths)} depth images")
        many = len(rgbs) > 1
        for b, (rgb, depth) in enumerate(zip(rgbs, depths, strict=True)):
            self._check(rgb, depth, f"frame {b}: " if many else "")
        return depths

    # -- output --------------------------------------------------------------------------------------

    def _labels(self, out: np.ndarray, count: int) -> list[np.ndarray]:
        """Our class ids ``(h, w)`` uint8 at the model's output size, one per image, from the raw output."""
        spec = self.info.output
        if out.ndim == 0 or out.shape[0] < count:
            raise ValueError(f"{self.path}: output {spec.name!r} is {out.shape}, expected a batch of {count}")
        if spec.kind == "labels":
            if out.ndim == 4 and out.shape[1] == 1:
                out = out[:, 0]
            elif out.ndim == 4 and out.shape[3] == 1:
                out = out[..., 0]
            if out.ndim != 3:
                raise ValueError(f"{self.path}: labels output {spec.name!r} is {out.shape}, expected [batch, H, W]")
            return [_lookup(out[b], self.info.lookup) for b in range(count)]
        if out.ndim != 4:
            raise ValueError(f"{self.path}: logits output {spec.name!r} is {out.shape}, expected 4 axes")
        k = out.shape[1] if spec.layout == "NCHW" else out.shape[3]
        lookup = self._lookup_for(k)
        if spec.layout == "NCHW":
            return [_argmax_lookup(out[b], lookup) for b in range(count)]
        return [_lookup(np.argmax(out[b], axis=-1), lookup) for b in range(count)]

    def _lookup_for(self, k: int) -> np.ndarray:
        """The lookup table for ``k`` output channels (only a model with a dynamic channel axis can differ
        from the table made at load time)."""
        lookup = self.info.lookup
        if k == len(lookup):
            return lookup
        if self.info.class_map is None or k < len(lookup):
            raise ValueError(
                f"{self.path}: output {self.info.output.name!r} has {k} channels, but the "
                f"{self.info.source} maps {len(lookup)}"
            )
        return np.concatenate([lookup, np.zeros(k - len(lookup), np.uint8)])  # the map's unlisted -> void

    # -- the API -------------------------------------------------------------------------------------

    def segment(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        """Our class ids ``(H, W)`` uint8 of one RGB frame (``(H, W, 3)`` uint8), at the frame's size.

        ``depth`` (``(H, W)`` float32 metres, NaN where invalid) is needed by a model with a depth channel
        and ignored by others.
        """
        return self.segment_batch([rgb], None if depth is None else [depth])[0]

    def segment_batch(
        self,
        rgbs: Sequence[np.ndarray],
        depths: Sequence[np.ndarray | None] | None = None,
        batch_size: int = 8,
    ) -> list[np.ndarray]:
        """``segment`` of many frames (any sizes), run ``batch_size`` at a time (a model with a fixed batch
        size runs that many at a time, the last batch padded)."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        rgbs = list(rgbs)
        depths = self._depths(rgbs, depths)
        fixed = self.info.input.batch
        step = fixed if fixed is not None else batch_size
        labels: list[np.ndarray] = []
        for s in range(0, len(rgbs), step):
            chunk = rgbs[s : s + step]
            x = self._input(chunk, depths[s : s + step])
            if fixed is not None and len(chunk) < fixed:
                pad = np.zeros((fixed - len(chunk), *x.shape[1:]), x.dtype)
                x = np.concatenate([x, pad])
            out = self.session.run([self.info.output.name], {self.info.input.name: x})[0]
            for rgb, lab in zip(chunk, self._labels(out, len(chunk)), strict=True):
                labels.append(_to_size(lab, rgb.shape[:2]))
        return labels


def _to_size(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``labels`` at ``size`` (h, w): nearest neighbour, so every pixel keeps one of the model's labels."""
    h, w = size
    if labels.shape == (h, w):
        return labels
    return cv2.resize(labels, (w, h), interpolation=cv2.INTER_NEAREST)


def _describe(a: object) -> str:
    if isinstance(a, np.ndarray):
        return f"shape {a.shape} dtype {a.dtype}"
    return type(a).__name__
