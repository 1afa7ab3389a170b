"""``vpr-db``: build, inspect and evaluate place databases with the lean runtime (no torch).

    vpr-db build DATASET --out places.npz [--model model.onnx] [--condition day --camera forward]
                         [--place-spacing 5] [--turns 30,-30 [--turn-margin 0.02]]
    vpr-db info places.npz
    vpr-db eval DATASET [--db places.npz] [--model model.onnx] [--condition night --camera left] [--json]
                        [--no-verify] [--streams] [--viz DIR] [--truth {auto,place,pose}]
                        [--tolerance-m 5] [--tolerance-deg D]

``--model`` defaults to the shipped model (``vpr.runtime.default_model_path()``), ``--db`` to the shipped
demo database (``default_db_path()``). Labels (``--labels``): ``auto`` uses a dataset's label images and
segments the RGB of a dataset without them (an RGB-D-only one) with ``--segmenter`` (default: the shipped
segmenter; ``--class-map`` for one of your own, ``docs/segmenter.md``); ``frame`` requires label images;
``segmenter`` segments every frame even where labels exist. ``build`` and ``eval`` take ``--condition``,
``--camera`` and ``--sequence`` filters (comma-separated, may be repeated); an unknown value is an error listing the
dataset's values; and the reader options ``--intrinsics`` and ``--sync-ms`` of a recording (a TUM RGB-D
folder; an error for a format that does not take them). ``build`` refuses to replace an existing file unless
``--force`` (or adds to it with ``--append``, which checks the model and keeps the file's turned views).
``--turns`` gives each entry turned views (``PlaceDB``'s ``turns``: the frame's graph as seen from its
camera turned by those angles, left positive), so queries from a robot whose camera points another way
still find the place; ``bench/generalisation.md`` measures what they gain and cost. Errors print
``vpr-db: error: <message>`` and exit 2.

``eval`` verifies the matches geometrically by default (``Recognizer``; ``--no-verify`` for the embedding
alone), ``--streams`` sends each sequence and camera as one stream, ``--viz DIR`` draws the first queries'
best matches. Each entry ``build`` enrolls keeps its scene structure, so that it can be verified.

Recordings (TUM RGB-D folders, robot logs) have poses but no place ids (``meta.place == -1``). ``build``
gives such frames places from their poses: each sequence and camera's camera path (in dataset order, 3-D
arc length over the frames that have a pose) is cut into stretches of ``--place-spacing`` metres (5), as
``places.bin_by_distance`` bins a route but without dropping a vertical axis, numbered past every place id
already in the database and the dataset (``places_from_poses``); the entries' metadata say
``"place_from": "pose"`` (and a recording's ``"stamp"``). A frame with neither a place id nor
a pose is skipped (and counted); if no frame is left, ``build`` refuses. ``eval``'s ground truth
(``--truth``): ``place`` compares place ids; ``pose`` counts a database entry as the query's place when it
is within ``--tolerance-m`` metres (5) and, if given, ``--tolerance-deg`` degrees of the query's pose
(``metrics.PoseTolerance``; entries without a pose never count, queries without one are left out and
counted in ``queries_left_out``). ``auto`` (the default) takes ``pose`` when no query frame has a place id,
or when the database's places were made from poses and the queries have poses; else ``place``.

Each step is a function (``build_db``, ``evaluate_db``, ``evaluate_recognizer``) that the CLI only wraps.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.runtime import default_db_path, default_model_path, default_segmenter_path
from vpr.runtime.embedder import Embedder
from vpr.runtime.frame import Frame
from vpr.runtime.metrics import PoseTolerance, PRCurve, pose_distances, pr_curve
from vpr.runtime.placedb import DTYPES, PlaceDB
from vpr.runtime.placedb_inputs import check_turns
from vpr.runtime.readers import Dataset, open_dataset, open_frames
from vpr.runtime.readers.cli import add_filter_arguments, add_reader_arguments, filter_values, with_reader_options
from vpr.runtime.recognizer import LABEL_SOURCES, STAGES, Recognition, Recognizer
from vpr.runtime.segmenter import Segmenter

PROG = "vpr-db"
#: ``eval``'s ground truths (module docstring)
TRUTHS = ("auto", "place", "pose")


def _entry_metadata(frame: Frame, segmenter: Segmenter | None, labels: str, place_from_pose: bool = False) -> dict:
    m = frame.meta
    segmented = labels == "segmenter" or frame.labels is None
    out = {
        "source": m.source,
        "sequence": m.sequence,
        "condition": m.condition,
        "camera": m.camera,
        "index": m.index,
        "labels": f"segmenter {segmenter.info.model_id}" if segmented and segmenter is not None else "frame",
    }
    if "stamp" in m.extra:  # a recording's frames: find them again by time
        out["stamp"] = m.extra["stamp"]
    if place_from_pose:
        out["place_from"] = "pose"
    return out


def _check_spacing(spacing: float) -> None:
    if isinstance(spacing, bool) or not isinstance(spacing, int | float) or not 0 < spacing < math.inf:
        raise ValueError(f"--place-spacing must be a positive, finite number of metres, got {spacing!r}")


def places_from_poses(ds: Dataset, spacing: float = 5.0, first: int = 0) -> np.ndarray:
    """A place id per record of ``ds`` (-1 where none is made): the records without a place id but with a
    pose get the number of their stretch of ``spacing`` metres of 3-D camera path (``floor(arc length /
    spacing)``, the stretches that hold a frame numbered consecutively from ``first``), each (sequence,
    camera) on its own in dataset order, numbered after the previous one's. Records with a place id, or
    without a pose, get -1."""
    _check_spacing(spacing)
    out = np.full(len(ds), -1, dtype=np.int64)
    units: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(ds.records):
        if r.meta.place < 0 and r.pose is not None:
            units.setdefault((r.meta.sequence, r.meta.camera), []).append(i)
    nxt = first
    for rows in units.values():
        xyz = np.array([ds.records[i].pose_matrix()[:3, 3] for i in rows])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
        # stretches the camera jumped over (a gap in the ground truth) get no id: numbered consecutively
        _, bins = np.unique(np.floor(arc / spacing).astype(np.int64), return_inverse=True)
        out[rows] = nxt + bins
        nxt += int(bins[-1]) + 1
    return out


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
    place_spacing: float = 5.0,
    turns: Sequence[float] | None = None,
    turn_margin: float | None = None,
) -> Path:
    """Enroll every (filtered) frame of a dataset that has a place label, or else a pose (a place from the
    pose: ``places_from_poses``, ``place_spacing`` metres of camera path); returns the saved file. Each
    entry's metadata says where its labels came from (``"frame"`` or ``"segmenter <id>"``). ``turns`` (and
    ``turn_margin``, default ``PlaceDB``'s) give a new database turned views; ``append`` keeps the file's
    and refuses other ``turns``."""
    out = Path(out)
    if out.exists() and not (append or force):
        raise ValueError(f"{out} exists: pass --append to add to it or --force to replace it")
    _check_spacing(place_spacing)
    embedder = Embedder(model or default_model_path())
    ds = open_frames(dataset, conditions, cameras, sequences)
    if append and out.exists():
        db = PlaceDB.load(out, model_id=embedder.model_id)
        asked = check_turns(turns) if turns is not None else db.turns
        if asked != db.turns or (turn_margin is not None and turn_margin != db.turn_margin):
            raise ValueError(
                f"{out} keeps turns {list(db.turns)} with margin {db.turn_margin:g}; --append cannot change them "
                "(rebuild with --force)"
            )
    else:
        margin = {} if turn_margin is None else {"turn_margin": turn_margin}
        db = PlaceDB(embedder.dim, embedder.model_id, dtype, tuple(turns or ()), **margin)
    first = 1 + max(int(db.places.max()) if len(db) else -1, max((r.meta.place for r in ds.records), default=-1))
    derived = places_from_poses(ds, place_spacing, first)
    own = np.array([r.meta.place for r in ds.records], dtype=np.int64)
    places = np.where(own >= 0, own, derived)
    skipped = int((places < 0).sum())
    if skipped == len(ds):
        raise ValueError(
            f"none of the {len(ds)} frames has a place label or a pose; nothing to enroll "
            "(a recording needs its ground-truth poses, e.g. a TUM folder's groundtruth.txt)"
        )
    seg = open_segmenter(ds, labels, segmenter, class_map)
    rec = Recognizer(embedder, db, segmenter=seg, labels=labels)
    for i, frame in enumerate(tqdm(ds, total=len(ds), desc="enrolling", unit="frame", disable=not progress)):
        if places[i] < 0:
            continue
        rec.enroll(frame, int(places[i]), _entry_metadata(frame, seg, labels, bool(derived[i] >= 0)))
    made = derived[derived >= 0]
    if len(made):
        print(
            f"{PROG}: {len(made)} frames without a place label got places from their poses "
            f"({len(np.unique(made))} places of {place_spacing:g} m of camera path, ids {made.min()}..{made.max()})",
            file=sys.stderr,
        )
    if skipped:
        print(f"{PROG}: skipped {skipped} frames with neither a place label nor a pose", file=sys.stderr)
    return db.save(out)


LOCALISED = ((0.5, 5.0), (1.0, 10.0), (5.0, 20.0))  # (metres, degrees) bounds of the localised@ metrics
_NAN_POSE = np.full((4, 4), np.nan)  # a match without a pose: never within a pose tolerance


def _pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (degrees) between two camera-to-world poses."""
    dt, deg = pose_distances(estimate, truth)
    return float(dt), float(deg)


def resolve_truth(truth: str, ds: Dataset, db: PlaceDB | None = None) -> str:
    """``"place"`` or ``"pose"``: the ground truth ``eval`` uses for the query frames of ``ds`` against
    ``db`` (module docstring; without ``db``, as a client that cannot see the server's, ``auto`` decides by
    the frames alone); ValueError for an unknown name or a truth the queries cannot give."""
    if truth not in TRUTHS:
        raise ValueError(f"unknown ground truth {truth!r}; valid: {', '.join(TRUTHS)}")
    n = len(ds)
    with_place = sum(r.meta.place >= 0 for r in ds.records)
    with_pose = sum(r.pose is not None for r in ds.records)
    if truth == "auto":
        made_from_poses = db is not None and any(m.get("place_from") == "pose" for m in db.metadata)
        truth = "pose" if with_pose and (not with_place or made_from_poses) else "place"
    if truth == "place" and not with_place:
        hint = f"; {with_pose} of them have poses: use --truth pose" if with_pose else ""
        raise ValueError(f"none of the {n} query frames has a place label{hint}; nothing to evaluate")
    if truth == "pose" and not with_pose:
        raise ValueError(f"none of the {n} query frames has a pose, which --truth pose needs; nothing to evaluate")
    return truth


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
    truth: str = "auto",
    tolerance: PoseTolerance | None = None,
) -> dict:
    """Query every (filtered) frame against the database (``evaluate_recognizer``): Recall@K, the PR curve
    (area, recall at 100% and 99% precision), pose errors, hloc-style localisation rates and per-stage
    latency. ``verify=False``: the embedding alone. ``truth`` and ``tolerance`` (default 5 m): when a match
    is right (module docstring)."""
    if truth not in TRUTHS:
        raise ValueError(f"unknown ground truth {truth!r}; valid: {', '.join(TRUTHS)}")
    embedder = Embedder(model or default_model_path())
    places = PlaceDB.load(Path(db or default_db_path()), model_id=embedder.model_id)
    whole = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)  # --viz finds map frames in it
    ds = open_frames(whole, conditions, cameras, sequences)
    truth = resolve_truth(truth, ds, places)
    seg = open_segmenter(ds, labels, segmenter, class_map)
    rec = Recognizer(embedder, places, k=max(ks), segmenter=seg, labels=labels, verify="model" if verify else None)
    out, _ = evaluate_recognizer(rec, ds, ks, streams, progress, viz, viz_count, whole, truth, tolerance)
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
    truth: str = "place",
    tolerance: PoseTolerance | None = None,
) -> tuple[dict, PRCurve]:
    """Query the frames of ``ds`` that have a place label (``truth="place"``) or a pose (``"pose"``); the
    metrics and the PR curve.

    Place truth: a match is right when its place is the query's. With verification on
    (``rec.verify_config``), Recall@1 counts the recognised ``place`` (from the pose where there is one)
    and the PR curve thresholds the confidence (the re-ranking key for a model without the calibration);
    without it, the embedding's best match and its similarity. Pose truth: a match is right when its entry's
    pose is within ``tolerance`` (``PoseTolerance()``, 5 m, by default) of the query's, the best match being
    the re-ranked first one with verification on; a query "has a match" when some entry is within the
    tolerance. Either way Recall@K counts a query whose top-1 is right for every K. Pose errors are those of
    verified best matches against the queries' ground-truth poses; ``localised@Xm Ydeg`` is the fraction
    of all queries whose estimated pose is within both bounds. ``streams`` sends each sequence and camera
    as one stream, in dataset order. ``viz`` draws the first ``viz_count`` queries' best matches into that
    folder (``vpr.runtime.viz``), finding the matched entries' images in ``whole`` where they are."""
    if truth not in ("place", "pose"):
        raise ValueError(f"unknown ground truth {truth!r}; valid: place, pose")
    tolerance = PoseTolerance() if tolerance is None else tolerance
    by_pose = truth == "pose"
    tally = _Tally()
    for frame in tqdm(ds, total=len(ds), desc="querying", unit="frame", disable=not progress):
        if (frame.pose is None) if by_pose else (frame.meta.place < 0):
            tally.left_out += 1
            continue
        r = rec.recognize(frame, stream=f"{frame.meta.sequence}/{frame.meta.camera}" if streams else None)
        tally.add(rec, r, frame, _right_matches(rec, r, frame, tolerance if by_pose else None, max(ks)))
        if by_pose:
            tally.has_match.append(bool(tolerance.within(frame.pose, rec.db.poses).any()))
        if viz is not None and tally.drawn < viz_count and rec.verify_config is not None:
            _draw(Path(viz) / f"query-{tally.drawn:03d}.png", frame, r, whole or ds)
            tally.drawn += 1
    return _metrics(tally, rec, ks, streams, truth, tolerance)


@dataclass
class _Tally:
    """What ``evaluate_recognizer`` collects query by query."""

    hits: list[list[bool]] = field(default_factory=list)  # which of the top max(ks) are right
    top1: list[float] = field(default_factory=list)  # the score the PR curve thresholds
    query_places: list[int] = field(default_factory=list)
    has_match: list[bool] = field(default_factory=list)  # pose truth: some entry is within the tolerance
    errors: list[tuple[float, float]] = field(default_factory=list)  # of verified best matches
    localised: list[list[bool]] = field(default_factory=list)  # within each of LOCALISED's bounds
    timings: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in (*STAGES, "total")})
    verified: int = 0
    left_out: int = 0
    drawn: int = 0

    def add(self, rec: Recognizer, r: Recognition, frame: Frame, ranked: list[bool]) -> None:
        """Count one query's result ``r`` for ``frame``, ``ranked`` saying which of its matches are right."""
        self.hits.append(ranked)
        self.top1.append(_top1_score(rec, r))
        self.query_places.append(frame.meta.place)
        self.verified += r.verified
        err = _pose_error(r.pose, frame.pose) if r.pose is not None and frame.pose is not None else None
        if r.verified and err is not None:
            self.errors.append(err)
        self.localised.append([err is not None and err[0] <= m and err[1] <= d for m, d in LOCALISED])
        for s, v in r.timings_ms.items():
            self.timings[s].append(v)


def _right_matches(
    rec: Recognizer, r: Recognition, frame: Frame, tolerance: PoseTolerance | None, k: int
) -> list[bool]:
    """Which of ``r``'s ranked matches are right (padded to ``k``): within ``tolerance`` of the query's pose
    (pose truth) or of its place (``tolerance`` None). With verification the recognised place (from the pose
    where it has one) replaces the first match's, and a right first match counts for every K."""
    if tolerance is not None:
        entry_poses = np.array([_NAN_POSE if m.pose is None else m.pose for m in r.matches]).reshape(-1, 4, 4)
        ranked = tolerance.within(frame.pose, entry_poses).tolist()
    else:
        ranked = [m.place == frame.meta.place for m in r.matches]
    ranked += [False] * (k - len(ranked))
    if rec.verify_config is not None:
        if tolerance is None:
            ranked[0] = r.place == frame.meta.place
        ranked = [ranked[0] or h for h in ranked]
    return ranked


def _top1_score(rec: Recognizer, r: Recognition) -> float:
    """The score the PR curve thresholds: the best match's similarity without verification, else the
    confidence (the re-ranking key for a model without the calibration)."""
    if rec.verify_config is None:
        return r.matches[0].similarity
    if r.confidence is not None:
        return r.confidence
    return rec.verify_config.rank_key(r.verifications[0].support, r.matches[0].similarity)


def _draw(out_png: Path, frame: Frame, r: Recognition, whole: Dataset) -> None:
    """Draw the query ``frame`` with its best match (found in ``whole`` where it is) into ``out_png``."""
    from vpr.runtime.viz import draw_match, find_frame, title_for

    mf = find_frame(whole, r.matches[0].metadata)
    draw_match(out_png, frame.rgb, r.details_json(), None if mf is None else mf.rgb, title_for(r.to_json()))


def _metrics(
    t: _Tally, rec: Recognizer, ks: tuple[int, ...], streams: bool, truth: str, tolerance: PoseTolerance
) -> tuple[dict, PRCurve]:
    """``evaluate_recognizer``'s metrics and PR curve from what it collected."""
    by_pose = truth == "pose"
    places = rec.db
    if not t.hits:
        what = "a pose" if by_pose else "a place label"
        raise ValueError(f"none of the {t.left_out} query frames has {what}; nothing to evaluate")
    hit = np.array(t.hits)
    has_match = np.array(t.has_match, bool) if by_pose else np.isin(t.query_places, places.places)
    if by_pose and not has_match.any():
        raise ValueError(
            f"no database entry is within {tolerance.describe()} of any of the {len(t.hits)} queries' poses "
            f"({int(places.has_pose.sum())} of {len(places)} entries have a pose): are the map and the "
            "queries in the same world frame?"
        )
    curve = pr_curve(np.array(t.top1), hit[:, 0], has_match)
    verify = rec.verify_config is not None
    out: dict = {f"recall@{k}": float(hit[:, :k].any(axis=1).mean()) for k in ks}
    err = np.array(t.errors).reshape(-1, 2)
    loc = np.array(t.localised).reshape(-1, len(LOCALISED))
    out |= {
        "pr_auc": curve.auc,
        "recall@100%precision": curve.recall_at_100_precision,
        "recall@99%precision": curve.recall_at_precision(0.99),
        "pose_error_m_median": float(np.median(err[:, 0])) if len(err) else None,
        "pose_error_deg_median": float(np.median(err[:, 1])) if len(err) else None,
        **{f"localised@{m:g}m{d:g}deg": float(loc[:, i].mean()) for i, (m, d) in enumerate(LOCALISED)},
        "verified": t.verified / len(t.hits),
        "verification": verify,
        "streams": streams,
        "confidence_calibrated": verify and rec.confidence_model is not None,
        "truth": truth,
        "tolerance_m": tolerance.metres if by_pose else None,
        "tolerance_deg": tolerance.degrees if by_pose else None,
        "queries": len(t.hits),
        "queries_left_out": t.left_out,
        "queries_with_place_in_db": int(has_match.sum()),
        "database_entries": len(places),
        "database_places": len(np.unique(places.places)),
        "database_with_structure": int(places.has_structure.sum()),
        "model_id": rec.embedder.model_id,
        "segmenter_id": None if rec.segmenter is None else rec.segmenter.info.model_id,
    }
    for s, v in t.timings.items():
        out[f"{s}_ms_median"] = float(np.median(v))
        out[f"{s}_ms_p95"] = float(np.percentile(v, 95))
    return out, curve


def _angles(text: str) -> tuple[float, ...]:
    """``--turns``: comma-separated degrees."""
    try:
        return check_turns([float(t) for t in text.split(",") if t.strip()])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"{text!r}: {exc}" if "turn" in str(exc) else f"{text!r} is not a list of degrees"
        ) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Build, inspect and evaluate place databases (places.npz) with an ONNX model."
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def filters(sp: argparse.ArgumentParser) -> None:
        add_filter_arguments(sp)
        add_reader_arguments(sp)  # --intrinsics, --sync-ms: for the formats that take them (a TUM folder)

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

    b = sub.add_parser("build", help="enroll a dataset's frames into a place database")
    b.add_argument("dataset", type=Path, help="dataset folder (any format the readers know)")
    b.add_argument("--out", type=Path, required=True, help="places.npz to write")
    model(b)
    filters(b)
    b.add_argument("--dtype", choices=DTYPES, default="float32", help="storage type of the embeddings")
    b.add_argument(
        "--place-spacing",
        type=float,
        default=5.0,
        metavar="M",
        help="frames without a place id but with a pose (recordings) get a place every M metres of camera path "
        "(default 5)",
    )
    b.add_argument(
        "--turns",
        type=_angles,
        metavar="DEG[,DEG...]",
        help="also enroll each frame as seen from its camera turned by these angles (degrees, left positive; "
        "e.g. 30,-30 or --turns=-30,30), so queries from a camera turned that way find it",
    )
    b.add_argument(
        "--turn-margin",
        type=float,
        metavar="S",
        help="what a turned view's similarity is lowered by, so a straight view wins a near tie "
        f"(default {PlaceDB.DEFAULT_TURN_MARGIN:g})",
    )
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
    e.add_argument(
        "--truth",
        choices=TRUTHS,
        default="auto",
        help="when a match is right: place: the same place id; pose: the entry's pose within --tolerance-m "
        "(and --tolerance-deg) of the query's; auto (default): pose where the queries have no place ids or "
        "the database's places were made from poses, else place",
    )
    e.add_argument(
        "--tolerance-m",
        type=float,
        default=5.0,
        metavar="M",
        help="pose truth: the largest distance in metres between the query's and a right match's camera (default 5)",
    )
    e.add_argument(
        "--tolerance-deg",
        type=float,
        metavar="D",
        help="pose truth: also the largest rotation in degrees between them (default: not checked)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "build":
            path = build_db(
                with_reader_options(args.dataset, args),
                args.out,
                args.model,
                *filter_values(args),
                args.dtype,
                args.append,
                args.force,
                not args.quiet,
                args.labels,
                args.segmenter,
                args.class_map,
                args.place_spacing,
                args.turns,
                args.turn_margin,
            )
            s = PlaceDB.load(path).summary()
            turned = f", turned views {s['turns']}" if s["turns"] else ""
            print(f"wrote {path}: {s['entries']} entries of {s['places']} places (model {s['model_id']}{turned})")
        elif args.command == "info":
            s = PlaceDB.load(args.db or default_db_path()).summary()
            if args.json:
                print(json.dumps(s))
            else:
                for k, v in s.items():
                    print(f"{k:<24} {v}")
        else:
            tolerance = PoseTolerance(args.tolerance_m, args.tolerance_deg)
            m = evaluate_db(
                with_reader_options(args.dataset, args),
                args.db,
                args.model,
                *filter_values(args),
                progress=not args.quiet,
                labels=args.labels,
                segmenter=args.segmenter,
                class_map=args.class_map,
                verify=not args.no_verify,
                streams=args.streams,
                viz=args.viz,
                viz_count=args.viz_count,
                truth=args.truth,
                tolerance=tolerance,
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
