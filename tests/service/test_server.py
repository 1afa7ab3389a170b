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

from vpr.runtime.confidence import StreamConfig, Streams
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.runtime.recognizer import STAGES
from vpr.runtime.verify import REASONS
from vpr.service import protocol as P
from vpr.service import server as server_module
from vpr.service.broker import Server
from vpr.service.client import Client, ServiceError
from vpr.service.config import ServeConfig
from vpr.service.handler import QUERY_RESULT_FIELDS, open_service

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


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
    keys, allowed = tmp_path / "keys", tmp_path / "allowed"
    keys.mkdir()
    allowed.mkdir()
    server_module.make_keys(keys, "server")
    server_module.make_keys(keys, "robot")
    server_module.make_keys(keys, "stranger")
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


# ---------------------------------------------------------------------------------------------- verification


def _is_pose(value) -> bool:
    return isinstance(value, list) and len(value) == 4 and all(len(r) == 4 for r in value)


def _check_verification_fields(r: dict, verify: bool = True) -> None:
    """The reply fields verification adds, with their documented types."""
    assert set(QUERY_RESULT_FIELDS) <= set(r)
    assert isinstance(r["verified"], bool) and isinstance(r["inliers"], int) and r["inliers"] >= 0
    assert r["reason"] is None if r["verified"] else r["reason"] in (*REASONS, "off")
    assert (r["reason"] == "off") is (not verify)
    for key in ("confidence", "frame_confidence"):
        assert r[key] is None or (isinstance(r[key], float) and 0.0 <= r[key] <= 1.0)
    assert r["relative_pose"] is None or _is_pose(r["relative_pose"])
    assert r["pose"] is None or _is_pose(r["pose"])
    if not r["verified"]:
        assert r["relative_pose"] is None and r["pose"] is None
    assert isinstance(r["place"], int) and r["place_from"] in ("pose", "match")
    assert r["stream"] is None or (isinstance(r["stream"]["name"], str) and isinstance(r["stream"]["agreeing"], int))
    assert set(STAGES) | {"total"} <= set(r["timings"])
    for m in r["matches"]:
        if verify:
            assert isinstance(m["verified"], bool) and isinstance(m["inliers"], int)
            assert m["reason"] is None if m["verified"] else m["reason"] in REASONS
        else:
            assert m["verified"] is None and m["inliers"] is None and m["reason"] is None


def test_query_replies_say_whether_the_match_is_verified_and_where_the_camera_is(server, frames):
    with _client(server.endpoint) as c:
        for i, f in enumerate(frames[:12]):
            _send(c, f, "enroll", place=f.meta.place, pose=f.pose, metadata={"i": i})
        info = c.info()
        assert info["verify"] is True and info["db_with_structure"] == 12
        assert info["confidence_calibrated"] is (server.service.recognizer.confidence_model is not None)
        replies = [_send(c, f, k=3) for f in frames[:12]]
        detailed = _send(c, frames[4], k=3, details=True)
    doc = DOC.read_text()
    for f, r in zip(frames[:12], replies, strict=True):
        _check_verification_fields(r)
        assert "details" not in r and r["stream"] is None
        assert r["reason"] != "unverifiable"  # enrolled through the service: the entries keep their structure
        assert r["place"] == f.meta.place  # its own frame
        for key in r:
            assert f"`{key}`" in doc, f"the reply field {key!r} is not in docs/protocol.md"
        for key in r["matches"][0]:
            assert f'"{key}"' in doc, f"the match field {key!r} is not in docs/protocol.md"
        if r["verified"]:
            assert r["matches"][0]["verified"] is True and r["inliers"] >= 4
            # the query is the enrolled frame itself: it is where that entry's camera was (to within what
            # same-class blobs near each other let the fit pull)
            rel = np.array(r["relative_pose"])
            np.testing.assert_allclose(rel[:3, :3] @ rel[:3, :3].T, np.eye(3), atol=1e-6)
            np.testing.assert_allclose(rel, np.eye(4), atol=0.3)
            np.testing.assert_allclose(np.array(r["pose"])[:3, 3], f.pose[:3, 3], atol=0.3)
            assert r["place_from"] == "pose"
    assert sum(r["verified"] for r in replies) >= 6, [r["reason"] for r in replies]
    _check_verification_fields(detailed)
    d = detailed["details"]
    assert set(d) == {"query", "match", "inlier_pairs", "outlier_pairs"}
    assert len(d["query"]["labels"]) == len(d["query"]["boxes"]) > 0
    assert all(len(b) == 4 for b in d["query"]["boxes"]) and d["match"] is not None
    assert len(d["inlier_pairs"]) >= detailed["inliers"]
    for q, m in d["inlier_pairs"] + d["outlier_pairs"]:
        assert 0 <= q < len(d["query"]["labels"]) and 0 <= m < len(d["match"]["labels"])


def test_a_stream_is_echoed_and_its_consecutive_frames_agree(server, frames):
    with _client(server.endpoint) as c:
        for f in frames[:4]:
            _send(c, f, "enroll", place=f.meta.place, pose=f.pose)
        f = frames[2]
        got = [_send(c, f, stream="robot-1")["stream"] for _ in range(3)]
        assert got == [{"name": "robot-1", "agreeing": n} for n in range(3)]
        assert _send(c, f, stream="robot-2")["stream"] == {"name": "robot-2", "agreeing": 0}  # streams are apart
        assert _send(c, f, stream="robot-1")["stream"] == {"name": "robot-1", "agreeing": 3}
        assert _send(c, f)["stream"] is None


def test_bad_stream_names_get_bad_field_and_the_stream_limit_too_large(server, frames):
    f = frames[0]
    with _client(server.endpoint) as c:
        _send(c, f, "enroll", place=f.meta.place)
        with pytest.raises(ValueError, match="'stream' is a string of 65 characters"):
            _send(c, f, stream="s" * 65)  # the client checks what it sends
        valid = P.encode_request(
            "query", 1, rgb=f.rgb, depth=f.depth, labels=f.labels, intrinsics=list(f.intrinsics.as_tuple())
        )
        header = json.loads(valid[0])
        for field, value in (("stream", "s" * 65), ("stream", 5), ("stream", ""), ("details", "yes")):
            reply = c.send_frames([json.dumps(header | {field: value}).encode(), *valid[1:]])
            assert reply["ok"] is False and reply["error"]["code"] == P.BAD_FIELD
            assert f"'{field}'" in reply["error"]["message"]
        assert c.send_frames([json.dumps(header | {"stream": "s" * 64}).encode(), *valid[1:]])["ok"] is True

        server.service.recognizer.streams = Streams(StreamConfig(max_streams=1))
        assert _send(c, f, stream="a")["stream"]["name"] == "a"
        with pytest.raises(ServiceError) as exc:
            _send(c, f, stream="b")
        assert exc.value.code == P.TOO_LARGE and "streams are live" in exc.value.message
        assert _send(c, f, stream="a")["stream"] == {"name": "a", "agreeing": 1}  # a live stream goes on
        assert _send(c, f)["stream"] is None  # and frames without a stream are not limited
        assert c.ping()["pong"] is True
        counts = c.stats()["requests"]
        assert counts["query:too_large"] == 1 and not any(k.endswith(":internal") for k in counts)


def test_a_server_without_verification_says_so(tiny_model, tmp_path, frames, monkeypatch):
    cfg = ServeConfig(bind="tcp://127.0.0.1:0", workers=1, verify=False)
    srv = Server(open_service(tiny_model, tmp_path / "places.npz", cfg, use_segmenter=False), cfg)
    srv.start()
    try:
        with _client(srv.endpoint) as c:
            for f in frames[:3]:
                _send(c, f, "enroll", place=f.meta.place, pose=f.pose)
            info = c.info()
            assert info["verify"] is False and info["db_with_structure"] == 3  # kept for a verifying server
            r = _send(c, frames[1], k=2, stream="robot-1", details=True)
    finally:
        srv.stop(save=False)
    _check_verification_fields(r, verify=False)
    assert (r["verified"], r["reason"], r["inliers"], r["pose"], r["relative_pose"]) == (False, "off", 0, None, None)
    assert r["place"] == r["matches"][0]["place"] == frames[1].meta.place and r["place_from"] == "match"
    assert r["confidence"] is None and r["stream"] is None and r["details"] is None
    assert r["timings"]["verify"] < 1.0

    seen: list[ServeConfig] = []

    def fake_open_service(model, db, config, *args, **kw):
        seen.append(config)
        raise ValueError("not starting in this test")

    monkeypatch.setattr(server_module, "open_service", fake_open_service)
    assert server_module.main(["--db", str(tmp_path / "x.npz"), "--no-verify"]) == 2
    assert server_module.main(["--db", str(tmp_path / "x.npz")]) == 2
    assert [cfg.verify for cfg in seen] == [False, True]


def test_entries_enrolled_through_the_service_stay_verifiable_after_a_restart_and_a_save(tiny_model, tmp_path, frames):
    db = tmp_path / "places.npz"
    cfg = ServeConfig(bind="tcp://127.0.0.1:0", workers=1)

    def serve() -> Server:
        srv = Server(open_service(tiny_model, db, cfg, use_segmenter=False), cfg)
        srv.start()
        return srv

    def ask(srv: Server) -> list[dict]:
        with _client(srv.endpoint) as c:
            assert c.info()["db_with_structure"] == 6
            return [_send(c, f, k=3) for f in frames[:6]]

    def outcome(replies: list[dict]) -> list[tuple]:
        return [(r["verified"], r["reason"], r["inliers"], r["place"], r["matches"][0]["entry_id"]) for r in replies]

    srv = serve()
    try:
        with _client(srv.endpoint) as c:
            for f in frames[:6]:
                _send(c, f, "enroll", place=f.meta.place, pose=f.pose)
        first = ask(srv)
        structures = srv.service.ddb.db.structures(range(6))
    finally:
        srv.stop(save=False)
    assert not db.exists()  # only the journal holds the entries
    assert any(r["verified"] for r in first) and not any(r["reason"] == "unverifiable" for r in first)

    srv = serve()  # journal replay
    try:
        replayed = srv.service.ddb.db.structures(range(6))
        assert outcome(ask(srv)) == outcome(first)
        with _client(srv.endpoint) as c:
            c.save()  # compaction into places.npz
    finally:
        srv.stop(save=False)
    assert PlaceDB.load(db).has_structure.tolist() == [True] * 6
    for a, b in zip(structures, replayed, strict=True):
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.boxes, b.boxes)
        assert a.image_size == b.image_size

    srv = serve()  # from places.npz
    try:
        assert outcome(ask(srv)) == outcome(first)
    finally:
        srv.stop(save=False)


def test_vpr_query_prints_verification_and_sends_a_stream(server, frames, tiny_world, capsys):
    from vpr.service.query_cli import main as query_main

    day = [f for f in frames if f.meta.condition == "day" and f.meta.camera == "forward"]
    with _client(server.endpoint) as c:
        for f in day:
            _send(c, f, "enroll", place=f.meta.place, pose=f.pose)
    base = [str(tiny_world), "--connect", server.endpoint, "--condition", "day", "--camera", "forward"]
    assert query_main(base) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(day) + 1
    assert all("verified" in line and "confidence" in line and "inliers" in line for line in lines[:-1])
    assert lines[-1].startswith("queries 8  recall@1 1.000")

    assert query_main([*base, "--json", "--stream", "robot-1"]) == 0
    out = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    per_frame, summary = out[:-1], out[-1]
    assert summary["queries"] == 8 and summary["recall@1"] == 1.0 and 0.0 <= summary["verified"] <= 1.0
    for line in per_frame:
        reply = line["reply"]
        _check_verification_fields(reply)
        assert reply["place"] == line["place"] and reply["stream"]["name"] == "robot-1"
    assert per_frame[0]["reply"]["stream"]["agreeing"] == 0

    assert query_main([*base, "--stream", "s" * 65]) == 2
    assert "'stream'" in capsys.readouterr().err


def test_vpr_query_viz_draws_each_frames_best_match(server, frames, tiny_world, tmp_path, capsys, monkeypatch):
    viz = pytest.importorskip("vpr.runtime.viz", reason="vpr.runtime.viz is not there yet")
    from vpr.service.query_cli import main as query_main

    drawn_with: list[tuple[bool, bool]] = []  # (details, the matched frame's image) of each picture
    original = viz.draw_match

    def draw_match(out, query_rgb, details, match_rgb, title):
        drawn_with.append((details is not None, match_rgb is not None))
        assert isinstance(title, str) and title
        return original(out, query_rgb, details, match_rgb, title)

    monkeypatch.setattr(viz, "draw_match", draw_match)

    day = [f for f in frames if f.meta.condition == "day" and f.meta.camera == "forward"]
    with _client(server.endpoint) as c:
        for f in day:
            m = f.meta
            meta = {"sequence": m.sequence, "condition": m.condition, "camera": m.camera, "index": m.index}
            _send(c, f, "enroll", place=m.place, pose=f.pose, metadata=meta)
    out = tmp_path / "viz"
    argv = [str(tiny_world), "--connect", server.endpoint, "--condition", "night", "--camera", "forward"]
    assert query_main([*argv, "--viz", str(out), "--json"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()[:-1]]
    assert lines and all(isinstance(line["reply"]["details"], dict) for line in lines)
    drawn = sorted(p.name for p in out.iterdir())
    assert drawn == [f"query-{i:03d}.png" for i in range(len(lines))]
    assert drawn_with == [(True, True)] * len(lines)  # the matched day frames found in the dataset

    import cv2

    f = frames[0]  # one frame from files: no dataset to find the match in, so the match side is a schematic
    mm = np.where(np.isfinite(f.depth), np.round(f.depth * 1000.0), 0).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "rgb.png"), f.rgb[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "depth.png"), mm)
    cv2.imwrite(str(tmp_path / "labels.png"), f.labels)
    files = ["--rgb", str(tmp_path / "rgb.png"), "--depth", str(tmp_path / "depth.png")]
    files += ["--labels", str(tmp_path / "labels.png"), "--intrinsics", ",".join(map(str, f.intrinsics.as_tuple()))]
    assert query_main(["--connect", server.endpoint, *files, "--viz", str(tmp_path / "one")]) == 0
    assert json.loads(capsys.readouterr().out)["details"] is not None
    assert (tmp_path / "one" / "query-000.png").is_file() and drawn_with[-1] == (True, False)


def test_frames_enrolled_through_the_service_into_a_turned_database_keep_their_turned_views(
    tiny_model, tmp_path, frames
):
    from vpr.runtime.embedder import Embedder
    from vpr.runtime.graph import build_graph

    emb = Embedder(tiny_model)
    db = tmp_path / "places.npz"
    PlaceDB(emb.dim, emb.model_id, turns=(25, -25)).save(db)
    cfg = ServeConfig(bind="tcp://127.0.0.1:0", workers=1)
    srv = Server(open_service(tiny_model, db, cfg, use_segmenter=False), cfg)
    srv.start()
    try:
        with _client(srv.endpoint) as c:
            for f in frames[:3]:
                _send(c, f, "enroll", place=f.meta.place, pose=f.pose)
            assert _send(c, frames[1], k=1)["matches"][0]["entry_id"] == 1
            assert c.info()["db_turns"] == [25.0, -25.0]
            c.save()
    finally:
        srv.stop(save=False)
    saved = PlaceDB.load(db)
    assert saved.turns == (25.0, -25.0) and saved.turned.shape == (2, 3, emb.dim)
    for i, f in enumerate(frames[:3]):
        views = emb.embed_turned(
            build_graph(f.labels, f.depth, f.intrinsics, emb.graph_config), (25, -25), f.intrinsics
        )
        np.testing.assert_allclose(saved.turned[:, i], views / np.linalg.norm(views, axis=1, keepdims=True), atol=1e-5)
