"""Benchmark of ``vpr-serve`` on loopback: throughput and latency for 1, 2, 4 clients and 1, 2 workers.

    .venv/bin/vpr-sim --preset tiny --seed 1 --out data/tiny
    .venv/bin/python bench/service.py data/tiny --out bench/service.md

The server runs in this process (the shipped default model, the shipped demo database, onnxruntime on
one thread per worker); each client is its own process (spawned) sending ``query`` requests with the
320x240 frames of the dataset (rgb, depth and labels as PNG, ``Client``'s default) for ``--seconds``
seconds. Latency is the client's round trip (encode, send, server work, reply); p50 and p99 over all
requests of a cell. The table goes to stdout (and ``--out``).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")


def _client(endpoint: str, dataset: str, seconds: float, start: float, out: mp.Queue) -> None:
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


def main() -> None:
    ap = argparse.ArgumentParser(description="vpr-serve throughput and latency on loopback.")
    ap.add_argument("dataset", type=Path, help="query frames (e.g. the tiny world)")
    ap.add_argument("--seconds", type=float, default=8.0, help="length of each cell")
    ap.add_argument("--out", type=Path, help="also write the table here")
    args = ap.parse_args()

    import numpy as np

    from vpr.runtime import default_db_path, default_model_path
    from vpr.service.server import ServeConfig, Server, open_service

    lines = [
        f"vpr-serve on loopback ({platform.machine()}, {os.cpu_count()} cores), shipped model and demo database, "
        f"{args.dataset.name} frames 320x240 as PNG, {args.seconds:.0f} s per cell; clients are processes.",
        "",
        "| workers | clients | frames/s | p50 ms | p99 ms | requests |",
        "|---|---|---|---|---|---|",
    ]
    spawn = mp.get_context("spawn")
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            db = Path(tmp) / "places.npz"
            shutil.copyfile(default_db_path(), db)
            cfg = ServeConfig(bind="tcp://127.0.0.1:0", workers=workers)
            server = Server(open_service(default_model_path(), db, cfg), cfg)
            endpoint = server.start()
            try:
                for clients in (1, 2, 4):
                    q = spawn.Queue()
                    start = time.time() + 3.0 + 0.5 * clients  # let every client import and connect
                    procs = [
                        spawn.Process(target=_client, args=(endpoint, str(args.dataset), args.seconds, start, q))
                        for _ in range(clients)
                    ]
                    for p in procs:
                        p.start()
                    times = np.concatenate([np.asarray(q.get(timeout=120 + args.seconds)) for _ in procs])
                    for p in procs:
                        p.join(timeout=30)
                    lines.append(
                        f"| {workers} | {clients} | {len(times) / args.seconds:.1f} | "
                        f"{1e3 * np.percentile(times, 50):.1f} | {1e3 * np.percentile(times, 99):.1f} | {len(times)} |"
                    )
                    print(lines[-1], flush=True)
            finally:
                server.stop(save=False)
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
