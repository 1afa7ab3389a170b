"""Generalisation: place recognition on worlds no model was trained on, across the revisits robots make.

    .venv/bin/python bench/generalisation.py /tmp/g/eval101 /tmp/g/eval102 /tmp/g/eval103 \
        --system shipped=runtime/data/default.onnx,runtime/data/segmenter.onnx --out bench/generalisation.md

Each world is a ``vpr-sim --preset revisits`` world (with label images, so that both label sources and
the segmenter's mIoU can be measured) of a seed no model or segmenter was trained on (``--train-seeds``
lists those; a world of such a seed is refused). Its map is the ``dawn``/``forward`` traversal (t00,
400 frames, 40 places); the rows query it with:

- ``night``, ``day``, ``fog``: the other conditions' traversals (t02, t01, t03) from the forward camera;
- ``yaw30``, ``yaw-30``: a second ``dawn`` drive (t04) with the forward camera turned 30 degrees left
  and right (two thirds of the 90-degree view still overlap the map's);
- ``lane``: a ``dawn`` drive 3 m to the left, in the next lane (t05), forward camera;
- ``left``: the second ``dawn`` drive's left camera (90 degrees: no view shared with the map; a stretch).

Embedding only (no verification: what the embedding itself generalises), RGB-D only (map and queries
labelled by the system's segmenter, the product's main path) and with exact labels. Recall@1 and @5 per
world; mean and spread (min-max) over the worlds. Also each segmenter's mIoU (void ignored) per world
and row, on the frames it segmented.

A *system* is a graph model and the segmenter whose labels it was trained on: ``--system NAME=MODEL,SEG``
(repeatable). Each frame is read and segmented once per segmenter; each graph built once per graph
config. Writes the markdown (with the command), a JSON of every figure and a PNG of the mean Recall@1.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.runtime import default_model_path, default_segmenter_path
from vpr.runtime.embedder import Embedder
from vpr.runtime.graph import build_graph
from vpr.runtime.metrics import recall_at_k
from vpr.runtime.readers import Dataset, SimDataset, open_dataset
from vpr.runtime.segmenter import Segmenter

#: row -> (traversal index, camera); the map is traversal 0, forward
ROWS = {
    "night": (2, "forward"),
    "day": (1, "forward"),
    "fog": (3, "forward"),
    "yaw30": (4, "yaw30"),
    "yaw-30": (4, "yaw-30"),
    "lane": (5, "forward"),
    "left": (4, "left"),
}
MAP = (0, "forward")
LABELS = ("rgbd", "exact")


def training_seeds() -> tuple[int, ...]:
    """Seeds that trained or calibrated a shipped model or segmenter (``docs/default-model.md``): the
    recipe's, and those of the models shipped before (``paper`` seed 0, ``small`` seed 7)."""
    from vpr.export.recipe import Recipe

    r = Recipe()
    return tuple(sorted({0, 7, r.calibration_world.seed, *(w.seed for w in r.train_worlds)}))


TARGETS = {("rgbd", "night"): 0.85, ("rgbd", "fog"): 0.80, ("rgbd", "yaw30"): 0.60, ("rgbd", "yaw-30"): 0.60,
           ("rgbd", "lane"): 0.70, ("exact", "night"): 0.95}  # fmt: skip


@dataclass(frozen=True)
class System:
    name: str
    model: Path
    segmenter: Path


def parse_system(text: str) -> System:
    try:
        name, paths = text.split("=", 1)
        model, seg = paths.split(",", 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=MODEL.onnx,SEGMENTER.onnx, got {text!r}") from None
    return System(name, Path(model), Path(seg))


def traversal(ds: Dataset, index: int) -> str:
    prefix = f"t{index:02d}-"
    names = [s for s in ds.sequences if s.startswith(prefix)]
    if len(names) != 1:
        raise SystemExit(f"{ds.root}: no traversal {prefix}* (make the world with vpr-sim --preset revisits)")
    return names[0]


def open_systems(systems: list[System]) -> tuple[dict[str, Embedder], dict[Path, Segmenter]]:
    """Each system's graph model by name and each distinct segmenter by path, one thread each."""
    embedders = {s.name: Embedder(s.model, threads=1) for s in systems}
    segmenters = {p: Segmenter(p, threads=1) for p in {s.segmenter for s in systems}}
    return embedders, segmenters


def run_world(
    ds: SimDataset,
    systems: list[System],
    embedders: dict[str, Embedder],
    segmenters: dict[Path, Segmenter],
    progress: bool,
) -> tuple[list[dict], list[dict]]:
    """Recall rows and mIoU rows of one world (models from ``open_systems``)."""
    sets = {"map": MAP, **ROWS}
    # (set, system, labels) -> embeddings; places per set
    emb: dict[tuple[str, str, str], np.ndarray] = {}
    places: dict[str, np.ndarray] = {}
    confusions: dict[tuple[Path, str], np.ndarray] = {}
    from vpr.models.train_seg import confusion, mean_iou  # numpy metrics (the module imports torch)

    for name, (t, cam) in sets.items():
        part = ds.select(sequences={traversal(ds, t)}, cameras={cam})
        graphs: dict[tuple[str, str], list] = {}
        for frame in tqdm(part, total=len(part), desc=f"{Path(ds.root).name} {name}", disable=not progress):
            assert frame.labels is not None, "the benchmark needs worlds with label images"
            labels = {}
            for path, seg in segmenters.items():
                labels[path] = seg.segment(frame.rgb, frame.depth)
                c = confusion(labels[path], frame.labels, ignore=(0,))
                key = (path, name)
                confusions[key] = confusions[key] + c if key in confusions else c
            built: dict[tuple, object] = {}
            for s in systems:
                cfg = embedders[s.name].graph_config
                for lname, lab in (("rgbd", labels[s.segmenter]), ("exact", frame.labels)):
                    k = (cfg, lname, s.segmenter if lname == "rgbd" else None)
                    if k not in built:
                        built[k] = build_graph(lab, frame.depth, frame.intrinsics, cfg)
                    graphs.setdefault((s.name, lname), []).append(built[k])
        places[name] = np.array([r.meta.place for r in part.records])
        for (sname, lname), gs in graphs.items():
            emb[(name, sname, lname)] = embedders[sname].embed(gs)
    rows = []
    for s in systems:
        for lname in LABELS:
            db = emb[("map", s.name, lname)]
            for name in ROWS:
                r = recall_at_k(emb[(name, s.name, lname)], places[name], db, places["map"], ks=(1, 5))
                rows.append({"world": Path(ds.root).name, "seed": ds.info["seed"], "system": s.name,
                             "labels": lname, "row": name, **r})  # fmt: skip
    mious = [
        {
            "world": Path(ds.root).name,
            "segmenter": segmenters[p].info.model_id,
            "path": str(p),
            "row": name,
            "miou": mean_iou(c, ignore=(0,)),
        }
        for (p, name), c in confusions.items()
    ]
    return rows, mious


def speed(ds: Dataset, systems: list[System], repeat: int) -> list[dict]:
    """Median ms of each system's segmenter (two onnxruntime threads, whole ``segment`` call) and graph
    model (one thread, batch 1) on the map's first frames, measured in turn in this one run."""
    frames = list(ds.select(sequences={traversal(ds, MAP[0])}, cameras={MAP[1]}).every(40))
    out = []
    for s in systems:
        seg, emb = Segmenter(s.segmenter, threads=2), Embedder(s.model, threads=1)
        graphs = [build_graph(seg.segment(f.rgb, f.depth), f.depth, f.intrinsics, emb.graph_config) for f in frames]
        seg_ms, emb_ms = [], []
        for _ in range(repeat):
            for f, g in zip(frames, graphs, strict=True):
                t0 = time.perf_counter()
                seg.segment(f.rgb, f.depth)
                t1 = time.perf_counter()
                emb.embed([g])
                t2 = time.perf_counter()
                seg_ms.append((t1 - t0) * 1e3)
                emb_ms.append((t2 - t1) * 1e3)
        out.append({"system": s.name, "segment_ms": float(np.median(seg_ms)), "embed_ms": float(np.median(emb_ms))})
    return out


def summarise(rows: list[dict], key: str) -> dict[tuple[str, str, str], tuple[float, float, float]]:
    """(system, labels, row) -> (mean, min, max) of ``key`` over the worlds."""
    out: dict[tuple[str, str, str], list[float]] = {}
    for r in rows:
        out.setdefault((r["system"], r["labels"], r["row"]), []).append(r[key])
    return {k: (float(np.mean(v)), float(np.min(v)), float(np.max(v))) for k, v in out.items()}


def recall_table(rows: list[dict], systems: list[System], lname: str) -> list[str]:
    r1, r5 = summarise(rows, "recall@1"), summarise(rows, "recall@5")
    head = ["row", *(f"{s.name} R@1 (min-max)" for s in systems), *(f"{s.name} R@5" for s in systems), "target R@1"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in ROWS:
        cells = [row]
        for s in systems:
            mean, lo, hi = r1[(s.name, lname, row)]
            cells.append(f"{mean:.3f} ({lo:.2f}-{hi:.2f})")
        cells += [f"{r5[(s.name, lname, row)][0]:.3f}" for s in systems]
        t = TARGETS.get((lname, row))
        cells.append(f">= {t:.2f}" if t else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def miou_table(mious: list[dict]) -> list[str]:
    segs = sorted({m["segmenter"] for m in mious})
    worlds = sorted({m["world"] for m in mious})
    lines = ["| segmenter | world | " + " | ".join(["map", *ROWS]) + " | mean |", "|" + "---|" * (len(ROWS) + 4)]
    for sid in segs:
        for w in worlds:
            vals = {m["row"]: m["miou"] for m in mious if m["segmenter"] == sid and m["world"] == w}
            cells = [f"{vals[r]:.3f}" for r in ["map", *ROWS]]
            lines.append(f"| `{sid}` | {w} | " + " | ".join(cells) + f" | {np.mean(list(vals.values())):.3f} |")
    return lines


def plot(rows: list[dict], systems: list[System], chance: float, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r1 = summarise(rows, "recall@1")
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    width = 0.8 / len(systems)
    for ax, lname in zip(axes, LABELS, strict=True):
        x = np.arange(len(ROWS))
        for i, s in enumerate(systems):
            m = np.array([r1[(s.name, lname, r)] for r in ROWS])
            ax.bar(x + i * width, m[:, 0], width, yerr=[m[:, 0] - m[:, 1], m[:, 2] - m[:, 0]], label=s.name, capsize=2)
        ax.set_xticks(x + width * (len(systems) - 1) / 2, list(ROWS))
        ax.set_title("RGB-D only (segmenter labels)" if lname == "rgbd" else "exact labels")
        ax.set_ylim(0, 1)
        ax.axhline(chance, color="grey", lw=0.8, ls=":")
    axes[0].set_ylabel("Recall@1, mean over worlds (min-max)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100, metadata={"Software": None})
    plt.close(fig)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description="Recognition on unseen worlds (module docstring).")
    p.add_argument("worlds", type=Path, nargs="+", help="labelled vpr-sim --preset revisits worlds of unseen seeds")
    p.add_argument(
        "--system",
        type=parse_system,
        action="append",
        help="NAME=MODEL.onnx,SEGMENTER.onnx (repeatable; default: the shipped model and segmenter)",
    )
    p.add_argument(
        "--train-seeds",
        type=lambda t: tuple(int(v) for v in t.split(",")),
        default=None,
        help="seeds that trained or calibrated a model (comma-separated): refused as evaluation worlds",
    )
    p.add_argument("--out", type=Path, default=Path("bench/generalisation.md"), help="markdown results")
    p.add_argument("--progress", action="store_true", help="progress bars")
    p.add_argument("--repeat", type=int, default=5, help="passes over the 10 frames timed per system")
    args = p.parse_args()
    args.train_seeds = args.train_seeds or training_seeds()
    systems = args.system or [System("shipped", default_model_path(), default_segmenter_path())]
    worlds = [open_dataset(w) for w in args.worlds]
    not_ours = [str(w.root) for w in worlds if not isinstance(w, SimDataset)]
    if not_ours:
        raise SystemExit(f"not vpr-sim worlds: {', '.join(not_ours)} (make them with vpr-sim --preset revisits)")
    seeds = [w.info["seed"] for w in worlds]
    if set(seeds) & set(args.train_seeds):
        raise SystemExit(f"worlds of seeds {sorted(set(seeds) & set(args.train_seeds))} trained a model: use others")
    t0 = time.time()
    rows: list[dict] = []
    mious: list[dict] = []
    embedders, segmenters = open_systems(systems)
    for ds in worlds:
        r, m = run_world(ds, systems, embedders, segmenters, args.progress)
        rows += r
        mious += m
        for x in r:
            print(f"{x['world']} {x['system']:10s} {x['labels']:5s} {x['row']:7s} R@1 {x['recall@1']:.3f}", flush=True)
    minutes = (time.time() - t0) / 60
    timing = speed(worlds[0], systems, args.repeat)
    map0 = worlds[0].select(sequences={traversal(worlds[0], MAP[0])}, cameras={MAP[1]})
    places = {r.meta.place for r in map0.records}
    presets = sorted({w.info["preset"] for w in worlds})
    png = plot(rows, systems, 1 / len(places), args.out.with_suffix(".png"))
    ids = {s.name: (embedders[s.name].model_id, segmenters[s.segmenter].info.model_id) for s in systems}
    command = " ".join(
        ["python bench/generalisation.py", *map(str, args.worlds)]
        + [f"--system {s.name}={s.model},{s.segmenter}" for s in systems]
        + [f"--out {args.out}"]
    )
    lines = [
        "# Generalisation to unseen worlds (`bench/generalisation.py`)",
        "",
        f"Command: `{command}`, {time.strftime('%Y-%m-%d')}, {platform.machine()}, {minutes:.1f} min.",
        "",
        f"- Worlds: `{'`, `'.join(presets)}` preset, seeds {', '.join(map(str, seeds))}; no model or segmenter "
        f"was trained or calibrated on them (training and calibration seeds: {', '.join(map(str, args.train_seeds))}). "
        f"Map: `dawn`/`forward` (t00, {len(map0)} frames, {len(places)} places); as many queries per row; chance "
        f"{1 / len(places):.3f}.",
        "- Rows: `night`/`day`/`fog` other conditions, forward camera; `yaw30`/`yaw-30` a second dawn drive "
        "with the camera turned 30 degrees left/right; `lane` a dawn drive in the next lane (3 m left); "
        "`left` the second dawn drive's 90-degree left camera (no view shared with the map).",
        "- Embedding only (`--no-verify`): nearest map entry by cosine similarity; Recall@1 is the mean "
        "over the worlds with the min-max over them in brackets.",
        "- Systems: " + "; ".join(f"`{n}`: model `{m}`, segmenter `{s}`" for n, (m, s) in ids.items()) + ".",
        "",
        "## RGB-D only (map and queries labelled by the system's segmenter)",
        "",
        *recall_table(rows, systems, "rgbd"),
        "",
        "## Exact labels",
        "",
        *recall_table(rows, systems, "exact"),
        "",
        "## Segmenter mIoU (void ignored) per world and row",
        "",
        *miou_table(mious),
        "",
        f"Plot: `{png}`.",
        "",
        f"## Speed (median ms over {args.repeat} passes of 10 map frames of {Path(worlds[0].root).name}, in turn, "
        "in this one run)",
        "",
        "| system | segment, 2 threads | embed, batch 1, 1 thread |",
        "|---|---|---|",
        *(f"| {t['system']} | {t['segment_ms']:.2f} | {t['embed_ms']:.2f} |" for t in timing),
        "",
    ]
    args.out.write_text("\n".join(lines))
    args.out.with_suffix(".json").write_text(
        json.dumps(
            {
                "seeds": seeds,
                "systems": {n: list(v) for n, v in ids.items()},
                "rows": rows,
                "miou": mious,
                "speed": timing,
            },
            indent=1,
        )
    )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
