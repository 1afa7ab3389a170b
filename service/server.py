"""``vpr-serve``: the ZeroMQ request/reply service (protocol: ``docs/protocol.md``).

    vpr-serve --db places.npz [--model model.onnx] [--segmenter seg.onnx [--class-map map.json]]
              [--bind tcp://127.0.0.1:5555] [--workers 2] [--no-verify]
    vpr-serve keys --out keys/ --name robot1        # a CURVE key pair (zmq.auth), the secret file 0600
    vpr-serve repair --db places.npz                # a journal damaged before its end: quarantine, keep the rest

A ROUTER front end (clients: REQ, or DEALER sending an empty delimiter frame first) feeds a pool of
worker threads through a load-balancing broker (an in-process ROUTER; a worker gets a request only when
it has said it is idle); onnxruntime and OpenCV release the GIL, so one slow request does not hold up
the others. The broker takes every message as it arrives: one over the limits is refused at once, the
rest wait in a bounded queue (``busy`` beyond it), and requests of clients that left or whose
``deadline_ms`` passed are not worked on (``Server``). Every request is validated
(``vpr.service.protocol``); a bad one gets an error reply and the server goes on. Enrollments and removals
go through ``vpr.service.journal.DurableDB``: journaled and fsynced before the reply, replayed on start,
compacted into ``places.npz`` by ``save`` and on SIGTERM/SIGINT.

Without ``--db`` the server works on ``./places.npz``, copied from the shipped demo database the first
time, so that enrollments are never written into the installed package.

A frame sent with labels is used as it is; a frame without them (RGB-D only) is segmented by the
server's segmenter: the shipped one unless ``--segmenter`` names another (a user's own ONNX model plugs
in with ``--class-map``, ``docs/segmenter.md``); ``--no-segmenter`` makes such frames an error
(``no_labels``).

Queries are verified geometrically against the matched entries' stored scene structure and re-ranked
(``vpr.runtime.recognizer``): the reply says whether the best match is ``verified`` (or why not), the
recognised ``place``, the query's pose and a calibrated ``confidence``; a query may name a ``stream``
(one robot's consecutive frames) for temporal consistency. ``--no-verify`` turns verification off (the
embedding alone). Enrollments keep the frame's scene structure (journaled with the entry), so they are
verifiable after a restart and after ``save``.
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import shutil
import signal
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils.monitor import recv_monitor_message

from vpr.runtime import default_db_path, default_model_path, default_segmenter_path
from vpr.runtime.classes import class_table_json
from vpr.runtime.confidence import StreamLimitError
from vpr.runtime.embedder import Embedder
from vpr.runtime.placedb import UnknownEntryError
from vpr.runtime.recognizer import STAGES, Recognizer
from vpr.runtime.segmenter import Segmenter
from vpr.runtime.verify import Structure
from vpr.service import protocol as P
from vpr.service.journal import DurableDB, repair_journal

log = logging.getLogger("vpr.service")
DEFAULT_BIND = P.DEFAULT_BIND
#: The ``busy`` message of a request that arrives or waits while the server stops.
SHUTTING_DOWN = "the server is shutting down; retry later"
#: The verification, localisation and confidence fields of a query reply, as ``Recognition.to_json`` has
#: them (``docs/protocol.md``).
QUERY_RESULT_FIELDS = (
    "verified",
    "reason",
    "confidence",
    "frame_confidence",
    "inliers",
    "relative_pose",
    "pose",
    "pose_views",
    "pose_sigma_m",
    "place",
    "place_from",
    "stream",
)


@dataclass(frozen=True)
class ServeConfig:
    bind: str = DEFAULT_BIND
    workers: int = 2
    k: int = 5  # matches per query when the request names no k
    onnx_threads: int = 1  # onnxruntime threads per worker
    limits: P.Limits = field(default_factory=P.Limits)
    curve_secret_file: Path | None = None  # the server's secret key file (zmq.auth format)
    curve_clients: Path | None = None  # folder of allowed client public keys (*.key)
    latency_window: int = 10_000  # requests kept for the stats percentiles
    verify: bool = True  # geometric verification of query matches (False: the embedding alone, --no-verify)
    max_queue: int = 64  # requests waiting for a worker, over all clients; more get ``busy`` at once
    max_queue_per_client: int = 8  # requests waiting for a worker from one connection; more get ``busy``
    stop_grace_s: float = 1.0  # on stop: how long the requests being worked on may take to be answered
    log_burst: int = 5  # warnings of one kind (an error code, CURVE denials) logged per log_window_s
    log_window_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("workers", "max_queue", "max_queue_per_client", "log_burst"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ServeConfig.{name} must be a positive integer, got {value!r}")
        for name in ("stop_grace_s", "log_window_s"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"ServeConfig.{name} must be a positive number of seconds, got {getattr(self, name)!r}"
                )
        if self.curve_clients is not None and self.curve_secret_file is None:
            raise ValueError(
                "--curve-clients needs --curve-secret-file (the server's secret key): without it the server "
                "would serve plaintext to anyone; give both, or neither"
            )


class RateLimitedLog:
    """At most ``burst`` log lines of each kind per ``window`` seconds; the lines held back are counted and
    reported with the next line of that kind (``... and N more like it since HH:MM:SS``), so junk traffic
    cannot grow the log without bound and nothing is hidden."""

    def __init__(self, logger: logging.Logger, burst: int, window: float) -> None:
        self.logger, self.burst, self.window = logger, burst, window
        self._lock = threading.Lock()
        self._state: dict[str, list] = {}  # kind -> [window start, lines logged in it, lines held back]

    def log(self, level: int, kind: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            state = self._state.get(kind)
            if state is None or now - state[0] >= self.window:  # a new window; what was held back stays counted
                state = self._state[kind] = [now, 0, state[2] if state else 0]
            if state[1] >= self.burst:
                state[2] += 1
                return
            held, state[1], state[2] = state[2], state[1] + 1, 0
        if held:
            msg += " (and %d more %s like it held back by the log's rate limit)"
            args = (*args, int(held), kind)
        self.logger.log(level, msg, *args)


class Service:
    """The request handler, without sockets: frames in, reply bytes out; never raises."""

    def __init__(
        self, embedder: Embedder, db: DurableDB, config: ServeConfig | None = None, segmenter: Segmenter | None = None
    ) -> None:
        self.config = config or ServeConfig()
        self.embedder, self.ddb, self.segmenter = embedder, db, segmenter
        # queries read the arrays that enroll/remove replace: the recogniser takes the journal's lock for them
        self.recognizer = Recognizer(
            embedder,
            db.db,
            k=self.config.k,
            lock=db.lock,
            segmenter=segmenter,
            verify="model" if self.config.verify else None,
        )
        self._lock = threading.Lock()
        self.log = RateLimitedLog(log, self.config.log_burst, self.config.log_window_s)
        self._counts: collections.Counter[str] = collections.Counter()
        self._latency: dict[str, collections.deque[float]] = {
            s: collections.deque(maxlen=self.config.latency_window) for s in (*STAGES, "total", "request")
        }
        self.started = time.time()

    def handle(self, frames: Sequence[bytes], peer: str = "") -> bytes:
        t0 = time.perf_counter()
        request_id = None
        op = "?"
        try:
            req = P.decode_request(frames, self.config.limits)
            request_id, op = req.id, req.op
            reply = P.encode_reply(req.id, getattr(self, f"_op_{req.op}")(req, peer))
            outcome = "ok"
        except P.ProtocolError as exc:
            request_id = request_id if exc.request_id is None else exc.request_id
            op = op if exc.op is None else exc.op
            reply, outcome = P.encode_error(request_id, exc.code, exc.message), exc.code
        except ValueError as exc:  # a value the database or graph builder refused
            reply, outcome = P.encode_error(request_id, P.BAD_FIELD, str(exc)), P.BAD_FIELD
        except Exception:  # a bug must not take the server down: log it, answer, go on
            log.exception("internal error handling op %s id %r from %s", op, request_id, peer)
            reply, outcome = P.encode_error(request_id, P.INTERNAL, "internal error; the server logged it"), P.INTERNAL
        ms = 1e3 * (time.perf_counter() - t0)
        with self._lock:
            self._counts[f"{op}:{outcome}"] += 1
            self._latency["request"].append(ms)
        if outcome == "ok":
            log.debug("op=%s id=%r peer=%s -> ok in %.1f ms", op, request_id, peer, ms)
        else:
            self.log.log(
                logging.WARNING, outcome, "op=%s id=%r peer=%s -> %s in %.1f ms", op, request_id, peer, outcome, ms
            )
        return reply

    def note_gone(self, n: int) -> None:
        """Count (and log) ``n`` requests dropped unworked because their connection closed while they waited."""
        with self._lock:
            self._counts["?:gone"] += n
        self.log.log(logging.INFO, "gone", "dropped %d waiting request(s) of a client that disconnected", n)

    def refuse(self, frames: Sequence[bytes], code: str, message: str, peer: str = "") -> bytes:
        """The error reply to a request the server does not work on (too large, ``busy``), with its id,
        counted and logged (rate-limited) like every other outcome."""
        request_id, op, _ = P.peek_header(frames, self.config.limits)
        with self._lock:
            self._counts[f"{op or '?'}:{code}"] += 1
        self.log.log(logging.WARNING, code, "op=%s id=%r peer=%s -> %s: %s", op or "?", request_id, peer, code, message)
        return P.encode_error(request_id, code, message)

    # -- ops ----------------------------------------------------------------------------------------

    def _op_ping(self, req: P.Request, peer: str) -> dict:
        return {"pong": True}

    def _op_info(self, req: P.Request, peer: str) -> dict:
        with self.ddb.lock:
            size, with_structure = len(self.ddb.db), int(self.ddb.db.has_structure.sum())
        return {
            "model_id": self.embedder.model_id,
            "embedding_dim": self.embedder.dim,
            "kmax": self.embedder.kmax,
            "classes": class_table_json(),
            "db_size": size,
            "protocol": P.PROTOCOL_VERSION,
            "segmenter_id": None if self.segmenter is None else self.segmenter.info.model_id,
            "verify": self.recognizer.verify_config is not None,
            "confidence_calibrated": self.recognizer.confidence_model is not None,
            "db_with_structure": with_structure,
        }

    def _need_labels(self, req: P.Request) -> None:
        assert req.frame is not None
        if req.frame.labels is None and self.segmenter is None:
            raise P.ProtocolError(
                P.NO_LABELS, "the frame has no labels and this server has no segmenter: send labels", req.id
            )

    def _op_query(self, req: P.Request, peer: str) -> dict:
        self._need_labels(req)
        if len(self.ddb.db) == 0:
            raise P.ProtocolError(P.NOT_FOUND, "the place database is empty: enroll frames first", req.id)
        try:  # the database part under ddb.lock
            r = self.recognizer.recognize(req.frame, req.k, stream=req.stream)
        except StreamLimitError as exc:  # a new stream while the most the recogniser keeps are live
            raise P.ProtocolError(P.TOO_LARGE, str(exc), req.id) from None
        self._record(r.timings_ms)
        out = r.to_json()
        reply = {
            "matches": out["matches"],
            "calibrated": out["calibrated"],
            "timings": out["timings_ms"],
            "num_nodes": out["num_nodes"],
            "dropped": out["dropped"],
            "labels_from": out["labels_from"],
        }
        reply |= {key: out[key] for key in QUERY_RESULT_FIELDS}
        if req.details:
            reply["details"] = r.details_json()
        return reply

    def _op_enroll(self, req: P.Request, peer: str) -> dict:
        self._need_labels(req)
        t0 = time.perf_counter()
        e, graph, timings, source = self.recognizer.embed(req.frame)
        client = str(req.header.get("client") or peer)
        entry, duplicate = self.ddb.enroll(
            e,
            req.place,
            req.pose,
            req.metadata,
            request_key=f"{client}:{req.id!r}",
            structure=Structure.of_graph(graph),  # kept for verification, across restarts and saves
        )
        timings["journal"] = 1e3 * (time.perf_counter() - t0) - sum(timings.values())
        return {
            "entry_id": entry,
            "duplicate": duplicate,
            "db_size": len(self.ddb.db),
            "timings": timings,
            "labels_from": source,
        }

    def _op_remove(self, req: P.Request, peer: str) -> dict:
        client = str(req.header.get("client") or peer)
        try:  # the request key is checked first, so a retried remove gets its first answer, not not_found
            n = self.ddb.remove(entry_ids=req.entry_ids, places=req.places, request_key=f"{client}:{req.id!r}")
        except UnknownEntryError as exc:
            raise P.ProtocolError(P.NOT_FOUND, f"{exc}; nothing removed", req.id) from None
        return {"removed": n, "db_size": len(self.ddb.db)}

    def _op_save(self, req: P.Request, peer: str) -> dict:
        path = self.ddb.save()
        return {"path": str(path), "db_size": len(self.ddb.db)}

    def _op_stats(self, req: P.Request, peer: str) -> dict:
        with self._lock:
            counts = dict(self._counts)
            lat = {s: list(v) for s, v in self._latency.items()}
        pct = {
            s: {
                "count": len(v),
                "p50": float(np.percentile(v, 50)),
                "p90": float(np.percentile(v, 90)),
                "p99": float(np.percentile(v, 99)),
            }
            for s, v in lat.items()
            if v
        }
        uptime = time.time() - self.started
        return {"requests": counts, "latency_ms": pct, "db_size": len(self.ddb.db), "uptime_s": uptime}

    def _record(self, timings: dict[str, float]) -> None:
        with self._lock:
            for s, v in timings.items():
                if s in self._latency:
                    self._latency[s].append(v)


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
        cfg = self.config
        idle: collections.deque[bytes] = collections.deque()
        queue: collections.deque[_Waiting] = collections.deque()
        per_conn: collections.Counter[tuple[int, int]] = collections.Counter()
        generation: collections.Counter[int] = collections.Counter()
        working = 0
        poller = zmq.Poller()
        for sock in (backend, frontend, monitor):
            poller.register(sock, zmq.POLLIN)

        def reply(envelope: list, frames: Sequence, code: str, message: str, why: str) -> None:
            self.skipped[why] += 1
            frontend.send_multipart([*envelope, self.service.refuse(frames, code, message, peer="broker")])

        def connection_events() -> None:
            while monitor.poll(0):
                event = recv_monitor_message(monitor)
                fd = int(event["value"])
                if event["event"] == zmq.EVENT_ACCEPTED:
                    generation[fd] += 1
                    continue
                gone = (fd, generation[fd])
                if per_conn.pop(gone, 0):
                    kept = [w for w in queue if w.conn != gone]
                    self.skipped["gone"] += len(queue) - len(kept)
                    self.service.note_gone(len(queue) - len(kept))
                    queue.clear()
                    queue.extend(kept)

        def admit(msg: list[zmq.Frame], stopping: bool) -> None:
            n = 2 if len(msg) > 1 and len(msg[1]) == 0 else 1  # REQ (and DEALER + delimiter) or bare DEALER
            envelope, frames = msg[:n], msg[n:]
            try:
                P.check_message_size(frames, cfg.limits)
            except P.ProtocolError as exc:
                return reply(envelope, frames, exc.code, exc.message, "too_large")
            if stopping:
                return reply(envelope, frames, P.BUSY, SHUTTING_DOWN, "stopping")
            fd = _source_fd(msg[0])
            conn = (fd, generation[fd])
            if len(queue) >= cfg.max_queue:
                return reply(
                    envelope,
                    frames,
                    P.BUSY,
                    f"the server's queue is full ({cfg.max_queue} requests wait); retry later",
                    "busy",
                )
            if per_conn[conn] >= cfg.max_queue_per_client:
                return reply(
                    envelope,
                    frames,
                    P.BUSY,
                    f"{cfg.max_queue_per_client} requests of this connection already wait; wait for their replies",
                    "busy",
                )
            _, _, deadline_ms = P.peek_header(frames, cfg.limits)
            deadline = None if deadline_ms is None else time.monotonic() + deadline_ms / 1e3
            queue.append(_Waiting(envelope, frames, conn, deadline))
            per_conn[conn] += 1

        def dispatch() -> None:
            nonlocal working
            while idle and queue:
                w = queue.popleft()
                per_conn[w.conn] -= 1
                if per_conn[w.conn] <= 0:
                    del per_conn[w.conn]
                if w.deadline is not None and time.monotonic() > w.deadline:
                    reply(
                        w.envelope, w.frames, P.BUSY, "deadline_ms passed before a worker was free; not done", "expired"
                    )
                    continue
                backend.send_multipart(
                    [idle.popleft(), b"", str(len(w.envelope)).encode(), *w.envelope, *w.frames], copy=False
                )
                working += 1

        def from_workers() -> None:
            nonlocal working
            while backend.poll(0):
                # [worker, b"", b"READY"] or [worker, b"", n, *client envelope, reply]
                msg = backend.recv_multipart(copy=False)
                idle.append(msg[0].bytes)
                if msg[2].bytes != b"READY":
                    working -= 1
                    frontend.send_multipart(msg[3:], copy=False)

        def from_clients(stopping: bool) -> None:
            for _ in range(1000):  # a bounded batch, so that workers' replies are not held up
                connection_events()
                try:
                    msg = frontend.recv_multipart(zmq.NOBLOCK, copy=False)
                except zmq.Again:
                    return
                try:
                    admit(msg, stopping)
                except Exception:  # a bug must not take the broker (and so the server) down
                    log.exception("broker: a message could not be taken in; it gets no reply")
                if not stopping:
                    dispatch()  # an idle worker starts at once, before the rest of the batch is read

        try:
            while not self._stop.is_set():
                events = dict(poller.poll(100))
                if events.get(monitor):
                    connection_events()
                if events.get(backend):
                    from_workers()
                if events.get(frontend):
                    from_clients(stopping=False)
                dispatch()
            # stopping: take no new work, answer what waits, let the workers finish what they have
            for w in queue:
                reply(w.envelope, w.frames, P.BUSY, SHUTTING_DOWN, "stopping")
            queue.clear()
            until = time.monotonic() + cfg.stop_grace_s
            while working > 0 and time.monotonic() < until:
                poller.poll(20)
                from_workers()
                from_clients(stopping=True)
            from_clients(stopping=True)
            if working:
                log.warning("stopped with %d request(s) still being worked on; they get no reply", working)
        except zmq.ZMQError as exc:  # the context was terminated under us
            log.error("broker stopped: %s", exc)
        finally:
            self._workers_stop.set()
            frontend.disable_monitor()
            frontend.close(linger=500)  # let the last replies go out
            backend.close(linger=0)
            monitor.close(linger=0)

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


def open_service(
    model: str | Path | None,
    db: str | Path | None,
    config: ServeConfig,
    segmenter: str | Path | None = None,
    class_map: str | Path | None = None,
    use_segmenter: bool = True,
) -> Service:
    """Load the model, the segmenter (the shipped one unless ``segmenter`` names another; none with
    ``use_segmenter=False``) and the (journaled) database; without ``db``, ``./places.npz`` seeded from
    the demo."""
    embedder = Embedder(model or default_model_path(), threads=config.onnx_threads)
    seg = None
    if use_segmenter:
        seg = Segmenter(segmenter or default_segmenter_path(), class_map=class_map, threads=config.onnx_threads)
    elif segmenter is not None or class_map is not None:
        raise ValueError("--no-segmenter contradicts --segmenter/--class-map; give one or the other")
    if db is None:
        db = Path("places.npz")
        if not db.exists():
            shutil.copyfile(default_db_path(), db)
            log.info("copied the shipped demo database to %s", db)
    db = Path(db)
    if not db.exists():
        log.info("%s does not exist: starting an empty database", db)
    ddb = DurableDB(db, embedder.model_id, embedder.dim)
    unverifiable = len(ddb.db) - int(ddb.db.has_structure.sum())
    if unverifiable and config.verify:
        log.info(
            "%d of the %d entries of %s keep no scene structure (enrolled without it, or a version-1 file): "
            "their matches are unverifiable",
            unverifiable,
            len(ddb.db),
            db,
        )
    return Service(embedder, ddb, config, segmenter=seg)


def _keys(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="vpr-serve keys", description="Create a CURVE key pair (zmq.auth format).")
    p.add_argument("--out", type=Path, required=True, help="folder to write NAME.key and NAME.key_secret to")
    p.add_argument("--name", required=True, help="name of the key pair, e.g. server or robot1")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    public, secret = make_keys(args.out, args.name)
    print(f"public key {public}\nsecret key {secret} (mode 0600: keep it private)")
    return 0


def _repair(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="vpr-serve repair",
        description="Repair a journal damaged before its end (vpr-serve refuses to start on one): the damaged "
        "bytes go to a quarantine file beside it, every valid record that can be kept stays. Stop the server first.",
    )
    p.add_argument("--db", type=Path, default=Path("places.npz"), help="the database whose DB.journal to repair")
    p.add_argument("--model", type=Path, help="the ONNX model the server runs (default: the shipped model)")
    args = p.parse_args(argv)
    logging.basicConfig(level="INFO", format="%(levelname)s %(name)s: %(message)s")
    try:
        embedder = Embedder(args.model or default_model_path())
        report = repair_journal(args.db, embedder.model_id, embedder.dim)
    except (ValueError, FileNotFoundError) as exc:
        print(f"vpr-serve repair: error: {exc}", file=sys.stderr)
        return 2
    if report.damaged_at is None:
        print(f"{report.journal}: no damage before its end; nothing changed")
    else:
        print(
            f"{report.journal}: {report.quarantined_bytes} bytes from offset {report.damaged_at} moved to "
            f"{report.quarantined}; {report.kept_after} valid record(s) after the damage kept, {report.cut_after} cut"
        )
    return 0


def make_keys(folder: Path, name: str) -> tuple[Path, Path]:
    """A CURVE key pair ``folder/name.key`` and ``folder/name.key_secret`` (zmq.auth format); the secret
    file is created readable by its owner only (0600), never world-readable even for a moment."""
    old = os.umask(0o077)
    try:
        public, secret = zmq.auth.create_certificates(str(folder), name)
    finally:
        os.umask(old)
    os.chmod(public, 0o644)
    os.chmod(secret, 0o600)
    return Path(public), Path(secret)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["keys"]:
        return _keys(argv[1:])
    if argv[:1] == ["repair"]:
        return _repair(argv[1:])
    p = argparse.ArgumentParser(prog="vpr-serve", description="Serve place recognition over ZeroMQ (docs/protocol.md).")
    p.add_argument("--db", type=Path, help="places.npz to serve and enroll into (default: ./places.npz from the demo)")
    p.add_argument("--model", type=Path, help="ONNX model from vpr-export (default: the shipped model)")
    p.add_argument(
        "--segmenter", type=Path, help="ONNX segmenter for frames sent without labels (default: the shipped one)"
    )
    p.add_argument("--class-map", type=Path, help="class-map JSON for a segmenter of your own (docs/segmenter.md)")
    p.add_argument(
        "--no-segmenter", action="store_true", help="load no segmenter: frames without labels get a no_labels error"
    )
    p.add_argument(
        "--no-verify",
        action="store_true",
        help='no geometric verification of query matches: the embedding alone (replies say reason "off")',
    )
    p.add_argument("--bind", default=DEFAULT_BIND, help="ZeroMQ endpoint to bind")
    p.add_argument("--workers", type=int, default=ServeConfig.workers, help="worker threads")
    p.add_argument("--curve-secret-file", type=Path, help="server secret key file: turns on CURVE encryption")
    p.add_argument("--curve-clients", type=Path, help="folder of allowed client public keys (with CURVE)")
    p.add_argument("--log-level", choices=("debug", "info", "warning"), default="info", help="logging level")
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = ServeConfig(
            bind=args.bind,
            workers=args.workers,
            curve_secret_file=args.curve_secret_file,
            curve_clients=args.curve_clients,
            verify=not args.no_verify,
        )
        service = open_service(
            args.model, args.db, config, args.segmenter, args.class_map, use_segmenter=not args.no_segmenter
        )
        server = Server(service, config)
        endpoint = server.start()
    except (ValueError, FileNotFoundError) as exc:
        print(f"vpr-serve: error: {exc}", file=sys.stderr)
        return 2
    print(f"vpr-serve: serving on {endpoint} (Ctrl-C to stop and save)", flush=True)
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    while not done.wait(0.5):
        pass
    server.stop(save=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
