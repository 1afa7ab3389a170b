"""How ``vpr-serve``'s JSON is declared and decoded: the size ``Limits``, and ``convert``, which decodes a
parsed JSON object into a ``msgspec`` Struct (the request header, ``vpr.service.header``; an array
descriptor, ``vpr.service.arrays``; a reply's envelope, ``vpr.service.protocol``).

msgspec checks the types and the constraints declared with ``Meta``. What it cannot declare -- the limits
of ``Limits`` (known at run time), rules across fields, the wording -- is in each Struct's ``rules``
(``Rules``): ``convert`` maps a value msgspec refuses to the protocol's error code and a message naming
the field, and runs each field's checks after its type, field by field in the Struct's order (the spec's
order of checks, ``docs/protocol.md``). Unknown fields are ignored and an optional field sent as ``null``
is absent.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cache
from typing import Annotated, Any, TypeVar

import msgspec
from msgspec import Meta, Struct

from vpr.service.errors import BAD_FIELD, TOO_LARGE, ProtocolError
from vpr.service.strict_json import describe, is_int, short

ARRAY_NAMES = ("rgb", "depth", "labels")
#: Ids (``id``), place ids and entry ids that are integers must fit a signed 64-bit integer.
INT64_MAX = 2**63 - 1
INT64_MIN = -(2**63)
DOUBLE_MAX = sys.float_info.max
Finite = Annotated[float, Meta(ge=-DOUBLE_MAX, le=DOUBLE_MAX)]  # refuses NaN and infinities


@dataclass(frozen=True)
class Limits:
    """Size limits of one request. Anything above a limit is refused with ``too_large``.

    Attributes:
        max_message_bytes: all frames of a message together.
        max_frames: frames of a message (the header and one per array: 4).
        max_header_bytes: frame 0, the JSON header.
        max_pixels: width * height of a frame (2**22: 2560x1600, 2048x2048; a 1920x1080 frame is 2**21).
        max_side: width and height of a frame, each.
        max_k: ``k`` of a query.
        max_metadata_bytes: ``metadata`` of an enroll, re-serialised as compact UTF-8 JSON.
        max_remove: values in ``entry_ids`` / ``places`` of a remove.
        max_id_length: characters of a string ``id``.
    """

    # the largest frame (raw rgb, float32 depth and labels at max_pixels: 9 bytes a pixel) and a full header
    max_message_bytes: int = 9 * 2**22 + 2**20
    max_frames: int = 1 + len(ARRAY_NAMES)
    max_header_bytes: int = 2**20
    max_pixels: int = 2**22
    max_side: int = 8192
    max_k: int = 100
    max_metadata_bytes: int = 4096
    max_remove: int = 10_000
    max_id_length: int = 256

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not is_int(value) or value < 1:
                raise ValueError(f"Limits.{name} must be a positive integer, got {value!r}")

    @property
    def max_frame_bytes(self) -> int:
        """The largest single frame a valid request can have: the header, or a raw float32 depth image
        (4 bytes a pixel) at ``max_pixels``; the server sets ``ZMQ_MAXMSGSIZE`` (a limit per frame) to it,
        so ZeroMQ drops a peer that sends a bigger frame before buffering it."""
        return min(self.max_message_bytes, max(self.max_header_bytes, 4 * self.max_pixels))

    def check_size(self, where: str, h: int, w: int) -> None:
        """``too_large`` if an image of ``h`` x ``w`` pixels exceeds ``max_side`` or ``max_pixels``."""
        if h > self.max_side or w > self.max_side:
            raise ProtocolError(
                TOO_LARGE,
                f"{where}: {short(w)}x{short(h)} (width x height) exceeds the limit of {self.max_side} a side",
            )
        if h * w > self.max_pixels:
            raise ProtocolError(TOO_LARGE, f"{where}: {w}x{h} is {h * w} pixels, the limit is {self.max_pixels}")


DEFAULT_LIMITS = Limits()

# ============================================================================================ converting


@dataclass(frozen=True)
class Failure:
    """A field's value that msgspec refused (or a required field that is missing: ``value`` None)."""

    name: str
    value: Any
    path: tuple[int, ...]  # where inside the value msgspec stopped (list indices), () for the value itself
    given: Mapping[str, Any]  # the fields given; those before this one passed
    limits: Limits
    context: Mapping[str, Any]  # what the caller passed ``convert`` (a descriptor's index, ...)


Refusal = Callable[[Failure], ProtocolError]
Check = Callable[[Mapping[str, Any], Limits, Mapping[str, Any]], None]  # (given, limits, context); raises


@dataclass(frozen=True)
class Rules:
    """What a Struct's declaration cannot say (its ``rules`` class variable).

    Attributes:
        refuse: field -> the error for a value of it that msgspec refused.
        missing: required field -> the error when it is absent.
        after: field -> a check run once the field passed, absent or not: limits and rules across fields.
        keep_null: fields for which ``null`` is a value (to refuse, or to keep), not absence.
    """

    refuse: Mapping[str, Refusal] = field(default_factory=dict)
    missing: Mapping[str, Refusal] = field(default_factory=dict)
    after: Mapping[str, Check] = field(default_factory=dict)
    keep_null: frozenset[str] = frozenset()


S = TypeVar("S", bound=Struct)


def convert(schema: type[S], values: Mapping[str, Any], limits: Limits, context: Mapping[str, Any] | None = None) -> S:
    """``values`` (a parsed JSON object) as a ``schema``, or the ``ProtocolError`` of its first failing
    check: field by field in the Struct's order, each field's type (msgspec) and then its ``rules.after``."""
    rules: Rules = schema.rules
    context = context or {}
    given = {
        n: values[n]
        for n in schema.__struct_fields__
        if n in values and (values[n] is not None or n in rules.keep_null)
    }
    try:
        out = msgspec.convert(given, schema)
    except msgspec.ValidationError:
        _first_failure(schema, given, limits, context)
        raise AssertionError(f"{schema.__name__} refused values that each of its fields accepts") from None
    for check in _checks(schema):  # every type passed: the first failing check is the first in field order
        check(given, limits, context)
    return out


def convert_field(schema: type[Struct], name: str, value: Any, limits: Limits) -> Any:
    """One field of ``schema`` on its own, checked as ``convert`` checks it; its converted value."""
    given = {name: value}
    try:
        out = getattr(msgspec.convert(given, _alone(schema, name)), name)
    except msgspec.ValidationError:
        (f,) = (f for f in _fields(schema) if f.name == name)
        _check_type(f, schema.rules, given, limits, {})
        raise AssertionError(f"{schema.__name__}.{name} refused a value its type accepts") from None
    if name in schema.rules.after:
        schema.rules.after[name](given, limits, {})
    return out


def _first_failure(schema: type[Struct], given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    """Raise the error of the first failing check of ``given``, which msgspec refused: field by field."""
    rules: Rules = schema.rules
    for f in _fields(schema):
        _check_type(f, rules, given, limits, context)
        check = rules.after.get(f.name)
        if check is not None:
            check(given, limits, context)


@cache
def _fields(schema: type[Struct]) -> tuple[msgspec.structs.FieldInfo, ...]:
    return msgspec.structs.fields(schema)


@cache
def _checks(schema: type[Struct]) -> tuple[Check, ...]:
    """The ``rules.after`` checks of ``schema`` in field order."""
    after = schema.rules.after
    return tuple(after[name] for name in schema.__struct_fields__ if name in after)


@cache
def _alone(schema: type[Struct], name: str) -> type[Struct]:
    """A Struct of ``schema``'s field ``name`` alone (msgspec keeps what it learns of a Struct's types)."""
    (f,) = (f for f in _fields(schema) if f.name == name)
    return msgspec.defstruct(f"{schema.__name__}_{name}", [(name, f.type)])


_INDEX = re.compile(r"\[(\d+)\]")


def _check_type(
    f: msgspec.structs.FieldInfo, rules: Rules, given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]
) -> None:
    if f.name not in given:
        if f.required:
            raise rules.missing[f.name](Failure(f.name, None, (), given, limits, context))
        return
    try:
        msgspec.convert(given[f.name], f.type)
    except msgspec.ValidationError as exc:  # "Expected `int`, got `str` - at `$[2]`"
        at = str(exc).rpartition(" - at `")[2] if " - at `" in str(exc) else ""
        path = tuple(int(i) for i in _INDEX.findall(at))
        raise rules.refuse[f.name](Failure(f.name, given[f.name], path, given, limits, context)) from None


# ============================================================================================ wording


def must(requirement: str, code: str = BAD_FIELD) -> Refusal:
    """A refusal "'<field>' must be <requirement>, got <the value>"; ``requirement`` may name ``{limits.*}``."""
    return lambda f: ProtocolError(
        code, f"'{f.name}' must be {requirement.format(limits=f.limits)}, got {describe(f.value)}"
    )


def says(code: str, message: str) -> Refusal:
    """A refusal with a fixed message."""
    return lambda f: ProtocolError(code, message)


def number_error(value: Any, what: str) -> ProtocolError | None:
    """The ``bad_field`` error of a value that is not a finite JSON number, else None."""
    if not isinstance(value, int | float) or isinstance(value, bool):
        return ProtocolError(BAD_FIELD, f"{what} must be a number, got {describe(value)}")
    try:
        finite = abs(float(value)) <= DOUBLE_MAX
    except OverflowError:
        finite = False
    return None if finite else ProtocolError(BAD_FIELD, f"{what} must be a finite number, got {short(value)}")


def string_length(name: str, limit: Callable[[Limits], int]) -> Check:
    """``too_large`` for a string field ``name`` longer than ``limit(limits)`` characters."""

    def check(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
        value = given.get(name)
        if isinstance(value, str) and len(value) > limit(limits):
            raise ProtocolError(
                TOO_LARGE, f"'{name}' is a string of {len(value)} characters, the limit is {limit(limits)}"
            )

    return check
