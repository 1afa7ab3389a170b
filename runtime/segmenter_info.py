"""What the runtime knows about a segmentation model: how to feed it and what its output means.

``segmenter_info`` reads it from the model's graphvpr metadata (our segmenters, from ``vpr-export``) or
from a class-map file (anyone's model, ``vpr.runtime.class_map``), and checks it against the model's real
input and output. The fields of the ``input`` and ``output`` sections are declared once (``INPUT_FIELDS``,
``OUTPUT_FIELDS``); ``docs/segmenter.md`` is the contract.

Imports numpy only.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.class_map import DOCS, map_classes
from vpr.runtime.classes import CLASS_NAMES, NUM_CLASSES
from vpr.runtime.json_fields import (
    ANY,
    POSITIVE_INT,
    POSITIVE_NUMBER,
    Kind,
    check_format_fields,
    checked,
    choice,
    per_channel,
    read_fields,
    section,
    show,
)

SEGMENTER_FORMAT = "graphvpr-segmenter"
SEGMENTER_FORMAT_VERSION = 1
KNOWN_SEGMENTER_VERSIONS = (1,)
#: The errors for metadata of another format or version (``check_format_fields``).
_FORMAT_ERRORS = (
    "{where} is not a graphvpr segmenter (metadata format {found}, expected {expected!r}); an embedder model "
    "goes to vpr.runtime.embedder.Embedder",
    "{where} has segmenter format version {found}; this runtime reads {reads}: upgrade graphvpr",
)

LAYOUTS = ("NCHW", "NHWC")
CHANNELS = ("r", "g", "b", "depth")
INPUT_DTYPES = ("float32", "uint8")
OUTPUT_KINDS = ("logits", "labels")

_ORT_INPUT_TYPES = {"tensor(float)": "float32", "tensor(uint8)": "uint8"}
_ORT_FLOAT = ("tensor(float)", "tensor(float16)", "tensor(double)")
_ORT_INT = tuple(f"tensor({t})" for t in ("int64", "int32", "int16", "int8", "uint8", "uint16", "uint32"))
#: The output kind of each element type a segmenter's output may have.
_NATURAL_KIND = dict.fromkeys(_ORT_FLOAT, "logits") | dict.fromkeys(_ORT_INT, "labels")
#: A float32 input's normalisation, ``(pixel * scale - mean[c]) / std[c]``.
_NORMALISATION = ("scale", "mean", "std")

CHANNEL_LIST = Kind(
    lambda v, n: (
        isinstance(v, list)
        and all(isinstance(c, str) for c in v)
        and len(set(v)) == len(v)
        and {"r", "g", "b"} <= set(v) <= set(CHANNELS)
    ),
    lambda v, n: (
        f"is {show(v)}; it lists the model's input channels in order: r, g and b once each in any order "
        '(e.g. ["r", "g", "b"] or ["b", "g", "r"]), optionally "depth"'
    ),
    tuple,
)

#: The fields of the ``input`` section (of the metadata and of a class map).
INPUT_FIELDS: dict[str, Kind] = {
    "name": ANY,  # checked against the model's input
    "layout": choice(LAYOUTS),
    "height": POSITIVE_INT,
    "width": POSITIVE_INT,
    "channels": CHANNEL_LIST,
    "dtype": choice(INPUT_DTYPES),
    "scale": POSITIVE_NUMBER,
    "mean": per_channel(positive=False),
    "std": per_channel(positive=True),
    "max_depth": POSITIVE_NUMBER,
}
#: The fields of the ``output`` section.
OUTPUT_FIELDS: dict[str, Kind] = {"name": ANY, "kind": choice(OUTPUT_KINDS), "layout": choice(LAYOUTS)}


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
class Port:
    """One input or output of the ONNX session: name, shape (ints for fixed axes), element type."""

    name: str
    shape: tuple[int | None, ...] | None  # None when onnxruntime does not know the rank
    type: str

    @classmethod
    def of(cls, arg: Any) -> Port:
        shape = arg.shape
        if shape is not None:
            shape = tuple(d if isinstance(d, int) and d > 0 else None for d in shape)
        return cls(str(arg.name), shape, str(arg.type))


def segmenter_info(path: Path, session: Any, meta: dict | None, class_map: tuple[dict, str] | None) -> SegmenterInfo:
    """The ``SegmenterInfo`` of the model at ``path`` (open in ``session``): from ``class_map`` (a document
    and its name, ``load_class_map``) when one is given, else from its graphvpr metadata ``meta``."""
    inputs = [Port.of(a) for a in session.get_inputs()]
    outputs = [Port.of(a) for a in session.get_outputs()]
    if class_map is not None:
        return map_info(class_map[0], class_map[1], path, meta, inputs, outputs)
    if meta is not None:
        return metadata_info(meta, str(path), inputs, outputs)
    raise ValueError(
        f"{path} has no graphvpr segmenter metadata, so the runtime cannot tell how to feed it or what "
        f"its outputs mean: write a class-map file for it and pass it as class_map ({DOCS})"
    )


# ---------------------------------------------------------------------------------------------------
# The input and output sections, resolved against the model's real input and output. ``where`` names the
# file the section comes from, ``model`` the model file.


def _given_or(given: Mapping, key: str, default: str | None, options: Sequence[str], where: str, path: str) -> str:
    """``given[key]``, else ``default``; an error naming the options where neither is there."""
    if key in given:
        return given[key]
    if default is None:
        raise ValueError(f"{where}: {path}.{key} is missing; it is one of {', '.join(map(repr, options))}")
    return default


def _model_input(ports: Sequence[Port], name: str | None, where: str, model: str) -> Port:
    names = [p.name for p in ports]
    if name is not None and (not isinstance(name, str) or name not in names):
        raise ValueError(f"{where}: input.name is {show(name)}, but {model} has inputs {names}")
    if len(ports) != 1:
        raise ValueError(f"{model} has {len(ports)} inputs {names}; a segmenter takes exactly one (the image) ({DOCS})")
    return ports[0]


def _parse_input(sec: Mapping, where: str, port: Port, model: str, *, from_map: bool) -> InputSpec:
    channels = checked(sec.get("channels"), CHANNEL_LIST, where, "input.channels")
    given = read_fields(sec, INPUT_FIELDS, where, "input", n=len(channels))
    layout = _given_or(given, "layout", None, LAYOUTS, where, "input")
    dtype = _input_dtype(given, port, where, model, from_map=from_map)
    _check_normalisation(given, dtype, channels, where)
    batch, height, width = _input_size(given, port, layout, channels, where, model, from_map=from_map)
    return InputSpec(
        name=port.name,
        layout=layout,
        height=height,
        width=width,
        channels=channels,
        dtype=dtype,
        scale=given.get("scale"),  # a uint8 input has none of the three (_check_normalisation)
        mean=given.get("mean"),
        std=given.get("std"),
        max_depth=given.get("max_depth"),
        batch=batch,
    )


def _input_dtype(given: Mapping, port: Port, where: str, model: str, *, from_map: bool) -> str:
    """``input.dtype``: the model's input type for a class map that leaves it out, float32 for metadata."""
    model_dtype = _ORT_INPUT_TYPES.get(port.type)
    if model_dtype is None:
        raise ValueError(
            f"{model}: input {port.name!r} is {port.type}; a segmenter feeds {' or '.join(_ORT_INPUT_TYPES)} ({DOCS})"
        )
    dtype = _given_or(given, "dtype", model_dtype if from_map else "float32", INPUT_DTYPES, where, "input")
    if dtype != model_dtype:
        raise ValueError(f"{where}: input.dtype is {dtype!r}, but {model}'s input {port.name!r} is {port.type}")
    return dtype


def _check_normalisation(given: Mapping, dtype: str, channels: tuple[str, ...], where: str) -> None:
    """A float32 input needs scale, mean and std; a uint8 one takes none of them and no depth; depth needs
    max_depth."""
    if dtype == "float32":
        missing = [k for k in _NORMALISATION if k not in given]
        if missing:
            raise ValueError(
                f"{where}: input.{', input.'.join(missing)} missing: a float32 input is normalised as "
                f"(pixel * scale - mean[c]) / std[c] ({DOCS})"
            )
    else:
        present = [k for k in _NORMALISATION if k in given]
        if present:
            raise ValueError(
                f"{where}: input.{', input.'.join(present)} given for a uint8 input, which takes the raw colour "
                "bytes (the model normalises them itself); leave them out or use a float32 model"
            )
        if "depth" in channels:
            raise ValueError(f"{where}: a uint8 input cannot carry depth (metres); depth needs a float32 input")
    if "depth" in channels and "max_depth" not in given:
        raise ValueError(f"{where}: input.max_depth (metres) is missing; the depth channel needs it")


def _input_size(
    given: Mapping, port: Port, layout: str, channels: tuple[str, ...], where: str, model: str, *, from_map: bool
) -> tuple[int | None, int, int]:
    """The model's fixed batch size (None: dynamic), and the input's height and width, from the section
    and the model's input shape, which must agree."""
    shape = port.shape
    if shape is None or len(shape) != 4:
        raise ValueError(
            f"{model}: input {port.name!r} has shape {_dims(shape)}; a segmenter feeds images as "
            f"[batch, channels, height, width] (NCHW) or [batch, height, width, channels] (NHWC)"
        )
    c_dim, h_dim, w_dim = (shape[1], shape[2], shape[3]) if layout == "NCHW" else (shape[3], shape[1], shape[2])
    n = len(channels)
    if c_dim is not None and c_dim != n:
        raise ValueError(
            f"{where}: input.channels lists {n} channels {list(channels)}, but {model}'s input "
            f"{port.name!r} is {_dims(shape)}, with {c_dim} channels in {layout} layout"
        )
    sizes = [
        _input_side(given.get(key), key, model_size, port, layout, where, model, from_map=from_map)
        for key, model_size in (("height", h_dim), ("width", w_dim))
    ]
    return shape[0], sizes[0], sizes[1]


def _input_side(
    size: int | None,
    key: str,
    model_size: int | None,
    port: Port,
    layout: str,
    where: str,
    model: str,
    *,
    from_map: bool,
) -> int:
    """``input.height`` or ``input.width`` (``key``): as given, or the model's where a class map leaves it out."""
    shape = _dims(port.shape)
    if size is None:
        if model_size is None:
            raise ValueError(
                f"{where}: input.{key} is missing and {model}'s input {port.name!r} {shape} does not fix "
                f"it: give input.height and input.width"
            )
        if not from_map:
            raise ValueError(f"{where}: input.{key} is missing")
        return model_size
    if model_size is not None and size != model_size:
        raise ValueError(
            f"{where}: input.{key} is {size}, but {model}'s input {port.name!r} is {shape} "
            f"({layout}: {key} {model_size})"
        )
    return size


def _dims(shape: tuple[int | None, ...] | None) -> str:
    if shape is None:
        return "[unknown rank]"
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def _parse_output(
    sec: Mapping, where: str, ports: Sequence[Port], model: str, input_layout: str, *, from_map: bool
) -> OutputSpec:
    given = read_fields(sec, OUTPUT_FIELDS, where, "output")
    port = _model_output(ports, given.get("name"), where, model, from_map=from_map)
    natural = _NATURAL_KIND.get(port.type)
    if natural is None:
        raise ValueError(
            f"{model}: output {port.name!r} is {port.type}; a segmenter reads float scores (logits) or integer "
            f"labels ({DOCS})"
        )
    kind = _given_or(given, "kind", natural if from_map else None, OUTPUT_KINDS, where, "output")
    if kind != natural:
        need = "a float" if kind == "logits" else "an integer"
        raise ValueError(
            f"{where}: output.kind is {kind!r}, which needs {need} output, but {model}'s output {port.name!r} "
            f"is {port.type}: use kind {natural!r}"
        )
    if kind == "labels":
        return _labels_output(given, port, where, model)
    layout = _given_or(given, "layout", input_layout if from_map else "NCHW", LAYOUTS, where, "output")
    shape = port.shape
    if shape is None or len(shape) != 4:
        raise ValueError(
            f"{model}: logits output {port.name!r} is {_dims(shape)}; expected [batch, K, H, W] (NCHW) or "
            "[batch, H, W, K] (NHWC)"
        )
    k = shape[1] if layout == "NCHW" else shape[3]
    return OutputSpec(name=port.name, kind=kind, layout=layout, num_outputs=k)


def _model_output(ports: Sequence[Port], name: str | None, where: str, model: str, *, from_map: bool) -> Port:
    """The output ``output.name`` names; a class map may leave it out for the model's first."""
    names = [p.name for p in ports]
    if name is None:
        if not from_map:
            raise ValueError(f"{where}: output.name is missing")
        return ports[0]
    if not isinstance(name, str) or name not in names:
        raise ValueError(f"{where}: output.name is {show(name)}, but {model} has outputs {names}")
    return ports[names.index(name)]


def _labels_output(given: Mapping, port: Port, where: str, model: str) -> OutputSpec:
    if "layout" in given:
        raise ValueError(f"{where}: output.layout applies to logits only; a labels output is [batch, H, W]")
    shape = port.shape
    if shape is not None and not (len(shape) == 3 or (len(shape) == 4 and 1 in (shape[1], shape[3]))):
        raise ValueError(
            f"{model}: labels output {port.name!r} is {_dims(shape)}; expected [batch, H, W] "
            "(or with a channel axis of size 1)"
        )
    return OutputSpec(name=port.name, kind="labels", layout=None, num_outputs=None)


# ---------------------------------------------------------------------------------------------------
# The two sources: the model's metadata, a class map.


def metadata_info(meta: dict, where: str, inputs: Sequence[Port], outputs: Sequence[Port]) -> SegmenterInfo:
    """The ``SegmenterInfo`` of our segmenter's metadata ``meta`` (``where``: the model file)."""
    check_format_fields(meta, where, SEGMENTER_FORMAT, KNOWN_SEGMENTER_VERSIONS, _FORMAT_ERRORS)
    model_id = meta.get("model_id")
    if not (isinstance(model_id, str) and model_id):
        raise ValueError(f"{where}: graphvpr metadata has no model_id; export the model again with vpr-export")
    sec_in = section(meta, "input", where)
    if "name" not in sec_in:
        raise ValueError(f"{where}: graphvpr metadata has no input.name; export the model again with vpr-export")
    port_in = _model_input(inputs, sec_in["name"], where, where)
    spec_in = _parse_input(sec_in, where, port_in, where, from_map=False)
    spec_out = _parse_output(section(meta, "output", where), where, outputs, where, "NCHW", from_map=False)
    if spec_out.kind != "logits":
        raise ValueError(f"{where}: our segmenters give logits; the metadata says output.kind {spec_out.kind!r}")
    lookup = np.array(_metadata_classes(meta, where, spec_out), dtype=np.uint8)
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


def _metadata_classes(meta: Mapping, where: str, output: OutputSpec) -> list[int]:
    """The metadata's ``classes``: our class id of each output channel (``class_names``, if given, agrees)."""
    classes = meta.get("classes")
    if not (
        isinstance(classes, list)
        and classes
        and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c < NUM_CLASSES for c in classes)
    ):
        raise ValueError(
            f"{where}: metadata classes must list our class id (0..{NUM_CLASSES - 1}) of each output channel, "
            f"got {show(classes)}"
        )
    k = output.num_outputs
    if k is not None and len(classes) != k:
        raise ValueError(
            f"{where}: metadata classes lists {len(classes)} output channels, but output {output.name!r} has {k}"
        )
    names = meta.get("class_names")
    if names is not None and list(names) != [CLASS_NAMES[c] for c in classes]:
        raise ValueError(
            f"{where}: metadata class_names {show(names)} disagree with this runtime's class table for ids "
            f"{classes} (docs/classes.md): the model was made for another class table"
        )
    return classes


def map_info(
    doc: dict, where: str, model: Path, meta: dict | None, inputs: Sequence[Port], outputs: Sequence[Port]
) -> SegmenterInfo:
    """The ``SegmenterInfo`` of the class map ``doc`` (from ``where``) for the model file ``model``."""
    sec_in = section(doc, "input", where, INPUT_FIELDS, DOCS)
    port_in = _model_input(inputs, sec_in.get("name"), where, str(model))
    spec_in = _parse_input(sec_in, where, port_in, str(model), from_map=True)
    sec_out = section(doc, "output", where, OUTPUT_FIELDS, DOCS) if "output" in doc else {}
    spec_out = _parse_output(sec_out, where, outputs, str(model), spec_in.layout, from_map=True)
    lookup = _map_lookup(map_classes(doc, where), spec_out, where, model)
    return SegmenterInfo(
        model_id=_map_model_id(model, doc),
        input=spec_in,
        output=spec_out,
        lookup=lookup,
        source=f"class map {where}",
        code_version=str(meta.get("code_version", "unknown")) if meta else "unknown",
        raw=meta,
        class_map=doc,
    )


def _map_lookup(classes: dict[int, int], output: OutputSpec, where: str, model: Path) -> np.ndarray:
    """Output index -> our class id (read-only), the indices the map leaves out void."""
    k = output.num_outputs
    top = max(classes)
    if k is not None and top >= k:
        raise ValueError(
            f"{where}: classes lists output index {top}, but {model}'s output {output.name!r} has {k} channels "
            f"(indices 0..{k - 1})"
        )
    lookup = np.zeros(k if k is not None else top + 1, dtype=np.uint8)  # unlisted indices -> void (0)
    for index, ours in classes.items():
        lookup[index] = ours
    lookup.setflags(write=False)
    return lookup


def _map_model_id(model: Path, doc: dict) -> str:
    """A class-mapped model's id: a hash of the model file and the class map."""
    digest = hashlib.sha256()
    with model.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    digest.update(json.dumps(doc, sort_keys=True, default=str).encode())
    return f"map-{digest.hexdigest()[:16]}"
