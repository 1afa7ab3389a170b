"""The runtime segmenter: its quality on a world it never saw, its speed, and what it does to recognition.

    .venv/bin/python bench/segmenter.py data/paper --segmenter runtime/data/segmenter.onnx --out bench/segmenter.md

1. **Quality.** mIoU over our classes (void ignored) and pixel accuracy, per condition and camera, on
   every ``--stride``-th frame of a labelled dataset. The shipped segmenter was trained on the ``small``
   world of seed 7 (``docs/default-model.md``); the ``paper`` world of seed 0 is another street grid, so
   every one of its traversals is held out.
2. **Speed.** ``Segmenter.segment`` (pre-processing, network, argmax and resizing) on the dataset's
   320x240 frames with 1 and 2 onnxruntime threads, median of ``--repeat`` calls, and the network alone.
3. **Recognition.** The default graph model with ground-truth labels (``labels="frame"``) beside the same
   with the segmenter's labels (``labels="segmenter"``, database and queries both segmented): a database
   of the ``dawn``/``forward`` traversal, queries per setting (cross-condition ``night``, ``day``, ``fog``;
   cross-camera ``left``; both at once): Recall@1/5/10 and the PR-curve area.

Writes the tables (markdown, with this command), a JSON of every figure and a PNG of predictions beside
ground truth, one frame per condition.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import onnxruntime as ort

from vpr.baselines.protocol import PAPER_DATABASE, PAPER_SETTINGS
from vpr.baselines.report import fmt, publish
from vpr.runtime import default_model_path, default_segmenter_path
from vpr.runtime.classes import colorize
from vpr.runtime.db_cli import build_db, evaluate_db
from vpr.runtime.readers import Dataset, open_dataset
from vpr.runtime.segmenter import Segmenter

DATABASE = PAPER_DATABASE
#: name -> (query condition, query camera)
SETTINGS = {f"{name} ({t.kind(DATABASE)})": t for name, t in PAPER_SETTINGS.items()}


def segmentation_quality(ds: Dataset, seg: Segmenter, stride: int) -> list[dict]:
    """mIoU and pixel accuracy per condition and camera (every ``stride``-th frame)."""
    from vpr.models.seg_metrics import evaluate_segmenter

    rows = []
    for cam in ds.cameras:
        m = evaluate_segmenter(seg.segment, ds.select(cameras={cam}).every(stride), progress=True)
        for cond, v in m["per_condition"].items():
            rows.append({"camera": cam, "condition": cond, "frames": v["frames"], "miou": v["miou"],
                         "pixel_accuracy": v["pixel_accuracy"]})  # fmt: skip
        rows.append({"camera": cam, "condition": "all", "frames": m["frames"], "miou": m["miou"],
                     "pixel_accuracy": m["pixel_accuracy"], "per_class_iou": m["per_class_iou"]})  # fmt: skip
    return rows


def speed(path: Path, ds: Dataset, repeat: int) -> list[dict]:
    """Median ms per frame of ``Segmenter.segment`` and of the network alone, for 1 and 2 threads."""
    frames = [ds[i] for i in range(0, len(ds), max(1, len(ds) // 20))][:20]
    rows = []
    for threads in (1, 2):
        seg = Segmenter(path, threads=threads)
        x = seg.preprocess([frames[0].rgb], [frames[0].depth])
        name = seg.session.get_inputs()[0].name
        for _ in range(5):
            seg.segment(frames[0].rgb, frames[0].depth)
        full, net = [], []
        for i in range(repeat):
            f = frames[i % len(frames)]
            t0 = time.perf_counter()
            seg.segment(f.rgb, f.depth)
            full.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            seg.session.run(None, {name: x})
            net.append(time.perf_counter() - t0)
        rows.append({"threads": threads, "segment_ms": 1e3 * statistics.median(full),
                     "network_ms": 1e3 * statistics.median(net)})  # fmt: skip
    return rows


def recognition(ds: Dataset, model: Path, seg: Segmenter, work: Path, query_stride: int) -> list[dict]:
    """Recall@K and PR area per setting with ground-truth and with predicted labels."""
    rows = []
    for labels in ("frame", "segmenter"):
        db = work / f"db-{labels}.npz"
        cond, cam = DATABASE
        build_db(
            ds, db, model, (cond,), (cam,), force=True, labels=labels, segmenter=seg if labels != "frame" else None
        )
        for name, (qc, qcam) in SETTINGS.items():
            m = evaluate_db(
                ds.select(conditions={qc}, cameras={qcam}).every(query_stride),
                db,
                model,
                labels=labels,
                segmenter=seg if labels != "frame" else None,
            )
            keep = ("recall@1", "recall@5", "recall@10", "pr_auc", "queries", "segment_ms_median", "total_ms_median")
            rows.append({"setting": name, "labels": labels} | {k: m[k] for k in keep})
    return rows


def predictions_png(ds: Dataset, seg: Segmenter, out: Path) -> Path:
    """RGB | ground truth | prediction for the middle frame of each condition (forward camera)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conds = ds.conditions
    fig, axes = plt.subplots(len(conds), 3, figsize=(9, 2.3 * len(conds)), squeeze=False)
    for r, cond in enumerate(conds):
        part = ds.select(conditions={cond}, cameras={ds.cameras[0]})
        f = part[len(part) // 2]
        for ax, img, title in zip(
            axes[r],
            (f.rgb, colorize(f.labels), colorize(seg.segment(f.rgb, f.depth))),
            ("rgb", "ground truth", "segmenter"),
            strict=True,
        ):
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(title, fontsize=9)
        axes[r][0].set_ylabel(cond, fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def report(command: str, seg: Segmenter, quality: list[dict], timing: list[dict], rec: list[dict]) -> str:
    lines = [
        f"Segmenter benchmark ({platform.machine()}, onnxruntime {ort.__version__}); segmenter "
        f"{seg.info.model_id}, input {seg.info.input.width}x{seg.info.input.height} "
        f"{'RGB-D' if seg.uses_depth else 'RGB'}.",
        "",
        f"Command: `{command}`",
        "",
        "Quality on a world the segmenter never saw (mIoU over classes present, void ignored)",
        "",
        "| camera | condition | frames | mIoU | pixel accuracy |",
        "|---|---|---:|---:|---:|",
    ]
    lines += [f"| {q['camera']} | {q['condition']} | {q['frames']} | {fmt(q['miou'])} | {fmt(q['pixel_accuracy'])} |"
              for q in quality]  # fmt: skip
    lines += ["", "Speed per 320x240 frame, ms (median)", "", "| threads | Segmenter.segment | network alone |",
              "|---:|---:|---:|"]  # fmt: skip
    lines += [f"| {t['threads']} | {t['segment_ms']:.2f} | {t['network_ms']:.2f} |" for t in timing]
    lines += ["", f"Recognition, default model, database {DATABASE[0]}/{DATABASE[1]}", "",
              "| setting | labels | queries | Recall@1 | Recall@5 | Recall@10 | PR AUC | segment ms | total ms |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    lines += [f"| {r['setting']} | {r['labels']} | {r['queries']} | {r['recall@1']:.3f} | {r['recall@5']:.3f} | "
              f"{r['recall@10']:.3f} | {r['pr_auc']:.3f} | {r['segment_ms_median']:.1f} | {r['total_ms_median']:.1f} |"
              for r in rec]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Segmenter quality, speed and effect on recognition.")
    ap.add_argument("dataset", type=Path, help="a labelled dataset with dawn/day/night/fog and forward/left")
    ap.add_argument("--segmenter", type=Path, help="ONNX segmenter (default: the shipped one)")
    ap.add_argument("--model", type=Path, help="ONNX graph model (default: the shipped one)")
    ap.add_argument("--stride", type=int, default=10, help="score every this many frames for mIoU")
    ap.add_argument("--query-stride", type=int, default=5, help="query every this many frames")
    ap.add_argument("--repeat", type=int, default=100, help="timed calls per thread count")
    ap.add_argument("--out", type=Path, default=Path("bench/segmenter.md"), help="markdown table to write")
    ap.add_argument("--work", type=Path, default=Path("/tmp/vpr-bench-segmenter"), help="scratch folder")
    args = ap.parse_args(argv)
    seg_path = args.segmenter or default_segmenter_path()
    model = args.model or default_model_path()
    ds = open_dataset(args.dataset)
    if not ds.has_labels:
        print(f"{args.dataset} has no label images to score the segmenter against", file=sys.stderr)
        return 2
    args.work.mkdir(parents=True, exist_ok=True)
    seg = Segmenter(seg_path, threads=1)
    quality = segmentation_quality(ds, seg, args.stride)
    timing = speed(seg_path, ds, args.repeat)
    rec = recognition(ds, model, seg, args.work, args.query_stride)
    png = predictions_png(ds, seg, args.out.with_suffix(".png"))
    command = "python bench/segmenter.py " + " ".join(argv if argv is not None else sys.argv[1:])
    doc = {"segmenter": seg.info.model_id, "quality": quality, "speed": timing, "recognition": rec}
    publish(report(command, seg, quality, timing, rec), args.out, doc)
    print(f"wrote {args.out}, {args.out.with_suffix('.json')}, {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
