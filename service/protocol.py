"""The wire protocol of ``vpr-serve`` (version 1): encoding, decoding and validation of messages.

Pure functions, no sockets. The full specification, written for client authors in any language, is
``docs/protocol.md``; this module is its reference implementation. In short:

- A request is a multipart message: frame 0 is a UTF-8 JSON object (the *header*: ``v``, ``op``, ``id``,
  the op's fields and, for ``query``/``enroll``, ``intrinsics`` and ``arrays``), then one binary frame per
  entry of ``arrays`` (``rgb``, ``depth``, ``labels``; ``raw``, ``png`` or ``jpeg``).
- A reply is one JSON frame: ``{"v": 1, "ok": true, "id": ..., ...}`` or
  ``{"v": 1, "ok": false, "id": ..., "error": {"code": ..., "message": ...}}``.

Server side: ``decode_request`` turns the frames of a request into a ``Request`` (with a ``Frame`` for
``query``/``enroll``) or raises ``ProtocolError`` -- nothing else, whatever the bytes -- whose ``code``,
``message`` and ``request_id`` go straight into ``encode_error``. Every size is checked against ``Limits``
before anything is allocated or decoded: a raw array's claimed shape from its descriptor, a PNG's from
its IHDR chunk, a JPEG's from its SOF segment.

Client side: ``encode_request`` builds the frames of a request (validating its inputs with ``ValueError``)
and ``decode_reply`` parses a reply.

The parts, each in a module of its own: the error codes (``vpr.service.errors``), strict JSON
(``vpr.service.strict_json``), the header declared as ``msgspec`` Structs (``vpr.service.header``, decoded
by ``vpr.service.schema``), the binary frames (``vpr.service.arrays``) and their PNG/JPEG headers
(``vpr.service.images``); this module puts them together and re-exports their public names.

Imports numpy, OpenCV, msgspec and ``vpr.runtime`` only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from msgspec import Struct

from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.service.arrays import DEPTH_MM, ENCODINGS, check_frame_arrays, decode_arrays, encode_arrays
from vpr.service.errors import (
    BAD_ARRAY,
    BAD_FIELD,
    BAD_FRAMES,
    BAD_HEADER,
    BAD_IMAGE,
    BAD_JSON,
    BAD_VERSION,
    BUSY,
    ERROR_CODES,
    INTERNAL,
    NO_LABELS,
    NOT_FOUND,
    TOO_LARGE,
    UNKNOWN_OP,
    ProtocolError,
)
from vpr.service.header import (
    CLIENT_OPS,
    COMMON_FIELDS,
    DEFAULT_K,
    FRAME_OPS,
    MAX_DEADLINE_MS,
    MAX_STREAM_LENGTH,
    OP_FIELDS,
    OPS,
    PROTOCOL_VERSION,
    Common,
    Envelope,
    FrameFields,
    op_fields,
)
from vpr.service.schema import (
    ARRAY_NAMES,
    DEFAULT_LIMITS,
    INT64_MAX,
    INT64_MIN,
    Failure,
    Limits,
    Refusal,
    Rules,
    convert,
    convert_field,
)
from vpr.service.strict_json import describe, dumps, is_int, jsonable, parse_json

__all__ = [
    "ARRAY_NAMES",
    "BAD_ARRAY",
    "BAD_FIELD",
    "BAD_FRAMES",
    "BAD_HEADER",
    "BAD_IMAGE",
    "BAD_JSON",
    "BAD_VERSION",
    "BUSY",
    "CLIENT_OPS",
    "COMMON_FIELDS",
    "DEFAULT_BIND",
    "DEFAULT_K",
    "DEFAULT_LIMITS",
    "DEPTH_MM",
    "ENCODINGS",
    "ERROR_CODES",
    "FRAME_OPS",
    "INT64_MAX",
    "INT64_MIN",
    "INTERNAL",
    "MAX_DEADLINE_MS",
    "MAX_STREAM_LENGTH",
    "NOT_FOUND",
    "NO_LABELS",
    "OPS",
    "OP_FIELDS",
    "PROTOCOL_VERSION",
    "REPLY_KEYS",
    "TOO_LARGE",
    "UNKNOWN_OP",
    "Limits",
    "ProtocolError",
    "Request",
    "check_message_size",
    "decode_reply",
    "decode_request",
    "encode_error",
    "encode_reply",
    "encode_request",
    "peek_header",
]

#: Where ``vpr-serve`` binds and ``vpr-query`` connects unless told otherwise.
DEFAULT_BIND = "tcp://127.0.0.1:5555"
#: Keys of a reply envelope; a result dict may not use them.
REPLY_KEYS = ("v", "ok", "id", "error")


@dataclass(frozen=True)
class Request:
    """A decoded, validated request.

    Attributes:
        op: one of ``OPS``.
        id: the client's request id (echo it in the reply).
        header: the parsed JSON header, as sent (unknown fields included).
        frame: the frame of a ``query``/``enroll`` (``meta.source == "zmq"``; an enroll's pose is set on it),
            else ``None``.
        k: matches wanted (``query``; ``DEFAULT_K`` when not given and for other ops).
        stream: the stream name of a ``query`` (consecutive frames of one robot), else ``None``.
        details: whether a ``query`` asks for the verification details (``False`` when not given).
        place: the place id of an ``enroll``, else ``None``.
        pose: the (4, 4) float64 camera-to-world pose of an ``enroll`` if given, else ``None``.
        metadata: the metadata dict of an ``enroll`` (``{}`` when not given and for other ops).
        entry_ids: the entry ids of a ``remove`` by entry id, else ``None``.
        places: the place ids of a ``remove`` by place, else ``None``.
        client: the ``client`` name of the header (required by ``CLIENT_OPS``), else ``None``.
        deadline_ms: the optional ``deadline_ms`` of the header (any op), else ``None``.
    """

    op: str
    id: str | int
    header: dict
    frame: Frame | None = None
    k: int = DEFAULT_K
    stream: str | None = None
    details: bool = False
    place: int | None = None
    pose: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    entry_ids: tuple[int, ...] | None = None
    places: tuple[int, ...] | None = None
    client: str | None = None
    deadline_ms: int | None = None


# ============================================================================================ decoding


class _Seen:
    """What decoding has learnt so far that an error reply (and its log line) needs: the header (for its
    id, read only if there is an error to send it with), the op."""

    header: dict | None = None
    op: str | None = None


def decode_request(frames: Sequence[bytes], limits: Limits = DEFAULT_LIMITS) -> Request:
    """Decode and validate the frames of one request (the ZMQ envelope already removed).

    ``frames`` are bytes-like (``bytes``, ``bytearray``, ``memoryview``, ``zmq.Frame``). Raises
    ``ProtocolError`` for any content, and only that; a ``TypeError`` means the caller passed something
    that is not a sequence of buffers (a programming error, not a bad message).
    """
    bufs = _as_buffers(frames)
    seen = _Seen()
    try:
        return _decode(bufs, limits, seen)
    except ProtocolError as exc:
        if exc.request_id is None and seen.header is not None:
            exc.request_id = _peek(Envelope, "id", seen.header, limits)
        exc.op = exc.op or seen.op
        raise


def check_message_size(frames: Sequence[Any], limits: Limits = DEFAULT_LIMITS) -> None:
    """``too_large`` if a message (the ZMQ envelope removed) has more than ``max_frames`` frames or more
    than ``max_message_bytes`` bytes in all; the server checks this as it receives a message, before
    queueing it, and ``decode_request`` checks it again."""
    if len(frames) > limits.max_frames:
        raise ProtocolError(
            TOO_LARGE,
            f"the message has {len(frames)} frames, the limit is {limits.max_frames} (the header and one per array)",
        )
    total = sum(len(memoryview(f)) if not isinstance(f, bytes) else len(f) for f in frames)
    if total > limits.max_message_bytes:
        raise ProtocolError(TOO_LARGE, f"the message is {total} bytes, the limit is {limits.max_message_bytes}")


def peek_header(
    frames: Sequence[Any], limits: Limits = DEFAULT_LIMITS
) -> tuple[str | int | None, str | None, int | None]:
    """What the server needs before it decodes a request: its ``id``, ``op`` and ``deadline_ms``, each
    ``None`` where the header does not give a valid one. Never raises (the decoding reports what is wrong)."""
    if not frames or len(frames[0]) > limits.max_header_bytes:
        return None, None, None
    try:
        header = parse_json(_as_buffers(frames[:1])[0], "frame 0 (the header)")
    except (ProtocolError, TypeError):
        return None, None, None
    if not isinstance(header, dict):
        return None, None, None
    op = header.get("op")
    return (
        _peek(Envelope, "id", header, limits),
        op if op in OPS else None,
        _peek(Common, "deadline_ms", header, limits),
    )


def _peek(schema: type[Struct], name: str, header: Mapping[str, Any], limits: Limits) -> Any:
    """The header's field ``name`` if it is a valid one, else None."""
    if header.get(name) is None:
        return None
    try:
        return convert_field(schema, name, header[name], limits)
    except ProtocolError:
        return None


def _as_buffers(frames: Sequence[Any]) -> list[bytes | memoryview]:
    if isinstance(frames, bytes | bytearray | memoryview | str) or not isinstance(frames, Sequence):
        raise TypeError(f"decode_request takes the list of a message's frames, got {type(frames).__name__}")
    out: list[bytes | memoryview] = []
    for i, f in enumerate(frames):
        if isinstance(f, bytes):
            out.append(f)
            continue
        try:
            view = memoryview(f)
            if view.format != "B" or view.ndim != 1:
                view = view.cast("B")
        except TypeError:
            raise TypeError(f"frame {i} is a {type(f).__name__}, not a bytes-like object") from None
        out.append(view)
    return out


def _decode(bufs: list[bytes | memoryview], limits: Limits, seen: _Seen) -> Request:
    if not bufs:
        raise ProtocolError(BAD_JSON, "empty message: frame 0 must be the JSON header")
    if len(bufs[0]) > limits.max_header_bytes:
        raise ProtocolError(
            TOO_LARGE, f"the header (frame 0) is {len(bufs[0])} bytes, the limit is {limits.max_header_bytes}"
        )
    header = parse_json(bufs[0], "frame 0 (the header)")
    if not isinstance(header, dict):
        raise ProtocolError(BAD_JSON, f"frame 0 (the header) must be a JSON object, got {describe(header)}")
    seen.header = header
    seen.op = header.get("op") if header.get("op") in OPS else None
    check_message_size(bufs, limits)

    envelope = convert(Envelope, header, limits)
    _check_frame_count(envelope, len(bufs) - 1)
    fields = op_fields(envelope.op, header, limits)
    frame = None
    if envelope.op in FRAME_OPS:
        intrinsics = Intrinsics(*convert(FrameFields, header, limits).intrinsics)
        rgb, depth, labels = decode_arrays(envelope.op, envelope.arrays, bufs[1:], limits)
        try:
            frame = Frame(rgb, depth, labels, intrinsics, pose=fields.get("pose"), meta=FrameMeta(source="zmq"))
        except ValueError as exc:  # validated above; kept so nothing but ProtocolError escapes
            raise ProtocolError(BAD_ARRAY, str(exc)) from None
    return Request(op=envelope.op, id=envelope.id, header=header, frame=frame, **fields)


def _check_frame_count(envelope: Envelope, n_bin: int) -> None:
    """One binary frame per descriptor of ``arrays``; none for an op that takes no frame."""
    op, arrays = envelope.op, envelope.arrays
    if op not in FRAME_OPS:
        if n_bin or arrays:
            raise ProtocolError(
                BAD_FRAMES,
                f"op {op!r} takes no binary frames, got {n_bin} binary frame(s) and {len(arrays)} array descriptor(s)",
            )
    elif len(arrays) != n_bin:
        raise ProtocolError(
            BAD_FRAMES,
            f"'arrays' has {len(arrays)} descriptor(s) but the message has {n_bin} binary frame(s) after the "
            "header; send exactly one binary frame per descriptor, in order",
        )


# ============================================================================================ encoding


def encode_request(
    op: str,
    id: str | int,
    *,
    rgb: np.ndarray | None = None,
    depth: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    intrinsics: Intrinsics | Sequence[float] | None = None,
    encoding: str = "raw",
    **fields: Any,
) -> list[bytes]:
    """The frames of a request (client side): ``[header JSON, binary frames...]``.

    Args:
        op: one of ``OPS``.
        id: the request id, a string or an integer, echoed in the reply.
        rgb, depth, labels, intrinsics: the frame of a ``query``/``enroll`` (rgb, depth and intrinsics
            required, labels optional): rgb ``(H, W, 3)`` uint8 RGB; depth ``(H, W)`` uint16 millimetres
            (0 = no reading) or float32 metres (NaN, inf, 0 or negative = no reading); labels ``(H, W)``
            uint8 class ids; intrinsics an ``Intrinsics`` or ``[fx, fy, cx, cy]``.
        encoding: ``"raw"`` (every array as its bytes), ``"png"`` (rgb, uint16 depth and labels as
            lossless PNG; float32 depth raw) or ``"jpeg"`` (rgb as JPEG quality 95, lossy; depth and labels
            as with ``"png"``).
        fields: the op's fields (``OP_FIELDS``): ``k``, ``stream``, ``details``; ``place``, ``pose``,
            ``metadata``; ``entry_ids`` or ``places``; and, for any op, ``client`` (required by ``enroll``
            and ``remove``) and ``deadline_ms`` (``COMMON_FIELDS``). numpy
            values are accepted; a field given as ``None`` is left out.

    Raises:
        ValueError: naming the bad input (an unknown op or field, a bad value, a malformed array).
    """
    frame = {"rgb": rgb, "depth": depth, "labels": labels, "intrinsics": intrinsics}
    try:
        return _encode_request(op, id, frame, encoding, fields)
    except ProtocolError as exc:
        raise ValueError(exc.message) from None


def _encode_request(
    op: str, request_id: Any, frame: dict[str, Any], encoding: str, fields: dict[str, Any]
) -> list[bytes]:
    if op not in OPS:
        raise ValueError(f"unknown op {op!r}; the ops are {', '.join(OPS)}")
    header = _encode_header(op, request_id, fields)
    if op not in FRAME_OPS:
        given = [name for name, value in frame.items() if value is not None]
        if given:
            raise ValueError(f"op {op!r} takes no frame; got {', '.join(given)}")
        return [dumps(header).encode("utf-8")]

    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    missing = [name for name in ("rgb", "depth", "intrinsics") if frame[name] is None]
    if missing:
        raise ValueError(f"op {op!r} needs a frame: rgb, depth and intrinsics; missing {', '.join(missing)}")
    header["intrinsics"] = _encode_intrinsics(frame["intrinsics"])
    check_frame_arrays(frame["rgb"], frame["depth"], frame["labels"])
    header["arrays"], blobs = encode_arrays({name: frame[name] for name in ARRAY_NAMES}, encoding)
    return [dumps(header).encode("utf-8"), *blobs]


def _encode_header(op: str, request_id: Any, fields: dict[str, Any]) -> dict[str, Any]:
    """The header of a request without its frame, checked as the decoder checks it."""
    request_id = convert_field(Envelope, "id", jsonable(request_id, "id"), DEFAULT_LIMITS)
    unknown = sorted(set(fields) - set(OP_FIELDS[op]) - set(COMMON_FIELDS))
    if unknown:
        takes = ", ".join(OP_FIELDS[op]) or "no fields"
        raise ValueError(
            f"op {op!r} takes {takes} (and, like every op, {', '.join(COMMON_FIELDS)}); "
            f"got {', '.join(map(repr, unknown))}"
        )
    header: dict[str, Any] = {"v": PROTOCOL_VERSION, "op": op, "id": request_id}
    header.update({k: jsonable(v, k) for k, v in fields.items() if v is not None})
    op_fields(op, header, DEFAULT_LIMITS)  # the decoder's own checks
    return header


def _encode_intrinsics(intrinsics: Any) -> list[float]:
    if isinstance(intrinsics, Intrinsics):
        intrinsics = intrinsics.as_tuple()
    if isinstance(intrinsics, Sequence | np.ndarray) and not isinstance(intrinsics, str):
        intrinsics = [v.item() if isinstance(v, np.generic) else v for v in intrinsics]
    return list(convert(FrameFields, {"intrinsics": intrinsics}, DEFAULT_LIMITS).intrinsics)  # checked, as floats


def encode_reply(request_id: str | int | None, result: Mapping[str, Any]) -> bytes:
    """An ``ok`` reply: ``{"v": 1, "ok": true, "id": request_id, **result}`` as strict UTF-8 JSON.

    numpy scalars and arrays in ``result`` become JSON numbers and lists. Raises ``ValueError`` for a
    result that is not strict JSON (NaN, inf, a non-JSON type) or uses a reserved key (``REPLY_KEYS``).
    """
    if not isinstance(result, Mapping):
        raise ValueError(f"result must be a dict, got {type(result).__name__}")
    reserved = [k for k in result if k in REPLY_KEYS]
    if reserved:
        raise ValueError(f"result may not use the reply keys {', '.join(map(repr, reserved))}")
    body = {"v": PROTOCOL_VERSION, "ok": True, "id": _reply_id(request_id)}
    body.update(jsonable(dict(result), "result"))
    return dumps(body).encode("utf-8")


def encode_error(request_id: str | int | None, code: str, message: str) -> bytes:
    """An error reply: ``{"v": 1, "ok": false, "id": request_id, "error": {"code": code, "message": message}}``.

    ``code`` must be one of ``ERROR_CODES``; ``request_id`` ``None`` (sent as ``null``) when the request's id
    could not be read.
    """
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}; the codes are {', '.join(ERROR_CODES)}")
    if not isinstance(message, str):
        raise ValueError(f"message must be a string, got {type(message).__name__}")
    body = {
        "v": PROTOCOL_VERSION,
        "ok": False,
        "id": _reply_id(request_id),
        "error": {"code": code, "message": jsonable(message, "message")},
    }
    return dumps(body).encode("utf-8")


def _reply_id(request_id: Any) -> str | int | None:
    if request_id is None or isinstance(request_id, str) or is_int(request_id):
        if isinstance(request_id, str):
            jsonable(request_id, "id")
        return request_id
    if isinstance(request_id, np.integer):
        return int(request_id)
    raise ValueError(f"a request id is a string, an integer or None, got {type(request_id).__name__}")


# ============================================================================================ replies


def _reply_must(requirement: str) -> Refusal:
    """A refused reply field; past ``id`` (``ok``), the error carries the reply's id."""
    return lambda f: ProtocolError(
        BAD_HEADER,
        f"the reply's '{f.name}' must be {requirement}, got {describe(f.value)}",
        f.given["id"] if f.name == "ok" else None,
    )


def _check_reply_version(given: Mapping[str, Any], limits: Limits, context: Mapping[str, Any]) -> None:
    if given["v"] != PROTOCOL_VERSION:
        raise ProtocolError(
            BAD_VERSION, f"the reply is protocol version {given['v']}, this client speaks {PROTOCOL_VERSION}"
        )


_REPLY_FIELDS = {
    "v": _reply_must("an integer"),
    "id": _reply_must("a string, an integer or null"),
    "ok": _reply_must("true or false"),
}


class Reply(Struct):
    """The envelope of a reply (``null`` is an ``id``); the result fields of an ``ok`` one are the op's."""

    rules: ClassVar[Rules] = Rules(
        refuse=_REPLY_FIELDS, missing=_REPLY_FIELDS, after={"v": _check_reply_version}, keep_null=frozenset({"id"})
    )
    v: int
    id: str | int | None
    ok: bool


def _refuse_reply_error(f: Failure) -> ProtocolError:
    return ProtocolError(
        BAD_HEADER, 'an error reply needs \'error\': {"code": string, "message": string}', f.context["id"]
    )


class ReplyError(Struct):
    """The ``error`` of a reply that is not ``ok``."""

    rules: ClassVar[Rules] = Rules(
        refuse={"code": _refuse_reply_error, "message": _refuse_reply_error},
        missing={"code": _refuse_reply_error, "message": _refuse_reply_error},
    )
    code: str
    message: str


def decode_reply(data: bytes) -> dict:
    """Parse a reply (client side) and check its envelope; returns the reply dict.

    Raises ``ProtocolError``: ``bad_json`` when ``data`` is not a UTF-8 JSON object, ``bad_version`` for
    another protocol version, ``bad_header`` for a missing or wrong-typed ``v``, ``ok``, ``id`` or ``error``.
    Error codes the client does not know are returned as they are (a newer server may add codes).
    """
    try:
        buf = data if isinstance(data, bytes) else memoryview(data).cast("B")
    except TypeError:
        raise ProtocolError(BAD_JSON, f"a reply is bytes, got {type(data).__name__}") from None
    reply = parse_json(buf, "the reply")
    if not isinstance(reply, dict):
        raise ProtocolError(BAD_JSON, f"the reply must be a JSON object, got {describe(reply)}")
    envelope = convert(Reply, reply, DEFAULT_LIMITS)
    if not envelope.ok:
        error = reply.get("error")
        convert(ReplyError, error if isinstance(error, dict) else {}, DEFAULT_LIMITS, {"id": envelope.id})
    return reply
