"""The vpr-serve wire protocol (``vpr.service.protocol``): round trips, every error code, limits, fuzzing."""

from __future__ import annotations

import json
import re
import struct
import threading
import time
import tracemalloc
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vpr.runtime.classes import NUM_CLASSES
from vpr.runtime.confidence import StreamConfig
from vpr.runtime.frame import Intrinsics
from vpr.service import protocol as P

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
H, W = 6, 8
INTR = (50.0, 51.0, 3.5, 2.5)


def fuzz(n: int) -> settings:
    """Modest example counts (the whole file runs in seconds), no example database written to the repo."""
    return settings(max_examples=n, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(autouse=True, scope="module")
def _quiet_opencv():
    """Corrupt images make OpenCV log warnings; keep the test output readable."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    yield
    cv2.utils.logging.setLogLevel(level)


# ---------------------------------------------------------------------------------------------- inputs


def _rgb() -> np.ndarray:
    """A frame whose R, G and B differ everywhere, so a swap of channels shows."""
    rows, cols = np.mgrid[0:H, 0:W]
    return np.stack([200 + rows, 10 * cols, 100 + 3 * rows + cols], axis=-1).astype(np.uint8)


def _depth_mm() -> np.ndarray:
    d = (np.arange(H * W, dtype=np.uint16) * 997 + 1).reshape(H, W)
    d[0, 0] = 0
    d[2, 3] = 0
    d[-1, -1] = 65535
    return d


def _depth_m() -> np.ndarray:
    d = np.linspace(0.3, 80.0, H * W, dtype=np.float32).reshape(H, W)
    d[0, 0], d[0, 1], d[0, 2], d[0, 3], d[0, 4] = np.nan, 0.0, -1.5, np.inf, -np.inf
    return d


def _labels() -> np.ndarray:
    return (np.arange(H * W) % NUM_CLASSES).astype(np.uint8).reshape(H, W)


def _expected_depth(depth: np.ndarray) -> np.ndarray:
    if depth.dtype == np.uint16:
        out = depth.astype(np.float32) * np.float32(0.001)
        out[depth == 0] = np.nan
        return out
    out = depth.copy()
    out[~(np.isfinite(out) & (out > 0))] = np.nan
    return out


def _query(encoding: str = "raw", **kw) -> list[bytes]:
    args = {"rgb": _rgb(), "depth": _depth_mm(), "labels": _labels(), "intrinsics": INTR, "encoding": encoding}
    args.update(kw)
    return P.encode_request("query", "q1", **args)


def _edit(fields: dict, changes: dict) -> None:
    """Replace ``fields``' values by ``changes`` (a value of ``...`` deletes the field)."""
    for key, value in changes.items():
        if value is ...:
            fields.pop(key, None)
        else:
            fields[key] = value


def _with_header(frames: list[bytes], **changes) -> list[bytes]:
    """``frames`` with header fields replaced (a value of ``...`` deletes the field)."""
    header = json.loads(frames[0])
    _edit(header, changes)
    return [json.dumps(header).encode(), *frames[1:]]


def _with_array(frames: list[bytes], index: int, **changes) -> list[bytes]:
    """``frames`` with fields of descriptor ``index`` replaced (a value of ``...`` deletes the field)."""
    header = json.loads(frames[0])
    _edit(header["arrays"][index], changes)
    return [json.dumps(header).encode(), *frames[1:]]


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def _jpeg(image: np.ndarray, quality: int = 95) -> bytes:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return data.tobytes()


def _png_claiming(width: int, height: int, bit_depth: int = 8, colour: int = 2) -> bytes:
    """A PNG signature and a valid IHDR chunk claiming a size, then junk (no real image data)."""
    body = b"IHDR" + struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    ihdr = struct.pack(">I", 13) + body + struct.pack(">I", zlib.crc32(body))
    return b"\x89PNG\r\n\x1a\n" + ihdr + b"\x00\x00\x00\x00IDAT" + b"\x00" * 16


def _jpeg_claiming(width: int, height: int, components: int = 3) -> bytes:
    """SOI, an APP0 segment and a baseline SOF0 claiming a size (no scan data)."""
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    comps = b"".join(bytes([i + 1, 0x11, 0]) for i in range(components))
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 8 + 3 * components, 8, height, width, components) + comps
    return b"\xff\xd8" + app0 + sof + b"\xff\xd9"


def _decode_error(frames, limits: P.Limits = P.DEFAULT_LIMITS) -> P.ProtocolError:
    with pytest.raises(P.ProtocolError) as exc:
        P.decode_request(frames, limits)
    return exc.value


def _assert_valid(req: P.Request) -> None:
    """Invariants of every Request decode_request returns."""
    assert req.op in P.OPS
    assert isinstance(req.id, str | int) and not isinstance(req.id, bool)
    assert 1 <= req.k <= P.DEFAULT_LIMITS.max_k
    assert isinstance(req.details, bool)
    if req.op == "query":
        assert req.stream is None or (isinstance(req.stream, str) and 1 <= len(req.stream) <= P.MAX_STREAM_LENGTH)
    else:
        assert req.stream is None and req.details is False
    if req.op not in P.FRAME_OPS:
        assert req.frame is None
        return
    f = req.frame
    assert f is not None and f.meta.source == "zmq"
    assert f.rgb.dtype == np.uint8 and f.rgb.ndim == 3 and f.rgb.shape[2] == 3
    assert f.depth.dtype == np.float32 and f.depth.shape == f.rgb.shape[:2]
    assert np.all(np.isnan(f.depth) | (np.isfinite(f.depth) & (f.depth > 0)))
    if f.labels is not None:
        assert f.labels.dtype == np.uint8 and f.labels.shape == f.rgb.shape[:2]
        assert int(f.labels.max()) < NUM_CLASSES
    assert all(np.isfinite(v) for v in f.intrinsics.as_tuple()) and f.intrinsics.fx > 0 and f.intrinsics.fy > 0
    if req.op == "enroll":
        assert isinstance(req.place, int) and req.place >= 0
        assert (
            len(json.dumps(req.metadata, allow_nan=False, ensure_ascii=False, separators=(",", ":")).encode()) <= 4096
        )


# ---------------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("op", ["query", "enroll"])
@pytest.mark.parametrize("encoding", ["raw", "png"])
@pytest.mark.parametrize("depth_kind", ["uint16 mm", "float32 m"])
@pytest.mark.parametrize("with_labels", [True, False])
def test_a_frame_survives_encode_and_decode(op, encoding, depth_kind, with_labels):
    rgb, labels = _rgb(), _labels() if with_labels else None
    depth = _depth_mm() if depth_kind == "uint16 mm" else _depth_m()
    fields = (
        {"k": 7}
        if op == "query"
        else {"place": 12, "pose": np.eye(4) * 2 - 1, "metadata": {"run": "a", "n": 3}, "client": "c"}
    )
    frames = P.encode_request(
        op, 41, rgb=rgb, depth=depth, labels=labels, intrinsics=Intrinsics(*INTR), encoding=encoding, **fields
    )
    assert len(frames) == (4 if with_labels else 3)
    req = P.decode_request(frames)
    _assert_valid(req)
    assert (req.op, req.id) == (op, 41)
    f = req.frame
    np.testing.assert_array_equal(f.rgb, rgb)
    np.testing.assert_array_equal(f.depth, _expected_depth(depth))
    if with_labels:
        np.testing.assert_array_equal(f.labels, labels)
    else:
        assert f.labels is None
    assert f.intrinsics == Intrinsics(*INTR)
    descriptors = json.loads(frames[0])["arrays"]
    depth_encoding = "raw" if depth.dtype == np.float32 else encoding
    assert [d["encoding"] for d in descriptors[:2]] == [encoding, depth_encoding]
    if op == "query":
        assert (req.k, req.place, req.pose, req.metadata, f.pose) == (7, None, None, {}, None)
    else:
        assert (req.place, req.metadata, req.k) == (12, {"run": "a", "n": 3}, P.DEFAULT_K)
        np.testing.assert_array_equal(req.pose, np.eye(4) * 2 - 1)
        np.testing.assert_array_equal(f.pose, req.pose)


def test_millimetre_depth_zero_is_nan_and_float_depth_without_a_reading_is_nan():
    req = P.decode_request(_query(depth=_depth_mm()))
    assert np.isnan(req.frame.depth[0, 0]) and np.isnan(req.frame.depth[2, 3])
    assert req.frame.depth[-1, -1] == np.float32(65535) * np.float32(0.001)
    req = P.decode_request(_query(depth=_depth_m()))
    # NaN, 0, negative, +inf and -inf: all "no reading"
    assert np.all(np.isnan(req.frame.depth[0, :5]))
    assert np.all(np.isfinite(req.frame.depth[1:]))


def test_a_png_frame_is_a_true_rgb_png_so_any_decoder_sees_the_right_colours():
    rgb = _rgb()
    frames = _query("png", rgb=rgb)
    on_disk = cv2.imdecode(np.frombuffer(frames[1], np.uint8), cv2.IMREAD_UNCHANGED)  # BGR, as OpenCV reads
    np.testing.assert_array_equal(on_disk[:, :, ::-1], rgb)
    np.testing.assert_array_equal(P.decode_request(frames).frame.rgb, rgb)


def test_a_jpeg_rgb_keeps_its_channel_order():
    rgb = np.empty((16, 16, 3), np.uint8)
    rgb[...] = (220, 120, 20)
    frames = P.encode_request("query", 1, rgb=rgb, depth=np.ones((16, 16), np.uint16), intrinsics=INTR, encoding="jpeg")
    descriptors = json.loads(frames[0])["arrays"]
    assert [d["encoding"] for d in descriptors] == ["jpeg", "png"]
    got = P.decode_request(frames).frame.rgb.astype(int)
    assert np.abs(got - (220, 120, 20)).max() <= 4


def test_hand_made_jpeg_and_rgba_and_palette_pngs_decode():
    rgb = _rgb()
    bgra = np.dstack([rgb[:, :, ::-1], np.full((H, W), 77, np.uint8)])
    base = _query(labels=None)
    for blob, encoding in [(_png(bgra), "png"), (_jpeg(rgb[:, :, ::-1], 100), "jpeg")]:
        frames = _with_array([base[0], blob, base[2]], 0, encoding=encoding, dtype=..., shape=...)
        got = P.decode_request(frames).frame.rgb
        assert got.shape == (H, W, 3)
        if encoding == "png":
            np.testing.assert_array_equal(got, rgb)  # alpha dropped
        else:
            assert np.abs(got.astype(int) - rgb).mean() < 8


@pytest.mark.parametrize(
    ("op", "fields", "expected"),
    [
        ("ping", {}, {}),
        ("info", {}, {}),
        ("save", {}, {}),
        ("stats", {}, {}),
        ("remove", {"entry_ids": [3, 1, 4], "client": "c"}, {"entry_ids": (3, 1, 4), "places": None}),
        ("remove", {"places": np.array([0, 9]), "client": "c"}, {"entry_ids": None, "places": (0, 9)}),
    ],
)
def test_the_ops_without_a_frame_round_trip(op, fields, expected):
    frames = P.encode_request(op, "r-1", **fields)
    assert len(frames) == 1
    req = P.decode_request(frames)
    _assert_valid(req)
    assert (req.op, req.id, req.frame) == (op, "r-1", None)
    for key, value in expected.items():
        assert getattr(req, key) == value


def test_any_op_may_name_its_client():
    for op, fields in [("ping", {}), ("remove", {"places": [1]})]:
        req = P.decode_request(P.encode_request(op, 3, client="robot-7", **fields))
        assert (req.client, req.header["client"]) == ("robot-7", "robot-7")
    req = P.decode_request(_query(client="robot-7"))
    assert req.client == "robot-7" and req.frame is not None
    assert P.decode_request(_query()).client is None


def test_frames_may_be_any_bytes_like_object():
    frames = _query()
    req = P.decode_request([memoryview(frames[0]), bytearray(frames[1]), *frames[2:]])
    np.testing.assert_array_equal(req.frame.rgb, _rgb())
    with pytest.raises(TypeError, match="list of a message's frames"):
        P.decode_request(frames[0])
    with pytest.raises(TypeError, match="frame 1 is a int"):
        P.decode_request([frames[0], 5])


def test_unknown_fields_are_ignored_and_null_optional_fields_are_absent():
    frames = _with_header(_query(), future_option={"x": [1, 2]}, k=None, trace="abc")
    frames = _with_array(frames, 0, colourspace="srgb")
    req = P.decode_request(frames)
    assert req.k == P.DEFAULT_K and req.header["future_option"] == {"x": [1, 2]}
    ping = json.dumps({"v": 1, "op": "ping", "id": 5, "arrays": [], "intrinsics": "ignored", "k": "ignored"})
    assert P.decode_request([ping.encode()]).op == "ping"


def test_a_query_names_a_stream_and_asks_for_details():
    req = P.decode_request(_query(stream="robot-1", details=True))
    assert (req.stream, req.details) == ("robot-1", True)
    header = json.loads(_query(stream="r", details=False)[0])
    assert header["stream"] == "r" and header["details"] is False
    req = P.decode_request(_query())
    assert (req.stream, req.details) == (None, False)
    assert "stream" not in json.loads(_query()[0]) and "details" not in json.loads(_query(details=None)[0])
    req = P.decode_request(_with_header(_query(), stream=None, details=None))  # null counts as absent
    assert (req.stream, req.details) == (None, False)
    longest = "é" * P.MAX_STREAM_LENGTH  # characters, not bytes
    assert P.decode_request(_query(stream=longest)).stream == longest
    assert P.MAX_STREAM_LENGTH == StreamConfig().max_name_length == 64  # the recogniser's limit
    # a field of another op is ignored
    enroll = P.encode_request("enroll", 1, rgb=_rgb(), depth=_depth_mm(), intrinsics=INTR, place=2, client="c")
    req = P.decode_request(_with_header(enroll, stream="x" * 100, details="yes"))
    assert (req.op, req.stream, req.details) == ("enroll", None, False)


def test_the_worked_example_in_the_doc_is_what_encode_request_makes():
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255]], [[255, 255, 255], [0, 0, 0], [128, 128, 128]]], np.uint8)
    depth = np.array([[1000, 2500, 0], [65535, 1, 300]], np.uint16)
    labels = np.array([[3, 3, 2], [1, 0, 17]], np.uint8)
    frames = P.encode_request("query", "q-1", rgb=rgb, depth=depth, labels=labels, intrinsics=[2, 2, 1, 0.5], k=3)
    text = DOC.read_text()
    assert frames[0].decode() in text
    for blob in frames[1:]:
        assert " ".join(f"{b:02x}" for b in blob) in text
    req = P.decode_request(frames)
    assert req.k == 3 and np.isnan(req.frame.depth[0, 2]) and req.frame.depth[1, 0] == np.float32(65.535)


def test_the_python_client_in_the_doc_speaks_the_protocol():
    zmq = pytest.importorskip("zmq")
    code = re.search(r"```python\n(.*?)```", DOC.read_text(), re.S).group(1)
    snippet: dict = {"__name__": "doc_snippet"}  # not "__main__": its demo block does not run
    exec(compile(code, str(DOC), "exec"), snippet)
    snippet["ENDPOINT"] = "inproc://doc-snippet"  # the snippet's sockets come from zmq.Context.instance()
    server = zmq.Context.instance().socket(zmq.REP)
    server.setsockopt(zmq.LINGER, 0)
    server.bind("inproc://doc-snippet")
    seen: list[P.Request] = []

    def serve() -> None:
        for _ in range(2):
            req = P.decode_request(server.recv_multipart())
            seen.append(req)
            server.send(P.encode_reply(req.id, {"pong": True} if req.op == "ping" else {"matches": [{"place": 4}]}))

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        assert snippet["request"]({"v": 1, "op": "ping", "id": 0}, timeout_ms=5000)["pong"] is True
        reply = snippet["query"](_rgb(), _depth_mm(), _labels(), INTR, k=3, request_id=9)
    finally:
        thread.join(5)
        server.close(0)
    assert reply["id"] == 9 and reply["matches"] == [{"place": 4}]
    assert seen[0].client == seen[1].client == snippet["CLIENT"]  # every request names the client
    frame = seen[1].frame
    np.testing.assert_array_equal(frame.rgb, _rgb())
    np.testing.assert_array_equal(frame.depth, _expected_depth(_depth_mm()))
    np.testing.assert_array_equal(frame.labels, _labels())
    assert (seen[1].k, frame.intrinsics.as_tuple()) == (3, INTR)


# ---------------------------------------------------------------------------------------------- encode_request


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"op": "jump"}, "unknown op 'jump'"),
        ({"op": "ping", "k": 3}, "takes no fields \\(and, like every op, client, deadline_ms\\); got 'k'"),
        ({"op": "ping", "client": ""}, "'client' must be a non-empty string"),
        ({"op": "enroll", "plcae": 3}, "got 'plcae'"),
        ({"op": "query"}, "missing rgb, depth, intrinsics"),
        ({"op": "query", "depth": np.zeros((H, W))}, "depth must be a \\(H, W\\) uint16 or float32"),
        ({"op": "query", "rgb": np.zeros((H, W, 3), np.float32)}, "rgb must be a \\(H, W, 3\\) uint8"),
        ({"op": "query", "depth": np.zeros((H, W + 1), np.uint16)}, "differ in size"),
        ({"op": "query", "labels": np.full((H, W), 200, np.uint8)}, "class id 200"),
        ({"op": "query", "intrinsics": [0, 1, 2, 3]}, "fx must be > 0"),
        ({"op": "query", "intrinsics": [1, 1, float("nan"), 3]}, "cx must be a finite number"),
        ({"op": "query", "k": 0}, "'k' must be an integer from 1 to 100"),
        ({"op": "query", "stream": "s" * 65}, "'stream' is a string of 65 characters"),
        ({"op": "query", "stream": 7}, "'stream' must be a non-empty string"),
        ({"op": "query", "details": "yes"}, "'details' must be true or false"),
        ({"op": "enroll", "place": 1, "stream": "r1"}, "got 'stream'"),
        ({"op": "query", "encoding": "webp"}, "encoding must be one of"),
        ({"op": "enroll"}, "enroll needs 'place'"),
        ({"op": "enroll", "place": 1, "metadata": {"x": float("nan")}}, "metadata.x is nan"),
        ({"op": "enroll", "place": 1, "pose": np.eye(3)}, "4x4"),
        ({"op": "ping", "rgb": np.zeros((2, 2, 3), np.uint8)}, "takes no frame"),
        ({"op": "remove", "entry_ids": [1], "places": [2]}, "exactly one of"),
        ({"op": "ping", "id": 1.5}, "'id' must be a string or an integer"),
    ],
)
def test_encode_request_refuses_bad_input_with_a_clear_value_error(kwargs, message):
    kwargs = dict(kwargs)
    op, request_id = kwargs.pop("op"), kwargs.pop("id", 1)
    if op in P.CLIENT_OPS:
        kwargs.setdefault("client", "c")
    if op == "query" or (op == "enroll" and "place" in kwargs):
        base = {"rgb": _rgb(), "depth": _depth_mm(), "intrinsics": INTR}
        if kwargs == {}:
            base = {}
        kwargs = base | kwargs
    with pytest.raises(ValueError, match=message) as exc:
        P.encode_request(op, request_id, **kwargs)
    assert not isinstance(exc.value, P.ProtocolError)


# ---------------------------------------------------------------------------------------------- error codes


def _gray_png() -> bytes:
    return _png(np.zeros((H, W), np.uint8))


def _corrupt_png() -> bytes:
    blob = bytearray(_png(_rgb()[:, :, ::-1]))
    for i in range(40, len(blob) - 12):  # inside IDAT (past IHDR, before IEND)
        blob[i] ^= 0x5A
    return bytes(blob)


def _replace_frame(frames: list[bytes], index: int, blob: bytes, **desc) -> list[bytes]:
    frames = _with_array(frames, index - 1, **desc)
    frames[index] = blob
    return frames


RAW = _query()
SMALL = P.Limits(max_message_bytes=len(RAW[0]) + 100, max_header_bytes=len(RAW[0]) + 50)

ERROR_CASES = [
    # (frames, limits, code, words in the message, request id in the error)
    ([], None, P.BAD_JSON, "empty message", None),
    ([b"\xff\xfe{}"], None, P.BAD_JSON, "not UTF-8", None),
    ([b'{"v": 1, "op": "ping"'], None, P.BAD_JSON, "not valid JSON", None),
    ([b"[1, 2]"], None, P.BAD_JSON, "must be a JSON object, got a list", None),
    ([b'{"v": 1, "op": "ping", "op": "info", "id": 1}'], None, P.BAD_JSON, "duplicate key 'op'", None),
    ([b'{"v": 1, "op": "ping", "id": 1, "x": NaN}'], None, P.BAD_JSON, "NaN is not a JSON number", None),
    ([b'{"v": 1, "op": "ping", "id": 1, "x": 1e999}'], None, P.BAD_JSON, "does not fit a 64-bit float", None),
    ([b'{"v": 1, "op": "ping", "id": "\\ud800"}'], None, P.BAD_JSON, "lone UTF-16 surrogate", None),
    ([b"[" * 100_000], None, P.BAD_JSON, "nested too deeply", None),
    ([b'{"v": 1, "op": "ping", "id": ' + b"9" * 5000 + b"}"], None, P.BAD_JSON, "not usable JSON", None),
    ([b'{"v": 2, "op": "ping", "id": 8}'], None, P.BAD_VERSION, "version 2 is not supported", 8),
    ([b'{"op": "ping", "id": 8}'], None, P.BAD_HEADER, "no 'v'", 8),
    ([b'{"v": "1", "op": "ping", "id": 8}'], None, P.BAD_HEADER, "'v' must be the integer 1", 8),
    ([b'{"v": true, "op": "ping", "id": 8}'], None, P.BAD_HEADER, "'v' must be the integer 1, got the boolean", 8),
    ([b'{"v": 1, "op": "ping"}'], None, P.BAD_HEADER, "no 'id'", None),
    ([b'{"v": 1, "op": "ping", "id": 1.5}'], None, P.BAD_HEADER, "'id' must be a string or an integer", None),
    ([b'{"v": 1, "op": "ping", "id": true}'], None, P.BAD_HEADER, "'id' must be a string or an integer", None),
    ([b'{"v": 1, "op": "ping", "id": 99999999999999999999}'], None, P.BAD_HEADER, "64-bit", None),
    ([b'{"v": 1, "id": "a"}'], None, P.BAD_HEADER, "no 'op'", "a"),
    ([b'{"v": 1, "op": 3, "id": "a"}'], None, P.BAD_HEADER, "'op' must be a string", "a"),
    ([b'{"v": 1, "op": "query", "id": "a", "arrays": {}}'], None, P.BAD_HEADER, "'arrays' must be a list", "a"),
    ([b'{"v": 1, "op": "query", "id": "a", "arrays": [1]}'], None, P.BAD_HEADER, "arrays[0] must be an object", "a"),
    ([b'{"v": 1, "op": "frobnicate", "id": "a"}'], None, P.UNKNOWN_OP, "ping, info, query, enroll, remove", "a"),
    ([b'{"v": 1, "op": "PING", "id": "a"}'], None, P.UNKNOWN_OP, "unknown op 'PING'", "a"),
    (_with_header(RAW, k=0), None, P.BAD_FIELD, "'k' must be an integer from 1 to 100", "q1"),
    (_with_header(RAW, k="5"), None, P.BAD_FIELD, "'k' must be an integer", "q1"),
    (_with_header(RAW, stream=5), None, P.BAD_FIELD, "'stream' must be a non-empty string", "q1"),
    (_with_header(RAW, stream=""), None, P.BAD_FIELD, "'stream' must be a non-empty string", "q1"),
    (_with_header(RAW, stream=["a"]), None, P.BAD_FIELD, "'stream' must be a non-empty string", "q1"),
    (_with_header(RAW, stream="s" * 65), None, P.BAD_FIELD, "'stream' is a string of 65 characters", "q1"),
    (_with_header(RAW, details="yes"), None, P.BAD_FIELD, "'details' must be true or false", "q1"),
    (_with_header(RAW, details=1), None, P.BAD_FIELD, "'details' must be true or false, got the integer 1", "q1"),
    (_with_header(RAW, intrinsics=...), None, P.BAD_FIELD, "needs 'intrinsics'", "q1"),
    (_with_header(RAW, intrinsics=[1, 2, 3]), None, P.BAD_FIELD, "'intrinsics' must be a list of 4 numbers", "q1"),
    (_with_header(RAW, intrinsics=[1, -2, 3, 4]), None, P.BAD_FIELD, "'intrinsics' fy must be > 0", "q1"),
    (_with_header(RAW, intrinsics=[1, 2, "3", 4]), None, P.BAD_FIELD, "'intrinsics' cx must be a number", "q1"),
    (_with_header(RAW, intrinsics=[1, 2, 10**400, 4]), None, P.BAD_FIELD, "cx must be a finite number", "q1"),
    (_with_header(RAW, op="enroll"), None, P.BAD_FIELD, "enroll needs 'place'", "q1"),
    (_with_header(RAW, op="enroll", place=-1), None, P.BAD_FIELD, "'place' must be an integer from 0", "q1"),
    (_with_header(RAW, op="enroll", place=1, pose=[[1, 0, 0]] * 3), None, P.BAD_FIELD, "'pose' must be a 4x4", "q1"),
    (_with_header(RAW, op="enroll", place=1, pose=[[1, 0, 0, "x"]] * 4), None, P.BAD_FIELD, "'pose' element", "q1"),
    (
        _with_header(RAW, op="enroll", place=1, metadata=[1]),
        None,
        P.BAD_FIELD,
        "'metadata' must be a JSON object",
        "q1",
    ),
    (
        [b'{"v": 1, "op": "remove", "id": 2}'],
        None,
        P.BAD_FIELD,
        "exactly one of 'entry_ids' or 'places', got neither",
        2,
    ),
    ([b'{"v": 1, "op": "remove", "id": 2, "places": [1], "entry_ids": [2]}'], None, P.BAD_FIELD, "got both", 2),
    ([b'{"v": 1, "op": "remove", "id": 2, "places": []}'], None, P.BAD_FIELD, "'places' must not be empty", 2),
    ([b'{"v": 1, "op": "remove", "id": 2, "places": [1, -4]}'], None, P.BAD_FIELD, "'places'[1] must be an integer", 2),
    ([b'{"v": 1, "op": "remove", "id": 2, "entry_ids": [true]}'], None, P.BAD_FIELD, "'entry_ids'[0]", 2),
    ([b'{"v": 1, "op": "remove", "id": 2, "entry_ids": 5}'], None, P.BAD_FIELD, "must be a list of integers", 2),
    ([b'{"v": 1, "op": "ping", "id": 2, "client": 5}'], None, P.BAD_FIELD, "'client' must be a non-empty string", 2),
    ([b'{"v": 1, "op": "ping", "id": 2}', b"x"], None, P.BAD_FRAMES, "op 'ping' takes no binary frames", 2),
    (_with_header(RAW, op="stats"), None, P.BAD_FRAMES, "op 'stats' takes no binary frames", "q1"),
    (RAW[:-1], None, P.BAD_FRAMES, "3 descriptor(s) but the message has 2 binary frame(s)", "q1"),
    (
        [*_query(labels=None), b"extra"],
        None,
        P.BAD_FRAMES,
        "2 descriptor(s) but the message has 3 binary frame(s)",
        "q1",
    ),
    ([*RAW, b"extra"], None, P.TOO_LARGE, "the message has 5 frames, the limit is 4", "q1"),
    ([RAW[0], RAW[1][:-1], *RAW[2:]], None, P.BAD_ARRAY, "is 144 bytes, the frame has 143", "q1"),
    (_with_array(RAW, 2, name="normals"), None, P.BAD_ARRAY, "'name' must be one of rgb, depth, labels", "q1"),
    (_with_array(RAW, 2, name="rgb"), None, P.BAD_ARRAY, "'rgb' is sent twice", "q1"),
    (_with_array(RAW, 1, encoding="jpeg"), None, P.BAD_ARRAY, "JPEG is lossy and 8-bit; send depth raw", "q1"),
    (_with_array(RAW, 2, encoding="jpeg"), None, P.BAD_ARRAY, "would change class ids", "q1"),
    (_with_array(RAW, 0, encoding="bmp"), None, P.BAD_ARRAY, "'encoding' must be one of raw, png, jpeg", "q1"),
    (_with_array(RAW, 0, dtype="uint16"), None, P.BAD_ARRAY, "'dtype' must be uint8 for raw rgb", "q1"),
    (_with_array(RAW, 1, dtype="float64"), None, P.BAD_ARRAY, "'dtype' must be uint16 or float32", "q1"),
    (_with_array(RAW, 1, dtype=...), None, P.BAD_ARRAY, "a raw array needs 'dtype'", "q1"),
    (_with_array(RAW, 1, shape=...), None, P.BAD_ARRAY, "a raw array needs 'shape'", "q1"),
    (_with_array(RAW, 1, shape=[H, W, 1]), None, P.BAD_ARRAY, "'shape' must be [height, width]", "q1"),
    (_with_array(RAW, 0, shape=[H, W, 4]), None, P.BAD_ARRAY, "rgb must have 3 channels", "q1"),
    (_with_array(RAW, 0, shape=[0, W, 3]), None, P.BAD_ARRAY, "height and width must be >= 1", "q1"),
    (_with_array(RAW, 0, shape=[-H, -W, 3]), None, P.BAD_ARRAY, "height and width must be >= 1", "q1"),
    (_with_array(RAW, 0, shape=[H, 2.5, 3]), None, P.BAD_ARRAY, "(integers)", "q1"),
    (_with_header(RAW, arrays=[]), None, P.BAD_FRAMES, "0 descriptor(s)", "q1"),
    (_with_header(RAW[:1], arrays=[]), None, P.BAD_ARRAY, "missing: rgb, depth", "q1"),
    (
        [_with_header(RAW, arrays=json.loads(RAW[0])["arrays"][:1])[0], RAW[1]],
        None,
        P.BAD_ARRAY,
        "missing: depth",
        "q1",
    ),
    (
        _replace_frame(RAW, 2, np.zeros((H, W + 1), np.uint16).tobytes(), shape=[H, W + 1]),
        None,
        P.BAD_ARRAY,
        f"arrays differ in size: rgb is {W}x{H}, depth is {W + 1}x{H}",
        "q1",
    ),
    (_replace_frame(RAW, 3, np.full((H, W), 18, np.uint8).tobytes()), None, P.BAD_ARRAY, "class id 18 at row 0", "q1"),
    (
        _replace_frame(RAW, 1, _png(_rgb()), encoding="png", shape=[H + 1, W, 3]),
        None,
        P.BAD_ARRAY,
        f"'shape' says [{H + 1}, {W}, 3] but the png image is {W}x{H}",
        "q1",
    ),
    (_replace_frame(RAW, 1, _gray_png(), encoding="png"), None, P.BAD_IMAGE, "the PNG is 8-bit grayscale", "q1"),
    (_replace_frame(RAW, 1, _corrupt_png(), encoding="png"), None, P.BAD_IMAGE, "does not decode", "q1"),
    (_replace_frame(RAW, 1, b"GIF89a" + bytes(40), encoding="png"), None, P.BAD_IMAGE, "not a PNG", "q1"),
    (_replace_frame(RAW, 1, _png(_rgb())[:30], encoding="png"), None, P.BAD_IMAGE, "truncated PNG", "q1"),
    (_replace_frame(RAW, 1, b"", encoding="png"), None, P.BAD_IMAGE, "frame is empty", "q1"),
    (
        _replace_frame(RAW, 2, _png(np.zeros((H, W), np.uint8)), encoding="png", dtype=...),
        None,
        P.BAD_IMAGE,
        "depth must be a 16-bit grayscale PNG of millimetres; the PNG is 8-bit grayscale",
        "q1",
    ),
    (
        _replace_frame(RAW, 3, _png(_rgb()), encoding="png"),
        None,
        P.BAD_IMAGE,
        "labels must be an 8-bit grayscale PNG of class ids; the PNG is 8-bit RGB",
        "q1",
    ),
    (
        _replace_frame(RAW, 1, _jpeg(np.zeros((H, W), np.uint8)), encoding="jpeg"),
        None,
        P.BAD_IMAGE,
        "a grayscale JPEG",
        "q1",
    ),
    (_replace_frame(RAW, 1, b"\xff\xd8\xff\xd9", encoding="jpeg"), None, P.BAD_IMAGE, "corrupt JPEG", "q1"),
    (_replace_frame(RAW, 1, _jpeg(_rgb())[:40], encoding="jpeg"), None, P.BAD_IMAGE, "JPEG", "q1"),
    (_replace_frame(RAW, 1, b"\x89PNG", encoding="jpeg"), None, P.BAD_IMAGE, "not a JPEG", "q1"),
    (_with_header(RAW, k=101), None, P.TOO_LARGE, "'k' is 101, the limit is 100", "q1"),
    (_with_array(RAW, 0, shape=[100_000, 100_000, 3]), None, P.TOO_LARGE, "exceeds the limit of 8192 a side", "q1"),
    (_with_array(RAW, 0, shape=[5000, 5000, 3]), None, P.TOO_LARGE, "25000000 pixels, the limit is 4194304", "q1"),
    (
        _replace_frame(RAW, 1, _png_claiming(100_000, 100_000), encoding="png", shape=...),
        None,
        P.TOO_LARGE,
        "100000x100000 (width x height) exceeds the limit",
        "q1",
    ),
    (
        _replace_frame(RAW, 1, _jpeg_claiming(65535, 60000), encoding="jpeg", shape=...),
        None,
        P.TOO_LARGE,
        "65535x60000 (width x height) exceeds the limit",
        "q1",
    ),
    (_with_header(RAW, id="x" * 257), None, P.TOO_LARGE, "'id' is a string of 257 characters", None),
    (_with_header(RAW, client="c" * 300), None, P.TOO_LARGE, "'client' is a string of 300 characters", "q1"),
    (
        _with_header(RAW, op="enroll", place=1, metadata={"note": "x" * 5000}),
        None,
        P.TOO_LARGE,
        "'metadata' is 5011 bytes as compact JSON, the limit is 4096",
        "q1",
    ),
    (
        [json.dumps({"v": 1, "op": "remove", "id": 3, "places": list(range(10_001))}).encode()],
        None,
        P.TOO_LARGE,
        "'places' has 10001 values, the limit is 10000",
        3,
    ),
    (RAW, SMALL, P.TOO_LARGE, f"bytes, the limit is {len(RAW[0]) + 100}", "q1"),
    (_with_header(RAW, pad="x" * 600), SMALL, P.TOO_LARGE, "the header (frame 0) is", None),
]


@pytest.mark.parametrize(("frames", "limits", "code", "words", "request_id"), ERROR_CASES)
def test_each_bad_message_gets_its_error_code_and_a_message_naming_the_problem(frames, limits, code, words, request_id):
    err = _decode_error(frames, limits or P.DEFAULT_LIMITS)
    assert err.code == code, err.message
    assert words in err.message
    assert err.request_id == request_id
    assert str(err) == f"{code}: {err.message}"
    # and it makes a valid error reply
    reply = P.decode_reply(P.encode_error(err.request_id, err.code, err.message))
    assert reply == {"v": 1, "ok": False, "id": request_id, "error": {"code": code, "message": err.message}}


def test_every_request_side_error_code_has_a_case():
    server_side = {P.NO_LABELS, P.NOT_FOUND, P.INTERNAL, P.BUSY}
    assert {case[2] for case in ERROR_CASES} == set(P.ERROR_CODES) - server_side
    assert len(set(P.ERROR_CODES)) == len(P.ERROR_CODES) == 13


@pytest.mark.parametrize("code", [P.NO_LABELS, P.NOT_FOUND, P.INTERNAL, P.BUSY])
def test_the_server_side_error_codes_make_error_replies(code):
    reply = P.decode_reply(P.encode_error("id-9", code, f"{code} happened"))
    assert reply["error"] == {"code": code, "message": f"{code} happened"}
    assert P.ProtocolError(code, "m", 4).request_id == 4


def test_every_error_code_is_documented():
    text = DOC.read_text()
    for code in P.ERROR_CODES:
        assert f"`{code}`" in text, code
    for op in P.OPS:
        assert f"`{op}`" in text, op


def test_a_huge_claimed_shape_is_refused_from_the_header_without_allocating():
    cases = [
        _with_array(RAW, 0, shape=[100_000, 100_000, 3]),
        _replace_frame(RAW, 1, _png_claiming(100_000, 100_000), encoding="png", shape=...),
        _replace_frame(RAW, 2, _png_claiming(8000, 8000, 16, 0), encoding="png", dtype=..., shape=...),
        _replace_frame(RAW, 1, _jpeg_claiming(65535, 65535), encoding="jpeg", shape=...),
    ]
    for frames in cases:
        tracemalloc.start()
        t0 = time.perf_counter()
        try:
            err = _decode_error(frames)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert err.code == P.TOO_LARGE
        assert peak < 1_000_000, peak
        assert time.perf_counter() - t0 < 0.5


def test_a_png_within_the_limits_whose_data_is_missing_is_a_bad_image_not_a_crash():
    frames = _replace_frame(RAW, 1, _png_claiming(W, H), encoding="png", shape=...)
    assert _decode_error(frames).code == P.BAD_IMAGE


# ---------------------------------------------------------------------------------------------- replies


def test_replies_are_strict_json_and_round_trip():
    result = {
        "matches": [{"entry_id": np.int64(3), "score": np.float32(0.25), "pose": np.eye(4)}],
        "db_size": np.uint32(10),
        "calibrated": np.bool_(True),
        "names": ("a", "b"),
        "by_place": {np.int64(4): 1},
    }
    data = P.encode_reply("q-7", result)
    parsed = json.loads(data, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert parsed == P.decode_reply(data)
    assert parsed["v"] == 1 and parsed["ok"] is True and parsed["id"] == "q-7"
    assert parsed["matches"][0] == {"entry_id": 3, "score": 0.25, "pose": np.eye(4).tolist()}
    assert (parsed["db_size"], parsed["calibrated"], parsed["names"], parsed["by_place"]) == (
        10,
        True,
        ["a", "b"],
        {"4": 1},
    )
    assert P.decode_reply(P.encode_reply(None, {"pong": True})) == {"v": 1, "ok": True, "id": None, "pong": True}
    assert P.decode_reply(bytearray(P.encode_reply(5, {})))["id"] == 5


@pytest.mark.parametrize(
    ("result", "message"),
    [
        ({"score": float("nan")}, "result.score is nan"),
        ({"m": [{"s": np.float32("inf")}]}, r"result.m\[0\].s is inf"),
        ({"x": object()}, "result.x is a object"),
        ({"ok": False}, "may not use the reply keys 'ok'"),
        ({"s": "\ud800"}, "lone surrogate"),
        ([1, 2], "result must be a dict"),
    ],
)
def test_encode_reply_refuses_results_that_are_not_strict_json(result, message):
    with pytest.raises(ValueError, match=message):
        P.encode_reply(1, result)


def test_encode_error_checks_its_code_and_id():
    with pytest.raises(ValueError, match="unknown error code 'oops'"):
        P.encode_error(1, "oops", "m")
    with pytest.raises(ValueError, match="a request id is a string, an integer or None"):
        P.encode_error(1.5, P.INTERNAL, "m")
    with pytest.raises(ValueError, match="unknown protocol error code"):
        P.ProtocolError("oops", "m")


@pytest.mark.parametrize(
    ("data", "code"),
    [
        (b"", P.BAD_JSON),
        (b"\x00\xff garbage", P.BAD_JSON),
        (b"[]", P.BAD_JSON),
        (b'{"v": 1, "ok": true, "id": 1, "x": NaN}', P.BAD_JSON),
        (b'{"ok": true, "id": 1}', P.BAD_HEADER),
        (b'{"v": 2, "ok": true, "id": 1}', P.BAD_VERSION),
        (b'{"v": 1, "ok": "yes", "id": 1}', P.BAD_HEADER),
        (b'{"v": 1, "ok": true}', P.BAD_HEADER),
        (b'{"v": 1, "ok": false, "id": 1}', P.BAD_HEADER),
        (b'{"v": 1, "ok": false, "id": 1, "error": {"code": 3, "message": "m"}}', P.BAD_HEADER),
    ],
)
def test_decode_reply_refuses_garbage(data, code):
    with pytest.raises(P.ProtocolError) as exc:
        P.decode_reply(data)
    assert exc.value.code == code


def test_decode_reply_passes_unknown_error_codes_through():
    data = b'{"v": 1, "ok": false, "id": "a", "error": {"code": "new_code", "message": "m"}, "extra": 1}'
    assert P.decode_reply(data)["error"]["code"] == "new_code"


def test_limits_are_checked():
    limits = P.Limits()
    assert (limits.max_pixels, limits.max_frames) == (2**22, 4)
    # the largest valid message fits: raw rgb, float32 depth and labels at max_pixels, and a full header
    assert limits.max_message_bytes >= (3 + 4 + 1) * limits.max_pixels + limits.max_header_bytes
    assert limits.max_frame_bytes == 4 * limits.max_pixels  # the biggest frame: float32 depth
    with pytest.raises(ValueError, match=r"Limits\.max_k must be a positive integer"):
        P.Limits(max_k=0)


# ---------------------------------------------------------------------------------------------- fuzzing


def _decodes_or_refuses(frames, limits: P.Limits = P.DEFAULT_LIMITS) -> P.Request | None:
    """decode_request either returns a valid Request or raises ProtocolError with a known code."""
    try:
        req = P.decode_request(frames, limits)
    except P.ProtocolError as exc:
        assert exc.code in P.ERROR_CODES
        assert isinstance(exc.message, str) and exc.message
        assert exc.request_id is None or isinstance(exc.request_id, str | int)
        P.decode_reply(P.encode_error(exc.request_id, exc.code, exc.message))  # always a valid reply
        return None
    _assert_valid(req)
    return req


@fuzz(150)
@given(st.lists(st.binary(max_size=80), max_size=5))
def test_fuzz_arbitrary_byte_frames(frames):
    _decodes_or_refuses(frames)


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    # no subnormals: Embedders made by earlier tests left this thread flushing them to zero (onnxruntime's
    # set_denormal_as_zero is per thread and for good, runtime/embedder.py), and hypothesis refuses them then
    | st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=False)
    | st.text(max_size=12),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12,
)
HEADER_KEYS = [
    "v",
    "op",
    "id",
    "client",
    "k",
    "stream",
    "details",
    "place",
    "pose",
    "metadata",
    "entry_ids",
    "places",
    "intrinsics",
    "arrays",
]


@fuzz(150)
@given(
    st.dictionaries(st.sampled_from(HEADER_KEYS) | st.text(max_size=5), JSON_VALUES, max_size=8),
    st.sampled_from(P.OPS),
    st.lists(st.binary(max_size=40), max_size=3),
)
def test_fuzz_json_headers_of_random_values(header, op, blobs):
    header = {"v": 1, "op": op, "id": 1, **header}
    _decodes_or_refuses([json.dumps(header).encode(), *blobs])


def _base_messages() -> list[list[bytes]]:
    return [
        _query(),
        _query("png"),
        _query("jpeg", labels=None),
        P.encode_request(
            "enroll",
            "e",
            rgb=_rgb(),
            depth=_depth_m(),
            labels=_labels(),
            intrinsics=INTR,
            place=2,
            pose=np.eye(4),
            client="c",
        ),
    ]


BASES = _base_messages()
FIELD_VALUES = JSON_VALUES | st.sampled_from(
    [
        [100_000, 100_000, 3],
        [H, W, 3],
        [H, W],
        [0, W],
        [-1, W, 3],
        [H, W, 1],
        [2**64, 1],
        "uint16",
        "float32",
        "float64",
        "int8",
        "png",
        "jpeg",
        "raw",
        "rgb",
        "depth",
        "labels",
        "robot-1",
        "s" * 64,
        "s" * 65,
        True,
        [1.0, 1.0, 1.0, 1.0],
        [0.0, 1.0, 1.0, 1.0],
        [1e308, 1e308, -1e308, 1.0],
        10**400,
    ]
)


# Field and descriptor edits weigh more: they reach deeper checks than frame-count changes.
MUTATIONS = (
    ["drop", "duplicate", "truncate", "extra", "delete", "nonfinite", "nan_depth", "swap", "text"]
    + ["flip"] * 3
    + ["field"] * 4
    + ["descriptor"] * 4
)


class _Message:
    """A message being mutated: its binary frames, its header and, once a mutation garbled it, its header text."""

    def __init__(self, frames: list[bytes]) -> None:
        self.frames = list(frames)
        self.header = json.loads(frames[0])
        self.raw_header: bytes | None = None

    def binary_frame(self, draw) -> int | None:
        """A binary frame's index, or None if there is none."""
        return draw(st.integers(1, len(self.frames) - 1)) if len(self.frames) > 1 else None


def _drop(draw, m: _Message) -> None:
    i = m.binary_frame(draw)
    if i is not None:
        del m.frames[i]


def _duplicate(draw, m: _Message) -> None:
    i = m.binary_frame(draw)
    if i is not None:
        m.frames.insert(i, m.frames[i])


def _truncate(draw, m: _Message) -> None:
    i = m.binary_frame(draw)
    if i is not None:
        m.frames[i] = m.frames[i][: draw(st.integers(0, max(0, len(m.frames[i]) - 1)))]


def _flip(draw, m: _Message) -> None:
    i = m.binary_frame(draw)
    if i is None or not m.frames[i]:
        return
    blob = bytearray(m.frames[i])
    for _ in range(draw(st.integers(1, 6))):
        j = draw(st.integers(0, len(blob) - 1))
        blob[j] ^= draw(st.integers(1, 255))
    m.frames[i] = bytes(blob)


def _extra(draw, m: _Message) -> None:
    m.frames.append(draw(st.binary(max_size=64)))


def _field(draw, m: _Message) -> None:
    m.header[draw(st.sampled_from(HEADER_KEYS))] = draw(FIELD_VALUES)


def _descriptor(draw, m: _Message) -> None:
    arrays = m.header.get("arrays")
    if isinstance(arrays, list) and arrays:
        d = arrays[draw(st.integers(0, len(arrays) - 1))]
        if isinstance(d, dict):
            d[draw(st.sampled_from(["name", "encoding", "dtype", "shape"]))] = draw(FIELD_VALUES)


def _delete(draw, m: _Message) -> None:
    m.header.pop(draw(st.sampled_from(HEADER_KEYS)), None)


def _nonfinite(draw, m: _Message) -> None:
    """NaN/inf become JSON NaN/Infinity tokens, 1e308 * 10 overflows on parsing."""
    value = draw(st.sampled_from([float("nan"), float("inf"), -float("inf"), 0.0, -1.0, 1e308, 10**400]))
    m.header["intrinsics"] = [value, 1.0, 1.0, 1.0]


def _nan_depth(draw, m: _Message) -> None:
    depth = np.full((H, W), np.nan, np.float32)
    depth[draw(st.integers(0, H - 1))] = draw(st.floats(width=32, allow_subnormal=False))
    m.frames[2:3] = [depth.tobytes()]
    if isinstance(m.header.get("arrays"), list) and len(m.header["arrays"]) > 1:
        m.header["arrays"][1] = {"name": "depth", "encoding": "raw", "dtype": "float32", "shape": [H, W]}


def _swap(draw, m: _Message) -> None:
    if len(m.frames) > 2:
        i, j = m.binary_frame(draw), m.binary_frame(draw)
        m.frames[i], m.frames[j] = m.frames[j], m.frames[i]


def _text(draw, m: _Message) -> None:
    raw = json.dumps(m.header).encode()
    cut = draw(st.integers(0, len(raw)))
    m.raw_header = raw[:cut] + draw(st.binary(max_size=3)) + raw[cut + 1 :]


MUTATORS = {
    "drop": _drop,
    "duplicate": _duplicate,
    "truncate": _truncate,
    "flip": _flip,
    "extra": _extra,
    "field": _field,
    "descriptor": _descriptor,
    "delete": _delete,
    "nonfinite": _nonfinite,
    "nan_depth": _nan_depth,
    "swap": _swap,
    "text": _text,
}


@st.composite
def mutated_messages(draw) -> list[bytes]:
    m = _Message(BASES[draw(st.integers(0, len(BASES) - 1))])
    for _ in range(draw(st.integers(1, 4))):
        MUTATORS[draw(st.sampled_from(MUTATIONS))](draw, m)
    head = m.raw_header if m.raw_header is not None else json.dumps(m.header).encode()  # allow_nan: NaN tokens too
    return [head, *m.frames[1:]]


@fuzz(400)
@given(mutated_messages())
def test_fuzz_mutations_of_valid_messages(frames):
    _decodes_or_refuses(frames)


@fuzz(60)
@given(st.sampled_from(range(len(BASES))), st.integers(0, 10**6))
def test_fuzz_tiny_limits(base, seed):
    rng = np.random.default_rng(seed)
    limits = P.Limits(**{name: int(rng.integers(1, 5000)) for name in P.Limits.__dataclass_fields__})
    _decodes_or_refuses(BASES[base], limits)


def test_enroll_and_remove_need_a_client_and_deadline_ms_is_a_bounded_integer():
    for frames in (
        _with_header(
            P.encode_request("enroll", 1, rgb=_rgb(), depth=_depth_mm(), intrinsics=INTR, place=2, client="c"),
            client=...,
        ),
        [b'{"v": 1, "op": "remove", "id": 2, "places": [1]}'],
    ):
        err = _decode_error(frames, P.DEFAULT_LIMITS)
        assert err.code == P.BAD_FIELD and "needs 'client'" in err.message and err.op in P.CLIENT_OPS
    assert P.decode_request([b'{"v": 1, "op": "ping", "id": 3, "deadline_ms": 250}']).deadline_ms == 250
    for bad in (0, -1, 1.5, "10", True, P.MAX_DEADLINE_MS + 1):
        err = _decode_error(
            [json.dumps({"v": 1, "op": "ping", "id": 3, "deadline_ms": bad}).encode()], P.DEFAULT_LIMITS
        )
        assert err.code == P.BAD_FIELD and "'deadline_ms'" in err.message


def test_peek_header_reads_what_the_server_needs_and_never_raises():
    frames = _with_header(_query(), deadline_ms=40)
    assert P.peek_header(frames) == ("q1", "query", 40)
    assert P.peek_header([b'{"v": 1, "op": "jump", "id": 7, "deadline_ms": "soon"}']) == (7, None, None)
    for junk in ([], [b""], [b"\xff\xfe"], [b"[1, 2]"], [b'{"id": {"x": 1}}'], [b"x" * (2**20 + 1)]):
        assert P.peek_header(junk) == (None, None, None)
    with pytest.raises(P.ProtocolError, match="5 frames, the limit is 4"):
        P.check_message_size([b"{}"] * 5)
    with pytest.raises(P.ProtocolError, match="the message is 11 bytes, the limit is 10"):
        P.check_message_size([b"x" * 6, memoryview(b"y" * 5)], P.Limits(max_message_bytes=10))


def test_focal_lengths_are_refused_at_zero_on_a_thread_that_flushes_denormals(tmp_path):
    """The first onnxruntime session sets denormals-are-zero on its thread (vpr.runtime.onnx_model), where
    msgspec's ``gt=0`` on floats would let 0 through: fx and fy are checked in Python. Run in a fresh
    interpreter so that the order of the tests does not decide which thread state this sees."""
    code = r"""
import json, sys
from vpr.runtime import default_model_path
from vpr.runtime.embedder import Embedder
from vpr.service import protocol as P
Embedder(default_model_path())  # the process's first session: flush-to-zero and denormals-are-zero here
out = []
for fx in (0.0, -0.0, 5e-324, -1.0):
    header = {"v": 1, "op": "query", "id": "q", "intrinsics": [fx, 1.0, 1.0, 1.0], "arrays": []}
    try:
        P.decode_request([json.dumps(header).encode()])
        out.append("accepted")
    except P.ProtocolError as exc:
        out.append(f"{exc.code}: {exc}")
print(json.dumps(out))
"""
    import json
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 0, res.stderr
    replies = json.loads(res.stdout.strip().splitlines()[-1])
    assert all("'intrinsics' fx must be > 0" in r for r in replies), replies
