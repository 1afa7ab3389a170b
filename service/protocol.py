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

Imports numpy, OpenCV and ``vpr.runtime`` only.
"""

from __future__ import annotations

import json
import math
import re
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from vpr.runtime.classes import NUM_CLASSES
from vpr.runtime.confidence import StreamConfig
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.runtime.readers.base import bgr_to_rgb, depth_to_metres

PROTOCOL_VERSION = 1
#: Where ``vpr-serve`` binds and ``vpr-query`` connects unless told otherwise.
DEFAULT_BIND = "tcp://127.0.0.1:5555"

OPS = ("ping", "info", "query", "enroll", "remove", "save", "stats")
#: The ops that carry a frame (binary frames, ``intrinsics`` and ``arrays``); every other op takes none.
FRAME_OPS = ("query", "enroll")
#: The header fields of each op besides ``v``, ``op`` and ``id`` (and, for ``FRAME_OPS``, ``intrinsics``
#: and ``arrays``).
OP_FIELDS: dict[str, tuple[str, ...]] = {
    "ping": (),
    "info": (),
    "query": ("k", "stream", "details"),
    "enroll": ("place", "pose", "metadata"),
    "remove": ("entry_ids", "places"),
    "save": (),
    "stats": (),
}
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
ARRAY_NAMES = ("rgb", "depth", "labels")
ENCODINGS = ("raw", "png", "jpeg")
#: Millimetres per unit of uint16 depth.
DEPTH_MM = 0.001
#: Ids (``id``), place ids and entry ids that are integers must fit a signed 64-bit integer.
INT64_MAX = 2**63 - 1
INT64_MIN = -(2**63)

# ---------------------------------------------------------------------------------------------- error codes
BAD_JSON = "bad_json"  # frame 0 is not a UTF-8 JSON object (or the message is empty)
BAD_VERSION = "bad_version"  # ``v`` is an integer other than 1
BAD_HEADER = "bad_header"  # ``v``, ``op``, ``id`` or ``arrays`` missing or of the wrong type
UNKNOWN_OP = "unknown_op"  # ``op`` is not one of ``OPS``
BAD_FIELD = "bad_field"  # a field of the op is missing or has a bad value
BAD_FRAMES = "bad_frames"  # the number of binary frames does not match ``arrays``, or the op takes none
BAD_ARRAY = "bad_array"  # an array descriptor or raw array is wrong (name, encoding, dtype, shape, size)
BAD_IMAGE = "bad_image"  # a png/jpeg frame does not decode, or decodes to the wrong kind of image
TOO_LARGE = "too_large"  # something exceeds a ``Limits`` value
NO_LABELS = "no_labels"  # server: a frame without labels, and the server has no segmenter
NOT_FOUND = "not_found"  # server: remove of entry ids that do not exist
INTERNAL = "internal"  # server: a bug; the message only says an internal error happened and was logged
BUSY = "busy"  # server: overloaded, shutting down, or the request's deadline_ms passed in the queue (not done)

ERROR_CODES = (
    BAD_JSON,
    BAD_VERSION,
    BAD_HEADER,
    UNKNOWN_OP,
    BAD_FIELD,
    BAD_FRAMES,
    BAD_ARRAY,
    BAD_IMAGE,
    TOO_LARGE,
    NO_LABELS,
    NOT_FOUND,
    INTERNAL,
    BUSY,
)

#: Keys of a reply envelope; a result dict may not use them.
REPLY_KEYS = ("v", "ok", "id", "error")


def _is_int(value: Any) -> bool:
    """An int that is not a bool (JSON true/false parse as bools)."""
    return isinstance(value, int) and not isinstance(value, bool)


class ProtocolError(ValueError):
    """A request (or reply) that breaks the protocol.

    Attributes:
        code: one of ``ERROR_CODES``.
        message: human text naming the problem.
        request_id: the request's ``id`` if it could be read, else ``None`` (send it back in the error reply).
        op: the request's ``op`` if the header named a valid one, else ``None`` (for the server's log).
    """

    def __init__(self, code: str, message: str, request_id: str | int | None = None) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown protocol error code {code!r}; the codes are {', '.join(ERROR_CODES)}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.request_id = request_id
        self.op: str | None = None  # the request's op, where the header named a valid one (for logs)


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
            if not _is_int(value) or value < 1:
                raise ValueError(f"Limits.{name} must be a positive integer, got {value!r}")

    @property
    def max_frame_bytes(self) -> int:
        """The largest single frame a valid request can have: the header, or a raw float32 depth image
        (4 bytes a pixel) at ``max_pixels``; the server sets ``ZMQ_MAXMSGSIZE`` (a limit per frame) to it,
        so ZeroMQ drops a peer that sends a bigger frame before buffering it."""
        return min(self.max_message_bytes, max(self.max_header_bytes, 4 * self.max_pixels))


DEFAULT_LIMITS = Limits()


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
    """What decoding has learnt so far that an error reply (and its log line) needs: the request id, the op."""

    request_id: str | int | None = None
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
        if exc.request_id is None:
            exc.request_id = seen.request_id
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
        header = _parse_json(_as_buffers(frames[:1])[0], "frame 0 (the header)")
    except (ProtocolError, TypeError):
        return None, None, None
    if not isinstance(header, dict):
        return None, None, None
    op = header.get("op")
    try:
        deadline = _field_deadline(header)
    except ProtocolError:
        deadline = None
    return _peek_id(header, limits), op if op in OPS else None, deadline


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
    header = _parse_json(bufs[0], "frame 0 (the header)")
    if not isinstance(header, dict):
        raise ProtocolError(BAD_JSON, f"frame 0 (the header) must be a JSON object, got {_describe(header)}")
    seen.request_id = _peek_id(header, limits)
    seen.op = header.get("op") if header.get("op") in OPS else None
    check_message_size(bufs, limits)

    _check_version(header)
    request_id = _check_id(header, limits)
    op = _check_op(header)
    arrays = _check_arrays_list(header)

    n_bin = len(bufs) - 1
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

    fields = _parse_fields(op, header, limits)
    frame = None
    if op in FRAME_OPS:
        intrinsics = _field_intrinsics(header)
        rgb, depth, labels = _decode_arrays(op, arrays, bufs[1:], limits)
        try:
            frame = Frame(rgb, depth, labels, intrinsics, pose=fields.get("pose"), meta=FrameMeta(source="zmq"))
        except ValueError as exc:  # validated above; kept so nothing but ProtocolError escapes
            raise ProtocolError(BAD_ARRAY, str(exc)) from None
    return Request(op=op, id=request_id, header=header, frame=frame, **fields)


# ---------------------------------------------------------------------------------------------- JSON


class _JsonRefused(ValueError):
    """Raised from the JSON parser's hooks for valid-syntax JSON this protocol refuses."""


def _object_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _JsonRefused(f"duplicate key {_short_str(key)}")
        out[key] = value
    return out


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _JsonRefused(f"the number {_short_str(text)} does not fit a 64-bit float")
    return value


def _no_constant(name: str) -> float:
    raise _JsonRefused(f"{name} is not a JSON number (JSON has no NaN or Infinity)")


_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F]")


def _parse_json(buf: bytes | memoryview, what: str) -> Any:
    """Strict JSON: UTF-8, no NaN/Infinity, numbers that fit a double, no duplicate keys, no lone surrogates."""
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
        raise ProtocolError(BAD_JSON, f"{what} is not usable JSON: {_clip(str(exc))}") from None
    if _SURROGATE_ESCAPE.search(text):
        try:
            json.dumps(value, ensure_ascii=False).encode("utf-8")
        except UnicodeEncodeError:
            raise ProtocolError(BAD_JSON, f"{what} contains a lone UTF-16 surrogate escape (\\ud800-\\udfff)") from None
        except RecursionError:
            raise ProtocolError(BAD_JSON, f"{what} is nested too deeply") from None
    return value


# ---------------------------------------------------------------------------------------------- header


def _peek_id(header: dict, limits: Limits) -> str | int | None:
    """The header's id if it is a valid one (for error replies), else None."""
    value = header.get("id")
    try:
        return _valid_id(value, limits)
    except ProtocolError:
        return None


def _valid_id(value: Any, limits: Limits) -> str | int:
    if isinstance(value, str):
        if len(value) > limits.max_id_length:
            raise ProtocolError(
                TOO_LARGE, f"'id' is a string of {len(value)} characters, the limit is {limits.max_id_length}"
            )
        return value
    if _is_int(value):
        if not INT64_MIN <= value <= INT64_MAX:
            raise ProtocolError(BAD_HEADER, "'id' must fit a signed 64-bit integer")
        return value
    raise ProtocolError(BAD_HEADER, f"'id' must be a string or an integer, got {_describe(value)}")


def _check_version(header: dict) -> None:
    if "v" not in header:
        raise ProtocolError(BAD_HEADER, f"the header has no 'v' (the protocol version, {PROTOCOL_VERSION})")
    v = header["v"]
    if not _is_int(v):
        raise ProtocolError(BAD_HEADER, f"'v' must be the integer {PROTOCOL_VERSION}, got {_describe(v)}")
    if v != PROTOCOL_VERSION:
        raise ProtocolError(
            BAD_VERSION, f"protocol version {_short(v)} is not supported; this server speaks version {PROTOCOL_VERSION}"
        )


def _check_id(header: dict, limits: Limits) -> str | int:
    if "id" not in header:
        raise ProtocolError(BAD_HEADER, "the header has no 'id' (the client's request id, a string or an integer)")
    return _valid_id(header["id"], limits)


def _check_op(header: dict) -> str:
    if "op" not in header:
        raise ProtocolError(BAD_HEADER, f"the header has no 'op' (one of {', '.join(OPS)})")
    op = header["op"]
    if not isinstance(op, str):
        raise ProtocolError(BAD_HEADER, f"'op' must be a string, got {_describe(op)}")
    if op not in OPS:
        raise ProtocolError(UNKNOWN_OP, f"unknown op {_short_str(op)}; the ops are {', '.join(OPS)}")
    return op


def _check_arrays_list(header: dict) -> list[dict]:
    arrays = header.get("arrays")
    if arrays is None:
        return []
    if not isinstance(arrays, list):
        raise ProtocolError(BAD_HEADER, f"'arrays' must be a list of array descriptors, got {_describe(arrays)}")
    for i, d in enumerate(arrays):
        if not isinstance(d, dict):
            raise ProtocolError(BAD_HEADER, f"arrays[{i}] must be an object (an array descriptor), got {_describe(d)}")
    return arrays


# ---------------------------------------------------------------------------------------------- op fields


def _parse_fields(op: str, header: Mapping[str, Any], limits: Limits) -> dict[str, Any]:
    """The Request fields of an op's header fields (``bad_field`` / ``too_large`` on a bad value)."""
    out: dict[str, Any] = {"client": _field_client(header, limits), "deadline_ms": _field_deadline(header)}
    if op == "query":
        out["k"] = _field_k(header, limits)
        out["stream"] = _field_stream(header)
        out["details"] = _field_details(header)
    elif op == "enroll":
        out["place"] = _field_place(header)
        out["metadata"] = _field_metadata(header, limits)
        pose = _field_pose(header)
        if pose is not None:
            out["pose"] = pose
    elif op == "remove":
        out.update(_field_remove(header, limits))
    if op in CLIENT_OPS and out["client"] is None:  # last, so that an op's own bad field is named first
        raise ProtocolError(
            BAD_FIELD,
            f"{op} needs 'client', a name of this client that stays the same across retries (for example "
            f"'robot1-<uuid>'): the server applies a retried {op} once by its (client, id)",
        )
    return out


def _field_client(header: Mapping[str, Any], limits: Limits) -> str | None:
    client = header.get("client")
    if client is None:
        return None
    if not isinstance(client, str) or not client:
        raise ProtocolError(BAD_FIELD, f"'client' must be a non-empty string, got {_describe(client)}")
    if len(client) > limits.max_id_length:
        raise ProtocolError(
            TOO_LARGE, f"'client' is a string of {len(client)} characters, the limit is {limits.max_id_length}"
        )
    return client


def _field_deadline(header: Mapping[str, Any]) -> int | None:
    deadline = header.get("deadline_ms")
    if deadline is None:
        return None
    if not _is_int(deadline) or not 1 <= deadline <= MAX_DEADLINE_MS:
        raise ProtocolError(
            BAD_FIELD, f"'deadline_ms' must be an integer from 1 to {MAX_DEADLINE_MS}, got {_describe(deadline)}"
        )
    return deadline


def _field_k(header: Mapping[str, Any], limits: Limits) -> int:
    k = header.get("k")
    if k is None:
        return min(DEFAULT_K, limits.max_k)
    if not _is_int(k) or k < 1:
        raise ProtocolError(BAD_FIELD, f"'k' must be an integer from 1 to {limits.max_k}, got {_describe(k)}")
    if k > limits.max_k:
        raise ProtocolError(TOO_LARGE, f"'k' is {_short(k)}, the limit is {limits.max_k}")
    return k


def _field_stream(header: Mapping[str, Any]) -> str | None:
    stream = header.get("stream")
    if stream is None:
        return None
    if not isinstance(stream, str) or not stream:
        raise ProtocolError(BAD_FIELD, f"'stream' must be a non-empty string (a stream name), got {_describe(stream)}")
    if len(stream) > MAX_STREAM_LENGTH:
        raise ProtocolError(
            BAD_FIELD,
            f"'stream' is a string of {len(stream)} characters; a stream name has at most {MAX_STREAM_LENGTH}",
        )
    return stream


def _field_details(header: Mapping[str, Any]) -> bool:
    details = header.get("details")
    if details is None:
        return False
    if not isinstance(details, bool):
        raise ProtocolError(BAD_FIELD, f"'details' must be true or false, got {_describe(details)}")
    return details


def _field_place(header: Mapping[str, Any]) -> int:
    if header.get("place") is None:
        raise ProtocolError(BAD_FIELD, "enroll needs 'place', the place id (an integer >= 0)")
    place = header["place"]
    if not _is_int(place) or not 0 <= place <= INT64_MAX:
        raise ProtocolError(BAD_FIELD, f"'place' must be an integer from 0 to 2**63-1, got {_describe(place)}")
    return place


def _field_pose(header: Mapping[str, Any]) -> np.ndarray | None:
    pose = header.get("pose")
    if pose is None:
        return None
    rows_ok = isinstance(pose, list) and len(pose) == 4 and all(isinstance(r, list) and len(r) == 4 for r in pose)
    if not rows_ok:
        raise ProtocolError(
            BAD_FIELD,
            f"'pose' must be a 4x4 camera-to-world matrix as a list of 4 rows of 4 numbers, got {_shape_of(pose)}",
        )
    out = np.empty((4, 4), np.float64)
    for r, row in enumerate(pose):
        for c, value in enumerate(row):
            out[r, c] = _number(value, f"'pose' element [{r}][{c}]")
    return out


def _field_metadata(header: Mapping[str, Any], limits: Limits) -> dict:
    meta = header.get("metadata")
    if meta is None:
        return {}
    if not isinstance(meta, dict):
        raise ProtocolError(BAD_FIELD, f"'metadata' must be a JSON object, got {_describe(meta)}")
    try:
        size = len(_dumps(meta).encode("utf-8"))
    except RecursionError:
        raise ProtocolError(BAD_FIELD, "'metadata' is nested too deeply") from None
    except (ValueError, TypeError, UnicodeEncodeError) as exc:
        raise ProtocolError(BAD_FIELD, f"'metadata' is not strict JSON: {_clip(str(exc))}") from None
    if size > limits.max_metadata_bytes:
        raise ProtocolError(
            TOO_LARGE,
            f"'metadata' is {size} bytes as compact JSON, the limit is {limits.max_metadata_bytes}",
        )
    return meta


def _field_remove(header: Mapping[str, Any], limits: Limits) -> dict[str, Any]:
    given = [name for name in ("entry_ids", "places") if header.get(name) is not None]
    if len(given) != 1:
        found = "both" if given else "neither"
        raise ProtocolError(BAD_FIELD, f"remove takes exactly one of 'entry_ids' or 'places', got {found}")
    name = given[0]
    values = header[name]
    if not isinstance(values, list):
        raise ProtocolError(BAD_FIELD, f"'{name}' must be a list of integers >= 0, got {_describe(values)}")
    if not values:
        raise ProtocolError(BAD_FIELD, f"'{name}' must not be empty")
    if len(values) > limits.max_remove:
        raise ProtocolError(TOO_LARGE, f"'{name}' has {len(values)} values, the limit is {limits.max_remove}")
    for i, v in enumerate(values):
        if not _is_int(v) or not 0 <= v <= INT64_MAX:
            raise ProtocolError(BAD_FIELD, f"'{name}'[{i}] must be an integer from 0 to 2**63-1, got {_describe(v)}")
    return {name: tuple(values)}


def _field_intrinsics(header: Mapping[str, Any]) -> Intrinsics:
    value = header.get("intrinsics")
    if value is None:
        raise ProtocolError(BAD_FIELD, "a frame needs 'intrinsics': [fx, fy, cx, cy] in pixels")
    if not isinstance(value, list) or len(value) != 4:
        raise ProtocolError(
            BAD_FIELD, f"'intrinsics' must be a list of 4 numbers [fx, fy, cx, cy], got {_describe(value)}"
        )
    names = ("fx", "fy", "cx", "cy")
    nums = [_number(v, f"'intrinsics' {n}") for n, v in zip(names, value, strict=True)]
    for n, v in zip(names[:2], nums[:2], strict=True):
        if v <= 0:
            raise ProtocolError(BAD_FIELD, f"'intrinsics' {n} must be > 0, got {v!r}")
    return Intrinsics(*nums)


def _number(value: Any, what: str) -> float:
    """A finite JSON number as a float (``bad_field`` otherwise)."""
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ProtocolError(BAD_FIELD, f"{what} must be a number, got {_describe(value)}")
    try:
        out = float(value)
    except OverflowError:
        out = math.inf
    if not math.isfinite(out):
        raise ProtocolError(BAD_FIELD, f"{what} must be a finite number, got {_short(value)}")
    return out


# ---------------------------------------------------------------------------------------------- arrays

_DTYPES: dict[str, np.dtype] = {
    "uint8": np.dtype("u1"),
    "uint16": np.dtype("<u2"),
    "float32": np.dtype("<f4"),
}
#: name -> encoding -> dtypes allowed.
_ALLOWED: dict[str, dict[str, tuple[str, ...]]] = {
    "rgb": {"raw": ("uint8",), "png": ("uint8",), "jpeg": ("uint8",)},
    "depth": {"raw": ("uint16", "float32"), "png": ("uint16",)},
    "labels": {"raw": ("uint8",), "png": ("uint8",)},
}
_WHY_NOT = {
    ("depth", "jpeg"): "JPEG is lossy and 8-bit; send depth raw or as a 16-bit PNG",
    ("labels", "jpeg"): "JPEG is lossy and would change class ids; send labels raw or as PNG",
}


@dataclass(frozen=True)
class _Descriptor:
    index: int
    name: str
    encoding: str
    dtype: str | None
    shape: tuple[int, ...] | None


def _decode_arrays(
    op: str, descriptors: list[dict], bufs: list[bytes | memoryview], limits: Limits
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """rgb (RGB uint8), depth (float32 metres, NaN = no reading) and labels (uint8 or None)."""
    descs: dict[str, _Descriptor] = {}
    for i, raw in enumerate(descriptors):
        d = _parse_descriptor(i, raw, limits, descs)
        descs[d.name] = d
    missing = [n for n in ("rgb", "depth") if n not in descs]
    if missing:
        raise ProtocolError(BAD_ARRAY, f"{op} needs the arrays 'rgb' and 'depth'; missing: {', '.join(missing)}")

    # Sizes from descriptors and image headers only: nothing is allocated or decoded yet.
    sizes = {name: _claimed_size(d, bufs[d.index], limits) for name, d in descs.items()}
    h, w = sizes["rgb"]
    for name, (hh, ww) in sizes.items():
        if (hh, ww) != (h, w):
            raise ProtocolError(
                BAD_ARRAY, f"arrays differ in size: rgb is {w}x{h}, {name} is {ww}x{hh} (width x height)"
            )

    rgb = _decode_rgb(descs["rgb"], bufs[descs["rgb"].index], (h, w))
    depth = _decode_depth(descs["depth"], bufs[descs["depth"].index], (h, w))
    labels = None
    if "labels" in descs:
        labels = _decode_labels(descs["labels"], bufs[descs["labels"].index], (h, w))
    return rgb, depth, labels


def _parse_descriptor(i: int, d: dict, limits: Limits, earlier: Mapping[str, _Descriptor]) -> _Descriptor:
    where = f"arrays[{i}]"
    name = d.get("name")
    if not isinstance(name, str) or name not in ARRAY_NAMES:
        raise ProtocolError(
            BAD_ARRAY, f"{where}: 'name' must be one of {', '.join(ARRAY_NAMES)}, got {_describe(name)}"
        )
    if name in earlier:
        raise ProtocolError(
            BAD_ARRAY,
            f"{where}: array {name!r} is sent twice, also as arrays[{earlier[name].index}] (each name at most once)",
        )
    where = f"{where} ({name})"
    encoding = d.get("encoding")
    if not isinstance(encoding, str) or encoding not in ENCODINGS:
        raise ProtocolError(
            BAD_ARRAY, f"{where}: 'encoding' must be one of {', '.join(ENCODINGS)}, got {_describe(encoding)}"
        )
    allowed = _ALLOWED[name]
    if encoding not in allowed:
        raise ProtocolError(BAD_ARRAY, f"{where}: encoding {encoding!r} is not allowed: {_WHY_NOT[name, encoding]}")
    dtype = d.get("dtype")
    if dtype is None and encoding == "raw":
        raise ProtocolError(BAD_ARRAY, f"{where}: a raw array needs 'dtype' ({' or '.join(allowed['raw'])})")
    if dtype is not None and (not isinstance(dtype, str) or dtype not in allowed[encoding]):
        raise ProtocolError(
            BAD_ARRAY,
            f"{where}: 'dtype' must be {' or '.join(allowed[encoding])} for {encoding} {name}, got {_describe(dtype)}",
        )
    shape = d.get("shape")
    if shape is None:
        if encoding == "raw":
            raise ProtocolError(BAD_ARRAY, f"{where}: a raw array needs 'shape'")
        return _Descriptor(i, name, encoding, dtype, None)
    return _Descriptor(i, name, encoding, dtype, _check_shape(where, name, shape, limits))


def _check_shape(where: str, name: str, shape: Any, limits: Limits) -> tuple[int, ...]:
    expected = "[height, width, 3]" if name == "rgb" else "[height, width]"
    ndim = 3 if name == "rgb" else 2
    if not isinstance(shape, list) or len(shape) != ndim or not all(_is_int(s) for s in shape):
        raise ProtocolError(BAD_ARRAY, f"{where}: 'shape' must be {expected} (integers), got {_shape_of(shape)}")
    if name == "rgb" and shape[2] != 3:
        raise ProtocolError(BAD_ARRAY, f"{where}: rgb must have 3 channels (shape [height, width, 3]), got {shape[2]}")
    if shape[0] < 1 or shape[1] < 1:
        raise ProtocolError(BAD_ARRAY, f"{where}: height and width must be >= 1, got shape {shape}")
    _check_limits(where, shape[0], shape[1], limits)
    return tuple(shape)


def _check_limits(where: str, h: int, w: int, limits: Limits) -> None:
    if h > limits.max_side or w > limits.max_side:
        raise ProtocolError(
            TOO_LARGE,
            f"{where}: {_short(w)}x{_short(h)} (width x height) exceeds the limit of {limits.max_side} a side",
        )
    if h * w > limits.max_pixels:
        raise ProtocolError(TOO_LARGE, f"{where}: {w}x{h} is {h * w} pixels, the limit is {limits.max_pixels}")


def _claimed_size(d: _Descriptor, buf: bytes | memoryview, limits: Limits) -> tuple[int, int]:
    """(height, width) of an array, from its descriptor (raw) or its image header (png/jpeg), checked
    against the limits and the descriptor; raw byte lengths are checked here too."""
    where = f"arrays[{d.index}] ({d.name}, frame {d.index + 1})"
    if d.encoding == "raw":
        assert d.shape is not None and d.dtype is not None
        need = math.prod(d.shape) * _DTYPES[d.dtype].itemsize
        if len(buf) != need:
            raise ProtocolError(
                BAD_ARRAY,
                f"{where}: raw {d.dtype} array of shape {list(d.shape)} is {need} bytes, the frame has {len(buf)}",
            )
        return d.shape[0], d.shape[1]
    if not len(buf):
        raise ProtocolError(BAD_IMAGE, f"{where}: the {d.encoding} frame is empty")
    if d.encoding == "png":
        w, h, bit_depth, colour = _png_header(buf, where)
        _check_png_kind(where, d.name, bit_depth, colour)
    else:
        w, h, precision, components = _jpeg_header(buf, where)
        if precision != 8:
            raise ProtocolError(BAD_IMAGE, f"{where}: a {precision}-bit JPEG; rgb JPEGs must be 8-bit")
        if components != 3:
            kind = "a grayscale" if components == 1 else f"a {components}-component"
            raise ProtocolError(BAD_IMAGE, f"{where}: {kind} JPEG; rgb must be a 3-channel colour image")
    if w < 1 or h < 1:
        raise ProtocolError(BAD_IMAGE, f"{where}: the {d.encoding} header gives an empty image ({w}x{h})")
    _check_limits(where, h, w, limits)
    if d.shape is not None and tuple(d.shape[:2]) != (h, w):
        raise ProtocolError(
            BAD_ARRAY,
            f"{where}: 'shape' says {list(d.shape)} but the {d.encoding} image is {w}x{h} (width x height)",
        )
    return h, w


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_COLOUR = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale+alpha", 6: "RGBA"}


def _png_header(buf: bytes | memoryview, where: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk (bytes 16..26), CRC checked."""
    if bytes(buf[:8]) != _PNG_SIGNATURE:
        raise ProtocolError(BAD_IMAGE, f"{where}: not a PNG (no PNG signature)")
    if len(buf) < 33:
        raise ProtocolError(BAD_IMAGE, f"{where}: truncated PNG ({len(buf)} bytes, no complete IHDR chunk)")
    length, kind = struct.unpack(">I4s", buf[8:16])
    if kind != b"IHDR" or length != 13:
        raise ProtocolError(BAD_IMAGE, f"{where}: corrupt PNG (the first chunk is not a 13-byte IHDR)")
    (crc,) = struct.unpack(">I", buf[29:33])
    if zlib.crc32(buf[12:29]) != crc:
        raise ProtocolError(BAD_IMAGE, f"{where}: corrupt PNG (IHDR CRC mismatch)")
    w, h, bit_depth, colour = struct.unpack(">IIBB", buf[16:26])
    return w, h, bit_depth, colour


def _check_png_kind(where: str, name: str, bit_depth: int, colour: int) -> None:
    found = f"{bit_depth}-bit {_PNG_COLOUR.get(colour, f'colour type {colour}')}"
    if name == "rgb":
        ok = colour == 3 or (colour in (2, 6) and bit_depth == 8)
        need = "an 8-bit RGB (or RGBA, alpha ignored, or palette) PNG"
    elif name == "depth":
        ok = colour == 0 and bit_depth == 16
        need = "a 16-bit grayscale PNG of millimetres"
    else:
        ok = colour == 0 and bit_depth == 8
        need = "an 8-bit grayscale PNG of class ids"
    if not ok:
        raise ProtocolError(BAD_IMAGE, f"{where}: {name} must be {need}; the PNG is {found}")


_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
_JPEG_MAX_STEPS = 4096


def _jpeg_header(buf: bytes | memoryview, where: str) -> tuple[int, int, int, int]:
    """(width, height, precision, components) from a JPEG's first SOF segment, walking the segments
    before it (at most ``_JPEG_MAX_STEPS`` markers and fill bytes)."""
    n = len(buf)
    if n < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        raise ProtocolError(BAD_IMAGE, f"{where}: not a JPEG (no SOI marker)")
    i, steps = 2, 0
    while True:
        steps += 1
        if steps > _JPEG_MAX_STEPS:
            raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (no frame header in the first {steps - 1} markers)")
        if i >= n:
            raise ProtocolError(BAD_IMAGE, f"{where}: truncated JPEG (no frame header)")
        if buf[i] != 0xFF:
            raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (expected a marker at byte {i})")
        i += 1
        if i < n and buf[i] == 0xFF:  # fill byte: the marker follows
            continue
        if i >= n:
            raise ProtocolError(BAD_IMAGE, f"{where}: truncated JPEG (no frame header)")
        marker = buf[i]
        i += 1
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # TEM, RSTn: no length
            continue
        if marker in (0xDA, 0xD9):
            raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (image data before any frame header)")
        if marker in (0x00, 0xD8):
            raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (unexpected marker 0x{marker:02X} at byte {i - 1})")
        if i + 2 > n:
            raise ProtocolError(BAD_IMAGE, f"{where}: truncated JPEG (no frame header)")
        length = (buf[i] << 8) | buf[i + 1]
        if length < 2 or i + length > n:
            raise ProtocolError(BAD_IMAGE, f"{where}: corrupt or truncated JPEG (segment at byte {i - 2})")
        if marker in _JPEG_SOF:
            if length < 8:
                raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (short frame header)")
            precision = buf[i + 2]
            h = (buf[i + 3] << 8) | buf[i + 4]
            w = (buf[i + 5] << 8) | buf[i + 6]
            return w, h, precision, buf[i + 7]
        i += length


def _imdecode(d: _Descriptor, buf: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    """Decode a png/jpeg frame whose header said it is ``size`` (height, width); the result must be that size."""
    where = f"arrays[{d.index}] ({d.name}, frame {d.index + 1})"
    try:
        image = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise ProtocolError(BAD_IMAGE, f"{where}: the {d.encoding} image does not decode: {_clip(str(exc))}") from None
    if image is None:
        raise ProtocolError(BAD_IMAGE, f"{where}: the {d.encoding} image does not decode (corrupt or truncated)")
    if image.shape[:2] != size:
        raise ProtocolError(
            BAD_IMAGE,
            f"{where}: the {d.encoding} image decodes to {image.shape[1]}x{image.shape[0]}, its header says "
            f"{size[1]}x{size[0]} (width x height)",
        )
    return image


def _check_decoded(d: _Descriptor, image: np.ndarray, dtype: np.dtype, channels: tuple[int, ...]) -> None:
    where = f"arrays[{d.index}] ({d.name}, frame {d.index + 1})"
    found = 1 if image.ndim == 2 else image.shape[2]
    if image.dtype != dtype or found not in channels:
        raise ProtocolError(
            BAD_IMAGE,
            f"{where}: the {d.encoding} image decodes to {found} channel(s) of {image.dtype}, "
            f"expected {' or '.join(map(str, channels))} channel(s) of {dtype}",
        )


def _decode_rgb(d: _Descriptor, buf: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    if d.encoding == "raw":
        assert d.shape is not None
        return np.frombuffer(buf, np.uint8).reshape(d.shape).copy()
    image = _imdecode(d, buf, size)
    _check_decoded(d, image, np.dtype(np.uint8), (3, 4))
    return bgr_to_rgb(image)


def _decode_depth(d: _Descriptor, buf: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    if d.encoding == "raw":
        assert d.shape is not None and d.dtype is not None
        raw = np.frombuffer(buf, _DTYPES[d.dtype]).reshape(d.shape)
        if d.dtype == "float32":
            return _clean_metres(raw)
        return depth_to_metres(raw, DEPTH_MM)
    image = _imdecode(d, buf, size)
    _check_decoded(d, image, np.dtype(np.uint16), (1,))
    return depth_to_metres(image, DEPTH_MM)


def _clean_metres(raw: np.ndarray) -> np.ndarray:
    """float32 metres with every value that is not a finite number > 0 (NaN, +-inf, 0, negative) as NaN."""
    depth = raw.astype(np.float32)  # a native-endian copy
    with np.errstate(invalid="ignore"):
        bad = ~(np.isfinite(depth) & (depth > 0))
    depth[bad] = np.nan
    return depth


def _decode_labels(d: _Descriptor, buf: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    if d.encoding == "raw":
        assert d.shape is not None
        labels = np.frombuffer(buf, np.uint8).reshape(d.shape).copy()
    else:
        labels = _imdecode(d, buf, size)
        _check_decoded(d, labels, np.dtype(np.uint8), (1,))
    top = int(labels.max())
    if top >= NUM_CLASSES:
        row, col = np.unravel_index(int(np.argmax(labels >= NUM_CLASSES)), labels.shape)
        raise ProtocolError(
            BAD_ARRAY,
            f"arrays[{d.index}] (labels): class id {int(labels[row, col])} at row {row}, column {col} is not a class "
            f"id (0..{NUM_CLASSES - 1}, vpr.runtime.classes)",
        )
    return labels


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
    try:
        return _encode_request(op, id, rgb, depth, labels, intrinsics, encoding, fields)
    except ProtocolError as exc:
        raise ValueError(exc.message) from None


def _encode_request(
    op: str,
    request_id: Any,
    rgb: Any,
    depth: Any,
    labels: Any,
    intrinsics: Any,
    encoding: str,
    fields: dict[str, Any],
) -> list[bytes]:
    if op not in OPS:
        raise ValueError(f"unknown op {op!r}; the ops are {', '.join(OPS)}")
    request_id = _valid_id(_jsonable(request_id, "id"), DEFAULT_LIMITS)
    unknown = sorted(set(fields) - set(OP_FIELDS[op]) - set(COMMON_FIELDS))
    if unknown:
        takes = ", ".join(OP_FIELDS[op]) or "no fields"
        raise ValueError(
            f"op {op!r} takes {takes} (and, like every op, {', '.join(COMMON_FIELDS)}); "
            f"got {', '.join(map(repr, unknown))}"
        )
    header: dict[str, Any] = {"v": PROTOCOL_VERSION, "op": op, "id": request_id}
    header.update({k: _jsonable(v, k) for k, v in fields.items() if v is not None})
    _parse_fields(op, header, DEFAULT_LIMITS)  # the decoder's own checks

    if op not in FRAME_OPS:
        given = [
            n
            for n, a in (("rgb", rgb), ("depth", depth), ("labels", labels), ("intrinsics", intrinsics))
            if a is not None
        ]
        if given:
            raise ValueError(f"op {op!r} takes no frame; got {', '.join(given)}")
        return [_dumps(header).encode("utf-8")]

    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    if rgb is None or depth is None or intrinsics is None:
        missing = [n for n, a in (("rgb", rgb), ("depth", depth), ("intrinsics", intrinsics)) if a is None]
        raise ValueError(f"op {op!r} needs a frame: rgb, depth and intrinsics; missing {', '.join(missing)}")
    if isinstance(intrinsics, Intrinsics):
        intrinsics = intrinsics.as_tuple()
    if isinstance(intrinsics, Sequence | np.ndarray) and not isinstance(intrinsics, str):
        intrinsics = [v.item() if isinstance(v, np.generic) else v for v in intrinsics]
    header["intrinsics"] = list(_field_intrinsics({"intrinsics": intrinsics}).as_tuple())  # checked, as floats

    _check_array("rgb", rgb, (np.uint8,), 3)
    _check_array("depth", depth, (np.uint16, np.float32), 2)
    if labels is not None:
        _check_array("labels", labels, (np.uint8,), 2)
        if labels.size and int(labels.max()) >= NUM_CLASSES:
            raise ValueError(f"labels hold class id {int(labels.max())}; class ids are 0..{NUM_CLASSES - 1}")
    for name, a in (("depth", depth), ("labels", labels)):
        if a is not None and a.shape != rgb.shape[:2]:
            raise ValueError(f"{name} {a.shape} and rgb {rgb.shape[:2]} differ in size")

    descriptors: list[dict[str, Any]] = []
    blobs: list[bytes] = []
    for name, a in (("rgb", rgb), ("depth", depth), ("labels", labels)):
        if a is None:
            continue
        enc = encoding
        if name != "rgb" and enc == "jpeg":
            enc = "png"
        if name == "depth" and a.dtype == np.float32:
            enc = "raw"
        dtype = str(a.dtype)
        if enc == "raw":
            blob = np.ascontiguousarray(a, dtype=_DTYPES[dtype]).tobytes()
        else:
            image = cv2.cvtColor(a, cv2.COLOR_RGB2BGR) if name == "rgb" else np.ascontiguousarray(a)
            params = [cv2.IMWRITE_JPEG_QUALITY, 95] if enc == "jpeg" else []
            ok, data = cv2.imencode(".jpg" if enc == "jpeg" else ".png", image, params)
            if not ok:
                raise ValueError(f"OpenCV could not encode {name} as {enc}")
            blob = data.tobytes()
        descriptors.append({"name": name, "encoding": enc, "dtype": dtype, "shape": list(a.shape)})
        blobs.append(blob)
    header["arrays"] = descriptors
    return [_dumps(header).encode("utf-8"), *blobs]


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
    body.update(_jsonable(dict(result), "result"))
    return _dumps(body).encode("utf-8")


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
        "error": {"code": code, "message": _jsonable(message, "message")},
    }
    return _dumps(body).encode("utf-8")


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
    reply = _parse_json(buf, "the reply")
    if not isinstance(reply, dict):
        raise ProtocolError(BAD_JSON, f"the reply must be a JSON object, got {_describe(reply)}")
    v = reply.get("v")
    if not _is_int(v):
        raise ProtocolError(BAD_HEADER, f"the reply's 'v' must be an integer, got {_describe(v)}")
    if v != PROTOCOL_VERSION:
        raise ProtocolError(BAD_VERSION, f"the reply is protocol version {v}, this client speaks {PROTOCOL_VERSION}")
    rid = reply.get("id")
    if "id" not in reply or not (rid is None or isinstance(rid, str) or _is_int(rid)):
        raise ProtocolError(BAD_HEADER, f"the reply's 'id' must be a string, an integer or null, got {_describe(rid)}")
    ok = reply.get("ok")
    if not isinstance(ok, bool):
        raise ProtocolError(BAD_HEADER, f"the reply's 'ok' must be true or false, got {_describe(ok)}", rid)
    if not ok:
        err = reply.get("error")
        if not (isinstance(err, dict) and isinstance(err.get("code"), str) and isinstance(err.get("message"), str)):
            raise ProtocolError(BAD_HEADER, 'an error reply needs \'error\': {"code": string, "message": string}', rid)
    return reply


# ============================================================================================ helpers


def _reply_id(request_id: Any) -> str | int | None:
    if request_id is None or isinstance(request_id, str) or _is_int(request_id):
        if isinstance(request_id, str):
            _jsonable(request_id, "id")
        return request_id
    if isinstance(request_id, np.integer):
        return int(request_id)
    raise ValueError(f"a request id is a string, an integer or None, got {type(request_id).__name__}")


def _dumps(value: Any) -> str:
    return json.dumps(value, allow_nan=False, ensure_ascii=False, separators=(",", ":"))


def _jsonable(value: Any, path: str) -> Any:  # noqa: PLR0911 - one return per JSON type
    """``value`` as plain JSON types (numpy scalars and arrays converted, tuples as lists); ``ValueError``
    naming ``path`` for NaN/inf, a lone surrogate, or a type JSON has no value for."""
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
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{path} is {value}: JSON has no NaN or infinity")
        return float(value)
    if isinstance(value, np.generic):
        if isinstance(value, np.bool_ | np.integer | np.floating):
            return _jsonable(value.item(), path)
        raise ValueError(f"{path} is a numpy {value.dtype} value, which has no JSON form")
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), path)
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if isinstance(k, bool) or not isinstance(k, str | int | np.integer):
                raise ValueError(f"{path} has a key {k!r} of type {type(k).__name__}; JSON keys are strings")
            key = _jsonable(k, path) if isinstance(k, str) else str(int(k))
            out[key] = _jsonable(v, f"{path}.{key}")
        return out
    if isinstance(value, list | tuple):
        return [_jsonable(v, f"{path}[{i}]") for i, v in enumerate(value)]
    raise ValueError(f"{path} is a {type(value).__name__}, which has no JSON form")


def _clip(text: str, n: int = 160) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def _short_str(text: str, n: int = 60) -> str:
    return repr(text) if len(text) <= n else repr(text[:n]) + f"... ({len(text)} characters)"


def _short(value: Any) -> str:
    """A bounded rendering of a scalar JSON value for messages."""
    if isinstance(value, str):
        return _short_str(value)
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        return f"an integer of {len(str(abs(value)))} digits"
    return repr(value)


def _describe(value: Any) -> str:  # noqa: PLR0911 - one return per JSON type
    """A short description of a JSON value for messages (never its whole contents)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"the boolean {'true' if value else 'false'}"
    if isinstance(value, int):
        return f"the integer {_short(value)}"
    if isinstance(value, float):
        return f"the number {value!r}"
    if isinstance(value, str):
        return f"the string {_short_str(value)}"
    if isinstance(value, list):
        return f"a list of {len(value)} item(s)"
    if isinstance(value, dict):
        return f"an object with {len(value)} key(s)"
    return f"a {type(value).__name__}"


def _shape_of(value: Any) -> str:
    """A description of a (nested) list's shape, e.g. 'a list of 3 rows of lengths 4, 4, 2'."""
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value[:8]) and len(value) <= 8:
        return f"a list of {len(value)} rows of lengths {', '.join(str(len(v)) for v in value)}"
    if isinstance(value, list) and len(value) <= 8 and all(_is_int(v) for v in value):
        return json.dumps(value)
    return _describe(value)
