"""``vpr-query``: send frames to a running ``vpr-serve`` and print what it recognises.

    vpr-query data/tiny --condition night --camera left           # every frame of a dataset; Recall@1 at the end
    vpr-query data/tiny --condition night --stream robot-1 --viz viz/   # one stream; draw each frame's match
    vpr-query --rgb a.png --depth a_depth.png --labels a_labels.png --intrinsics 160,160,159.5,119.5
    vpr-query /tmp/tum-night --intrinsics 160,160,159.5,119.5 [--sync-ms 20]   # a TUM RGB-D folder
    vpr-query --ping | --info | --stats

Depth files are 16-bit PNGs in millimetres (0 = no reading); labels are 8-bit PNGs of class ids. A frame
goes without labels when it has none (``--labels`` not given, an RGB-D-only dataset) or with
``--no-labels``: the server segments its RGB.

For each frame of a dataset it prints the recognised place (``place`` of the reply: where the query's
estimated pose puts it, else the best match's), whether the best match is verified (or why not), the
confidence, the inliers and the translation of the estimated pose; ``--json`` prints one JSON line per
frame with the whole reply. Recall@1 follows ``vpr-db eval``'s ground truth (``--truth``, ``--tolerance-m``,
``--tolerance-deg``; ``vpr.runtime.db_cli.resolve_truth``, ``metrics.PoseTolerance``): ``place`` counts a hit
when the recognised place is the frame's place id; ``pose`` when the best match's entry pose is within the
tolerance (5 m; rotation unchecked unless ``--tolerance-deg``) of the frame's pose, and the line adds how
far that entry is; ``auto`` (the default) takes ``pose`` when no frame has a place id but some have poses
(a recording: a TUM folder, a ROS bag), else ``place``, and only prints the answers when frames have
neither. Frames without the truth used are left out of Recall@1 and counted (``left_out``); the summary
names the truth (and tolerance). ``--stream NAME`` sends all frames as
one stream (temporal consistency); ``--viz DIR`` asks for the verification details and draws each
frame's best match to ``DIR/query-NNN.png`` (``vpr.runtime.viz``).
Errors print ``vpr-query: error: <message>`` and exit 2 (no reply in time: exit 3).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from vpr.runtime.db_cli import TRUTHS, resolve_truth
from vpr.runtime.frame import Frame
from vpr.runtime.metrics import PoseTolerance, pose_distances
from vpr.runtime.readers import Dataset, open_dataset, reader_kwargs
from vpr.runtime.readers.cli import add_filter_arguments, add_reader_arguments, filter_values, reader_options
from vpr.service import protocol as P
from vpr.service.client import Client, ServiceError


def _read(path: Path, flags: int, what: str) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ValueError(f"{path} is not a readable image ({what})")
    return img


def _files(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, list[float]]:
    rgb = _read(args.rgb, cv2.IMREAD_COLOR, "rgb")[:, :, ::-1].copy()
    raw = _read(args.depth, cv2.IMREAD_UNCHANGED, "depth")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        got = f"{raw.dtype} {raw.shape}"
        raise ValueError(f"{args.depth} must be a 16-bit single-channel PNG of millimetres, got {got}")
    labels = _read(args.labels, cv2.IMREAD_UNCHANGED, "labels") if args.labels else None
    try:
        intr = [float(v) for v in args.intrinsics.split(",")]
    except ValueError:
        intr = []
    if len(intr) != 4:
        raise ValueError(f"--intrinsics takes fx,fy,cx,cy, got {args.intrinsics!r}")
    return rgb, raw, labels, intr


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="vpr-query", description="Query a running vpr-serve with frames.")
    p.add_argument("dataset", type=Path, nargs="?", help="a dataset folder: send every (filtered) frame")
    p.add_argument("--connect", default=P.DEFAULT_BIND, help="the server's endpoint")
    add_filter_arguments(p, lead="send frames of these")
    p.add_argument("--rgb", type=Path, help="one frame: colour image file")
    p.add_argument("--depth", type=Path, help="one frame: 16-bit depth PNG, millimetres")
    p.add_argument("--labels", type=Path, help="one frame: 8-bit label PNG")
    p.add_argument(
        "--intrinsics",
        help="one frame: fx,fy,cx,cy; a DATASET that takes them (a TUM RGB-D folder): fx,fy,cx,cy or a TUM camera "
        "by name (freiburg1, freiburg2, freiburg3, default)",
    )
    add_reader_arguments(p, exclude=("intrinsics",))  # --sync-ms, for a DATASET of a format that takes it
    p.add_argument(
        "--no-labels", action="store_true", help="send RGB-D only, without the dataset's labels: the server segments"
    )
    p.add_argument("-k", type=int, default=5, help="matches per query")
    p.add_argument("--ping", action="store_true", help="only check the server answers")
    p.add_argument("--info", action="store_true", help="print the server's model and database")
    p.add_argument("--stats", action="store_true", help="print the server's request counts and latency")
    p.add_argument("--timeout-ms", type=int, default=5000, help="wait this long for each reply")
    p.add_argument("--retries", type=int, default=2, help="re-send this many times after a timeout")
    p.add_argument("--json", action="store_true", help="print JSON lines")
    p.add_argument("--stream", metavar="NAME", help="send all frames as one stream of this name (default: none)")
    p.add_argument("--viz", type=Path, metavar="DIR", help="draw each frame's best match to DIR/query-NNN.png")
    p.add_argument(
        "--truth",
        choices=TRUTHS,
        default="auto",
        help="when a DATASET frame's answer is right: place: the recognised place is the frame's place id; pose: "
        "the best match's entry pose is within --tolerance-m (and --tolerance-deg) of the frame's pose; auto "
        "(default): pose where no frame has a place id, else place",
    )
    p.add_argument(
        "--tolerance-m",
        type=float,
        default=5.0,
        metavar="M",
        help="pose truth: the largest distance in metres between the frame's and a right match's camera (default 5)",
    )
    p.add_argument(
        "--tolerance-deg",
        type=float,
        metavar="D",
        help="pose truth: also the largest rotation in degrees between them (default: not checked)",
    )
    args = p.parse_args(argv)
    try:
        with Client(args.connect, timeout_ms=args.timeout_ms, retries=args.retries) as c:
            if args.ping or args.info or args.stats:
                op = "ping" if args.ping else "info" if args.info else "stats"
                reply = c.request(op)
                if op == "info":
                    reply.pop("classes", None)
                print(json.dumps(reply) if args.json else "\n".join(f"{k:<14} {v}" for k, v in reply.items()))
                return 0
            if args.dataset is None:
                if not (args.rgb and args.depth and args.intrinsics):
                    p.error("give a DATASET, or --rgb, --depth and --intrinsics (and --labels)")
                if args.sync_ms is not None:
                    p.error("--sync-ms applies to a DATASET (a recording), not to one frame")
                viz = _viz_module() if args.viz else None
                rgb, depth, labels, intr = _files(args)
                r = c.query(rgb, depth, intr, labels=labels, k=args.k, stream=args.stream, details=viz is not None)
                print(json.dumps(r))
                if viz is not None:
                    _draw(viz, args.viz, 0, rgb, r, None)
                return 0
            return _dataset(c, args)
    except TimeoutError as exc:
        print(f"vpr-query: error: {exc}", file=sys.stderr)
        return 3
    except (ValueError, FileNotFoundError, ServiceError) as exc:
        print(f"vpr-query: error: {exc}", file=sys.stderr)
        return 2


def _viz_module():
    """``vpr.runtime.viz``, imported only for ``--viz``."""
    try:
        from vpr.runtime import viz
    except ImportError as exc:
        raise ValueError(f"--viz needs vpr.runtime.viz, which cannot be imported here: {exc}") from None
    return viz


def _draw(viz, folder: Path, n: int, query_rgb: np.ndarray, reply: dict, match_rgb: np.ndarray | None) -> Path:
    """Draw a reply's best match to ``folder/query-NNN.png`` (without ``details``, from a server that does
    not verify, the images bare). ``match_rgb``: the matched entry's frame, or None (a schematic)."""
    out = folder / f"query-{n:03d}.png"
    return viz.draw_match(out, query_rgb, reply.get("details"), match_rgb, viz.title_for(reply))


def _fmt_frame(frame: Frame, r: dict, metres: float | None = None) -> str:
    """One text line per frame: the true place, the recognised one, verification, confidence, pose;
    ``metres``: how far the best match's entry is from the frame (pose truth), or None."""
    m = frame.meta
    best = r["matches"][0] if r["matches"] else None
    place = r.get("place", best["place"] if best else None)
    if r.get("verified"):
        check = f"verified, {r.get('inliers', 0)} inliers"
    else:
        check = f"not verified ({r.get('reason') or '-'}), {r.get('inliers', 0)} inliers"
    conf = r.get("confidence")
    parts = [check, "confidence -" if conf is None else f"confidence {conf:.2f}"]
    pose = r.get("pose")
    if pose is not None:
        at = "at " + ",".join(f"{float(v):.2f}" for v in (pose[0][3], pose[1][3], pose[2][3]))
        sigma = r.get("pose_sigma_m")
        views = r.get("pose_views")
        parts.append(at if sigma is None else f"{at} +-{sigma:.2f} m from {views} view{'s' * (views != 1)}")
    else:
        parts.append("no pose")
    if best is not None:
        parts.append(f"best entry {best['entry_id']} score {best['score']:.2f}")
        if metres is not None:
            parts.append("entry without a pose" if np.isnan(metres) else f"entry {metres:.2f} m away")
    stream = r.get("stream")
    if stream is not None:
        parts.append(f"stream {stream['name']} agreeing {stream['agreeing']}")
    return f"{m.sequence}/{m.camera}/{m.index}: place {m.place} -> {place} ({'; '.join(parts)})"


def _truth(name: str, ds: Dataset) -> str | None:
    """``"place"`` or ``"pose"`` (``resolve_truth``; ValueError for one the frames cannot give), or None:
    ``auto`` on frames with neither place ids nor poses (answers only, no Recall@1)."""
    if name == "auto" and not any(r.meta.place >= 0 or r.pose is not None for r in ds.records):
        return None
    return resolve_truth(name, ds)  # the server's database is not here: auto decides by the frames alone


def _entry_metres(frame: Frame, best: dict) -> float:
    """Camera distance from the frame's pose to the best match's entry pose (NaN: the entry has none)."""
    if best.get("pose") is None:
        return float("nan")
    return float(pose_distances(frame.pose, np.asarray(best["pose"], np.float64))[0])


def _dataset(c: Client, args: argparse.Namespace) -> int:
    viz = _viz_module() if args.viz else None
    # --viz finds the matched map frames in all of it; --intrinsics and --sync-ms go to a reader that takes them
    whole = open_dataset(args.dataset, **reader_kwargs(args.dataset, reader_options(args)))
    ds = whole
    cond, cam, seq = filter_values(args)
    if cond is not None or cam is not None or seq is not None:
        ds = ds.select(conditions=cond, cameras=cam, sequences=seq)
    tolerance = PoseTolerance(args.tolerance_m, args.tolerance_deg)
    truth = _truth(args.truth, ds) if len(ds) else None
    hits, round_trips, verified, left_out = [], [], [], 0
    for n, frame in enumerate(ds):
        t0 = time.perf_counter()
        labels = None if args.no_labels else frame.labels
        r = c.query(
            frame.rgb,
            frame.depth,
            frame.intrinsics.as_tuple(),
            labels=labels,
            k=args.k,
            stream=args.stream,
            details=viz is not None,
        )
        round_trips.append(1e3 * (time.perf_counter() - t0))
        best = r["matches"][0] if r["matches"] else None
        place = r.get("place", best["place"] if best else None)  # an older server sends no "place"
        verified.append(bool(r.get("verified")))
        metres = None
        if truth == "pose" and frame.pose is not None:
            if best is not None:
                entry = np.full((4, 4), np.nan) if best.get("pose") is None else np.asarray(best["pose"], np.float64)
                hits.append(bool(tolerance.within(frame.pose, entry)[0]))
                metres = _entry_metres(frame, best)
        elif truth == "place" and frame.meta.place >= 0:
            if best is not None:
                hits.append(place == frame.meta.place)
        else:
            left_out += 1
        if viz is not None:
            found = viz.find_frame(whole, best["metadata"]) if best is not None else None
            _draw(viz, args.viz, n, frame.rgb, r, None if found is None else found.rgb)
        _print_frame(args.json, frame, r, best, metres)
    by_pose = truth == "pose"
    summary = {
        "queries": len(round_trips),
        "truth": truth,
        "tolerance_m": tolerance.metres if by_pose else None,
        "tolerance_deg": tolerance.degrees if by_pose else None,
        "left_out": left_out,
        "recall@1": float(np.mean(hits)) if hits else None,
        "verified": float(np.mean(verified)) if verified else None,
        "round_trip_ms_median": float(np.median(round_trips)) if round_trips else None,
    }
    _print_summary(args.json, summary, by_pose)
    return 0


def _print_frame(as_json: bool, frame: Frame, r: dict, best: dict | None, metres: float | None) -> None:
    """A frame's line: a JSON line with the whole reply, or the text of ``_fmt_frame``."""
    if not as_json:
        print(_fmt_frame(frame, r, metres))
        return
    result = {k: v for k, v in r.items() if k not in ("v", "ok", "id")}
    m = frame.meta
    line = {"frame": m.index, "sequence": m.sequence, "camera": m.camera, "place": m.place, "best": best}
    if metres is not None:
        line["entry_distance_m"] = None if np.isnan(metres) else metres
    print(json.dumps(line | {"reply": result}))


def _print_summary(as_json: bool, summary: dict, by_pose: bool) -> None:
    if as_json:
        print(json.dumps(summary))
        return
    # the text line names the truth only when it is not the usual place ids, and left-out frames if any
    shown = {
        k: v
        for k, v in summary.items()
        if not (k in ("truth", "tolerance_m", "tolerance_deg") and not by_pose) and not (k == "left_out" and not v)
    }
    print("  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in shown.items()))


if __name__ == "__main__":
    raise SystemExit(main())
