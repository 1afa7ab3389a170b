"""The serving loop of ``vpr-serve``: ``Server`` binds the client socket (a ZeroMQ ROUTER, optionally
with CURVE) and runs a broker thread and a pool of worker threads around a ``Service``.

The broker (``_Broker``) takes every message as it arrives: one over the limits is refused at once, the
rest wait in a bounded queue (``busy`` beyond it) for an idle worker (an in-process ROUTER: a worker gets
a request only when it has said it is idle), and requests of clients that left or whose ``deadline_ms``
passed are not worked on.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils.monitor import recv_monitor_message

from vpr.service import protocol as P
from vpr.service.config import ServeConfig
from vpr.service.handler import RateLimitedLog, Service

log = logging.getLogger("vpr.service")
#: The ``busy`` message of a request that arrives or waits while the server stops.
SHUTTING_DOWN = "the server is shutting down; retry later"


class _CurveAuthenticator(ThreadAuthenticator):
    """zmq.auth's authenticator, with refused connections logged at INFO (rate-limited) with the peer's
    address; pyzmq logs them only at DEBUG."""

    def __init__(self, context: zmq.Context, log_: RateLimitedLog) -> None:
        super().__init__(context)
        self._rlog = log_
        self._address = "?"

    async def handle_zap_message(self, msg: list[bytes]) -> None:
        self._address = msg[3].decode("utf-8", "replace") if len(msg) > 3 else "?"
        await super().handle_zap_message(msg)

    def _send_zap_reply(
        self, request_id: bytes, status_code: bytes, status_text: bytes, user_id: str = "anonymous"
    ) -> None:
        if status_code != b"200":
            why = status_text.decode("utf-8", "replace")
            self._rlog.log(logging.INFO, "curve", "CURVE: refused a connection from %s: %s", self._address, why)
        super()._send_zap_reply(request_id, status_code, status_text, user_id)


def check_secret_file(path: Path) -> None:
    """Refuse a CURVE secret key file that others may read (as ssh does): ``chmod 600`` it."""
    if os.name == "posix":
        mode = Path(path).stat().st_mode & 0o777
        if mode & 0o077:
            raise ValueError(
                f"{path} holds a secret key but others may read it (mode {mode:04o}); run chmod 600 {path}"
            )


def _source_fd(frame: zmq.Frame) -> int:
    """The socket a message came in on (TCP, IPC); -1 for an in-process peer, which has none: in-process
    clients share one queue bound and are never seen to disconnect."""
    try:
        return int(frame.get(zmq.SRCFD))
    except zmq.ZMQError:
        return -1


@dataclass
class _Waiting:
    """A request in the broker's queue: the client's envelope, the request frames, where it came from."""

    envelope: list[zmq.Frame]
    frames: list[zmq.Frame]
    conn: tuple[int, int]  # (socket fd, generation): the connection, told apart from a later one on that fd
    deadline: float | None  # time.monotonic() after which it is not started


class Server:
    """Sockets and threads around a ``Service``. ``start()`` returns the bound endpoint (``tcp://127.0.0.1:0``
    binds a free port); ``stop()`` stops taking requests, answers the ones in hand and, with ``save``,
    compacts the database.

    One broker thread owns the client socket (a ROUTER). It takes every message as it arrives, so that a
    message over the limits is answered (``too_large``) and freed at once, and keeps the requests that
    wait for a worker in a bounded queue (``max_queue`` over all, ``max_queue_per_client`` per connection):
    beyond those a request is answered ``busy`` at once. A request whose connection closed while it waited,
    or whose ``deadline_ms`` passed, is not worked on (a ``busy`` reply goes out for the latter; ZeroMQ
    discards a reply to a closed connection). Workers get requests only when idle, so one slow request
    holds up nobody else."""

    def __init__(self, service: Service, config: ServeConfig | None = None, context: zmq.Context | None = None) -> None:
        self.service = service
        self.config = config or service.config
        self.ctx = context or zmq.Context.instance()
        self._backend = f"inproc://vpr-workers-{uuid.uuid4().hex}"
        self._stop = threading.Event()
        self._workers_stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._auth: _CurveAuthenticator | None = None
        self.endpoint: str | None = None
        self.skipped = collections.Counter()  # requests not worked on: "gone", "expired", "busy", "stopping"

    def _frontend(self) -> zmq.Socket:
        s = self.ctx.socket(zmq.ROUTER)
        s.setsockopt(zmq.LINGER, 0)
        # ZMQ_MAXMSGSIZE bounds each frame: a peer sending a bigger one is dropped before it is buffered
        s.setsockopt(zmq.MAXMSGSIZE, self.config.limits.max_frame_bytes)
        # no handover: a second peer that claims a connected client's routing id gets nothing of its replies
        s.setsockopt(zmq.ROUTER_HANDOVER, 0)
        if self.config.curve_secret_file is not None:
            if self.config.curve_clients is None or not Path(self.config.curve_clients).is_dir():
                s.close()
                raise ValueError("CURVE needs --curve-clients, a folder of allowed client public keys")
            check_secret_file(self.config.curve_secret_file)
            public, secret = zmq.auth.load_certificate(str(self.config.curve_secret_file))
            if secret is None:
                s.close()
                raise ValueError(f"{self.config.curve_secret_file} holds no secret key (use the .key_secret file)")
            self._auth = _CurveAuthenticator(self.ctx, self.service.log)
            self._auth.start()
            self._auth.configure_curve(domain="*", location=str(self.config.curve_clients))
            s.curve_secretkey, s.curve_publickey, s.curve_server = secret, public, True
        try:
            s.bind(self.config.bind)
        except zmq.ZMQError as exc:
            s.close()
            if self._auth is not None:
                self._auth.stop()
            raise ValueError(f"cannot bind {self.config.bind}: {exc}") from exc
        return s

    def start(self) -> str:
        frontend = self._frontend()
        self.endpoint = frontend.getsockopt_string(zmq.LAST_ENDPOINT)
        monitor = frontend.get_monitor_socket(zmq.EVENT_ACCEPTED | zmq.EVENT_DISCONNECTED | zmq.EVENT_CLOSED)
        backend = self.ctx.socket(zmq.ROUTER)
        backend.setsockopt(zmq.LINGER, 0)
        backend.bind(self._backend)
        broker = threading.Thread(
            target=self._broker, args=(frontend, backend, monitor), name="vpr-broker", daemon=True
        )
        self._threads = [broker]
        self._threads += [
            threading.Thread(target=self._worker, args=(i,), name=f"vpr-worker-{i}", daemon=True)
            for i in range(self.config.workers)
        ]
        for t in self._threads:
            t.start()
        log.info("serving on %s with %d workers", self.endpoint, self.config.workers)
        return self.endpoint

    def _broker(self, frontend: zmq.Socket, backend: zmq.Socket, monitor: zmq.Socket) -> None:
        _Broker(self, frontend, backend, monitor).run()

    def _worker(self, i: int) -> None:
        sock = self.ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(self._backend)
        sock.send(b"READY")
        try:
            while not self._workers_stop.is_set():
                if not sock.poll(100):
                    continue
                msg = sock.recv_multipart(copy=False)  # [n, *client envelope (n frames), *request frames]
                n = int(msg[0].bytes)
                envelope, frames = msg[1 : 1 + n], msg[1 + n :]
                out = self.service.handle(frames, peer=f"worker{i}")
                try:
                    sock.send_multipart([msg[0], *envelope, out], zmq.NOBLOCK, copy=False)
                except zmq.Again:  # the broker is gone (stopped): nobody to hand the reply to
                    log.warning("worker %d: a reply was lost at shutdown", i)
                    return
        finally:
            sock.close(linger=0)

    def stop(self, save: bool = True) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=self.config.stop_grace_s + 1.0)
        if self._auth is not None:
            self._auth.stop()
        if save:
            path = self.service.ddb.save()
            log.info("saved %d entries to %s", len(self.service.ddb.db), path)
        self.service.ddb.close()


class _Broker:
    """The broker thread of a ``Server``: it owns the client socket (``frontend``), the workers' socket
    (``backend``) and the client socket's connection events (``monitor``), and keeps the requests that
    wait for a worker."""

    def __init__(self, server: Server, frontend: zmq.Socket, backend: zmq.Socket, monitor: zmq.Socket) -> None:
        self.server, self.cfg = server, server.config
        self.frontend, self.backend, self.monitor = frontend, backend, monitor
        self.idle: collections.deque[bytes] = collections.deque()  # the workers waiting for a request
        self.queue: collections.deque[_Waiting] = collections.deque()
        self.per_conn: collections.Counter[tuple[int, int]] = collections.Counter()  # waiting, per connection
        self.generation: collections.Counter[int] = collections.Counter()  # connections accepted on each fd
        self.working = 0  # requests a worker has
        self.poller = zmq.Poller()
        for sock in (backend, frontend, monitor):
            self.poller.register(sock, zmq.POLLIN)

    def run(self) -> None:
        try:
            self._serve()
            self._drain()
        except zmq.ZMQError as exc:  # the context was terminated under us
            log.error("broker stopped: %s", exc)
        finally:
            self.server._workers_stop.set()
            self.frontend.disable_monitor()
            self.frontend.close(linger=500)  # let the last replies go out
            self.backend.close(linger=0)
            self.monitor.close(linger=0)

    def _serve(self) -> None:
        while not self.server._stop.is_set():
            events = dict(self.poller.poll(100))
            if events.get(self.monitor):
                self.connection_events()
            if events.get(self.backend):
                self.from_workers()
            if events.get(self.frontend):
                self.from_clients(stopping=False)
            self.dispatch()

    def _drain(self) -> None:
        """Stopping: take no new work, answer what waits, let the workers finish what they have."""
        for w in self.queue:
            self.reply(w.envelope, w.frames, P.BUSY, SHUTTING_DOWN, "stopping")
        self.queue.clear()
        until = time.monotonic() + self.cfg.stop_grace_s
        while self.working > 0 and time.monotonic() < until:
            self.poller.poll(20)
            self.from_workers()
            self.from_clients(stopping=True)
        self.from_clients(stopping=True)
        if self.working:
            log.warning("stopped with %d request(s) still being worked on; they get no reply", self.working)

    def reply(self, envelope: list, frames: Sequence, code: str, message: str, why: str) -> None:
        """Answer a request that is not worked on (``why``: counted in ``Server.skipped``)."""
        self.server.skipped[why] += 1
        self.frontend.send_multipart([*envelope, self.server.service.refuse(frames, code, message, peer="broker")])

    def connection_events(self) -> None:
        """Count accepted connections per fd; drop the waiting requests of one that closed."""
        while self.monitor.poll(0):
            event = recv_monitor_message(self.monitor)
            fd = int(event["value"])
            if event["event"] == zmq.EVENT_ACCEPTED:
                self.generation[fd] += 1
                continue
            gone = (fd, self.generation[fd])
            if self.per_conn.pop(gone, 0):
                kept = [w for w in self.queue if w.conn != gone]
                self.server.skipped["gone"] += len(self.queue) - len(kept)
                self.server.service.note_gone(len(self.queue) - len(kept))
                self.queue.clear()
                self.queue.extend(kept)

    def admit(self, msg: list[zmq.Frame], stopping: bool) -> None:
        """Queue a message from a client, or answer it at once (too large, stopping, queue full)."""
        n = 2 if len(msg) > 1 and len(msg[1]) == 0 else 1  # REQ (and DEALER + delimiter) or bare DEALER
        envelope, frames = msg[:n], msg[n:]
        try:
            P.check_message_size(frames, self.cfg.limits)
        except P.ProtocolError as exc:
            return self.reply(envelope, frames, exc.code, exc.message, "too_large")
        if stopping:
            return self.reply(envelope, frames, P.BUSY, SHUTTING_DOWN, "stopping")
        fd = _source_fd(msg[0])
        conn = (fd, self.generation[fd])
        full = self._full(conn)
        if full is not None:
            return self.reply(envelope, frames, P.BUSY, full, "busy")
        _, _, deadline_ms = P.peek_header(frames, self.cfg.limits)
        deadline = None if deadline_ms is None else time.monotonic() + deadline_ms / 1e3
        self.queue.append(_Waiting(envelope, frames, conn, deadline))
        self.per_conn[conn] += 1
        return None

    def _full(self, conn: tuple[int, int]) -> str | None:
        """The ``busy`` message if the queue, or this connection's share of it, is full; else None."""
        if len(self.queue) >= self.cfg.max_queue:
            return f"the server's queue is full ({self.cfg.max_queue} requests wait); retry later"
        if self.per_conn[conn] >= self.cfg.max_queue_per_client:
            return f"{self.cfg.max_queue_per_client} requests of this connection already wait; wait for their replies"
        return None

    def dispatch(self) -> None:
        """Hand waiting requests to idle workers (a request whose deadline passed gets ``busy``)."""
        while self.idle and self.queue:
            w = self.queue.popleft()
            self.per_conn[w.conn] -= 1
            if self.per_conn[w.conn] <= 0:
                del self.per_conn[w.conn]
            if w.deadline is not None and time.monotonic() > w.deadline:
                self.reply(
                    w.envelope, w.frames, P.BUSY, "deadline_ms passed before a worker was free; not done", "expired"
                )
                continue
            self.backend.send_multipart(
                [self.idle.popleft(), b"", str(len(w.envelope)).encode(), *w.envelope, *w.frames], copy=False
            )
            self.working += 1

    def from_workers(self) -> None:
        while self.backend.poll(0):
            # [worker, b"", b"READY"] or [worker, b"", n, *client envelope, reply]
            msg = self.backend.recv_multipart(copy=False)
            self.idle.append(msg[0].bytes)
            if msg[2].bytes != b"READY":
                self.working -= 1
                self.frontend.send_multipart(msg[3:], copy=False)

    def from_clients(self, stopping: bool) -> None:
        for _ in range(1000):  # a bounded batch, so that workers' replies are not held up
            self.connection_events()
            try:
                msg = self.frontend.recv_multipart(zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return
            try:
                self.admit(msg, stopping)
            except Exception:  # a bug must not take the broker (and so the server) down
                log.exception("broker: a message could not be taken in; it gets no reply")
            if not stopping:
                self.dispatch()  # an idle worker starts at once, before the rest of the batch is read
