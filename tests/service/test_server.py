"""vpr-serve end to end on loopback: ops, bad requests, concurrency, retries, kill -9, SIGTERM, CURVE."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.service import protocol as P
from vpr.service.client import Client, ServiceError
from vpr.service.server import ServeConfig, Server, open_service


@pytest.fixture(scope="module")
def frames(tiny_world):
    return list(open_dataset(tiny_world))


@pytest.fixture
def server(tiny_model, tiny_segmenter, tmp_path):
    cfg = ServeConfig(bind="tcp://127.0.0.1:0", workers=2)
    srv = Server(open_service(tiny_model, tmp_path / "places.npz", cfg, segmenter=tiny_segmenter), cfg)
    srv.start()
    yield srv
    srv.stop(save=False)


def _client(endpoint: str, **kw) -> Client:
    return Client(endpoint, timeout_ms=kw.pop("timeout_ms", 10000), retries=kw.pop("retries", 1), **kw)


def _send(c: Client, f, op: str = "query", **kw) -> dict:
    return getattr(c, op)(f.rgb, f.depth, f.intrinsics.as_tuple(), labels=f.labels, **kw)


def test_enrolled_frames_are_found_and_every_op_answers(server, frames):
    with _client(server.endpoint) as c:
        assert c.ping()["pong"] is True
        info = c.info()
        assert info["model_id"] == server.service.embedder.model_id and info["db_size"] == 0
        assert info["kmax"] == 50 and len(info["classes"]) == 18
        with pytest.raises(ServiceError) as exc:
            _send(c, frames[0])
        assert exc.value.code == P.NOT_FOUND  # empty database
        pose = np.eye(4)
        for i, f in enumerate(frames[:12]):
            r = _send(c, f, "enroll", place=f.meta.place, pose=pose, metadata={"i": i})
            assert r["entry_id"] == i and r["duplicate"] is False
        for i, f in enumerate(frames[:12]):
            r = _send(c, f, k=3)
            assert r["matches"][0]["entry_id"] == i and r["matches"][0]["metadata"] == {"i": i}
            assert r["matches"][0]["place"] == f.meta.place and len(r["matches"]) == 3
            assert {"graph", "embed", "query"} <= set(r["timings"])
        assert c.remove(places=[frames[0].meta.place])["removed"] >= 1
        with pytest.raises(ServiceError) as exc:
            c.remove(entry_ids=[999])
        assert exc.value.code == P.NOT_FOUND
        stats = c.stats()
        assert stats["requests"]["enroll:ok"] == 12 and stats["latency_ms"]["embed"]["count"] == 12
        saved = c.save()
        assert Path(saved["path"]).is_file() and PlaceDB.load(saved["path"]).summary()["entries"] == saved["db_size"]


def test_frames_without_labels_are_segmented_by_the_server(server, frames):
    f = frames[6]
    with _client(server.endpoint) as c:
        assert c.info()["segmenter_id"] == server.service.segmenter.info.model_id
        r = c.enroll(f.rgb, f.depth, f.intrinsics.as_tuple(), place=f.meta.place)  # RGB-D only
        assert r["labels_from"] == "segmenter" and r["timings"]["segment"] > 0
        q = c.query(f.rgb, f.depth, f.intrinsics.as_tuple())
        assert q["labels_from"] == "segmenter" and q["matches"][0]["entry_id"] == r["entry_id"]
        assert q["matches"][0]["similarity"] == pytest.approx(1.0, abs=1e-4)
        assert _send(c, f)["labels_from"] == "frame"  # labels sent with the frame are used as they are


def test_without_a_segmenter_frames_without_labels_get_a_clear_error(tiny_model, tmp_path, frames):
    cfg = ServeConfig(bind="tcp://127.0.0.1:0", workers=1)
    srv = Server(open_service(tiny_model, tmp_path / "places.npz", cfg, use_segmenter=False), cfg)
    srv.start()
    f = frames[0]
    try:
        with _client(srv.endpoint) as c:
            with pytest.raises(ServiceError) as exc:
                c.query(f.rgb, f.depth, f.intrinsics.as_tuple())
            assert exc.value.code == P.NO_LABELS and "labels" in exc.value.message
            assert c.info()["segmenter_id"] is None
    finally:
        srv.stop(save=False)
    with pytest.raises(ValueError, match="--no-segmenter contradicts"):
        open_service(tiny_model, tmp_path / "p.npz", cfg, segmenter=tmp_path / "s.onnx", use_segmenter=False)


def test_a_retried_enrolment_is_not_enrolled_twice(server, frames):
    f = frames[3]
    with _client(server.endpoint, client_id="robot-7") as c:
        msg = P.encode_request(
            "enroll",
            41,
            rgb=f.rgb,
            depth=f.depth,
            labels=f.labels,
            intrinsics=list(f.intrinsics.as_tuple()),
            place=2,
            client="robot-7",
        )
        first, again = c.send_frames(msg), c.send_frames(msg)
    assert first["ok"] and again["ok"] and again["entry_id"] == first["entry_id"] and again["duplicate"] is True
    assert len(server.service.ddb.db) == 1
    with _client(server.endpoint, client_id="robot-7") as c:  # a retried remove gets its first answer
        msg = P.encode_request("remove", 42, entry_ids=[first["entry_id"]], client="robot-7")
        first_rm, again_rm = c.send_frames(msg), c.send_frames(msg)
    assert first_rm["ok"] and again_rm["ok"] and again_rm["removed"] == first_rm["removed"] == 1


def test_bad_requests_get_error_replies_and_the_server_goes_on(server, frames):
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.RCVTIMEO, 10000)
    s.connect(server.endpoint)
    cases = [
        [b"not json"],
        [json.dumps({"v": 1, "op": "query", "id": 1}).encode()],
        [json.dumps({"v": 2, "op": "ping", "id": 1}).encode()],
        [json.dumps({"v": 1, "op": "fly", "id": 1}).encode()],
        [json.dumps({"v": 1, "op": "ping", "id": 1}).encode(), b"extra"],
        [
            json.dumps(
                {
                    "v": 1,
                    "op": "query",
                    "id": 5,
                    "intrinsics": [1, 1, 1, 1],
                    "arrays": [{"name": "rgb", "encoding": "raw", "dtype": "uint8", "shape": [100000, 100000, 3]}],
                }
            ).encode(),
            b"x",
        ],
    ]
    for frames_ in cases:
        s.send_multipart(frames_)
        reply = json.loads(s.recv())
        assert reply["ok"] is False and reply["error"]["code"] in P.ERROR_CODES
    s.close()
    with _client(server.endpoint) as c:
        assert c.ping()["pong"] is True


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.binary(max_size=64), min_size=1, max_size=4))
def test_fuzzed_messages_each_get_one_error_reply(server, junk):
    s = zmq.Context.instance().socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.RCVTIMEO, 10000)
    s.connect(server.endpoint)
    try:
        s.send_multipart(junk)
        reply = json.loads(s.recv())
    finally:
        s.close()
    assert reply["ok"] is False or reply.get("pong") is True


def test_concurrent_clients_each_get_their_own_answers(server, frames):
    with _client(server.endpoint) as c:
        for f in frames[:8]:
            _send(c, f, "enroll", place=f.meta.place)
    errors: list[str] = []

    def run(offset: int) -> None:
        with _client(server.endpoint) as c:
            for j in range(10):
                i = (offset + j) % 8
                r = _send(c, frames[i], k=1)
                if r["matches"][0]["entry_id"] != i:
                    errors.append(f"client {offset} asked for frame {i}, got entry {r['matches'][0]['entry_id']}")

    threads = [threading.Thread(target=run, args=(o,)) for o in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors and not any(t.is_alive() for t in threads)


def test_a_client_gives_up_after_bounded_retries():
    port = _free_port()  # nobody listens there
    t0 = time.monotonic()
    with Client(f"tcp://127.0.0.1:{port}", timeout_ms=150, retries=2) as c:
        with pytest.raises(TimeoutError, match="3 tries"):
            c.ping()
    assert time.monotonic() - t0 < 5


def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def _spawn(model: Path, db: Path, port: int) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "vpr.service.server",
        "--db",
        str(db),
        "--model",
        str(model),
        "--bind",
        f"tcp://127.0.0.1:{port}",
        "--log-level",
        "warning",
        "--no-segmenter",
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_up(port: int) -> None:
    with Client(f"tcp://127.0.0.1:{port}", timeout_ms=500, retries=40) as c:
        c.ping()


def test_acknowledged_enrolments_survive_kill_9(tiny_model, frames, tmp_path):
    db, port = tmp_path / "places.npz", _free_port()
    proc = _spawn(tiny_model, db, port)
    acked: list[int] = []
    try:
        _wait_up(port)
        with _client(f"tcp://127.0.0.1:{port}", timeout_ms=3000, retries=0) as c:
            for i in range(20):
                f = frames[i % len(frames)]
                acked.append(_send(c, f, "enroll", place=f.meta.place)["entry_id"])
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not db.exists()  # never saved: everything is in the journal
    proc = _spawn(tiny_model, db, port)
    try:
        _wait_up(port)
        with _client(f"tcp://127.0.0.1:{port}") as c:
            assert c.info()["db_size"] == len(acked) == 20
        proc.send_signal(signal.SIGTERM)  # a clean stop saves
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    saved = PlaceDB.load(db)
    assert sorted(saved.entry_ids.tolist()) == sorted(acked)


def test_curve_lets_only_allowed_clients_in(tiny_model, frames, tmp_path):
    import zmq.auth

    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    keys.mkdir()
    allowed.mkdir()
    zmq.auth.create_certificates(str(keys), "server")
    zmq.auth.create_certificates(str(keys), "robot")
    zmq.auth.create_certificates(str(keys), "stranger")
    os.replace(keys / "robot.key", allowed / "robot.key")
    cfg = ServeConfig(
        bind="tcp://127.0.0.1:0", workers=1, curve_secret_file=keys / "server.key_secret", curve_clients=allowed
    )
    srv = Server(open_service(tiny_model, tmp_path / "places.npz", cfg, use_segmenter=False), cfg)
    endpoint = srv.start()
    try:
        with Client(endpoint, timeout_ms=5000, curve=(keys / "server.key", keys / "robot.key_secret")) as c:
            assert c.ping()["pong"] is True
        stranger = (keys / "server.key", keys / "stranger.key_secret")
        with Client(endpoint, timeout_ms=300, retries=1, curve=stranger) as c:
            with pytest.raises(TimeoutError):
                c.ping()
        with Client(endpoint, timeout_ms=300, retries=0) as c, pytest.raises(TimeoutError):
            c.ping()  # no CURVE at all: nothing
    finally:
        srv.stop(save=False)


def test_vpr_query_sends_a_dataset_and_vpr_serve_makes_keys(server, frames, tiny_world, tmp_path, capsys):
    from vpr.service.query_cli import main as query_main
    from vpr.service.server import main as serve_main

    with _client(server.endpoint) as c:
        for f in frames:
            if f.meta.condition == "day" and f.meta.camera == "forward":
                _send(c, f, "enroll", place=f.meta.place)
    argv = [str(tiny_world), "--connect", server.endpoint, "--condition", "day", "--camera", "forward", "--json"]
    assert query_main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["queries"] == 8 and summary["recall@1"] == 1.0  # its own frames
    assert query_main(["--connect", server.endpoint, "--info", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["db_size"] == 8
    assert (
        query_main(["--connect", f"tcp://127.0.0.1:{_free_port()}", "--ping", "--timeout-ms", "100", "--retries", "0"])
        == 3
    )
    assert "no reply" in capsys.readouterr().err
    assert serve_main(["keys", "--out", str(tmp_path / "k"), "--name", "robot"]) == 0
    assert (tmp_path / "k" / "robot.key").is_file() and (tmp_path / "k" / "robot.key_secret").is_file()


def test_vpr_query_sends_image_files(server, frames, tmp_path, capsys):
    import cv2

    from vpr.service.query_cli import main as query_main

    f = frames[5]
    with _client(server.endpoint) as c:
        _send(c, f, "enroll", place=f.meta.place)
    mm = np.where(np.isfinite(f.depth), np.round(f.depth * 1000.0), 0).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "rgb.png"), f.rgb[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "depth.png"), mm)
    cv2.imwrite(str(tmp_path / "labels.png"), f.labels)
    intr = ",".join(str(v) for v in f.intrinsics.as_tuple())
    files = ["--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png"), "--intrinsics", intr]
    assert query_main(["--connect", server.endpoint, *files, "--labels", str(tmp_path / "labels.png")]) == 0
    best = json.loads(capsys.readouterr().out)["matches"][0]
    assert best["place"] == f.meta.place and best["similarity"] > 0.99  # millimetre depth: nearly the same graph
    assert query_main(["--connect", server.endpoint, *files[:4], "--intrinsics", "1,2"]) == 2
    assert "fx,fy,cx,cy" in capsys.readouterr().err
    assert query_main(["--connect", server.endpoint, *files]) == 0  # no labels: the server segments the RGB
    assert json.loads(capsys.readouterr().out)["labels_from"] == "segmenter"


def test_a_slow_request_does_not_hold_up_the_others(server, frames, monkeypatch):
    release = threading.Event()
    original = server.service._op_query

    def slow_query(req, peer):
        release.wait(10)  # a request that takes long (a huge frame, a slow disk)
        return original(req, peer)

    monkeypatch.setattr(server.service, "_op_query", slow_query)
    with _client(server.endpoint) as c:
        _send(c, frames[0], "enroll", place=frames[0].meta.place)
    done: list[dict] = []
    t = threading.Thread(target=lambda: done.append(_send(_client(server.endpoint), frames[0])))
    t.start()
    time.sleep(0.3)  # the query now occupies one of the two workers
    t0 = time.monotonic()
    with _client(server.endpoint) as c:
        assert c.ping()["pong"] is True and c.info()["db_size"] == 1
    assert time.monotonic() - t0 < 2.0 and not done  # answered by the other worker meanwhile
    release.set()
    t.join(timeout=30)
    assert done and done[0]["matches"][0]["entry_id"] == 0
