"""``vpr-calibrate``: fit the verified-match confidence of a model on validation frames and store it in
the model file.

    vpr-calibrate model.onnx DATASET [--map-condition dawn --map-camera forward] [--out calibrated.onnx]

The map (``--map-condition``/``--map-camera``/``--map-sequence``) is enrolled in memory with its scene
structure and poses; every other traversal and camera of ``DATASET`` (or those of ``--query-*``) is
queried against it through ``Recognizer``, each traversal and camera as one stream in route order, as a
robot would send it. Three logistic fits (``vpr.runtime.confidence``): the location factor on
``FRAME_FEATURES`` of every query (right: the estimated position within ``rival_m`` of the true one, or,
without a pose, the right place), the border factor on the place margin of the queries located right
(right: the place label), then, with those, every traversal sent again as one stream for the stream
location factor on ``STREAM_FEATURES``. All three, with the verification configuration used, go into
the model's metadata under ``verification`` (the embedding weights and so the model id are unchanged:
databases built with the model stay valid).

Calibrate on a world that neither the model nor the segmenter was trained on, and evaluate on yet
another. Labels follow ``vpr-db`` (``--labels``, ``--segmenter``, ``--class-map``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.export.onnx_file import write_metadata
from vpr.runtime.confidence import BORDER_FEATURES, FRAME_FEATURES, RIVAL_M, STREAM_FEATURES, ConfidenceModel
from vpr.runtime.db_cli import open_segmenter
from vpr.runtime.embedder import Embedder
from vpr.runtime.metrics import fit_logistic
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import Dataset, open_dataset, open_frames
from vpr.runtime.readers.cli import comma_values
from vpr.runtime.recognizer import LABEL_SOURCES, Recognizer
from vpr.runtime.segmenter import Segmenter
from vpr.runtime.verify import VERIFY_PRESETS, VerifyConfig

PROG = "vpr-calibrate"
L2 = 1e-2  # a light ridge: keeps the weights finite where a feature separates the training set


def query_sets(ds: Dataset, map_ds: Dataset) -> list[tuple[str, str]]:
    """The (sequence, camera) pairs of ``ds`` with frames outside the map, in the dataset's order."""
    in_map = {(r.meta.sequence, r.meta.camera) for r in map_ds.records}
    seen: list[tuple[str, str]] = []
    for r in ds.records:
        key = (r.meta.sequence, r.meta.camera)
        if key not in in_map and key not in seen:
            seen.append(key)
    return seen


def calibrate(
    model: str | Path,
    dataset: str | Path | Dataset,
    out: str | Path | None = None,
    map_conditions: Sequence[str] | None = ("dawn",),
    map_cameras: Sequence[str] | None = ("forward",),
    map_sequences: Sequence[str] | None = None,
    query_conditions: Sequence[str] | None = None,
    query_cameras: Sequence[str] | None = None,
    labels: str = "auto",
    segmenter: str | Path | None = None,
    class_map: str | Path | None = None,
    verify: VerifyConfig | None = None,
    progress: bool = True,
) -> Path:
    """Fit the confidence of ``model`` (module docstring) and write the model with it to ``out``
    (``model`` itself by default, replaced atomically). Returns the path written."""
    model = Path(model)
    out = Path(out) if out is not None else model
    embedder = Embedder(model)
    base = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    map_ds = open_frames(base, map_conditions, map_cameras, map_sequences)
    queries = open_frames(base, query_conditions, query_cameras)
    sets = query_sets(queries, map_ds)
    if not sets:
        raise ValueError("no query frames outside the map: name other --query-* or --map-* values")
    seg = open_segmenter(map_ds, labels, segmenter, class_map)
    cfg = verify or VerifyConfig()
    rec = enrolled_recognizer(embedder, map_ds, seg, labels, cfg, progress)
    # 1. the location and border factors, from every query on its own
    rows = query_rows(rec, queries, sets, streams=False, progress=progress)
    if len(rows) < 10:
        raise ValueError(f"only {len(rows)} labelled query frames: too few to calibrate on")
    rec.confidence_model = ConfidenceModel(frame=_fit(rows, FRAME_FEATURES), border=_fit_border(rows), rival_m=RIVAL_M)
    # 2. the stream location factor, from the queries sent as streams with that frame confidence (which the
    # streams' ranking prior and agreement features use)
    srows = query_rows(rec, queries, sets, streams=True, progress=progress)
    model_conf = replace(rec.confidence_model, stream=_fit(srows, STREAM_FEATURES))
    meta = dict(embedder.info.raw)
    meta["verification"] = {
        "config": cfg.to_json(),
        "confidence": model_conf.to_json(),
        "fitted_on": {
            "dataset": str(map_ds.root),
            "map": {"conditions": map_conditions, "cameras": map_cameras, "sequences": map_sequences},
            "queries": [f"{s}/{c}" for s, c in sets],
            "frames": len(rows),
            "right": int(sum(row["right"] for row in rows)),
            "right_in_streams": int(sum(row["right"] for row in srows)),
            "labels": labels,
            "segmenter_id": None if seg is None else seg.info.model_id,
            "date": time.strftime("%Y-%m-%d"),
        },
    }
    write_metadata(model, out, meta)
    return out


def enrolled_recognizer(
    embedder: Embedder, map_ds: Dataset, seg: Segmenter | None, labels: str, cfg: VerifyConfig, progress: bool
) -> Recognizer:
    """A recognizer with every place-labelled map frame enrolled, scoring no confidence of its own (the
    fit makes the confidence model; the model's own calibration, of this runtime's features or not, is
    not read)."""
    db = PlaceDB(embedder.dim, embedder.model_id)
    rec = Recognizer(embedder, db, segmenter=seg, labels=labels, verify=cfg, confidence=None)
    for frame in tqdm(map_ds, desc="map", unit="frame", disable=not progress):
        if frame.meta.place >= 0:
            rec.enroll(frame, frame.meta.place)
    if not len(db):
        raise ValueError("none of the map frames has a place label")
    return rec


def query_rows(
    rec: Recognizer, queries: Dataset, sets: list[tuple[str, str]], streams: bool, progress: bool = True
) -> list[dict]:
    """Every place-labelled query frame of ``sets`` recognised, each traversal and camera in route order
    (as one stream with ``streams``): its confidence features and whether it was located and right."""
    rows = []
    for seq, cam in sets:
        name = f"{seq}/{cam}"
        part = queries.select(sequences={seq}, cameras={cam})
        for frame in tqdm(part, desc=name + (" (stream)" if streams else ""), disable=not progress):
            if frame.meta.place < 0:
                continue
            r = rec.recognize(frame, stream=name if streams else None)
            right = r.place == frame.meta.place
            if r.pose is not None and frame.pose is not None:  # where it says it is, whatever the label
                located = bool(np.linalg.norm(r.pose[:3, 3] - frame.pose[:3, 3]) <= RIVAL_M)
            else:
                located = right
            x = r.stream_features if streams else r.confidence_features
            rows.append({"x": x, "located": located, "right": right, "border": r.confidence_features})
    return rows


def _fit(rows: list[dict], features: Sequence[str]) -> tuple[float, ...]:
    """Logistic weights of ``located`` over the rows' ``features``."""
    x = np.array([[row["x"][f] for f in features] for row in rows])
    return tuple(float(w) for w in fit_logistic(x, [row["located"] for row in rows], L2))


def _fit_border(rows: list[dict]) -> tuple[float, ...] | None:
    """Logistic weights of ``right`` over ``BORDER_FEATURES`` of the rows located right with a place margin,
    or None when those are all right or all wrong (nothing to fit)."""
    on_pose = [row for row in rows if row["border"]["margin_sigmas"] is not None and row["located"]]
    if len({row["right"] for row in on_pose}) < 2:
        return None
    xb = np.array([[row["border"][f] for f in BORDER_FEATURES] for row in on_pose])
    return tuple(float(w) for w in fit_logistic(xb, [row["right"] for row in on_pose], L2))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Fit the verified-match confidence of an ONNX model from vpr-export on a labelled "
        "validation dataset and store it in the model's metadata.",
    )
    p.add_argument("model", type=Path, help="ONNX model from vpr-export")
    p.add_argument("dataset", type=Path, help="validation dataset with place labels and poses (not a training world)")
    p.add_argument("--out", type=Path, help="where to write the calibrated model (default: replace MODEL)")
    for side, default in (("map", {"condition": "dawn", "camera": "forward"}), ("query", {})):
        for what, plural in (("condition", "conditions"), ("camera", "cameras"), ("sequence", "sequences")):
            if side == "query" and what == "sequence":
                continue
            dflt = default.get(what)
            p.add_argument(
                f"--{side}-{what}",
                action="append",
                metavar="A,B",
                help=f"{side} frames: only these {plural} (comma-separated)"
                + (f"; default {dflt}" if dflt else "; default: all but the map's"),
            )
    p.add_argument(
        "--labels",
        choices=LABEL_SOURCES,
        default="auto",
        help="auto: label images where the dataset has them, else the segmenter; frame; segmenter: segment all",
    )
    p.add_argument("--segmenter", type=Path, help="ONNX segmenter (default: the shipped one)")
    p.add_argument("--class-map", type=Path, help="class-map JSON for a segmenter of your own (docs/segmenter.md)")
    p.add_argument(
        "--verify",
        choices=VERIFY_PRESETS,
        default="level",
        help="level: 4-DoF fits for level cameras (gravity known); free: 6-DoF for cameras of any tilt",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        path = calibrate(
            args.model,
            args.dataset,
            args.out,
            map_conditions=comma_values(args.map_condition) or ["dawn"],
            map_cameras=comma_values(args.map_camera) or ["forward"],
            map_sequences=comma_values(args.map_sequence),
            query_conditions=comma_values(args.query_condition),
            query_cameras=comma_values(args.query_camera),
            labels=args.labels,
            segmenter=args.segmenter,
            class_map=args.class_map,
            verify=VERIFY_PRESETS[args.verify],
            progress=not args.quiet,
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    fitted = Embedder(path).info.raw["verification"]["fitted_on"]
    print(f"wrote {path}: confidence fitted on {fitted['frames']} query frames ({fitted['right']} right)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
