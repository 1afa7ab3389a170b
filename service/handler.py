"""The request handler of ``vpr-serve``, without sockets: ``Service`` turns the frames of a request into
the bytes of its reply (protocol: ``docs/protocol.md``), counting and logging every outcome
(``RateLimitedLog``); ``open_service`` loads the model, the segmenter and the journaled database for it.
"""

from __future__ import annotations

import collections
import logging
import shutil
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vpr.runtime import default_db_path, default_model_path, default_segmenter_path
from vpr.runtime.classes import class_table_json
from vpr.runtime.confidence import StreamLimitError
from vpr.runtime.embedder import Embedder
from vpr.runtime.placedb import UnknownEntryError
from vpr.runtime.recognizer import STAGES, Recognizer
from vpr.runtime.segmenter import Segmenter
from vpr.runtime.verify import Structure
from vpr.service import protocol as P
from vpr.service.config import ServeConfig
from vpr.service.journal import DurableDB

log = logging.getLogger("vpr.service")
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
            "db_turns": list(self.ddb.db.turns),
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
            turned=self.recognizer.turned_views(graph, req.frame),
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
