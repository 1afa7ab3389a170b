"""``vpr-db``: build, inspect and evaluate place databases with the lean runtime (no torch).

    vpr-db build DATASET --out places.npz [--model model.onnx] [--condition day --camera forward]
    vpr-db info places.npz
    vpr-db eval DATASET [--db places.npz] [--model model.onnx] [--condition night --camera left] [--json]
                        [--no-verify] [--streams] [--viz DIR]

``--model`` defaults to the shipped model (``vpr.runtime.default_model_path()``), ``--db`` to the shipped
demo database (``default_db_path()``). Labels (``--labels``): ``auto`` uses a dataset's label images and
segments the RGB of a dataset without them (an RGB-D-only one) with ``--segmenter`` (default: the shipped
segmenter; ``--class-map`` for one of your own, ``docs/segmenter.md``); ``frame`` requires label images;
``segmenter`` segments every frame even where labels exist. ``build`` and ``eval`` take ``--condition``,
``--camera`` and ``--sequence`` filters (comma-separated, may be repeated); an unknown value is an error listing the
dataset's values. ``build`` refuses to replace an existing file unless ``--force`` (or adds to it with
``--append``, which checks the model). Errors print ``vpr-db: error: <message>`` and exit 2.

``eval`` verifies the matches geometrically by default (``Recognizer``; ``--no-verify`` for the embedding
alone), ``--streams`` sends each sequence and camera as one stream, ``--viz DIR`` draws the first queries'
best matches. Each entry ``build`` enrols keeps its scene structure, so that it can be verified.

Each step is a function (``build_db``, ``evaluate_db``, ``evaluate_recognizer``) that the CLI only wraps.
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
from vpr.runtime.metrics import PRCurve, pr_curve
from vpr.runtime.placedb import DTYPES, PlaceDB
from vpr.runtime.readers import Dataset, open_dataset, open_frames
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


LOCALISED = ((0.5, 5.0), (1.0, 10.0), (5.0, 20.0))  # (metres, degrees) bounds of the localised@ metrics


def _pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (degrees) between two camera-to-world poses."""
    dt = float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))
    r = estimate[:3, :3].T @ truth[:3, :3]
    return dt, float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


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
    verify: bool = True,
    streams: bool = False,
    viz: str | Path | None = None,
    viz_count: int = 8,
) -> dict:
    """Query every (filtered) frame against the database (``evaluate_recognizer``): Recall@K, the PR curve
    (area, recall at 100% and 99% precision), pose errors, hloc-style localisation rates and per-stage
    latency. ``verify=False``: the embedding alone."""
    embedder = Embedder(model or default_model_path())
    places = PlaceDB.load(Path(db or default_db_path()), model_id=embedder.model_id)
    whole = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)  # --viz finds map frames in it
    ds = open_frames(whole, conditions, cameras, sequences)
    seg = open_segmenter(ds, labels, segmenter, class_map)
    rec = Recognizer(embedder, places, k=max(ks), segmenter=seg, labels=labels, verify="model" if verify else None)
    out, _ = evaluate_recognizer(rec, ds, ks, streams, progress, viz, viz_count, whole)
    return out | {"labels": labels}


def evaluate_recognizer(
    rec: Recognizer,
    ds: Dataset,
    ks: tuple[int, ...] = (1, 5, 10),
    streams: bool = False,
    progress: bool = True,
    viz: str | Path | None = None,
    viz_count: int = 8,
    whole: Dataset | None = None,
) -> tuple[dict, PRCurve]:
    """Query the frames of ``ds`` that have a place label; the metrics and the PR curve.

    With verification on (``rec.verify_config``), Recall@1 counts the recognised ``place`` (from the pose
    where there is one) and the PR curve thresholds the confidence (the re-ranking key for a model without
    the calibration); without it, the embedding's best match and its similarity. Pose errors are those of
    verified best matches against the queries' ground-truth poses; ``localised@Xm Ydeg`` is the fraction
    of all queries whose estimated pose is within both bounds. ``streams`` sends each sequence and camera
    as one stream, in dataset order. ``viz`` draws the first ``viz_count`` queries' best matches into that
    folder (``vpr.runtime.viz``), finding the matched entries' images in ``whole`` where they are."""
    verify = rec.verify_config is not None
    hits, top1, query_places, errors, localised = [], [], [], [], []
    verified = 0
    timings: dict[str, list[float]] = {s: [] for s in (*STAGES, "total")}
    drawn = 0
    for frame in tqdm(ds, total=len(ds), desc="querying", unit="frame", disable=not progress):
        if frame.meta.place < 0:
            continue
        stream = f"{frame.meta.sequence}/{frame.meta.camera}" if streams else None
        r = rec.recognize(frame, stream=stream)
        ranked = [m.place == frame.meta.place for m in r.matches]
        ranked += [False] * (max(ks) - len(ranked))
        if verify:
            ranked[0] = r.place == frame.meta.place  # the recognised place, from the pose where it has one
            ranked = [ranked[0] or h for h in ranked]
        hits.append(ranked)
        if not verify:
            top1.append(r.matches[0].similarity)
        elif r.confidence is not None:
            top1.append(r.confidence)
        else:
            top1.append(rec.verify_config.rank_key(r.verifications[0].support, r.matches[0].similarity))
        query_places.append(frame.meta.place)
        verified += r.verified
        err = _pose_error(r.pose, frame.pose) if r.pose is not None and frame.pose is not None else None
        if r.verified and err is not None:
            errors.append(err)
        localised.append([err is not None and err[0] <= m and err[1] <= d for m, d in LOCALISED])
        for s, v in r.timings_ms.items():
            timings[s].append(v)
        if viz is not None and drawn < viz_count and verify:
            from vpr.runtime.viz import draw_match, find_frame, title_for

            mf = find_frame(whole or ds, r.matches[0].metadata)
            out_png = Path(viz) / f"query-{drawn:03d}.png"
            draw_match(out_png, frame.rgb, r.details_json(), None if mf is None else mf.rgb, title_for(r.to_json()))
            drawn += 1
    if not hits:
        raise ValueError("none of the query frames has a place label; nothing to evaluate")
    places = rec.db
    hit = np.array(hits)
    has_match = np.isin(query_places, places.places)
    curve = pr_curve(np.array(top1), hit[:, 0], has_match)
    out: dict = {f"recall@{k}": float(hit[:, :k].any(axis=1).mean()) for k in ks}
    err = np.array(errors).reshape(-1, 2)
    loc = np.array(localised).reshape(-1, len(LOCALISED))
    out |= {
        "pr_auc": curve.auc,
        "recall@100%precision": curve.recall_at_100_precision,
        "recall@99%precision": curve.recall_at_precision(0.99),
        "pose_error_m_median": float(np.median(err[:, 0])) if len(err) else None,
        "pose_error_deg_median": float(np.median(err[:, 1])) if len(err) else None,
        **{f"localised@{m:g}m{d:g}deg": float(loc[:, i].mean()) for i, (m, d) in enumerate(LOCALISED)},
        "verified": verified / len(hits),
        "verification": verify,
        "streams": streams,
        "confidence_calibrated": verify and rec.confidence_model is not None,
        "queries": len(hits),
        "queries_with_place_in_db": int(has_match.sum()),
        "database_entries": len(places),
        "database_places": len(np.unique(places.places)),
        "database_with_structure": int(places.has_structure.sum()),
        "model_id": rec.embedder.model_id,
        "segmenter_id": None if rec.segmenter is None else rec.segmenter.info.model_id,
    }
    for s, v in timings.items():
        out[f"{s}_ms_median"] = float(np.median(v))
        out[f"{s}_ms_p95"] = float(np.percentile(v, 95))
    return out, curve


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
    e.add_argument("--no-verify", action="store_true", help="the embedding alone: no geometric verification")
    e.add_argument(
        "--streams", action="store_true", help="send each sequence and camera as one stream (temporal consistency)"
    )
    e.add_argument("--viz", type=Path, metavar="DIR", help="draw the first queries' best matches into DIR")
    e.add_argument("--viz-count", type=int, default=8, metavar="N", help="how many queries --viz draws")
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
                verify=not args.no_verify,
                streams=args.streams,
                viz=args.viz,
                viz_count=args.viz_count,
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
