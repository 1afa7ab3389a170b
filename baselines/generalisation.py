"""The steps of ``bench/generalisation.py`` (its docstring has the protocol): the rows each revisits world
is queried with, each system's recall per row and label source and each segmenter's mIoU, the speed of
each system, and the tables and figure of the report.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpr.runtime.embedder import Embedder
from vpr.runtime.frame import Frame
from vpr.runtime.graph import SceneGraph, build_graph
from vpr.runtime.metrics import recall_at_k
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.placedb_inputs import check_turns
from vpr.runtime.readers import Dataset, SimDataset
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
    """A graph model and the segmenter whose labels it was trained on (``--system NAME=MODEL,SEG``), and the
    turned views its map keeps (``PlaceDB``'s ``turns``; ``--system NAME=MODEL,SEG,30,-30``)."""

    name: str
    model: Path
    segmenter: Path
    turns: tuple[float, ...] = ()


def parse_system(text: str) -> System:
    """``--system NAME=MODEL.onnx,SEGMENTER.onnx[,TURN,...]`` as a ``System`` (turns in degrees)."""
    try:
        name, paths = text.split("=", 1)
        model, seg, *turns = paths.split(",")
        angles = check_turns([float(t) for t in turns])
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected NAME=MODEL.onnx,SEGMENTER.onnx[,TURN,...] (turns: distinct non-zero degrees within +-90), "
            f"got {text!r}"
        ) from None
    return System(name, Path(model), Path(seg), angles)


def traversal(ds: Dataset, index: int) -> str:
    """The name of the world's traversal ``index`` (``tNN-...``); exits naming the preset if there is none."""
    prefix = f"t{index:02d}-"
    names = [s for s in ds.sequences if s.startswith(prefix)]
    if len(names) != 1:
        raise SystemExit(f"{ds.root}: no traversal {prefix}* (make the world with vpr-sim --preset revisits)")
    return names[0]


def part(ds: Dataset, index: int, camera: str) -> Dataset:
    """The frames of the world's traversal ``index`` seen from ``camera``."""
    return ds.select(sequences={traversal(ds, index)}, cameras={camera})


def map_part(ds: Dataset) -> Dataset:
    """The world's map: the ``MAP`` traversal's frames."""
    return part(ds, *MAP)


def evaluation_parts(ds: Dataset) -> dict[str, Dataset]:
    """The world's map and the frames of each of ``ROWS``, by name (``map`` first)."""
    return {name: part(ds, t, cam) for name, (t, cam) in {"map": MAP, **ROWS}.items()}


def open_systems(systems: list[System]) -> tuple[dict[str, Embedder], dict[Path, Segmenter]]:
    """Each system's graph model by name and each distinct segmenter by path, one thread each."""
    embedders = {s.name: Embedder(s.model, threads=1) for s in systems}
    segmenters = {p: Segmenter(p, threads=1) for p in {s.segmenter for s in systems}}
    return embedders, segmenters


def frame_graphs(
    frame: Frame,
    name: str,
    systems: list[System],
    embedders: dict[str, Embedder],
    segmenters: dict[Path, Segmenter],
    confusions: dict[tuple[Path, str], np.ndarray],
) -> dict[tuple[str, str], SceneGraph]:
    """The frame's graph for each (system, label source): segmented once per segmenter (its confusion
    against the frame's labels added to ``confusions`` under ``(path, name)``), built once per graph
    config and labels."""
    from vpr.models.seg_metrics import confusion

    assert frame.labels is not None, "the benchmark needs worlds with label images"
    labels = {}
    for path, seg in segmenters.items():
        labels[path] = seg.segment(frame.rgb, frame.depth)
        c = confusion(labels[path], frame.labels, ignore=(0,))
        key = (path, name)
        confusions[key] = confusions[key] + c if key in confusions else c
    built: dict[tuple, SceneGraph] = {}
    out = {}
    for s in systems:
        cfg = embedders[s.name].graph_config
        for lname, lab in (("rgbd", labels[s.segmenter]), ("exact", frame.labels)):
            k = (cfg, lname, s.segmenter if lname == "rgbd" else None)
            if k not in built:
                built[k] = build_graph(lab, frame.depth, frame.intrinsics, cfg)
            out[(s.name, lname)] = built[k]
    return out


def run_world(
    ds: SimDataset,
    systems: list[System],
    embedders: dict[str, Embedder],
    segmenters: dict[Path, Segmenter],
    progress: bool,
) -> tuple[list[dict], list[dict]]:
    """Recall rows and mIoU rows of one world (models from ``open_systems``)."""
    from vpr.models.seg_metrics import mean_iou

    # (set, system, labels) -> embeddings; places per set
    emb: dict[tuple[str, str, str], np.ndarray] = {}
    places: dict[str, np.ndarray] = {}
    confusions: dict[tuple[Path, str], np.ndarray] = {}
    maps: dict[tuple[str, str], PlaceDB] = {}  # the maps of systems with turned views
    by_name = {s.name: s for s in systems}
    for name, frames in evaluation_parts(ds).items():
        graphs: dict[tuple[str, str], list] = {}
        for frame in tqdm(frames, total=len(frames), desc=f"{Path(ds.root).name} {name}", disable=not progress):
            for key, g in frame_graphs(frame, name, systems, embedders, segmenters, confusions).items():
                graphs.setdefault(key, []).append((g, frame.intrinsics))
        places[name] = np.array([r.meta.place for r in frames.records])
        for (sname, lname), gs in graphs.items():
            e = embedders[sname]
            emb[(name, sname, lname)] = e.embed([g for g, _ in gs])
            turns = by_name[sname].turns
            if name == "map" and turns:
                m = maps[(sname, lname)] = PlaceDB(e.dim, e.model_id, turns=turns)
                turned = np.stack([e.embed_turned(g, turns, k) for g, k in gs])
                m.add(emb[(name, sname, lname)], places[name], turned=turned)
    rows = []
    for s in systems:
        for lname in LABELS:
            db = emb[("map", s.name, lname)]
            for name in ROWS:
                q = emb[(name, s.name, lname)]
                if s.turns:
                    found = maps[(s.name, lname)].places[maps[(s.name, lname)].query_batch(q, 5)[0]]
                    hit = found == places[name][:, None]
                    r = {f"recall@{k}": float(hit[:, :k].any(axis=1).mean()) for k in (1, 5)}
                else:
                    r = recall_at_k(q, places[name], db, places["map"], ks=(1, 5))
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
    frames = list(map_part(ds).every(40))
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
    """The Recall@1 (mean, min-max over the worlds) and Recall@5 table of label source ``lname``."""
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
    """Each segmenter's mIoU per world and row, and its mean."""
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
    """The mean Recall@1 per row of each system and label source, with the min-max and chance, as a PNG."""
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
