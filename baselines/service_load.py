"""Load on a ``vpr-serve`` on loopback, for ``bench/service.py`` (its docstring says what is measured): a
server of a source tree in its own process (``ServerProcess``), query clients in processes of their own
(``throughput``), and the abuse of issue 16 (``abuse``: oversized messages and a pipeline of queries;
``sigterm``: queries in flight when the server is told to stop).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vpr.baselines.checkout import checkout_env


def free_port() -> int:
    """A TCP port of the loopback interface nobody listens on (now)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``vpr-serve`` of a source tree (None: this environment's install) in its own process."""

    def __init__(self, src: Path | None, db: Path, workers: int, tmp: Path) -> None:
        env = checkout_env(src, tmp)
        self.port = free_port()
        self.endpoint = f"tcp://127.0.0.1:{self.port}"
        cmd = [sys.executable, "-m", "vpr.service.server", "--db", str(db), "--bind", self.endpoint]
        cmd += ["--workers", str(workers), "--log-level", "warning"]
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        from vpr.service.client import Client

        with Client(self.endpoint, timeout_ms=1000, retries=60) as c:
            c.ping()

    def memory_mb(self) -> tuple[float, float]:
        """(VmRSS, VmHWM) of the server process, in MB."""
        fields = {}
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            fields[key] = value
        return tuple(int(fields[k].split()[0]) / 1024 for k in ("VmRSS", "VmHWM"))

    def stop(self) -> float:
        """SIGTERM; seconds until the process exited."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return time.monotonic() - t0


def query_client(endpoint: str, dataset: str, seconds: float, start: float, out: mp.Queue) -> None:
    """From ``start``, ``query`` requests of the dataset's frames for ``seconds``; puts the round trips (s)."""
    from vpr.runtime.readers import open_dataset
    from vpr.service.client import Client

    frames = list(open_dataset(dataset))
    times = []
    with Client(endpoint, timeout_ms=30000, retries=0) as c:
        c.ping()
        while time.time() < start:
            time.sleep(0.001)
        i = 0
        while time.time() < start + seconds:
            f = frames[i % len(frames)]
            t0 = time.perf_counter()
            c.query(f.rgb, f.depth, f.intrinsics.as_tuple(), labels=f.labels, k=5)
            times.append(time.perf_counter() - t0)
            i += 1
    out.put(times)


def oversize_client(endpoint: str, frame_mb: int, start: float, out: mp.Queue) -> None:
    """At ``start``, one query of four ``frame_mb`` MB frames; puts the error code of the reply."""
    s = dealer(endpoint)
    blob = b"x" * (frame_mb * 10**6)
    header = json.dumps({"v": 1, "op": "query", "id": "big"}).encode()
    while time.time() < start:
        time.sleep(0.001)
    s.send_multipart([b"", header, blob, blob, blob, blob])
    got = s.poll(5000)
    out.put(json.loads(s.recv_multipart()[1])["error"]["code"] if got else "no reply (dropped)")
    s.close()


def dealer(endpoint: str) -> Any:
    """A ZeroMQ DEALER socket connected to ``endpoint`` that drops unsent messages on close."""
    import zmq

    s = zmq.Context.instance().socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    return s


def query_message(dataset: str, rid: object) -> list[bytes]:
    """The frames of a ``query`` request (id ``rid``) of the dataset's first frame, images as PNG."""
    from vpr.runtime.readers import open_dataset
    from vpr.service import protocol as P

    f = next(iter(open_dataset(dataset)))
    return P.encode_request(
        "query", rid, rgb=f.rgb, depth=f.depth, labels=f.labels, intrinsics=f.intrinsics.as_tuple(), encoding="png"
    )


def with_id(frames: list[bytes], rid: object) -> list[bytes]:
    """A request's frames with its id replaced by ``rid``."""
    return [json.dumps(json.loads(frames[0]) | {"id": rid}).encode(), *frames[1:]]


def pipeline(endpoint: str, dataset: str, n: int = 300) -> dict:
    """``n`` queries sent at once from one socket: the replies (served or ``busy``), and when the last came."""
    frames = query_message(dataset, 0)
    s = dealer(endpoint)
    t0 = time.monotonic()
    for i in range(n):
        s.send_multipart([b"", *with_id(frames, i)])
    codes, last = [], 0.0
    while len(codes) < n and s.poll(15000):
        r = json.loads(s.recv_multipart()[1])
        codes.append("ok" if r["ok"] else r["error"]["code"])
        last = time.monotonic() - t0
    s.close()
    return {"replies": len(codes), "served": codes.count("ok"), "busy": codes.count("busy"), "last_s": last}


def sigterm(server: ServerProcess, dataset: str, clients: int = 4, depth: int = 10) -> dict:
    """``clients`` sockets with ``depth`` queries each in flight, then SIGTERM: how long the server took to
    exit and how many requests got no reply."""
    frames = query_message(dataset, 0)
    socks = []
    for c in range(clients):
        s = dealer(server.endpoint)
        for i in range(depth):
            s.send_multipart([b"", *with_id(frames, c * depth + i)])
        socks.append(s)
    time.sleep(0.2)
    exit_s = server.stop()
    answered = 0
    for s in socks:
        while s.poll(500):
            s.recv_multipart()
            answered += 1
        s.close()
    return {"exit_s": exit_s, "unanswered": clients * depth - answered, "requests": clients * depth}


def in_processes(target: Callable[..., None], args: list[tuple], timeout: float) -> list:
    """``target(*a, queue)`` in a spawned process for each ``a`` of ``args``, each putting one result on the
    queue; the results in the order they came."""
    spawn = mp.get_context("spawn")
    q = spawn.Queue()
    procs = [spawn.Process(target=target, args=(*a, q)) for a in args]
    for p in procs:
        p.start()
    out = [q.get(timeout=timeout) for _ in procs]
    for p in procs:
        p.join(timeout=30)
    return out


def throughput(server: ServerProcess, dataset: Path, seconds: float, clients: int) -> tuple[float, float, float, int]:
    """Frames per second, p50 and p99 round trip (ms) and requests of ``clients`` query clients sending
    for ``seconds``."""
    import numpy as np

    start = time.time() + 3.0 + 0.5 * clients  # let every client import and connect
    args = [(server.endpoint, str(dataset), seconds, start)] * clients
    times = np.concatenate([np.asarray(t) for t in in_processes(query_client, args, 120 + seconds)])
    return len(times) / seconds, 1e3 * np.percentile(times, 50), 1e3 * np.percentile(times, 99), len(times)


def abuse(server: ServerProcess, dataset: Path) -> dict:
    """Peak memory added by oversized messages (50 MB frames, then 15 MB ones) and the replies, and the
    ``pipeline`` of queries."""
    out: dict = {}
    rss0, hwm0 = server.memory_mb()
    for mb in (50, 15):
        start = time.time() + 3.0
        replies = sorted(in_processes(oversize_client, [(server.endpoint, mb, start)] * 5, 120))
        time.sleep(0.5)
        _, hwm = server.memory_mb()
        out[f"oversize_{mb}"] = {"peak_added_mb": hwm - hwm0, "replies": replies}
        hwm0 = hwm
    out["rss_mb"] = rss0
    out["pipeline"] = pipeline(server.endpoint, str(dataset))
    return out
