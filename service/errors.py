"""The stable error codes of the ``vpr-serve`` protocol and ``ProtocolError``, which carries one.

Every module of the wire protocol raises ``ProtocolError``; ``vpr.service.protocol`` re-exports all of it.
"""

from __future__ import annotations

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
