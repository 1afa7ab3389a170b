"""Strict JSON for the ``vpr-serve`` wire: parsing that refuses what the protocol refuses (``bad_json``),
compact dumping, numpy values made JSON, and short descriptions of JSON values for error messages."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from vpr.service.errors import BAD_JSON, ProtocolError


def is_int(value: Any) -> bool:
    """An int that is not a bool (JSON true/false parse as bools)."""
    return isinstance(value, int) and not isinstance(value, bool)


# ---------------------------------------------------------------------------------------------- parsing


class _JsonRefused(ValueError):
    """Raised from the JSON parser's hooks for valid-syntax JSON this protocol refuses."""


def _object_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _JsonRefused(f"duplicate key {short_str(key)}")
        out[key] = value
    return out


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _JsonRefused(f"the number {short_str(text)} does not fit a 64-bit float")
    return value


def _no_constant(name: str) -> float:
    raise _JsonRefused(f"{name} is not a JSON number (JSON has no NaN or Infinity)")


_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F]")


def parse_json(buf: bytes | memoryview, what: str) -> Any:
    """Strict JSON: UTF-8, no NaN/Infinity, numbers that fit a double, no duplicate keys, no lone surrogates.
    ``bad_json`` naming ``what`` otherwise."""
    try:
        text = bytes(buf).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(BAD_JSON, f"{what} is not UTF-8: {exc.reason} at byte {exc.start}") from None
    try:
        value = json.loads(
            text, object_pairs_hook=_object_pairs, parse_float=_finite_float, parse_constant=_no_constant
        )
    except _JsonRefused as exc:
        raise ProtocolError(BAD_JSON, f"{what}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise ProtocolError(BAD_JSON, f"{what} is not valid JSON: {exc.msg} at character {exc.pos}") from None
    except RecursionError:
        raise ProtocolError(BAD_JSON, f"{what} is nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal of more than 4300 digits
        raise ProtocolError(BAD_JSON, f"{what} is not usable JSON: {clip(str(exc))}") from None
    if _SURROGATE_ESCAPE.search(text):
        try:
            json.dumps(value, ensure_ascii=False).encode("utf-8")
        except UnicodeEncodeError:
            raise ProtocolError(BAD_JSON, f"{what} contains a lone UTF-16 surrogate escape (\\ud800-\\udfff)") from None
        except RecursionError:
            raise ProtocolError(BAD_JSON, f"{what} is nested too deeply") from None
    return value


# ---------------------------------------------------------------------------------------------- writing


def dumps(value: Any) -> str:
    """Compact strict JSON (no NaN or infinity), non-ASCII characters as they are."""
    return json.dumps(value, allow_nan=False, ensure_ascii=False, separators=(",", ":"))


def jsonable(value: Any, path: str) -> Any:
    """``value`` as plain JSON types (numpy scalars and arrays converted, tuples as lists); ``ValueError``
    naming ``path`` for NaN/inf, a lone surrogate, or a type JSON has no value for."""
    if value is None or isinstance(value, bool | str | int | float):  # numpy's float64 is a float
        return _json_scalar(value, path)
    if isinstance(value, np.generic):
        if isinstance(value, np.bool_ | np.integer | np.floating):
            return jsonable(value.item(), path)
        raise ValueError(f"{path} is a numpy {value.dtype} value, which has no JSON form")
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist(), path)
    if isinstance(value, Mapping):
        return _json_object(value, path)
    if isinstance(value, list | tuple):
        return [jsonable(v, f"{path}[{i}]") for i, v in enumerate(value)]
    raise ValueError(f"{path} is a {type(value).__name__}, which has no JSON form")


def _json_scalar(value: bool | str | int | float | None, path: str) -> bool | str | int | float | None:
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise ValueError(f"{path} is a string with a lone surrogate (not valid Unicode)") from None
        return value
    if isinstance(value, int):
        return int(value)
    if not math.isfinite(value):
        raise ValueError(f"{path} is {value}: JSON has no NaN or infinity")
    return float(value)


def _json_object(value: Mapping, path: str) -> dict[str, Any]:
    out = {}
    for k, v in value.items():
        if isinstance(k, bool) or not isinstance(k, str | int | np.integer):
            raise ValueError(f"{path} has a key {k!r} of type {type(k).__name__}; JSON keys are strings")
        key = jsonable(k, path) if isinstance(k, str) else str(int(k))
        out[key] = jsonable(v, f"{path}.{key}")
    return out


# ---------------------------------------------------------------------------------------------- messages


def clip(text: str, n: int = 160) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def short_str(text: str, n: int = 60) -> str:
    return repr(text) if len(text) <= n else repr(text[:n]) + f"... ({len(text)} characters)"


def short(value: Any) -> str:
    """A bounded rendering of a scalar JSON value for messages."""
    if isinstance(value, str):
        return short_str(value)
    if is_int(value) and abs(value) >= 10**30:
        return f"an integer of {len(str(abs(value)))} digits"
    return repr(value)


#: How ``describe`` words each JSON type (bool before int: a bool is an int in Python).
_DESCRIPTIONS: tuple[tuple[type | tuple[type, ...], Callable[[Any], str]], ...] = (
    (type(None), lambda v: "null"),
    (bool, lambda v: f"the boolean {'true' if v else 'false'}"),
    (int, lambda v: f"the integer {short(v)}"),
    (float, lambda v: f"the number {v!r}"),
    (str, lambda v: f"the string {short_str(v)}"),
    (list, lambda v: f"a list of {len(v)} item(s)"),
    (dict, lambda v: f"an object with {len(v)} key(s)"),
)


def describe(value: Any) -> str:
    """A short description of a JSON value for messages (never its whole contents)."""
    for kind, words in _DESCRIPTIONS:
        if isinstance(value, kind):
            return words(value)
    return f"a {type(value).__name__}"


def shape_of(value: Any) -> str:
    """A description of a (nested) list's shape, e.g. 'a list of 3 rows of lengths 4, 4, 2'."""
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value[:8]) and len(value) <= 8:
        return f"a list of {len(value)} rows of lengths {', '.join(str(len(v)) for v in value)}"
    if isinstance(value, list) and len(value) <= 8 and all(is_int(v) for v in value):
        return json.dumps(value)
    return describe(value)
