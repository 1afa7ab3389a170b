"""The steps of ``bench/baselines_unseen.py`` (its docstring has the protocol): the image baselines trained
on the graph model's training worlds with the segmenter's appearance augmentation (or read back from the
cache), their recall on unseen ``revisits`` worlds with the generalisation benchmark's map and rows, beside
the graph systems' recall from ``vpr.baselines.generalisation.run_world``, and the report (markdown
table, JSON document and bar chart).

``run`` is the whole benchmark (it returns the JSON document), ``report`` its markdown, ``plot`` its
figure.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Collection, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from vpr.baselines.base import ImageDescriptor
from vpr.baselines.compare import comma_list, evaluate, single_thread_torch, train_or_load
from vpr.baselines.compare import configs as compare_configs
from vpr.baselines.generalisation import (
    MAP,
    ROWS,
    System,
    evaluation_parts,
    map_part,
    open_systems,
    run_world,
    summarise,
    training_seeds,
)
from vpr.baselines.protocol import FrameList
from vpr.baselines.report import head, machine
from vpr.runtime.readers import Dataset, JoinedDataset, SimDataset, open_dataset

METHODS = ("dbow", "amosnet", "netvlad")
#: default thinning of the training worlds: every 4th frame of each sequence and camera
EVERY = 4
#: the ``labels`` of a baseline's recall rows (``run_world``'s are ``rgbd`` and ``exact``): RGB only
IMAGE = "rgb"
#: frames read (once) and described by every baseline at a time
CHUNK = 32
#: what the CNNs' ``augment`` is set to here: the segmenter's appearance augmentation (``vpr.baselines.cnn``'s
#: ``APPEARANCE``, named here so that this module imports without torch)
APPEARANCE = "appearance"


@dataclass(frozen=True)
class Options:
    """What a run is asked to do (``bench/baselines_unseen.py``'s options). ``systems`` empty: no graph
    system."""

    worlds: tuple[Path, ...]
    train: tuple[Path, ...]
    methods: str = ",".join(METHODS)
    every: int = EVERY
    systems: tuple[System, ...] = ()
    epochs: int | None = None
    seed: int = 0
    threads: int = 1
    work: Path = Path("runs/baselines-unseen")
    quick: bool = False
    progress: bool = False


# ------------------------------------------------------------------------------------------ worlds


def checked_methods(text: str) -> list[str]:
    """The baselines of ``--methods`` (``ValueError`` naming the valid ones for any other)."""
    names = comma_list(text, "methods")
    bad = [m for m in names if m not in METHODS]
    if bad:
        raise ValueError(f"unknown methods {', '.join(bad)}; valid: {', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def world_seed(ds: Dataset) -> int | None:
    """A vpr-sim world's seed (None for any other dataset)."""
    return int(ds.info["seed"]) if isinstance(ds, SimDataset) else None


def open_training(paths: Sequence[Path]) -> list[Dataset]:
    """The training worlds (any format the readers know), each with place ids."""
    if not paths:
        raise ValueError("no training worlds: give them with --train")
    worlds = [open_dataset(p) for p in paths]
    for w in worlds:
        if not any(r.meta.place >= 0 for r in w.records):
            raise ValueError(f"{w.root}: no frame has a place id, nothing to train on")
    return worlds


def refused_seeds(train_worlds: Sequence[Dataset], model_seeds: Collection[int]) -> set[int]:
    """Seeds an evaluation world must not have: those of the training worlds and ``model_seeds`` (the
    worlds that trained or calibrated a shipped model, ``generalisation.training_seeds``)."""
    return {s for s in map(world_seed, train_worlds) if s is not None} | set(model_seeds)


def open_evaluation(paths: Sequence[Path], refused: Collection[int]) -> list[SimDataset]:
    """The evaluation worlds, after checking that each is a labelled vpr-sim ``revisits`` world (the
    map's and every row's traversal and camera) of a seed not in ``refused``."""
    if not paths:
        raise ValueError("no evaluation worlds given")
    opened = [open_dataset(p) for p in paths]
    not_sim = [str(w.root) for w in opened if not isinstance(w, SimDataset)]
    if not_sim:
        raise ValueError(f"not vpr-sim worlds: {', '.join(not_sim)} (make them with vpr-sim --preset revisits)")
    worlds = [w for w in opened if isinstance(w, SimDataset)]
    seen = sorted({s for w in worlds if (s := world_seed(w)) in refused})
    if seen:
        raise ValueError(
            f"evaluation worlds of seeds {seen} trained a baseline or a shipped model (refused: "
            f"{', '.join(map(str, sorted(refused)))}): evaluate on worlds of other seeds"
        )
    for w in worlds:
        for t, cam in dict.fromkeys([MAP, *ROWS.values()]):
            if not any(s.startswith(f"t{t:02d}-") for s in w.sequences) or cam not in w.cameras:
                raise ValueError(
                    f"{w.root}: no traversal t{t:02d}-* seen from camera {cam!r} (cameras: {', '.join(w.cameras)}); "
                    "make the world with vpr-sim --preset revisits"
                )
        if not w.has_labels:
            raise ValueError(f"{w.root} has no label images (the graph systems' exact-labels rows need them)")
    return worlds


def training_frames(worlds: Sequence[Dataset], every: int) -> FrameList:
    """Every ``every``-th frame of each sequence and camera of the training worlds (staggered, as
    ``vpr-train-seg --every`` thins them) that has a place id, the worlds joined so that each keeps
    places of its own (``JoinedDataset``: no two worlds share a place id). An ``every`` above a place's
    frames per traversal (10 in ``small``) leaves some places without a training frame."""
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    joined = JoinedDataset(worlds).every(every, stagger=True)
    rows = [i for i, r in enumerate(joined.records) if r.meta.place >= 0]
    if not rows:
        raise ValueError(f"--every {every} leaves no training frame with a place id")
    return FrameList(joined, rows)


def worlds_key(worlds: Sequence[Dataset]) -> str:
    """The cache folder's name of a set of training worlds: ``compare.cache_key`` names the first world
    only, so the trained baselines of each set of worlds (in order) live in a folder of their own."""
    doc = [str(Path(w.root).resolve()) for w in worlds]
    return "worlds-" + hashlib.sha256(json.dumps(doc).encode()).hexdigest()[:12]


# ------------------------------------------------------------------------------------------ training


def baseline_configs(names: Sequence[str], quick: bool, seed: int, threads: int, epochs: int | None) -> dict[str, Any]:
    """Each baseline's config: ``vpr_compare``'s (tiny ones for ``quick``), the CNNs' with the appearance
    augmentation and, if given, ``epochs``."""
    if epochs is not None and epochs < 1:
        raise ValueError(f"--epochs must be >= 1, got {epochs}")
    cfgs = compare_configs(quick, seed, threads)
    out: dict[str, Any] = {}
    for name in names:
        if name not in cfgs:
            raise ValueError(f"method {name!r} needs torch (pip install -e '.[train]'), which does not import")
        cfg = cfgs[name]
        if name != "dbow":
            cfg = replace(cfg, augment=APPEARANCE, **({} if epochs is None else {"epochs": epochs}))
        out[name] = cfg
    return out


def train_baselines(
    cfgs: dict[str, Any], train: FrameList, work: Path, progress: bool
) -> tuple[dict[str, ImageDescriptor], dict[str, dict]]:
    """The baselines of ``cfgs`` fitted on ``train`` (no validation frames: the CNNs keep their last
    epoch), each read back from ``work`` if a run with the same config and frames left it there
    (``compare.train_or_load``), and their report entries."""
    methods: dict[str, ImageDescriptor] = {}
    docs: dict[str, dict] = {}
    none = FrameList(train.ds, [])
    for name, cfg in cfgs.items():
        m, record = train_or_load(name, cfg, train, none, work, progress)
        methods[name] = m
        docs[name] = {"metric": m.metric, "config": asdict(cfg), "training": record}
    return methods, docs


# ------------------------------------------------------------------------------------------ evaluation


def describe_part(
    methods: dict[str, ImageDescriptor], part: Dataset, what: str, progress: bool
) -> dict[str, np.ndarray]:
    """Every method's descriptors of the part's frames (each frame read once), ``CHUNK`` at a time."""
    out: dict[str, list[np.ndarray]] = {n: [] for n in methods}
    bar = tqdm(total=len(part), desc=what, unit="frame", disable=not progress)
    for start in range(0, len(part), CHUNK):
        frames = [part[i] for i in range(start, min(start + CHUNK, len(part)))]
        for name, m in methods.items():
            out[name].append(m.describe(frames))
        bar.update(len(frames))
    bar.close()
    return {n: np.concatenate(d).astype(np.float32) for n, d in out.items()}


def baseline_rows(ds: SimDataset, methods: dict[str, ImageDescriptor], progress: bool) -> list[dict]:
    """Each baseline's Recall@1/5/10 and PR area per row of one world against its map, as
    ``run_world``'s rows (``system`` the method, ``labels`` ``IMAGE``)."""
    world = Path(ds.root).name
    desc, places = {}, {}
    for name, part in evaluation_parts(ds).items():
        desc[name] = describe_part(methods, part, f"{world} {name}", progress)
        places[name] = np.array([r.meta.place for r in part.records], np.int64)
    rows = []
    for mname, m in methods.items():
        for row in ROWS:
            metrics, _ = evaluate(m, desc[row][mname], places[row], desc["map"][mname], places["map"])
            keep = {k: metrics[k] for k in ("recall@1", "recall@5", "recall@10", "pr_auc")}
            rows.append({"world": world, "seed": world_seed(ds), "system": mname, "labels": IMAGE, "row": row, **keep})
    return rows


def columns(doc: dict) -> list[tuple[str, str, str]]:
    """The report's columns: (system, labels, title), the baselines first, then each graph system's
    RGB-D only and exact-labels rows."""
    out = [(n, IMAGE, n) for n in doc["methods"]]
    for s in doc["systems"]:
        out += [(s, "rgbd", f"{s} (RGB-D)"), (s, "exact", f"{s} (exact labels)")]
    return out


# ------------------------------------------------------------------------------------------ the run


def run(opts: Options) -> dict:
    """The whole benchmark: train (or read back) the baselines, then measure them and the graph systems
    on every evaluation world; returns the JSON document (``report`` and ``plot`` read it)."""
    t0 = time.perf_counter()
    names = checked_methods(opts.methods)
    if opts.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {opts.threads}")
    cfgs = baseline_configs(names, opts.quick, opts.seed, opts.threads, opts.epochs)
    train_worlds = open_training(opts.train)
    refused = refused_seeds(train_worlds, training_seeds())
    worlds = open_evaluation(opts.worlds, refused)
    train = training_frames(train_worlds, opts.every)
    clash = sorted({s.name for s in opts.systems} & set(METHODS))
    if clash:
        raise ValueError(f"graph systems named {', '.join(clash)} would share a column with a baseline: rename them")
    embedders, segmenters = open_systems(list(opts.systems))  # before the training: a bad model fails early
    cv2.setNumThreads(1)
    methods, docs = train_baselines(cfgs, train, opts.work / worlds_key(train_worlds), opts.progress)
    single_thread_torch()
    rows: list[dict] = []
    for ds in worlds:
        rows += baseline_rows(ds, methods, opts.progress)
        if opts.systems:
            rows += run_world(ds, list(opts.systems), embedders, segmenters, opts.progress)[0]
    map_places = [len({r.meta.place for r in map_part(w).records}) for w in worlds]
    return {
        "train_worlds": [{"path": str(w.root), "seed": world_seed(w)} for w in train_worlds],
        "eval_worlds": [{"path": str(w.root), "seed": world_seed(w)} for w in worlds],
        "refused_seeds": sorted(refused),
        "every": opts.every,
        "train_frames": len(train),
        "train_places": len(set(train.places().tolist())),
        "quick": opts.quick,
        "machine": machine(),
        "minutes": (time.perf_counter() - t0) / 60,
        "chance": float(np.mean([1 / n for n in map_places])),
        "map_frames": len(map_part(worlds[0])),
        "methods": docs,
        "systems": {
            s.name: {"model": embedders[s.name].model_id, "segmenter": segmenters[s.segmenter].info.model_id}
            for s in opts.systems
        },
        "rows": rows,
    }


# ------------------------------------------------------------------------------------------ report


def table(doc: dict, key: str) -> list[str]:
    """Rows x columns of ``key`` (``recall@1``, ``recall@5``): the mean over the worlds with the min-max."""
    stats = summarise(doc["rows"], key)
    cols = columns(doc)
    lines = ["| row | " + " | ".join(t for _, _, t in cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for row in ROWS:
        cells = []
        for system, labels, _ in cols:
            mean, lo, hi = stats[(system, labels, row)]
            cells.append(f"{mean:.3f} ({lo:.2f}-{hi:.2f})")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return lines


def _training(record: dict) -> str:
    info = record["train_info"]
    n = info.get("epochs")
    epochs = "" if n is None else f", {n} epoch{'s' if n != 1 else ''}"
    return f"{record['train_seconds']:.0f} s{epochs}" + (" (cached)" if record["reused"] else "")


def methods_table(doc: dict) -> list[str]:
    """Each baseline's training: frames, places, time, augmentation and config."""
    lines = ["| method | frames | places | training | augmentation | config |", "|---|---|---|---|---|---|"]
    for name, m in doc["methods"].items():
        cfg, record = m["config"], m["training"]
        aug = {APPEARANCE: "segmenter's appearance + shift", True: "generic jitter + shift", False: "none"}
        look = aug.get(cfg["augment"], str(cfg["augment"])) if "augment" in cfg else "- (unsupervised vocabulary)"
        places = record["train_info"].get("places", doc["train_places"])
        text = ", ".join(f"{k}={v}" for k, v in cfg.items())
        lines.append(f"| {name} | {record['train_frames']} | {places} | {_training(record)} | {look} | {text} |")
    return lines


def report(doc: dict, command: str, png: Path) -> list[str]:
    """The markdown: the command, the protocol in brief with the seeds, the Recall@1 and @5 tables and
    the baselines' training."""
    train_paths = ", ".join(f"`{w['path']}`" for w in doc["train_worlds"])
    train_seeds = ", ".join(str(w["seed"]) for w in doc["train_worlds"])
    eval_seeds = ", ".join(str(w["seed"]) for w in doc["eval_worlds"])
    systems = "; ".join(f"`{n}`: model `{v['model']}`, segmenter `{v['segmenter']}`" for n, v in doc["systems"].items())
    return [
        *head("Image baselines on unseen worlds (`bench/baselines_unseen.py`)", command, doc["minutes"]),
        f"- Training: worlds {train_paths} (seeds {train_seeds}), "
        f"one frame in {doc['every']} of each sequence and camera (all conditions and cameras): "
        f"{doc['train_frames']} frames of {doc['train_places']} places, place ids kept apart per world. The CNNs "
        "train from scratch with the segmenter's appearance augmentation (`vpr.models.seg_augment.photometric`: "
        "fog by depth, colour jitter, strong darkening, blur, noise) and a shift; the bag of words learns its "
        "vocabulary from the same frames."
        + (" **Quick smoke run: tiny configs, not results.**" if doc["quick"] else ""),
        f"- Evaluation: unseen `revisits` worlds of seeds {eval_seeds} (refused: seeds "
        f"{', '.join(map(str, doc['refused_seeds']))}, which trained a baseline or a shipped model). Map "
        f"`dawn`/`forward` (t00, {doc['map_frames']} frames), rows as `bench/generalisation.py`'s; Recall@K is the "
        f"mean over the worlds with the min-max in brackets; chance (R@1) {doc['chance']:.3f}.",
        "- Baselines rank by the cosine (`dbow`: DBoW2's L1 score) and see the RGB image only; "
        + (
            f"graph systems ({systems}) embed the graph of the segmenter's labels (RGB-D, the product's path) "
            "or of the exact labels, without verification."
            if systems
            else "no graph system in this run."
        ),
        f"- Machine: {doc['machine']}; one thread.",
        "",
        "## Recall@1",
        "",
        *table(doc, "recall@1"),
        "",
        "## Recall@5",
        "",
        *table(doc, "recall@5"),
        "",
        f"Plot: `{png}`.",
        "",
        "## Baselines' training",
        "",
        *methods_table(doc),
        "",
    ]


def plot(doc: dict, out: Path) -> Path:
    """The mean Recall@1 per row of every column, with the min-max over the worlds and chance, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r1 = summarise(doc["rows"], "recall@1")
    cols = columns(doc)
    fig, ax = plt.subplots(figsize=(max(7.0, 0.3 * len(ROWS) * len(cols)), 3.8))
    width = 0.8 / len(cols)
    x = np.arange(len(ROWS))
    for i, (system, labels, title) in enumerate(cols):
        m = np.array([r1[(system, labels, r)] for r in ROWS])
        ax.bar(x + i * width, m[:, 0], width, yerr=[m[:, 0] - m[:, 1], m[:, 2] - m[:, 0]], label=title, capsize=2)
    ax.set_xticks(x + width * (len(cols) - 1) / 2, list(ROWS))
    ax.set_ylim(0, 1)
    ax.axhline(doc["chance"], color="grey", lw=0.8, ls=":")
    ax.set_ylabel("Recall@1, mean over worlds (min-max)")
    ax.set_title("Unseen worlds: image baselines vs the graph model")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, metadata={"Software": None})
    plt.close(fig)
    return out
