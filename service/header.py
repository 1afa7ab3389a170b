"""The JSON header of a ``vpr-serve`` request, declared as ``msgspec`` Structs: the envelope every request
has (``Envelope``: ``v``, ``id``, ``op``, ``arrays``), the fields any op may have (``Common``), each op's
own (``OP_SCHEMAS``) and a frame's ``intrinsics`` (``FrameFields``), each with the ``Rules`` that word
what it refuses (``vpr.service.schema``). ``op_fields`` decodes a header's op fields into ``Request``
fields.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, ClassVar, Literal

import msgspec
import numpy as np
from msgspec import Meta, Struct

from vpr.runtime.confidence import StreamConfig
from vpr.service.errors import BAD_FIELD, BAD_HEADER, BAD_VERSION, TOO_LARGE, UNKNOWN_OP, ProtocolError
from vpr.service.schema import (
    INT64_MAX,
    INT64_MIN,
    Check,
    Failure,
    Finite,
    Limits,
    Rules,
    convert,
    must,
    number_error,
    says,
    string_length,
)
from vpr.service.strict_json import clip, describe, dumps, is_int, shape_of, short, short_str

PROTOCOL_VERSION = 1
OPS = ("ping", "info", "query", "enroll", "remove", "save", "stats")
#: The ops that carry a frame (binary frames, ``intrinsics`` and ``arrays``); every other op takes none.
FRAME_OPS = ("query", "enroll")
#: Header fields every op accepts. ``client`` names the client (a non-empty string of at most
#: ``Limits.max_id_length`` characters); the server keys retried ``enroll``/``remove`` requests on
#: ``(client, id)`` so a retry is applied once, so those two ops require it (``CLIENT_OPS``).
#: ``deadline_ms`` (optional, a positive integer of at most ``MAX_DEADLINE_MS``): if no worker has started
#: the request that many milliseconds after the server received it, the server answers ``busy`` without
#: doing it.
COMMON_FIELDS = ("client", "deadline_ms")
#: The ops that change the database: a retry must be recognised, so they require ``client``.
CLIENT_OPS = ("enroll", "remove")
MAX_DEADLINE_MS = 24 * 3600 * 1000
DEFAULT_K = 5
#: Characters of a query's ``stream`` name at most (the recogniser's limit, ``vpr.runtime.confidence``).
MAX_STREAM_LENGTH = StreamConfig.max_name_length

Id = Annotated[int, Meta(ge=0, le=INT64_MAX)]  # a place id or an entry id
Ids = Annotated[tuple[Id, ...], Meta(min_length=1)]
Row = tuple[Finite, Finite, Finite, Finite]

# ---------------------------------------------------------------------------------------------- envelope


def _refuse_version(f: Failure) -> ProtocolError:
    if is_int(f.value):
        return ProtocolError(
            BAD_VERSION,
            f"protocol version {short(f.value)} is not supported; this server speaks version {PROTOCOL_VERSION}",
        )
    return ProtocolError(BAD_HEADER, f"'v' must be the integer {PROTOCOL_VERSION}, got {describe(f.value)}")


def _refuse_id(f: Failure) -> ProtocolError:
    if is_int(f.value):
        return ProtocolError(BAD_HEADER, "'id' must fit a signed 64-bit integer")
    return ProtocolError(BAD_HEADER, f"'id' must be a string or an integer, got {describe(f.value)}")


def _refuse_op(f: Failure) -> ProtocolError:
    if isinstance(f.value, str):
        return ProtocolError(UNKNOWN_OP, f"unknown op {short_str(f.value)}; the ops are {', '.join(OPS)}")
    return ProtocolError(BAD_HEADER, f"'op' must be a string, got {describe(f.value)}")


def _refuse_arrays(f: Failure) -> ProtocolError:
    if not f.path:
        return ProtocolError(BAD_HEADER, f"'arrays' must be a list of array descriptors, got {describe(f.value)}")
    i = f.path[0]
    return ProtocolError(BAD_HEADER, f"arrays[{i}] must be an object (an array descriptor), got {describe(f.value[i])}")


class Envelope(Struct):
    """The fields every request has, checked first and in this order (``null`` is a bad ``v``, ``id`` or
    ``op``, not an absent one)."""

    rules: ClassVar[Rules] = Rules(
        refuse={"v": _refuse_version, "id": _refuse_id, "op": _refuse_op, "arrays": _refuse_arrays},
        missing={
            "v": says(BAD_HEADER, f"the header has no 'v' (the protocol version, {PROTOCOL_VERSION})"),
            "id": says(BAD_HEADER, "the header has no 'id' (the client's request id, a string or an integer)"),
            "op": says(BAD_HEADER, f"the header has no 'op' (one of {', '.join(OPS)})"),
        },
        after={"id": string_length("id", lambda limits: limits.max_id_length)},
        keep_null=frozenset({"v", "id", "op"}),
    )
    v: Literal[PROTOCOL_VERSION]
    id: str | Annotated[int, Meta(ge=INT64_MIN, le=INT64_MAX)]
    op: Literal[OPS]
    arrays: list[dict[str, Any]] = []


# ---------------------------------------------------------------------------------------------- op fields


class Common(Struct):
    """The fields any op may have (``COMMON_FIELDS``)."""

    rules: ClassVar[Rules] = Rules(
        refuse={"client": must("a non-empty string"), "deadline_ms": must(f"an integer from 1 to {MAX_DEADLINE_MS}")},
        after={"client": string_length("client", lambda limits: limits.max_id_length)},
    )
    client: Annotated[str, Meta(min_length=1)] | None = None
    deadline_ms: Annotated[int, Meta(ge=1, le=MAX_DEADLINE_MS)] | None = None


class NoFields(Struct):
    """The fields of ``ping``, ``info``, ``save`` and ``stats``: none."""

    rules: ClassVar[Rules] = Rules()


def _refuse_stream(f: Failure) -> ProtocolError:
    if isinstance(f.value, str) and len(f.value) > MAX_STREAM_LENGTH:
        return ProtocolError(
            BAD_FIELD,
            f"'stream' is a string of {len(f.value)} characters; a stream name has at most {MAX_STREAM_LENGTH}",
        )
    return ProtocolError(BAD_FIELD, f"'stream' must be a non-empty string (a stream name), got {describe(f.value)}")


def _check_k(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    k = given.get("k")
    if k is not None and k > limits.max_k:
        raise ProtocolError(TOO_LARGE, f"'k' is {short(k)}, the limit is {limits.max_k}")


class QueryFields(Struct):
    rules: ClassVar[Rules] = Rules(
        refuse={
            "k": must("an integer from 1 to {limits.max_k}"),
            "stream": _refuse_stream,
            "details": must("true or false"),
        },
        after={"k": _check_k},
    )
    k: Annotated[int, Meta(ge=1)] | None = None  # DEFAULT_K (at most Limits.max_k) when not given
    stream: Annotated[str, Meta(min_length=1, max_length=MAX_STREAM_LENGTH)] | None = None
    details: bool = False


def _check_metadata(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    if "metadata" not in given:
        return
    try:
        size = len(dumps(given["metadata"]).encode("utf-8"))
    except RecursionError:
        raise ProtocolError(BAD_FIELD, "'metadata' is nested too deeply") from None
    except (ValueError, TypeError, UnicodeEncodeError) as exc:
        raise ProtocolError(BAD_FIELD, f"'metadata' is not strict JSON: {clip(str(exc))}") from None
    if size > limits.max_metadata_bytes:
        raise ProtocolError(
            TOO_LARGE, f"'metadata' is {size} bytes as compact JSON, the limit is {limits.max_metadata_bytes}"
        )


def _refuse_pose(f: Failure) -> ProtocolError:
    pose = f.value
    if not (isinstance(pose, list) and len(pose) == 4 and all(isinstance(r, list) and len(r) == 4 for r in pose)):
        return ProtocolError(
            BAD_FIELD,
            f"'pose' must be a 4x4 camera-to-world matrix as a list of 4 rows of 4 numbers, got {shape_of(pose)}",
        )
    r, c = f.path[:2]
    error = number_error(pose[r][c], f"'pose' element [{r}][{c}]")
    assert error is not None, f"msgspec refused the number {pose[r][c]!r}"
    return error


class EnrollFields(Struct, kw_only=True):
    rules: ClassVar[Rules] = Rules(
        refuse={"place": must("an integer from 0 to 2**63-1"), "metadata": must("a JSON object"), "pose": _refuse_pose},
        missing={"place": says(BAD_FIELD, "enroll needs 'place', the place id (an integer >= 0)")},
        after={"metadata": _check_metadata},
    )
    place: Id
    metadata: dict[str, Any] = {}
    pose: tuple[Row, Row, Row, Row] | None = None  # camera to world, row-major


def _too_many(name: str, values: Any, limits: Limits) -> ProtocolError | None:
    if values is None or len(values) <= limits.max_remove:
        return None
    return ProtocolError(TOO_LARGE, f"'{name}' has {len(values)} values, the limit is {limits.max_remove}")


def _refuse_ids(f: Failure) -> ProtocolError:
    """A refused ``entry_ids`` / ``places``: not a list, empty, too long, or a value that is not an id."""
    values = f.value
    if not isinstance(values, list):
        return ProtocolError(BAD_FIELD, f"'{f.name}' must be a list of integers >= 0, got {describe(values)}")
    if not values:
        return ProtocolError(BAD_FIELD, f"'{f.name}' must not be empty")
    too_many = _too_many(f.name, values, f.limits)  # the count before the values
    if too_many is not None:
        return too_many
    i = f.path[0]
    return ProtocolError(BAD_FIELD, f"'{f.name}'[{i}] must be an integer from 0 to 2**63-1, got {describe(values[i])}")


def _count(name: str) -> Check:
    def check(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
        too_many = _too_many(name, given.get(name), limits)
        if too_many is not None:
            raise too_many

    return check


class RemoveFields(Struct):
    """Exactly one of the two is given (``check_one_of_lists``, before these)."""

    rules: ClassVar[Rules] = Rules(
        refuse={"entry_ids": _refuse_ids, "places": _refuse_ids},
        after={"entry_ids": _count("entry_ids"), "places": _count("places")},
    )
    entry_ids: Ids | None = None
    places: Ids | None = None


def check_one_of_lists(header: Mapping[str, Any]) -> None:
    """A remove names exactly one of ``entry_ids`` or ``places``."""
    given = [name for name in RemoveFields.__struct_fields__ if header.get(name) is not None]
    if len(given) != 1:
        found = "both" if given else "neither"
        raise ProtocolError(BAD_FIELD, f"remove takes exactly one of 'entry_ids' or 'places', got {found}")


OP_SCHEMAS: dict[str, type[Struct]] = {
    "ping": NoFields,
    "info": NoFields,
    "query": QueryFields,
    "enroll": EnrollFields,
    "remove": RemoveFields,
    "save": NoFields,
    "stats": NoFields,
}
#: The header fields of each op besides ``v``, ``op`` and ``id`` (and, for ``FRAME_OPS``, ``intrinsics``
#: and ``arrays``), in the order they are checked.
OP_FIELDS: dict[str, tuple[str, ...]] = {op: schema.__struct_fields__ for op, schema in OP_SCHEMAS.items()}


def op_fields(op: str, header: Mapping[str, Any], limits: Limits) -> dict[str, Any]:
    """The ``Request`` fields of an op's header fields (``bad_field`` / ``too_large`` on a bad value): the
    fields of every op, then the op's own, then, for ``CLIENT_OPS``, whether the client is named."""
    common = convert(Common, header, limits)
    if op == "remove":
        check_one_of_lists(header)
    fields = msgspec.structs.asdict(convert(OP_SCHEMAS[op], header, limits))
    if op in CLIENT_OPS and common.client is None:  # last, so that an op's own bad field is named first
        raise ProtocolError(
            BAD_FIELD,
            f"{op} needs 'client', a name of this client that stays the same across retries (for example "
            f"'robot1-<uuid>'): the server applies a retried {op} once by its (client, id)",
        )
    if op == "query" and fields["k"] is None:
        fields["k"] = min(DEFAULT_K, limits.max_k)
    if fields.get("pose") is not None:
        fields["pose"] = np.array(fields["pose"], np.float64)
    return {"client": common.client, "deadline_ms": common.deadline_ms, **fields}


# ---------------------------------------------------------------------------------------------- frame

_INTRINSICS = ("fx", "fy", "cx", "cy")


def _refuse_intrinsics(f: Failure) -> ProtocolError:
    value = f.value
    if not isinstance(value, list) or len(value) != 4:
        return ProtocolError(
            BAD_FIELD, f"'intrinsics' must be a list of 4 numbers [fx, fy, cx, cy], got {describe(value)}"
        )
    for name, v in zip(_INTRINSICS, value, strict=True):  # every value a number first, then fx, fy > 0
        error = number_error(v, f"'intrinsics' {name}")
        if error is not None:
            return error
    return ProtocolError(BAD_FIELD, f"'intrinsics' must be 4 finite numbers, got {describe(value)}")


def _focal_lengths_positive(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    """fx, fy > 0, checked in Python rather than by ``Meta(gt=0)``: msgspec tests ``gt=0`` on floats as
    ``>=`` the smallest denormal, which a thread with denormals-are-zero (the one that created the first
    onnxruntime session, ``vpr.runtime.onnx_model``) reads as ``>= 0``, and would let 0 through."""
    value = given.get("intrinsics")
    if value is None:
        return
    for name, v in zip(_INTRINSICS[:2], value[:2], strict=True):
        if not float(v) > 0:
            raise ProtocolError(BAD_FIELD, f"'intrinsics' {name} must be > 0, got {float(v)!r}")


class FrameFields(Struct):
    """The header fields of a frame besides ``arrays``."""

    rules: ClassVar[Rules] = Rules(
        refuse={"intrinsics": _refuse_intrinsics},
        missing={"intrinsics": says(BAD_FIELD, "a frame needs 'intrinsics': [fx, fy, cx, cy] in pixels")},
        after={"intrinsics": _focal_lengths_positive},
    )
    intrinsics: tuple[Finite, Finite, Finite, Finite]  # fx, fy (> 0: _focal_lengths_positive), cx, cy in pixels
