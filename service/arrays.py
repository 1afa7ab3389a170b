"""The binary frames of a ``query``/``enroll``: their descriptors in ``arrays`` (``Descriptor``, a
``msgspec`` Struct with its rules), the sizes the descriptors and image headers claim (checked against
``Limits`` before anything is allocated or decoded), their decoding into rgb, depth (metres) and labels,
and, client side, their encoding.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
from msgspec import Struct

from vpr.runtime.classes import NUM_CLASSES
from vpr.runtime.readers.base import bgr_to_rgb, depth_to_metres
from vpr.service.errors import BAD_ARRAY, ProtocolError
from vpr.service.images import check_decoded, image_size, imdecode
from vpr.service.schema import ARRAY_NAMES, Failure, Limits, Rules, convert
from vpr.service.strict_json import describe, shape_of

ENCODINGS = ("raw", "png", "jpeg")
#: The dtypes of arrays, as named in descriptors (raw frames are little-endian).
DTYPES: dict[str, np.dtype] = {
    "uint8": np.dtype("u1"),
    "uint16": np.dtype("<u2"),
    "float32": np.dtype("<f4"),
}
DTYPE_NAMES = tuple(DTYPES)
#: Millimetres per unit of uint16 depth.
DEPTH_MM = 0.001
#: array name -> encoding -> the dtypes it may have.
ALLOWED: dict[str, dict[str, tuple[str, ...]]] = {
    "rgb": {"raw": ("uint8",), "png": ("uint8",), "jpeg": ("uint8",)},
    "depth": {"raw": ("uint16", "float32"), "png": ("uint16",)},
    "labels": {"raw": ("uint8",), "png": ("uint8",)},
}
_WHY_NOT = {
    ("depth", "jpeg"): "JPEG is lossy and 8-bit; send depth raw or as a 16-bit PNG",
    ("labels", "jpeg"): "JPEG is lossy and would change class ids; send labels raw or as PNG",
}

# ============================================================================================ descriptors


def _where(given: Mapping[str, Any], context: Mapping[str, Any], named: bool = True) -> str:
    """``arrays[i] (name)``: the descriptor at hand in messages (``named`` once its name passed)."""
    return f"arrays[{context['index']}]" + (f" ({given['name']})" if named else "")


def _refuse_name(f: Failure) -> ProtocolError:
    where = _where(f.given, f.context, named=False)
    return ProtocolError(BAD_ARRAY, f"{where}: 'name' must be one of {', '.join(ARRAY_NAMES)}, got {describe(f.value)}")


def _check_once(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    earlier = context["earlier"].get(given["name"])
    if earlier is not None:
        raise ProtocolError(
            BAD_ARRAY,
            f"{_where(given, context, named=False)}: array {given['name']!r} is sent twice, also as "
            f"arrays[{earlier}] (each name at most once)",
        )


def _refuse_encoding(f: Failure) -> ProtocolError:
    where = _where(f.given, f.context)
    return ProtocolError(
        BAD_ARRAY, f"{where}: 'encoding' must be one of {', '.join(ENCODINGS)}, got {describe(f.value)}"
    )


def _check_encoding(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    name, encoding = given["name"], given["encoding"]
    if encoding not in ALLOWED[name]:
        where = _where(given, context)
        raise ProtocolError(BAD_ARRAY, f"{where}: encoding {encoding!r} is not allowed: {_WHY_NOT[name, encoding]}")


def _bad_dtype(given: Mapping[str, Any], value: Any, context: Mapping[str, Any]) -> ProtocolError:
    name, encoding = given["name"], given["encoding"]
    return ProtocolError(
        BAD_ARRAY,
        f"{_where(given, context)}: 'dtype' must be {' or '.join(ALLOWED[name][encoding])} for {encoding} {name}, "
        f"got {describe(value)}",
    )


def _check_dtype(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    name, encoding, dtype = given["name"], given["encoding"], given.get("dtype")
    if dtype is None and encoding == "raw":
        where = _where(given, context)
        raise ProtocolError(BAD_ARRAY, f"{where}: a raw array needs 'dtype' ({' or '.join(ALLOWED[name]['raw'])})")
    if dtype is not None and dtype not in ALLOWED[name][encoding]:
        raise _bad_dtype(given, dtype, context)


def _bad_shape(given: Mapping[str, Any], shape: Any, context: Mapping[str, Any]) -> ProtocolError:
    expected = "[height, width, 3]" if given["name"] == "rgb" else "[height, width]"
    return ProtocolError(
        BAD_ARRAY, f"{_where(given, context)}: 'shape' must be {expected} (integers), got {shape_of(shape)}"
    )


def _check_shape(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    name, shape, where = given["name"], given.get("shape"), _where(given, context)
    if shape is None:
        if given["encoding"] == "raw":
            raise ProtocolError(BAD_ARRAY, f"{where}: a raw array needs 'shape'")
        return
    if len(shape) != (3 if name == "rgb" else 2):
        raise _bad_shape(given, shape, context)
    if name == "rgb" and shape[2] != 3:
        raise ProtocolError(BAD_ARRAY, f"{where}: rgb must have 3 channels (shape [height, width, 3]), got {shape[2]}")
    if shape[0] < 1 or shape[1] < 1:
        raise ProtocolError(BAD_ARRAY, f"{where}: height and width must be >= 1, got shape {shape}")
    limits.check_size(where, shape[0], shape[1])


class Descriptor(Struct):
    """One entry of ``arrays``: what its binary frame holds. ``convert`` it with the context ``index``
    (its place in ``arrays``) and ``earlier`` (name -> index of the descriptors before it)."""

    rules: ClassVar[Rules] = Rules(
        refuse={
            "name": _refuse_name,
            "encoding": _refuse_encoding,
            "dtype": lambda f: _bad_dtype(f.given, f.value, f.context),
            "shape": lambda f: _bad_shape(f.given, f.value, f.context),
        },
        missing={"name": _refuse_name, "encoding": _refuse_encoding},
        after={"name": _check_once, "encoding": _check_encoding, "dtype": _check_dtype, "shape": _check_shape},
    )
    name: Literal[ARRAY_NAMES]
    encoding: Literal[ENCODINGS]
    dtype: Literal[DTYPE_NAMES] | None = None  # required for raw
    shape: tuple[int, ...] | None = None  # required for raw


# ============================================================================================ decoding


def decode_arrays(
    op: str, descriptors: list[dict], bufs: Sequence[bytes | memoryview], limits: Limits
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """rgb (RGB uint8), depth (float32 metres, NaN = no reading) and labels (uint8 or None) of the binary
    frames ``bufs`` that ``descriptors`` describe (as many, in order)."""
    arrays: dict[str, tuple[int, Descriptor]] = {}
    for i, raw in enumerate(descriptors):
        earlier = {name: index for name, (index, _) in arrays.items()}
        d = convert(Descriptor, raw, limits, {"index": i, "earlier": earlier})
        arrays[d.name] = (i, d)
    missing = [n for n in ("rgb", "depth") if n not in arrays]
    if missing:
        raise ProtocolError(BAD_ARRAY, f"{op} needs the arrays 'rgb' and 'depth'; missing: {', '.join(missing)}")

    # Sizes from descriptors and image headers only: nothing is allocated or decoded yet.
    sizes = {name: _claimed_size(i, d, bufs[i], limits) for name, (i, d) in arrays.items()}
    h, w = sizes["rgb"]
    for name, (hh, ww) in sizes.items():
        if (hh, ww) != (h, w):
            raise ProtocolError(
                BAD_ARRAY, f"arrays differ in size: rgb is {w}x{h}, {name} is {ww}x{hh} (width x height)"
            )
    out = {name: _DECODERS[name](i, d, bufs[i], (h, w)) for name, (i, d) in arrays.items()}
    return out["rgb"], out["depth"], out.get("labels")


def _frame_where(i: int, d: Descriptor) -> str:
    return f"arrays[{i}] ({d.name}, frame {i + 1})"


def _claimed_size(i: int, d: Descriptor, buf: bytes | memoryview, limits: Limits) -> tuple[int, int]:
    """(height, width) of an array, from its descriptor (raw) or its image header (png/jpeg), checked
    against the limits and the descriptor; raw byte lengths are checked here too."""
    where = _frame_where(i, d)
    if d.encoding == "raw":
        assert d.shape is not None and d.dtype is not None
        need = math.prod(d.shape) * DTYPES[d.dtype].itemsize
        if len(buf) != need:
            raise ProtocolError(
                BAD_ARRAY,
                f"{where}: raw {d.dtype} array of shape {list(d.shape)} is {need} bytes, the frame has {len(buf)}",
            )
        return d.shape[0], d.shape[1]
    h, w = image_size(d.encoding, d.name, buf, where)
    limits.check_size(where, h, w)
    if d.shape is not None and tuple(d.shape[:2]) != (h, w):
        raise ProtocolError(
            BAD_ARRAY,
            f"{where}: 'shape' says {list(d.shape)} but the {d.encoding} image is {w}x{h} (width x height)",
        )
    return h, w


def _decode_rgb(i: int, d: Descriptor, buf: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    if d.encoding == "raw":
        return np.frombuffer(buf, np.uint8).reshape(d.shape).copy()
    where = _frame_where(i, d)
    image = imdecode(where, d.encoding, buf, size)
    check_decoded(where, d.encoding, image, np.dtype(np.uint8), (3, 4))
    return bgr_to_rgb(image)


def _decode_depth(i: int, d: Descriptor, buf: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    if d.encoding == "raw":
        assert d.dtype is not None
        raw = np.frombuffer(buf, DTYPES[d.dtype]).reshape(d.shape)
        if d.dtype == "float32":
            return _clean_metres(raw)
        return depth_to_metres(raw, DEPTH_MM)
    where = _frame_where(i, d)
    image = imdecode(where, d.encoding, buf, size)
    check_decoded(where, d.encoding, image, np.dtype(np.uint16), (1,))
    return depth_to_metres(image, DEPTH_MM)


def _clean_metres(raw: np.ndarray) -> np.ndarray:
    """float32 metres with every value that is not a finite number > 0 (NaN, +-inf, 0, negative) as NaN."""
    depth = raw.astype(np.float32)  # a native-endian copy
    with np.errstate(invalid="ignore"):
        bad = ~(np.isfinite(depth) & (depth > 0))
    depth[bad] = np.nan
    return depth


def _decode_labels(i: int, d: Descriptor, buf: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    if d.encoding == "raw":
        labels = np.frombuffer(buf, np.uint8).reshape(d.shape).copy()
    else:
        labels = imdecode(_frame_where(i, d), d.encoding, buf, size)
        check_decoded(_frame_where(i, d), d.encoding, labels, np.dtype(np.uint8), (1,))
    top = int(labels.max())
    if top >= NUM_CLASSES:
        row, col = np.unravel_index(int(np.argmax(labels >= NUM_CLASSES)), labels.shape)
        raise ProtocolError(
            BAD_ARRAY,
            f"arrays[{i}] (labels): class id {int(labels[row, col])} at row {row}, column {col} is not a class "
            f"id (0..{NUM_CLASSES - 1}, vpr.runtime.classes)",
        )
    return labels


_DECODERS = {"rgb": _decode_rgb, "depth": _decode_depth, "labels": _decode_labels}

# ============================================================================================ encoding


def check_frame_arrays(rgb: Any, depth: Any, labels: Any) -> None:
    """``ValueError`` unless rgb ``(H, W, 3)`` uint8, depth ``(H, W)`` uint16 or float32 and labels (None or
    ``(H, W)`` uint8 class ids) make a frame."""
    _check_array("rgb", rgb, (np.uint8,), 3)
    _check_array("depth", depth, (np.uint16, np.float32), 2)
    if labels is not None:
        _check_array("labels", labels, (np.uint8,), 2)
        if labels.size and int(labels.max()) >= NUM_CLASSES:
            raise ValueError(f"labels hold class id {int(labels.max())}; class ids are 0..{NUM_CLASSES - 1}")
    for name, a in (("depth", depth), ("labels", labels)):
        if a is not None and a.shape != rgb.shape[:2]:
            raise ValueError(f"{name} {a.shape} and rgb {rgb.shape[:2]} differ in size")


def _check_array(name: str, a: Any, dtypes: tuple[type, ...], ndim: int) -> None:
    kinds = " or ".join(np.dtype(t).name for t in dtypes)
    shape = "(H, W, 3)" if ndim == 3 else "(H, W)"
    if not isinstance(a, np.ndarray) or a.dtype not in [np.dtype(t) for t in dtypes] or a.ndim != ndim:
        got = f"array of shape {a.shape} and dtype {a.dtype}" if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"{name} must be a {shape} {kinds} numpy array, got {got}")
    if ndim == 3 and a.shape[2] != 3:
        raise ValueError(f"{name} must have 3 channels (RGB), got {a.shape[2]}")
    if a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{name} is empty (shape {a.shape})")


def encode_arrays(arrays: Mapping[str, np.ndarray | None], encoding: str) -> tuple[list[dict[str, Any]], list[bytes]]:
    """The descriptors and binary frames of checked arrays (``check_frame_arrays``; None ones left out):
    ``encoding`` for each array that allows it, else PNG (jpeg depth and labels), raw for float32 depth."""
    descriptors: list[dict[str, Any]] = []
    blobs: list[bytes] = []
    for name, a in arrays.items():
        if a is None:
            continue
        enc = "png" if name != "rgb" and encoding == "jpeg" else encoding
        if name == "depth" and a.dtype == np.float32:
            enc = "raw"
        descriptors.append({"name": name, "encoding": enc, "dtype": str(a.dtype), "shape": list(a.shape)})
        blobs.append(_encode_array(name, a, enc))
    return descriptors, blobs


def _encode_array(name: str, a: np.ndarray, encoding: str) -> bytes:
    if encoding == "raw":
        return np.ascontiguousarray(a, dtype=DTYPES[str(a.dtype)]).tobytes()
    image = cv2.cvtColor(a, cv2.COLOR_RGB2BGR) if name == "rgb" else np.ascontiguousarray(a)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if encoding == "jpeg" else []
    ok, data = cv2.imencode(".jpg" if encoding == "jpeg" else ".png", image, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode {name} as {encoding}")
    return data.tobytes()
