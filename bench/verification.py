"""Verified localisation on worlds no shipped model was trained on: the embedding alone, with geometric
verification, and with verification and streams.

    .venv/bin/python bench/verification.py /tmp/w/small32 /tmp/w/small33 --out bench/verification.md

For each world (``vpr-sim --preset small --seed S``, with label images so that both label sources can be
measured) a database of its ``dawn``/``forward`` traversal is enrolled, with the shipped segmenter's labels
(RGB-D only, the product's main path) and with the world's exact labels; its ``night``, ``day`` and ``fog``
traversals of the forward camera and the ``dawn`` traversal of the ``left`` camera are queried against it
in three modes: ``embedding`` (``Recognizer(verify=None)``), ``verified`` (the default) and ``streams``
(each traversal sent as one stream, in route order). Every metric of ``vpr-db eval --json``
(``evaluate_recognizer``) per row, the cost per query by stage (one onnxruntime thread each for the
segmenter and the model), and PR-curve PNGs of the three modes, one per world and label source.

The model's confidence must have been calibrated (``vpr-calibrate``) on yet another world; the
benchmark reads where from the model's metadata and prints it. The shipped model and segmenter were
trained on the ``small`` worlds of seeds 201-204 (``docs/default-model.md``; those shipped before them on
seeds 0 and 7) and calibrated on seed 31: give other seeds.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from vpr.baselines.protocol import PAPER_DATABASE, PAPER_SETTINGS
from vpr.baselines.report import TRAINING_SEEDS, fmt, head, publish
from vpr.runtime import default_model_path, default_segmenter_path
from vpr.runtime.db_cli import evaluate_recognizer
from vpr.runtime.embedder import Embedder
from vpr.runtime.metrics import PRCurve
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.placedb_inputs import check_turns
from vpr.runtime.readers import Dataset, SimDataset, open_dataset
from vpr.runtime.recognizer import STAGES, Recognizer
from vpr.runtime.segmenter import Segmenter

MAP = PAPER_DATABASE
QUERIES = {q: PAPER_SETTINGS[q] for q in ("night", "day", "fog", "left")}
MODES = ("embedding", "verified", "streams")
LABELS = {"rgbd": "segmenter", "exact": "frame"}  # row name -> Recognizer label source
COLUMNS = (
    ("R@1", "recall@1"),
    ("R@5", "recall@5"),
    ("R@10", "recall@10"),
    ("PR AUC", "pr_auc"),
    ("R@100%P", "recall@100%precision"),
    ("R@99%P", "recall@99%precision"),
    ("pose m", "pose_error_m_median"),
    ("pose deg", "pose_error_deg_median"),
    ("loc 0.5m5°", "localised@0.5m5deg"),
    ("loc 1m10°", "localised@1m10deg"),
    ("loc 5m20°", "localised@5m20deg"),
)


def world_seed(ds: Dataset) -> int | None:
    """The seed of a vpr-sim world (its ``dataset.json``, read by the reader), None for other formats."""
    return ds.info.get("seed") if isinstance(ds, SimDataset) else None


def cost_pass(emb: Embedder, seg: Segmenter, db: PlaceDB, source: str, frames: dict[str, list]) -> list[dict]:
    """The time per stage (ms) of each mode on the same frames, the modes one after the other on each frame
    (so that all three see the same moments of a shared, noisy machine): one row per (frame, mode), with the
    frame's query set."""
    recs = {
        mode: Recognizer(emb, db, k=10, segmenter=seg, labels=source, verify=None if mode == "embedding" else "model")
        for mode in MODES
    }
    out = []
    for qname, part in frames.items():
        for frame in part:
            for mode, rec in recs.items():
                r = rec.recognize(frame, stream=qname if mode == "streams" else None)
                out.append({"set": qname, "mode": mode, **r.timings_ms})
    return out


def run_world(
    ds: Dataset, emb: Embedder, seg: Segmenter, progress: bool, turns: tuple[float, ...] = ()
) -> tuple[list[dict], dict, dict[str, list[dict]]]:
    """Every (labels, query, mode) row of one world, the PR curves by (labels, query, mode) and the cost
    pass's timings by labels (``cost_pass`` on every second query frame); ``turns``: the map's turned views."""
    rows, curves, costs = [], {}, {}
    for lname, source in LABELS.items():
        db = PlaceDB(emb.dim, emb.model_id, turns=turns)
        enroller = Recognizer(emb, db, segmenter=seg, labels=source)
        for frame in ds.select(conditions={MAP[0]}, cameras={MAP[1]}):
            enroller.enroll(frame, frame.meta.place)
        for qname, (cond, cam) in QUERIES.items():
            part = ds.select(conditions={cond}, cameras={cam})
            for mode in MODES:
                rec = Recognizer(
                    emb, db, k=10, segmenter=seg, labels=source, verify=None if mode == "embedding" else "model"
                )
                m, curve = evaluate_recognizer(rec, part, streams=mode == "streams", progress=progress)
                rows.append({**m, "world": Path(ds.root).name, "labels": lname, "set": qname, "mode": mode})
                curves[(lname, qname, mode)] = curve
                head = f"{Path(ds.root).name} {lname:5s} {qname:5s} {mode:9s}"
                r1, p100, ms = m["recall@1"], m["recall@100%precision"], m["verify_ms_median"]
                print(f"{head} R@1 {r1:.3f} R@100%P {p100:.3f} verify {ms:.2f} ms", flush=True)
        every_second = {q: list(ds.select(conditions={c}, cameras={cam}))[::2] for q, (c, cam) in QUERIES.items()}
        costs[lname] = cost_pass(emb, seg, db, source, every_second)
    return rows, curves, costs


def plot(curves: dict[tuple[str, str, str], PRCurve], title: str, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(QUERIES), figsize=(4 * len(QUERIES), 3.6), sharey=True)
    for ax, qname in zip(axes, QUERIES, strict=True):
        for mode, style in zip(MODES, ("-", "--", ":"), strict=True):
            c = curves[(qname, mode)]
            ax.plot(
                c.recall, c.precision, style, label=f"{mode} (AUC {c.auc:.2f}, R@100%P {c.recall_at_100_precision:.2f})"
            )
        ax.set_title(f"{qname} vs {MAP[0]}/{MAP[1]}")
        ax.set_xlabel("recall")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    axes[0].set_ylabel("precision")
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def mean_rows(rows: list[dict], labels: str) -> list[dict]:
    """Each (query, mode) averaged over the worlds."""
    out = []
    for q in QUERIES:
        for mode in MODES:
            sel = [r for r in rows if r["labels"] == labels and r["set"] == q and r["mode"] == mode]
            avg = {}
            for _, key in COLUMNS:
                vals = [r[key] for r in sel if r[key] is not None]
                avg[key] = float(np.mean(vals)) if vals else None
            out.append({**avg, "set": q, "mode": mode})
    return out


def table(rows: list[dict], keys: tuple[str, ...]) -> list[str]:
    head = [*keys, *(c for c, _ in COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([*(str(r[k]) for k in keys), *(fmt(r[key]) for _, key in COLUMNS)]) + " |")
    return lines


COST_GROUPS = {"night, day, fog": ("night", "day", "fog"), "left": ("left",)}  # the targets' sets; the stretch


def cost_table(costs: dict[str, list[dict]]) -> list[str]:
    """Medians per stage over the cost pass's frames (all worlds), by labels, query sets (``COST_GROUPS``)
    and mode."""
    head = "| labels | queries | mode | " + " | ".join(STAGES) + " | total | vs embedding |"
    lines = [head, "|" + "---|" * (len(STAGES) + 5)]
    for lname in LABELS:
        for gname, sets in COST_GROUPS.items():
            base = None
            for mode in MODES:
                sel = [r for r in costs[lname] if r["mode"] == mode and r["set"] in sets]
                med = {s: float(np.median([r[s] for r in sel])) for s in (*STAGES, "total")}
                base = base or med["total"]
                cells = " | ".join(f"{med[s]:.2f}" for s in STAGES)
                lines.append(
                    f"| {lname} | {gname} | {mode} | {cells} | {med['total']:.2f} | {med['total'] / base:.2f}x |"
                )
    return lines


def main() -> int:
    p = argparse.ArgumentParser(description="Verified localisation on unseen worlds (module docstring).")
    p.add_argument("worlds", type=Path, nargs="+", help="labelled vpr-sim worlds of seeds no model was trained on")
    p.add_argument("--model", type=Path, default=default_model_path(), help="ONNX model with a calibrated confidence")
    p.add_argument("--segmenter", type=Path, default=default_segmenter_path(), help="ONNX segmenter")
    p.add_argument("--out", type=Path, default=Path("bench/verification.md"), help="markdown results")
    p.add_argument("--progress", action="store_true", help="progress bars")
    p.add_argument(
        "--turns",
        type=lambda t: check_turns([float(v) for v in t.split(",")]),
        default=(),
        metavar="DEG[,DEG...]",
        help="give the map turned views (vpr-db build --turns), to see what they cost straight queries",
    )
    args = p.parse_args()

    emb = Embedder(args.model, threads=1)
    seg = Segmenter(args.segmenter, threads=1)
    fitted = (emb.info.raw.get("verification") or {}).get("fitted_on")
    worlds = [open_dataset(w) for w in args.worlds]
    seeds = [world_seed(w) for w in worlds]
    if TRAINING_SEEDS & set(seeds):
        raise SystemExit(f"worlds of seeds {sorted(TRAINING_SEEDS & set(seeds))} trained a shipped model: use others")
    t0 = time.time()
    rows: list[dict] = []
    costs: dict[str, list[dict]] = {lname: [] for lname in LABELS}
    pngs = []
    for ds in worlds:
        wrows, curves, wcosts = run_world(ds, emb, seg, args.progress, args.turns)
        rows += wrows
        for lname, c in wcosts.items():
            costs[lname] += c
        for lname in LABELS:
            png = args.out.with_name(f"{args.out.stem}-{Path(ds.root).name}-{lname}.png")
            title = f"{Path(ds.root).name}: {'RGB-D only (segmenter labels)' if lname == 'rgbd' else 'exact labels'}"
            pngs.append(plot({(q, m): c for (ln, q, m), c in curves.items() if ln == lname}, title, png))
    minutes = (time.time() - t0) / 60

    lines = [
        *head(
            "Verified localisation (`bench/verification.py`)",
            f"python bench/verification.py {' '.join(str(w) for w in args.worlds)}"
            + (f" --turns={','.join(f'{t:g}' for t in args.turns)}" if args.turns else "")
            + f" --out {args.out}",
            minutes,
        ),
        f"- Worlds: `small` preset, seeds {', '.join(map(str, seeds))} (the graph model and the segmenter were "
        "trained on the `small` worlds of seeds 201-204 and calibrated on seed 31). Map: the `dawn`/`forward` "
        "traversal (400 frames, 40 places)"
        + (
            f", with turned views {', '.join(f'{t:g}' for t in args.turns)} degrees (`vpr-db build --turns`)"
            if args.turns
            else ""
        )
        + "; 400 queries per row.",
        f"- Model `{emb.model_id}`, segmenter `{seg.info.model_id}`; confidence calibrated on "
        + (f"`{fitted['dataset']}` ({fitted['frames']} query frames)" if fitted else "nothing (uncalibrated)")
        + ".",
        "- `rgbd`: map and queries RGB-D only, labelled by the segmenter; `exact`: the worlds' label images. "
        "`embedding`: nearest embedding; `verified`: top 10 verified and re-ranked, place from the pose; "
        "`streams`: the same with each traversal sent as one stream.",
        "- R@1 counts the recognised place; PR curves threshold the confidence (the similarity for "
        "`embedding`); pose errors are medians over verified best matches; `loc` is the fraction of all queries "
        "localised within both bounds.",
        "",
        "## Mean over the worlds, RGB-D only (the targets' setting)",
        "",
        *table(mean_rows(rows, "rgbd"), ("set", "mode")),
        "",
        "## Mean over the worlds, exact labels",
        "",
        *table(mean_rows(rows, "exact"), ("set", "mode")),
        "",
        "## Cost per query by stage (ms; one thread each)",
        "",
        "Every second query frame of every set and world, each sent through the three modes one after the "
        "other (so that they share the machine's moments); medians over those frames, for the targets' query "
        "sets and for the `left` camera apart (whose answers are unsure, so that 20 candidates are verified "
        "instead of 10). The accuracy rows above keep their own `*_ms_median` in the JSON.",
        "",
        *cost_table(costs),
        "",
        "## Every row",
        "",
        *table(rows, ("world", "labels", "set", "mode")),
        "",
        "PR curves: " + ", ".join(f"`{png}`" for png in pngs),
        "",
    ]
    publish("\n".join(lines), args.out, {"seeds": seeds, "fitted_on": fitted, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
