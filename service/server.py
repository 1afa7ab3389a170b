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

This module is the command line; the parts: the settings (``vpr.service.config.ServeConfig``), the request
handler (``vpr.service.handler.Service``, ``open_service``) and the serving loop
(``vpr.service.broker.Server``).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import zmq.auth

from vpr.runtime import default_model_path
from vpr.runtime.embedder import Embedder
from vpr.service.broker import Server
from vpr.service.config import DEFAULT_BIND, ServeConfig
from vpr.service.handler import open_service
from vpr.service.journal import repair_journal

__all__ = ["ServeConfig", "Server", "main", "make_keys", "open_service"]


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
