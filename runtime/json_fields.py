"""The fields of a JSON document checked against a declared table (the segmenter's metadata, class maps).

A table maps each field a section may hold to its ``Kind``: which values it takes, what an error says of
one it refuses, and what the value becomes. ``read_fields`` checks and converts, in one pass, the fields a
section gives; ``section`` takes a sub-object of a document. Errors name the file (``where``) and the field
(``input.mean``).

Imports numpy only.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


def show(v: object) -> str:
    """``v`` as an error message quotes it: JSON where it is JSON, cut to 60 characters."""
    text = json.dumps(v) if isinstance(v, (dict, list, str, int, float, bool, type(None))) else repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _as_is(v: Any) -> Any:
    return v


@dataclass(frozen=True)
class Kind:
    """What a field takes. ``accepts(value, n)`` (``n``: the number of values a per-channel field holds),
    ``complaint(value, n)``: the end of the error for a value it refuses (after ``<where>: <field> ``),
    ``convert``: what an accepted value becomes."""

    accepts: Callable[[Any, int], bool]
    complaint: Callable[[Any, int], str]
    convert: Callable[[Any], Any] = _as_is


def choice(options: Sequence[str]) -> Kind:
    """One of ``options``."""
    valid = ", ".join(map(repr, options))
    return Kind(lambda v, n: v in options, lambda v, n: f"is {show(v)}; valid: {valid}")


#: Any value: the caller checks it (a tensor name, against the model's).
ANY = Kind(lambda v, n: True, lambda v, n: "")
STRING = Kind(lambda v, n: isinstance(v, str), lambda v, n: f"must be a string, got {show(v)}")
POSITIVE_INT = Kind(
    lambda v, n: isinstance(v, int) and not isinstance(v, bool) and v > 0,
    lambda v, n: f"must be a positive integer, got {show(v)}",
)
POSITIVE_NUMBER = Kind(
    lambda v, n: is_number(v) and np.isfinite(v) and v > 0,
    lambda v, n: f"must be a positive number, got {show(v)}",
    float,
)


def per_channel(*, positive: bool) -> Kind:
    """A list of ``n`` finite numbers (positive ones with ``positive``), one per channel; a tuple of floats."""
    what = "positive numbers" if positive else "numbers"

    def accepts(v: Any, n: int) -> bool:
        ok = isinstance(v, list) and len(v) == n and all(is_number(x) and np.isfinite(x) for x in v)
        return ok and not (positive and any(x <= 0 for x in v))

    return Kind(
        accepts,
        lambda v, n: f"must be a list of {n} {what} (one per channel), got {show(v)}",
        lambda v: tuple(float(x) for x in v),
    )


def checked(value: Any, kind: Kind, where: str, name: str, n: int = 0) -> Any:
    """``value`` of the field ``name`` converted, or ``ValueError`` naming ``where`` and ``name``."""
    if not kind.accepts(value, n):
        raise ValueError(f"{where}: {name} {kind.complaint(value, n)}")
    return kind.convert(value)


def read_fields(sec: Mapping, table: Mapping[str, Kind], where: str, path: str = "", n: int = 0) -> dict[str, Any]:
    """The fields of ``table`` that ``sec`` gives, checked and converted (``path``: the section's name in
    errors, ``input.mean``; ``n``: the length of per-channel fields). Fields ``sec`` lacks are left out."""
    prefix = f"{path}." if path else ""
    return {key: checked(sec[key], kind, where, prefix + key, n) for key, kind in table.items() if key in sec}


def check_format_fields(
    doc: Mapping, where: str, expected: str, versions: Collection[int], errors: tuple[str, str]
) -> None:
    """``doc["format"] == expected`` and ``doc["format_version"] in versions``, else ``ValueError`` with
    ``errors[0]`` (a wrong format) or ``errors[1]`` (a wrong version): templates of ``str.format`` with the
    fields ``where``, ``expected``, ``reads`` (the versions read, comma-separated), ``found`` (the value
    found, as ``show`` quotes it) and ``raw`` (the value itself). For documents whose errors have their own
    wording; ``vpr.runtime.files.check_format`` is the project's plain check."""
    fields = {"where": where, "expected": expected, "reads": ", ".join(map(str, versions))}
    for key, ok, template in (
        ("format", lambda v: v == expected, errors[0]),
        ("format_version", lambda v: v in versions, errors[1]),
    ):
        value = doc.get(key)
        if not ok(value):
            raise ValueError(template.format(found=show(value), raw=value, **fields))


def unknown_fields(sec: Mapping, known: Collection[str]) -> list[str]:
    """The fields of ``sec`` that are not ``known``, sorted (``_``-prefixed ones are comments)."""
    return sorted(k for k in sec if k not in known and not k.startswith("_"))


def section(doc: Mapping, key: str, where: str, known: Collection[str] | None = None, docs: str = "") -> dict:
    """``doc[key]``, which must be a JSON object; with ``known``, one that holds no other fields (the error
    lists them, and points to ``docs``)."""
    sec = doc.get(key)
    if not isinstance(sec, dict):
        raise ValueError(f"{where}: {key!r} must be a JSON object, got {show(sec)}")
    unknown = unknown_fields(sec, known) if known is not None else []
    if unknown:
        raise ValueError(
            f"{where}: unknown field(s) {', '.join(f'{key}.{k}' for k in unknown)}; "
            f"{key} takes {', '.join(sorted(known or ()))} ({docs})"
        )
    return sec
