"""Benchmark of ``vpr-serve`` on loopback: throughput and latency, and behaviour under abuse, for this
checkout's server and (optionally) an older one, side by side in one run.

    .venv/bin/vpr-sim --preset tiny --seed 1 --out data/tiny
    git worktree add /tmp/vpr-before <commit>          # only to compare with an older server
    .venv/bin/python bench/service.py data/tiny --before /tmp/vpr-before --out bench/service.md

Each server is its own process (``python -m vpr.service.server``; an older checkout runs from its own
source folders with this environment's packages), on the shipped default model and a copy of the shipped
demo database, onnxruntime on one thread per worker. Clients are processes too.

Throughput: each client sends ``query`` requests with the 320x240 frames of the dataset (rgb, depth and
labels as PNG, ``Client``'s default) for ``--seconds`` seconds; latency is the client's round trip;
p50 and p99 over all requests of a cell.

Abuse (issue 16's reproductions), two workers:

- ``oversize``: five clients at once each send one message of four 50 MB frames, then five send four
  15 MB frames (each under the per-frame limit, 60 MB in all); the server's peak memory (VmHWM) before
  and after, and the replies.
- ``pipeline``: one DEALER sends 300 queries at once; replies received (served or ``busy``), and when
  the last came.
- ``sigterm``: four DEALERs keep 10 queries each in flight; SIGTERM; how long until the process exits and
  how many of the 40 requests got no reply.

The server process and the load are ``vpr.baselines.service_load``'s.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path

from vpr.baselines.report import publish
from vpr.baselines.service_load import ServerProcess, abuse, sigterm, throughput


def measure(
    versions: list[tuple[str, Path | None]], dataset: Path, seconds: float
) -> tuple[dict[tuple[str, int, int], str], dict[str, dict]]:
    """Every server version's throughput rows by (version, workers, clients), and with two workers its
    behaviour under abuse; the versions alternate cell by cell (drift hits both)."""
    from vpr.runtime import default_db_path

    results: dict[str, dict] = {}
    rows: dict[tuple[str, int, int], str] = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            servers = {}
            try:
                for name, src in versions:
                    db = Path(tmp) / name / "places.npz"
                    db.parent.mkdir()
                    shutil.copyfile(default_db_path(), db)
                    servers[name] = ServerProcess(src, db, workers, Path(tmp) / name)
                for clients in (1, 2, 4):
                    for name, server in servers.items():
                        fps, p50, p99, n = throughput(server, dataset, seconds, clients)
                        rows[name, workers, clients] = (
                            f"| {name} | {workers} | {clients} | {fps:.1f} | {p50:.1f} | {p99:.1f} | {n} |"
                        )
                        print(rows[name, workers, clients], flush=True)
                if workers == 2:
                    for name, server in servers.items():
                        results[name] = abuse(server, dataset) | {"sigterm": sigterm(server, str(dataset))}
                        print(name, json.dumps(results[name]), flush=True)
            finally:
                for server in servers.values():
                    if server.proc.poll() is None:
                        server.stop()
    return rows, results


def abuse_lines(results: dict[str, dict]) -> list[str]:
    """The table of behaviour under abuse, one row per server version."""
    lines = [
        "",
        "Under abuse (two workers). oversize: five messages at once of four frames each, the server's peak memory "
        "added; pipeline: 300 queries at once from one DEALER; sigterm: 4 x 10 queries in flight.",
        "",
        "| server | 5 x 4 x 50 MB: peak added | replies | 5 x 4 x 15 MB: peak added | replies | pipeline: replies "
        "(served, busy) | last reply | SIGTERM: exit | unanswered |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, a in results.items():
        big, mid, pipe, term = a["oversize_50"], a["oversize_15"], a["pipeline"], a["sigterm"]
        lines.append(
            f"| {name} | {big['peak_added_mb']:.0f} MB | {', '.join(sorted(set(big['replies'])))} | "
            f"{mid['peak_added_mb']:.0f} MB | {', '.join(sorted(set(mid['replies'])))} | "
            f"{pipe['replies']} of 300 ({pipe['served']}, {pipe['busy']}) | {pipe['last_s']:.2f} s | "
            f"{term['exit_s']:.2f} s | {term['unanswered']} of {term['requests']} |"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description="vpr-serve throughput, latency and behaviour under abuse, on loopback.")
    ap.add_argument("dataset", type=Path, help="query frames (e.g. the tiny world)")
    ap.add_argument("--before", type=Path, help="a checkout of an older version, measured beside this one")
    ap.add_argument("--seconds", type=float, default=8.0, help="length of each throughput cell")
    ap.add_argument("--out", type=Path, help="also write the tables here")
    args = ap.parse_args()
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # for the servers and clients this starts
    versions: list[tuple[str, Path | None]] = [("now", None)]
    if args.before is not None:
        if not (args.before / "service" / "server.py").is_file():
            ap.error(f"{args.before} is not a checkout of this project (no service/server.py)")
        versions.insert(0, ("before", args.before.resolve()))
    rows, results = measure(versions, args.dataset, args.seconds)
    order = [v[0] for v in versions]
    lines = [
        f"vpr-serve on loopback ({platform.machine()}, {os.cpu_count()} cores), shipped model and demo database, "
        f"{args.dataset.name} frames 320x240 as PNG, {args.seconds:.0f} s per cell; servers and clients are "
        "processes, measured in one run.",
        "",
        "| server | workers | clients | frames/s | p50 ms | p99 ms | requests |",
        "|---|---|---|---|---|---|---|",
        *(rows[key] for key in sorted(rows, key=lambda k: (order.index(k[0]), k[1], k[2]))),
        *abuse_lines(results),
    ]
    publish("\n".join(lines) + "\n", args.out)


if __name__ == "__main__":
    main()
