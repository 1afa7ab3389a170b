"""Thousands of malformed requests through the socket: each gets one error reply, and the server still
answers correctly afterwards."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vpr.runtime.readers import open_dataset
from vpr.service import protocol as P
from vpr.service.broker import Server
from vpr.service.client import Client
from vpr.service.config import ServeConfig
from vpr.service.handler import open_service

SETTINGS = settings(max_examples=600, deadline=None, suppress_health_check=list(HealthCheck), database=None)


@pytest.fixture(scope="module")
def served(tiny_model, tiny_world, tmp_path_factory):
    cfg = ServeConfig(bind="tcp://127.0.0.1:0", workers=2)
    # no segmenter: a frame without labels is one more request to refuse (no_labels)
    srv = Server(
        open_service(tiny_model, tmp_path_factory.mktemp("fuzz") / "places.npz", cfg, use_segmenter=False), cfg
    )
    srv.start()
    frames = list(open_dataset(tiny_world))[:4]
    with Client(srv.endpoint, timeout_ms=10000) as c:
        for f in frames:
            c.enroll(f.rgb, f.depth, f.intrinsics.as_tuple(), labels=f.labels, place=f.meta.place)
    f = frames[0]
    valid = P.encode_request(
        "query",
        1,
        rgb=f.rgb,
        depth=f.depth,
        labels=f.labels,
        intrinsics=list(f.intrinsics.as_tuple()),
        encoding="png",
        k=2,
    )
    sock = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, 10000)
    sock.connect(srv.endpoint)
    yield srv, frames, valid, sock
    sock.close()
    srv.stop(save=False)


def _ask(sock: zmq.Socket, frames: list[bytes]) -> dict:
    sock.send_multipart(frames)
    reply = json.loads(sock.recv())  # one reply, strict JSON, for whatever was sent
    assert set(reply) >= {"v", "ok", "id"}
    if not reply["ok"]:
        assert reply["error"]["code"] in P.ERROR_CODES and reply["error"]["code"] != P.INTERNAL
    return reply


JSON = st.recursive(
    # no subnormals: this thread flushes them to zero after the Embedders made here (runtime/embedder.py)
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_subnormal=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)


@SETTINGS
@given(st.lists(st.binary(max_size=80), min_size=1, max_size=5))
def test_random_bytes(served, junk):
    _ask(served[3], junk)


@SETTINGS
@given(
    field=st.sampled_from(
        ["v", "op", "id", "arrays", "intrinsics", "k", "stream", "details", "place", "client", "metadata"]
    ),
    value=JSON,
)
def test_a_header_field_replaced_by_any_json(served, field, value):
    _, _, valid, sock = served
    header = json.loads(valid[0]) | {field: value}
    _ask(sock, [json.dumps(header).encode(), *valid[1:]])


@SETTINGS
@given(data=st.data())
def test_mutated_frames(served, data):
    _, _, valid, sock = served
    frames = list(valid)
    action = data.draw(st.sampled_from(["drop", "duplicate", "truncate", "flip", "shape", "dtype", "encoding"]))
    header = json.loads(frames[0])
    if action == "drop":
        del frames[data.draw(st.integers(1, len(frames) - 1))]
    elif action == "duplicate":
        frames.append(frames[data.draw(st.integers(1, len(frames) - 1))])
    elif action == "truncate":
        i = data.draw(st.integers(1, len(frames) - 1))
        frames[i] = frames[i][: data.draw(st.integers(0, max(0, len(frames[i]) - 1)))]
    elif action == "flip":
        i = data.draw(st.integers(1, len(frames) - 1))
        b = bytearray(frames[i])
        for _ in range(data.draw(st.integers(1, 8))):
            b[data.draw(st.integers(0, len(b) - 1))] ^= data.draw(st.integers(1, 255))
        frames[i] = bytes(b)
    else:
        i = data.draw(st.integers(0, len(header["arrays"]) - 1))
        if action == "shape":
            header["arrays"][i]["shape"] = data.draw(st.lists(st.integers(-5, 10**6), max_size=4))
        elif action == "dtype":
            header["arrays"][i]["dtype"] = data.draw(st.sampled_from(["uint8", "uint16", "float32", "float64", "x"]))
        else:
            header["arrays"][i]["encoding"] = data.draw(st.sampled_from(["raw", "png", "jpeg", "gif", ""]))
        frames[0] = json.dumps(header).encode()
    _ask(sock, frames)


def test_nan_depth_everywhere_is_a_valid_frame_without_depth(served):
    _, frames, _, sock = served
    f = frames[1]
    msg = P.encode_request(
        "query",
        7,
        rgb=f.rgb,
        depth=np.full_like(f.depth, np.nan),
        labels=f.labels,
        intrinsics=list(f.intrinsics.as_tuple()),
    )
    reply = _ask(sock, msg)
    assert reply["id"] == 7  # a defined answer (an empty or depth-less graph), not a crash


def test_the_server_is_still_correct_after_the_fuzzing(served):
    _, frames, _, sock = served
    for i, f in enumerate(frames):
        msg = P.encode_request(
            "query",
            100 + i,
            rgb=f.rgb,
            depth=f.depth,
            labels=f.labels,
            intrinsics=list(f.intrinsics.as_tuple()),
            k=1,
        )
        reply = _ask(sock, msg)
        assert reply["ok"] and reply["id"] == 100 + i and reply["matches"][0]["entry_id"] == i
    stats = _ask(sock, [json.dumps({"v": 1, "op": "stats", "id": "s"}).encode()])
    assert stats["db_size"] == 4 and not any(k.endswith(":internal") for k in stats["requests"])
