"""vpr-serve under abuse (issue 16's reproductions, D1-D9): retries keyed on the client, bounded messages,
backpressure, requests of gone clients skipped, a clean stop, no reply takeover, CURVE failing closed,
secret keys private, logs that name the request and do not flood."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

from vpr.runtime.readers import open_dataset
from vpr.service import protocol as P
from vpr.service import server as server_module
from vpr.service.broker import Server
from vpr.service.client import Client
from vpr.service.config import ServeConfig
from vpr.service.handler import open_service
from vpr.service.server import make_keys

from .test_server import _free_port, _spawn, _wait_up


@pytest.fixture(scope="module")
def frames(tiny_world):
    return list(open_dataset(tiny_world))


class Gate:
    """Makes ``ping`` block until ``open()``: a worker held busy, so that requests queue up."""

    def __init__(self, service) -> None:
        self.event, self.calls, self._original = threading.Event(), 0, service._op_ping
        service._op_ping = self._ping

    def _ping(self, req, peer):
        self.calls += 1
        assert self.event.wait(20)
        return self._original(req, peer)

    def open(self) -> None:
        self.event.set()


@contextlib.contextmanager
def _gated(tiny_model, tmp_path, **kw):
    """A server whose ``ping`` waits for its ``Gate``; stopped (and the gate opened) afterwards."""
    srv = _server(tiny_model, tmp_path, **kw)
    gate = Gate(srv.service)
    try:
        yield srv, gate
    finally:
        gate.open()
        srv.stop(save=False)


def _server(tiny_model, tmp_path, **kw) -> Server:
    cfg = ServeConfig(bind="tcp://127.0.0.1:0", **({"workers": 1} | kw))
    srv = Server(open_service(tiny_model, tmp_path / "places.npz", cfg, use_segmenter=False), cfg)
    srv.start()
    return srv


def _dealer(endpoint: str, identity: bytes | None = None) -> zmq.Socket:
    s = zmq.Context.instance().socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    if identity is not None:
        s.setsockopt(zmq.IDENTITY, identity)
    s.connect(endpoint)
    return s


def _send(sock: zmq.Socket, op: str, rid, **fields) -> None:
    sock.send_multipart([b"", *P.encode_request(op, rid, **fields)])


def _replies(sock: zmq.Socket, n: int, timeout_s: float = 10.0) -> list[dict]:
    """Up to ``n`` replies that arrive within ``timeout_s`` seconds."""
    out, until = [], time.monotonic() + timeout_s
    while len(out) < n and sock.poll(max(1, int(1e3 * (until - time.monotonic())))):
        msg = sock.recv_multipart()
        assert msg[0] == b""
        out.append(P.decode_reply(msg[1]))
    return out


def _wait_for(cond, timeout_s: float = 10.0) -> bool:
    until = time.monotonic() + timeout_s
    while time.monotonic() < until:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


# ---------------------------------------------------------------------------------------------- D1


def test_retries_are_keyed_on_the_client_so_four_senders_of_one_id_are_all_stored(tiny_model, tmp_path, frames):
    srv = _server(tiny_model, tmp_path, workers=2)
    try:
        f = frames[0]
        frame = {"rgb": f.rgb, "depth": f.depth, "labels": f.labels, "intrinsics": list(f.intrinsics.as_tuple())}
        out: list[dict] = []

        def robot(i: int) -> None:
            with Client(srv.endpoint, timeout_ms=10000, client_id=f"robot-{i}") as c:
                out.append(c.send_frames(P.encode_request("enroll", 100, **frame, place=i, client=f"robot-{i}")))

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert len(out) == 4 and all(r["ok"] and r["duplicate"] is False for r in out)
        assert len(srv.service.ddb.db) == 4
        with Client(srv.endpoint, timeout_ms=10000) as c:  # a retry of one of them is recognised
            again = c.send_frames(P.encode_request("enroll", 100, **frame, place=2, client="robot-2"))
            assert again["duplicate"] is True and len(srv.service.ddb.db) == 4
        bare = P.encode_request("enroll", 8, **frame, place=1, client="x")
        header = json.loads(bare[0])
        del header["client"]
        with Client(srv.endpoint, timeout_ms=10000) as c:
            r = c.send_frames([json.dumps(header).encode(), *bare[1:]])
            rm = c.send_frames([b'{"v": 1, "op": "remove", "id": 9, "entry_ids": [0]}'])
        assert r["error"]["code"] == P.BAD_FIELD and "enroll needs 'client'" in r["error"]["message"]
        assert rm["error"]["code"] == P.BAD_FIELD and "remove needs 'client'" in rm["error"]["message"]
        assert len(srv.service.ddb.db) == 4
    finally:
        srv.stop(save=False)


# ---------------------------------------------------------------------------------------------- D3, D4


def test_curve_clients_without_a_secret_key_refuses_to_start(tiny_model, tmp_path, capsys):
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    with pytest.raises(ValueError, match="--curve-clients needs --curve-secret-file"):
        ServeConfig(curve_clients=allowed)
    args = ["--db", str(tmp_path / "p.npz"), "--model", str(tiny_model), "--no-segmenter"]
    assert server_module.main([*args, "--curve-clients", str(allowed), "--bind", "tcp://127.0.0.1:0"]) == 2
    assert "would serve plaintext" in capsys.readouterr().err


def test_secret_keys_are_written_private_and_a_readable_one_is_refused(tiny_model, tmp_path, capsys):
    assert server_module.main(["keys", "--out", str(tmp_path / "k"), "--name", "server"]) == 0
    secret, public = tmp_path / "k" / "server.key_secret", tmp_path / "k" / "server.key"
    assert secret.stat().st_mode & 0o777 == 0o600 and public.stat().st_mode & 0o777 == 0o644
    make_keys(tmp_path / "k", "robot")
    allowed = tmp_path / "allowed"
    allowed.mkdir()
    os.replace(tmp_path / "k" / "robot.key", allowed / "robot.key")
    os.chmod(secret, 0o644)
    cfg = ServeConfig(bind="tcp://127.0.0.1:0", workers=1, curve_secret_file=secret, curve_clients=allowed)
    srv = Server(open_service(tiny_model, tmp_path / "places.npz", cfg, use_segmenter=False), cfg)
    with pytest.raises(ValueError, match=r"others may read it \(mode 0644\); run chmod 600"):
        srv.start()
    srv.service.ddb.close()


def test_curve_denials_are_logged_at_info_with_the_peer_address(tiny_model, tmp_path, caplog):
    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    keys.mkdir()
    allowed.mkdir()
    for name in ("server", "stranger"):
        make_keys(keys, name)
    srv = _server(tiny_model, tmp_path, curve_secret_file=keys / "server.key_secret", curve_clients=allowed)
    try:
        with caplog.at_level(logging.INFO, logger="vpr.service"):
            with Client(
                srv.endpoint, timeout_ms=300, retries=0, curve=(keys / "server.key", keys / "stranger.key_secret")
            ) as c:
                with pytest.raises(TimeoutError):
                    c.ping()
            assert _wait_for(lambda: any("CURVE: refused" in r.getMessage() for r in caplog.records), 5)
        [line] = [r for r in caplog.records if "CURVE: refused" in r.getMessage()][:1]
        assert line.levelno == logging.INFO and "from 127.0.0.1" in line.getMessage()
    finally:
        srv.stop(save=False)


# ---------------------------------------------------------------------------------------------- D5


def test_a_message_is_bounded_as_a_whole_and_each_frame_at_the_transport(tiny_model, tmp_path):
    limits = P.Limits(max_message_bytes=6000, max_header_bytes=1000, max_pixels=1000)
    assert limits.max_frame_bytes == 4000
    srv = _server(tiny_model, tmp_path, limits=limits)
    try:
        sock = _dealer(srv.endpoint)
        header = b'{"v": 1, "op": "query", "id": "big"}'
        sock.send_multipart([b"", header, b"x" * 3000, b"x" * 3000, b"x" * 100])  # frames fit, the whole does not
        [r] = _replies(sock, 1)
        assert (r["id"], r["error"]["code"]) == ("big", P.TOO_LARGE) and "6" in r["error"]["message"]
        sock.send_multipart([b"", header, *[b"x"] * 5])  # too many frames
        [r] = _replies(sock, 1)
        assert r["error"]["code"] == P.TOO_LARGE and "6 frames, the limit is 4" in r["error"]["message"]
        sock.send_multipart([b"", header, b"x" * 5000])  # one frame over max_frame_bytes: ZeroMQ drops the peer
        assert _replies(sock, 1, timeout_s=0.5) == []
        sock.close()
        with Client(srv.endpoint, timeout_ms=5000) as c:
            assert c.ping()["pong"] is True  # and the server goes on
    finally:
        srv.stop(save=False)


# ---------------------------------------------------------------------------------------------- D6


def test_beyond_the_queue_requests_get_busy_at_once_and_every_request_one_reply(tiny_model, tmp_path):
    with _gated(tiny_model, tmp_path, max_queue=6, max_queue_per_client=4) as (srv, gate):
        a, b = _dealer(srv.endpoint), _dealer(srv.endpoint)
        _send(a, "ping", 0)
        assert _wait_for(lambda: gate.calls == 1)  # the first one at the worker (held) before the others come
        for i in range(1, 20):
            _send(a, "ping", i)
        # one at the worker, four queued: the other fifteen are answered now, while the worker waits
        busy = _replies(a, 15, timeout_s=5)
        assert len(busy) == 15 and {r["error"]["code"] for r in busy} == {P.BUSY}
        assert {r["id"] for r in busy} == set(range(5, 20))
        for i in range(4):
            _send(b, "ping", 100 + i)
        # the queue holds six over all: two of b's fit, two are busy
        busy_b = _replies(b, 2, timeout_s=5)
        assert [r["error"]["code"] for r in busy_b] == [P.BUSY] * 2 and "queue is full" in busy_b[0]["error"]["message"]
        gate.open()
        served = _replies(a, 5) + _replies(b, 2)
        assert all(r["ok"] for r in served) and {r["id"] for r in served} == {0, 1, 2, 3, 4, 100, 101}
        assert _replies(a, 1, timeout_s=0.3) == [] and _replies(b, 1, timeout_s=0.3) == []  # one reply each


def test_requests_of_a_client_that_left_are_not_worked_on(tiny_model, tmp_path):
    with _gated(tiny_model, tmp_path) as (srv, gate):
        a = _dealer(srv.endpoint)
        for i in range(5):
            _send(a, "ping", i)
        assert _wait_for(lambda: gate.calls == 1)
        time.sleep(0.2)  # the other four reach the queue
        a.close()
        assert _wait_for(lambda: srv.skipped["gone"] == 4)
        gate.open()
        with Client(srv.endpoint, timeout_ms=5000) as c:
            assert c.ping()["pong"] is True
        assert gate.calls == 2  # the first one, and this one
        assert srv.service._counts["?:gone"] == 4


def test_a_request_whose_deadline_passed_in_the_queue_gets_busy_without_being_done(tiny_model, tmp_path):
    with _gated(tiny_model, tmp_path) as (srv, gate):
        a = _dealer(srv.endpoint)
        _send(a, "ping", "first")
        _send(a, "ping", "late", deadline_ms=50)
        _send(a, "ping", "patient", deadline_ms=60_000)
        time.sleep(0.3)
        gate.open()
        replies = {r["id"]: r for r in _replies(a, 3)}
        assert replies["first"]["ok"] and replies["patient"]["ok"]
        assert (
            replies["late"]["error"]["code"] == P.BUSY and "deadline_ms passed" in replies["late"]["error"]["message"]
        )
        assert gate.calls == 2
        with Client(srv.endpoint, timeout_ms=5000) as c:
            r = c.send_frames([b'{"v": 1, "op": "ping", "id": 1, "deadline_ms": 0}'])
        assert r["error"]["code"] == P.BAD_FIELD and "'deadline_ms' must be an integer from 1" in r["error"]["message"]


# ---------------------------------------------------------------------------------------------- D7


def test_stop_answers_every_request_in_hand(tiny_model, tmp_path):
    srv = _server(tiny_model, tmp_path)
    gate = Gate(srv.service)
    a = _dealer(srv.endpoint)
    for i in range(8):
        _send(a, "ping", i)
    assert _wait_for(lambda: gate.calls == 1)
    time.sleep(0.2)
    threading.Timer(0.3, gate.open).start()  # the request at the worker finishes during the stop
    t0 = time.monotonic()
    srv.stop(save=False)
    took = time.monotonic() - t0
    replies = _replies(a, 8, timeout_s=3)
    assert len(replies) == 8 and sorted(r["id"] for r in replies) == list(range(8))
    assert replies[-1]["ok"] or any(r["ok"] for r in replies)  # the one in hand was done
    assert sum(r["ok"] for r in replies) == 1
    assert all("shutting down" in r["error"]["message"] for r in replies if not r["ok"])
    assert took < 5


def test_sigterm_under_load_answers_every_request_and_exits(tiny_model, frames, tmp_path):
    db, port = tmp_path / "places.npz", _free_port()
    proc = _spawn(tiny_model, db, port)
    try:
        _wait_up(port)
        f = frames[0]
        with Client(f"tcp://127.0.0.1:{port}", timeout_ms=5000) as c:
            c.enroll(f.rgb, f.depth, f.intrinsics.as_tuple(), labels=f.labels, place=0)
        a = _dealer(f"tcp://127.0.0.1:{port}")
        query = P.encode_request(
            "query", 0, rgb=f.rgb, depth=f.depth, labels=f.labels, intrinsics=f.intrinsics.as_tuple()
        )
        for i in range(40):
            a.send_multipart([b"", json.dumps(json.loads(query[0]) | {"id": i}).encode(), *query[1:]])
        time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        replies = _replies(a, 40, timeout_s=10)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert sorted(r["id"] for r in replies) == list(range(40))  # every request answered: done or busy
    assert all(r["ok"] or r["error"]["code"] == P.BUSY for r in replies)


# ---------------------------------------------------------------------------------------------- D8


def test_a_second_peer_claiming_a_routing_id_gets_nothing_of_its_replies(tiny_model, tmp_path):
    with _gated(tiny_model, tmp_path) as (srv, gate):
        victim = _dealer(srv.endpoint, identity=b"robot-1")
        _send(victim, "ping", "mine")
        assert _wait_for(lambda: gate.calls == 1)
        thief = _dealer(srv.endpoint, identity=b"robot-1")
        _send(thief, "ping", "theirs")
        time.sleep(0.2)
        gate.open()
        assert [r["id"] for r in _replies(victim, 1)] == ["mine"]
        assert _replies(thief, 1, timeout_s=0.5) == []


# ---------------------------------------------------------------------------------------------- D9


def test_refused_requests_are_logged_with_their_op_and_id_and_junk_does_not_flood_the_log(tiny_model, tmp_path, caplog):
    srv = _server(tiny_model, tmp_path, log_burst=3, log_window_s=0.5)
    try:
        with caplog.at_level(logging.WARNING, logger="vpr.service"), Client(srv.endpoint, timeout_ms=5000) as c:
            r = c.send_frames([b'{"v": 1, "op": "query", "id": "bad-1", "k": 0}'])
            assert r["error"]["code"] == P.BAD_FIELD
            assert _wait_for(lambda: any("id='bad-1'" in m.getMessage() for m in caplog.records), 5)
            assert any("op=query id='bad-1'" in m.getMessage() for m in caplog.records)
            caplog.clear()
            for i in range(50):
                c.send_frames([json.dumps({"v": 2, "op": "ping", "id": i}).encode()])
            lines = [m.getMessage() for m in caplog.records if "bad_version" in m.getMessage()]
            assert len(lines) <= 3
            time.sleep(0.6)
            c.send_frames([b'{"v": 2, "op": "ping", "id": "after"}'])
            last = [m.getMessage() for m in caplog.records if "bad_version" in m.getMessage()][-1]
        assert f"and {50 - len(lines)} more bad_version like it" in last and "'after'" in last
        assert srv.service._counts["ping:bad_version"] == 51  # counted, all of them
    finally:
        srv.stop(save=False)


def test_the_limits_and_the_new_fields_are_in_the_protocol_doc():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    for words in ("deadline_ms", "max_frames", "max_queue_per_client", "busy", "handover", "vpr-serve repair"):
        assert words in doc, words


def test_the_minimal_client_in_the_doc_enrols_once_across_retries_and_queries(tiny_model, tmp_path, frames):
    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    code = doc.split("## A minimal Python client", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    srv = _server(tiny_model, tmp_path, workers=2)
    try:
        ns: dict = {"__name__": "minimal_client"}
        exec(compile(code, "docs/protocol.md", "exec"), ns)
        ns["ENDPOINT"] = srv.endpoint
        f = frames[0]
        depth_mm = np.nan_to_num(f.depth * 1000).astype(np.uint16)
        first = ns["enroll"](f.rgb, depth_mm, f.labels, f.intrinsics.as_tuple(), place=3, request_id="e1")
        again = ns["enroll"](f.rgb, depth_mm, f.labels, f.intrinsics.as_tuple(), place=3, request_id="e1")
        assert first["duplicate"] is False and again["duplicate"] is True and again["entry_id"] == first["entry_id"]
        reply = ns["query"](f.rgb, depth_mm, f.labels, f.intrinsics.as_tuple(), k=1)
        assert reply["matches"][0]["place"] == 3 and len(srv.service.ddb.db) == 1
    finally:
        srv.stop(save=False)


def test_the_client_backs_off_and_retries_a_busy_reply(tiny_model, tmp_path):
    with _gated(tiny_model, tmp_path, max_queue=1, max_queue_per_client=1) as (srv, gate):
        a = _dealer(srv.endpoint)
        _send(a, "ping", "holds the worker")
        _send(a, "ping", "holds the queue")
        assert _wait_for(lambda: gate.calls == 1)
        # The queue moves once the client has been answered busy (not after a fixed delay, which a loaded
        # machine can outlast before the client's first request arrives).
        threading.Thread(
            target=lambda: _wait_for(lambda: srv.service._counts["info:busy"] >= 1) and gate.open(), daemon=True
        ).start()
        with Client(srv.endpoint, timeout_ms=5000, retries=5) as c:
            assert c.info()["db_size"] == 0  # busy at first, served once the queue moved
        assert srv.service._counts["info:busy"] >= 1 and srv.service._counts["info:ok"] == 1


def test_a_server_bound_in_process_serves_too(tiny_model, tmp_path):
    cfg = ServeConfig(bind=f"inproc://vpr-test-{os.getpid()}", workers=1)
    srv = Server(open_service(tiny_model, tmp_path / "places.npz", cfg, use_segmenter=False), cfg)
    srv.start()
    try:
        with Client(srv.endpoint, timeout_ms=5000) as c:  # inproc messages have no source socket
            assert c.ping()["pong"] is True and c.info()["db_size"] == 0
    finally:
        srv.stop(save=False)
