"""``vpr.service.Client``: a ZeroMQ client of ``vpr-serve`` (protocol: ``docs/protocol.md``).

    with Client("tcp://127.0.0.1:5555") as c:
        c.ping()
        result = c.query(rgb, depth, intrinsics, labels=labels, k=5)   # numpy in, dicts out
        result["place"], result["verified"], result["confidence"], result["pose"]
        c.query(rgb, depth, intrinsics, labels=labels, stream="robot-1", details=True)  # one robot's frames
        c.enroll(rgb, depth, intrinsics, labels=labels, place=7, pose=pose)

Requests use a REQ socket and the "Lazy Pirate" pattern: wait ``timeout_ms`` for the reply; if none
comes, close the socket (linger 0), open a new one and send the same request again (same ``id``, same
``client``, so the server does not enroll a retried frame twice), at most ``retries`` more times; then
raise ``TimeoutError``. A ``busy`` reply is retried the same way, after a short back-off. An error
reply raises ``ServiceError`` with the server's stable ``code``.
"""

from __future__ import annotations

import itertools
import time
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import zmq
import zmq.auth

from vpr.service import protocol as P


class ServiceError(RuntimeError):
    """The server answered with an error: ``code`` is one of ``protocol.ERROR_CODES``."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


class Client:
    """Args:
    endpoint: the server's endpoint.
    timeout_ms: how long to wait for each reply.
    retries: extra attempts after a timeout (each on a fresh socket).
    client_id: names this client in retried enrollments (default: a random one per Client).
    curve: ``(server_public_key_file, client_secret_key_file)`` for a CURVE server.
    encoding: how frames are sent, ``"png"`` (smaller) or ``"raw"`` (no encode time).
    """

    def __init__(
        self,
        endpoint: str = "tcp://127.0.0.1:5555",
        timeout_ms: int = 5000,
        retries: int = 2,
        client_id: str | None = None,
        curve: tuple[str | Path, str | Path] | None = None,
        encoding: str = "png",
        context: zmq.Context | None = None,
    ) -> None:
        if timeout_ms <= 0 or retries < 0:
            raise ValueError(f"timeout_ms must be > 0 and retries >= 0, got {timeout_ms}, {retries}")
        self.endpoint, self.timeout_ms, self.retries, self.encoding = endpoint, timeout_ms, retries, encoding
        self.client_id = client_id or uuid.uuid4().hex[:12]
        self.ctx = context or zmq.Context.instance()
        self._curve = None
        if curve is not None:
            server_public, _ = zmq.auth.load_certificate(str(curve[0]))
            public, secret = zmq.auth.load_certificate(str(curve[1]))
            if secret is None:
                raise ValueError(f"{curve[1]} holds no secret key (use the .key_secret file)")
            self._curve = (server_public, public, secret)
        self._ids = itertools.count(1)
        self._sock: zmq.Socket | None = None

    def _socket(self) -> zmq.Socket:
        s = self.ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        if self._curve is not None:
            s.curve_serverkey, s.curve_publickey, s.curve_secretkey = self._curve
        s.connect(self.endpoint)
        return s

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send_frames(self, frames: Sequence[bytes]) -> dict:
        """Send one encoded request (Lazy Pirate) and return the decoded reply, ok or not. A ``busy`` reply
        (the server did not do the request) is retried too, after a back-off of 0.1 s, 0.2 s, 0.4 s, ..."""
        reply = None
        for attempt in range(self.retries + 1):
            if reply is not None:  # busy: not done, so sending it again is safe
                time.sleep(min(0.1 * 2 ** (attempt - 1), 2.0))
            if self._sock is None:
                self._sock = self._socket()
            self._sock.send_multipart(list(frames))
            if self._sock.poll(self.timeout_ms, zmq.POLLIN):
                reply = P.decode_reply(self._sock.recv())
                if reply.get("ok") or (reply.get("error") or {}).get("code") != P.BUSY:
                    return reply
                continue
            reply = None
            self.close()  # a REQ socket that lost its reply cannot send again: start afresh
        if reply is not None:
            return reply  # still busy after every try
        raise TimeoutError(f"no reply from {self.endpoint} after {self.retries + 1} tries of {self.timeout_ms} ms")

    def request(self, op: str, **kw: object) -> dict:
        """Encode, send and check one request; returns the reply's result fields."""
        rid = next(self._ids)
        frames = P.encode_request(op, rid, encoding=self.encoding, client=self.client_id, **kw)
        reply = self.send_frames(frames)
        if reply.get("id") not in (rid, None):
            raise ServiceError(P.INTERNAL, f"reply to request {reply.get('id')!r} received for request {rid}")
        if not reply.get("ok"):
            err = reply.get("error") or {}
            raise ServiceError(str(err.get("code", P.INTERNAL)), str(err.get("message", "no message")))
        return reply

    # -- one helper per op --------------------------------------------------------------------------

    def ping(self) -> dict:
        return self.request("ping")

    def info(self) -> dict:
        return self.request("info")

    def query(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        intrinsics: Sequence[float],
        labels: np.ndarray | None = None,
        k: int = 5,
        stream: str | None = None,
        details: bool = False,
    ) -> dict:
        """Recognise one frame. ``stream`` names this robot's stream of consecutive frames (temporal
        consistency: the reply's ``confidence`` then counts the earlier frames that agree); ``details``
        asks for the blobs behind the best match's verification (the reply's ``details``, for drawing)."""
        return self.request(
            "query",
            rgb=rgb,
            depth=depth,
            labels=labels,
            intrinsics=list(intrinsics),
            k=k,
            stream=stream,
            details=True if details else None,  # left out unless asked for
        )

    def enroll(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        intrinsics: Sequence[float],
        place: int,
        labels: np.ndarray | None = None,
        pose: np.ndarray | None = None,
        metadata: dict | None = None,
    ) -> dict:
        fields: dict[str, object] = {"place": int(place)}
        if pose is not None:
            fields["pose"] = np.asarray(pose, dtype=float).tolist()
        if metadata is not None:
            fields["metadata"] = metadata
        return self.request("enroll", rgb=rgb, depth=depth, labels=labels, intrinsics=list(intrinsics), **fields)

    def remove(self, entry_ids: Sequence[int] | None = None, places: Sequence[int] | None = None) -> dict:
        fields = {"entry_ids": list(map(int, entry_ids))} if entry_ids is not None else {}
        if places is not None:
            fields["places"] = list(map(int, places))
        return self.request("remove", **fields)

    def save(self) -> dict:
        return self.request("save")

    def stats(self) -> dict:
        return self.request("stats")
