"""``vpr-db``: build, inspect and evaluate place databases with the lean runtime (no torch).

    vpr-db build DATASET --out places.npz [--model model.onnx] [--condition day --camera forward]
    vpr-db info places.npz
    vpr-db eval DATASET [--db places.npz] [--model model.onnx] [--condition night --camera left] [--json]

``--model`` defaults to the shipped model (``vpr.runtime.default_model_path()``), ``--db`` to the shipped
demo database (``default_db_path()``). Labels (``--labels``): ``auto`` uses a dataset's label images and
segments the RGB of a dataset without them (an RGB-D-only one) with ``--segmenter`` (default: the shipped
segmenter; ``--class-map`` for one of your own, ``docs/segmenter.md``); ``frame`` requires label images;
``segmenter`` segments every frame even where labels exist. ``build`` and ``eval`` take ``--condition``,
``--camera`` and ``--sequence`` filters (comma-separated, may be repeated); an unknown value is an error listing the
dataset's values. ``build`` refuses to replace an existing file unless ``--force`` (or adds to it with
``--append``, which checks the model). Errors print ``vpr-db: error: <message>`` and exit 2.

Each step is a function (``build_db``, ``evaluate_db``) that the CLI only wraps.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.runtime import default_db_path, default_model_path, default_segmenter_path
from vpr.runtime.embedder import Embedder
from vpr.runtime.frame import Frame
from vpr.runtime.metrics import pr_curve
from vpr.runtime.placedb import DTYPES, PlaceDB
from vpr.runtime.readers import Dataset, open_frames
from vpr.runtime.readers.cli import _values
from vpr.runtime.recognizer import LABEL_SOURCES, STAGES, Recognizer
from vpr.runtime.segmenter import Segmenter

PROG = "vpr-db"


def _entry_metadata(frame: Frame, segmenter: Segmenter | None, labels: str) -> dict:
    m = frame.meta
    segmented = labels == "segmenter" or frame.labels is None
    return {
        "source": m.source,
        "sequence": m.sequence,
        "condition": m.condition,
        "camera": m.camera,
        "index": m.index,
        "labels": f"segmenter {segmenter.info.model_id}" if segmented and segmenter is not None else "frame",
    }


def open_segmenter(
    ds: Dataset,
    labels: str = "auto",
    segmenter: str | Path | Segmenter | None = None,
    class_map: str | Path | None = None,
) -> Segmenter | None:
    """The segmenter the label source needs for ``ds``: none with ``labels="frame"``, or with ``"auto"``
    on a dataset whose frames all have label images (unless ``segmenter`` is given); else the given one
    or the shipped default."""
    if labels not in LABEL_SOURCES:
        raise ValueError(f"unknown label source {labels!r}; valid: {', '.join(LABEL_SOURCES)}")
    if labels == "frame":
        if segmenter is not None or class_map is not None:
            raise ValueError("a segmenter or class map was given, but labels='frame' uses none")
        return None
    if isinstance(segmenter, Segmenter):
        return segmenter
    if labels == "auto" and segmenter is None and class_map is None and ds.has_labels:
        return None
    return Segmenter(segmenter or default_segmenter_path(), class_map=class_map)


def build_db(
    dataset: str | Path | Dataset,
    out: str | Path,
    model: str | Path | None = None,
    conditions: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    sequences: Sequence[str] | None = None,
    dtype: str = "float32",
    append: bool = False,
    force: bool = False,
    progress: bool = True,
    labels: str = "auto",
    segmenter: str | Path | Segmenter | None = None,
    class_map: str | Path | None = None,
) -> Path:
    """Enrol every (filtered) frame of a dataset that has a place label; returns the saved file. Each
    entry's metadata says where its labels came from (``"frame"`` or ``"segmenter <id>"``)."""
    out = Path(out)
    if out.exists() and not (append or force):
        raise ValueError(f"{out} exists: pass --append to add to it or --force to replace it")
    embedder = Embedder(model or default_model_path())
    ds = open_frames(dataset, conditions, cameras, sequences)
    db = (
        PlaceDB.load(out, model_id=embedder.model_id)
        if append and out.exists()
        else PlaceDB(embedder.dim, embedder.model_id, dtype)
    )
    seg = open_segmenter(ds, labels, segmenter, class_map)
    rec = Recognizer(embedder, db, segmenter=seg, labels=labels)
    skipped = 0
    for frame in tqdm(ds, total=len(ds), desc="enrolling", unit="frame", disable=not progress):
        if frame.meta.place < 0:
            skipped += 1
            continue
        rec.enrol(frame, frame.meta.place, _entry_metadata(frame, seg, labels))
    if skipped == len(ds):
        raise ValueError(f"none of the {len(ds)} frames has a place label; nothing to enrol")
    if skipped:
        print(f"{PROG}: skipped {skipped} frames without a place label", file=sys.stderr)
    return db.save(out)


def evaluate_db(
    dataset: str | Path | Dataset,
    db: str | Path | None = None,
    model: str | Path | None = None,
    conditions: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    sequences: Sequence[str] | None = None,
    ks: tuple[int, ...] = (1, 5, 10),
    progress: bool = True,
    labels: str = "auto",
    segmenter: str | Path | Segmenter | None = None,
    class_map: str | Path | None = None,
) -> dict:
    """Query every (filtered) frame against the database: Recall@K, the PR-curve area (VPR-Bench),
    the recall at 100% precision and per-stage latency (median and 95th percentile, ms)."""
    embedder = Embedder(model or default_model_path())
    db_path = Path(db or default_db_path())
    places = PlaceDB.load(db_path, model_id=embedder.model_id)
    ds = open_frames(dataset, conditions, cameras, sequences)
    seg = open_segmenter(ds, labels, segmenter, class_map)
    rec = Recognizer(embedder, places, k=max(ks), segmenter=seg, labels=labels)
    hits, top1, query_places = [], [], []
    timings: dict[str, list[float]] = {s: [] for s in (*STAGES, "total")}
    for frame in tqdm(ds, total=len(ds), desc="querying", unit="frame", disable=not progress):
        if frame.meta.place < 0:
            continue
        r = rec.recognize(frame)
        hits.append([m.place == frame.meta.place for m in r.matches] + [False] * (max(ks) - len(r.matches)))
        top1.append(r.matches[0].similarity)
        query_places.append(frame.meta.place)
        for s, v in r.timings_ms.items():
            timings[s].append(v)
    if not hits:
        raise ValueError("none of the query frames has a place label; nothing to evaluate")
    hit = np.array(hits)
    has_match = np.isin(query_places, places.places)
    curve = pr_curve(np.array(top1), hit[:, 0], has_match)
    out: dict = {f"recall@{k}": float(hit[:, :k].any(axis=1).mean()) for k in ks}
    out |= {
        "pr_auc": curve.auc,
        "recall@100%precision": curve.recall_at_100_precision,
        "queries": len(hits),
        "queries_with_place_in_db": int(has_match.sum()),
        "database_entries": len(places),
        "database_places": len(np.unique(places.places)),
        "model_id": embedder.model_id,
        "labels": labels,
        "segmenter_id": None if seg is None else seg.info.model_id,
    }
    for s, v in timings.items():
        out[f"{s}_ms_median"] = float(np.median(v))
        out[f"{s}_ms_p95"] = float(np.percentile(v, 95))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Build, inspect and evaluate place databases (places.npz) with an ONNX model."
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def filters(sp: argparse.ArgumentParser) -> None:
        for flag, what in (("--condition", "conditions"), ("--camera", "cameras"), ("--sequence", "sequences")):
            sp.add_argument(flag, action="append", metavar="A,B", help=f"only these {what} (comma-separated)")

    def model(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--model", type=Path, help="ONNX model from vpr-export (default: the shipped model)")
        sp.add_argument(
            "--labels",
            choices=LABEL_SOURCES,
            default="auto",
            help="auto: the dataset's label images, or the segmenter where it has none; frame: label images "
            "only; segmenter: segment every frame",
        )
        sp.add_argument("--segmenter", type=Path, help="ONNX segmenter (default: the shipped one)")
        sp.add_argument("--class-map", type=Path, help="class-map JSON for a segmenter of your own (docs/segmenter.md)")

    b = sub.add_parser("build", help="enrol a dataset's frames into a place database")
    b.add_argument("dataset", type=Path, help="dataset folder (any format the readers know)")
    b.add_argument("--out", type=Path, required=True, help="places.npz to write")
    model(b)
    filters(b)
    b.add_argument("--dtype", choices=DTYPES, default="float32", help="storage type of the embeddings")
    g = b.add_mutually_exclusive_group()
    g.add_argument("--append", action="store_true", help="add to an existing database (same model)")
    g.add_argument("--force", action="store_true", help="replace an existing database")
    b.add_argument("--quiet", action="store_true", help="no progress bar")

    i = sub.add_parser("info", help="print a summary of a place database")
    i.add_argument("db", type=Path, nargs="?", help="places.npz (default: the shipped demo database)")
    i.add_argument("--json", action="store_true", help="print one JSON line")

    e = sub.add_parser("eval", help="query a dataset's frames against a database: Recall@K, PR area, latency")
    e.add_argument("dataset", type=Path, help="dataset folder of query frames")
    e.add_argument("--db", type=Path, help="places.npz (default: the shipped demo database)")
    model(e)
    filters(e)
    e.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "build":
            path = build_db(
                args.dataset,
                args.out,
                args.model,
                _values(args.condition),
                _values(args.camera),
                _values(args.sequence),
                args.dtype,
                args.append,
                args.force,
                not args.quiet,
                args.labels,
                args.segmenter,
                args.class_map,
            )
            s = PlaceDB.load(path).summary()
            print(f"wrote {path}: {s['entries']} entries of {s['places']} places (model {s['model_id']})")
        elif args.command == "info":
            s = PlaceDB.load(args.db or default_db_path()).summary()
            if args.json:
                print(json.dumps(s))
            else:
                for k, v in s.items():
                    print(f"{k:<24} {v}")
        else:
            m = evaluate_db(
                args.dataset,
                args.db,
                args.model,
                _values(args.condition),
                _values(args.camera),
                _values(args.sequence),
                progress=not args.quiet,
                labels=args.labels,
                segmenter=args.segmenter,
                class_map=args.class_map,
            )
            if args.json:
                print(json.dumps(m))
            else:
                for k, v in m.items():
                    print(f"{k:<26} {v:.4f}" if isinstance(v, float) else f"{k:<26} {v}")
    except (ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
