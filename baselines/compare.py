"""The steps of ``bench/vpr_compare.py`` (its docstring has the protocol): the frames of each role, the
baselines trained or read back from the cache, every method's descriptions and searches timed, the
metrics and the two PR figures of each setting (ours: the queries against the database map; the
paper's: every pair of the setting's queries among themselves), and the report.

``run`` is the whole comparison, ``write_report`` its ``OUT.md`` and ``OUT.json``. ``bench/figure7.py``
runs it too, with a graph model it trains itself.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from vpr.baselines.base import ImageDescriptor
from vpr.baselines.bow import BagOfWords, BoWConfig
from vpr.baselines.graph_method import GraphMethod
from vpr.baselines.protocol import (
    PAPER_DATABASE,
    PAPER_SETTINGS,
    SPLIT_NOTES,
    FrameList,
    Split,
    Traversal,
    first_places,
    make_split,
)
from vpr.baselines.report import machine
from vpr.models.pr_plot import plot_pr
from vpr.runtime.metrics import PairwisePR, PRCurve, evaluate_retrieval, pairwise_pr, pairwise_pr_scores, top_k_scores
from vpr.runtime.readers import Dataset, open_dataset
from vpr.runtime.readers.cli import comma_values

DATABASE = str(PAPER_DATABASE)
QUERIES = tuple(str(t) for t in PAPER_SETTINGS.values())
METHODS = ("dbow", "amosnet", "netvlad", "ours")
KS = (1, 5, 10)
#: The report's title (``write_report``; ``bench/figure7.py`` gives its own).
TITLE = "Image baselines vs the graph model (paper sections 4.4-4.5, Figures 6-7)"
#: File names of a setting's two PR figures in ``Options.figures``: ours (queries against the map) and the
#: paper's (all pairs of the queries); ``{slug}`` is the query traversal's (``night-forward``).
FIGURE_NAMES = ("{slug}.png", "{slug}-paper.png")
#: Most points of a curve in the JSON (evenly along its path; the areas are the full curve's): an
#: all-pairs curve has a point per distinct pair score, some 500,000 for 1,000 queries.
JSON_CURVE_POINTS = 400
#: Most points of a curve drawn in a figure.
PLOT_CURVE_POINTS = 5000
CACHE_VERSION = 1
QUICK_PLACES = 4
SHIPPED_MODEL_NOTE = (
    "ours: the shipped default model (docs/default-model.md), trained by vpr-train in the `mixed` "
    "setting (route positions 6:2:2, seed 0, all conditions and both cameras). With `--split "
    "positions --split-seed 0` no database or query frame is at a position it trained on, but it "
    "has seen the query conditions and the left camera at its training positions, which the "
    "baselines have not."
)


@dataclass(frozen=True)
class Options:
    """What a comparison is asked to do (``bench/vpr_compare.py``'s options)."""

    dataset: Path
    database: str = DATABASE
    queries: str = ",".join(QUERIES)
    methods: str = ",".join(METHODS)
    split: str = "positions"
    split_seed: int = 0
    model: Path | None = None
    segmenter: Path | None = None
    seed: int = 0
    threads: int = 2
    work: Path = Path("runs/vpr-compare")
    out: Path = Path("bench/vpr_compare")
    figures: Path = Path("bench/compare")
    places: int | None = None
    quick: bool = False
    quiet: bool = False
    #: the two figures' file names of each setting (``FIGURE_NAMES``); without ``{slug}`` only one setting
    figure_names: tuple[str, str] = FIGURE_NAMES


@dataclass(frozen=True)
class Roles:
    """The frames of each role: training, validation and the database (of the database traversal), and
    each setting's queries."""

    split: Split
    train: FrameList
    val: FrameList
    database: FrameList
    queries: dict[Traversal, FrameList]


def comma_list(text: str, what: str) -> list[str]:
    """The comma-separated items of option ``--what`` (``ValueError`` if there are none)."""
    items = comma_values([text]) or []
    if not items:
        raise ValueError(f"--{what} is empty")
    return items


def checked_methods(opts: Options) -> tuple[list[str], int | None]:
    """The methods asked for and how many places to keep (None: all), after checking the options."""
    names = comma_list(opts.methods, "methods")
    bad = [m for m in names if m not in METHODS]
    if bad:
        raise ValueError(f"unknown methods {', '.join(bad)}; valid: {', '.join(METHODS)}")
    if opts.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {opts.threads}")
    n_places = opts.places if opts.places is not None else (QUICK_PLACES if opts.quick else None)
    if n_places is not None and n_places < 2:
        raise ValueError(f"--places must be >= 2, got {n_places}")
    return names, n_places


def select_roles(
    ds: Dataset, database: Traversal, settings: list[Traversal], kind: str, seed: int, n_places: int | None
) -> Roles:
    """The frames of each role (``make_split``), only those of the ``n_places`` lowest place ids if given."""
    db_ds = database.select(ds)
    query_sets = {q: q.select(ds) for q in settings}  # fail early on an unknown condition or camera
    split = make_split(ds, db_ds, kind, seed)
    keep = None
    if n_places is not None:
        keep = set(sorted({db_ds.records[r].meta.place for r in split.database + split.train})[:n_places])
    train = FrameList(db_ds, first_places(db_ds, split.train, keep))
    val = FrameList(db_ds, first_places(db_ds, split.val, keep))
    db = FrameList(db_ds, first_places(db_ds, split.database, keep))
    if len(train) == 0 or len(db) == 0:
        raise ValueError(f"the {kind} split of {database} leaves no training or no database frames")
    queries = {}
    for q, qds in query_sets.items():
        queries[q] = FrameList(qds, first_places(qds, split.queries(qds), keep))
        if len(queries[q]) == 0:
            raise ValueError(f"no query frames of {q} in the {kind} split")
    return Roles(split, train, val, db, queries)


# ------------------------------------------------------------------------------------------ training


def configs(quick: bool, seed: int, threads: int) -> dict[str, Any]:
    """Each baseline's hyper-parameters: the defaults on the components, or tiny ones for ``--quick``."""
    from_torch: dict[str, Any] = {}
    try:
        from vpr.baselines.cnn import AMOSNetConfig, NetVLADConfig
    except ImportError:
        pass
    else:
        small = {"epochs": 1, "width": 64, "height": 48, "shift": 4} if quick else {}
        from_torch = {
            "amosnet": AMOSNetConfig(seed=seed, threads=threads, **small),
            "netvlad": NetVLADConfig(seed=seed, threads=threads, **small),
        }
    bow = BoWConfig(seed=seed)
    if quick:
        bow = replace(bow, n_features=300, branching=6, depth=3, max_iterations=5)
    return {"dbow": bow} | from_torch


def cache_key(name: str, config: Any, train: FrameList, val: FrameList) -> str:
    """What a trained baseline is cached under: its config and the exact training and validation frames."""
    doc = {
        "cache_version": CACHE_VERSION,
        "method": name,
        "config": asdict(config),
        "dataset": str(train.ds.root.resolve()),
        "train": train.ids(),
        "val": val.ids(),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def method_class(name: str) -> tuple[Any, str]:
    """The class of baseline ``name`` and the suffix of its saved file."""
    if name == "dbow":
        return BagOfWords, ".npz"
    from vpr.baselines.cnn import method_classes

    return method_classes()[name], ".pt"


def train_or_load(
    name: str, config: Any, train: FrameList, val: FrameList, work: Path, progress: bool
) -> tuple[ImageDescriptor, dict]:
    """A fitted baseline: from ``work`` if a run with the same config and frames is there, else trained
    (and saved there). Returns it and its training record (seconds, reused, the method's own info).
    The bag of words has no use for validation frames (DBoW2 has nothing to select)."""
    if name == "dbow":
        val = FrameList(train.ds, [])
    cls, suffix = method_class(name)
    path = work / f"{name}-{cache_key(name, config, train, val)}{suffix}"
    record_path = path.with_suffix(".json")
    if path.is_file() and record_path.is_file():
        return cls.load(path), json.loads(record_path.read_text()) | {"reused": True}
    method = cls(config)
    t0 = time.perf_counter()
    if name == "dbow":
        method.fit(train, train.places(), progress=progress)
    else:
        method.fit(train, train.places(), val, val.places() if len(val) else None, progress=progress)
    seconds = time.perf_counter() - t0
    method.save(path)
    record = {
        "train_seconds": seconds,
        "train_frames": len(train),
        "val_frames": len(val),
        "train_info": method.train_info,
        "history": getattr(method, "history", []),
        "file": path.name,
    }
    record_path.write_text(json.dumps(record, indent=2) + "\n")
    return method, record | {"reused": False}


def train_baselines(
    names: list[str], cfgs: dict[str, Any], roles: Roles, work: Path, progress: bool
) -> tuple[dict[str, ImageDescriptor], dict[str, dict]]:
    """The learnt baselines among ``names`` (trained or from the cache) and their report entries."""
    methods: dict[str, ImageDescriptor] = {}
    docs: dict[str, dict] = {}
    for name in names:
        if name == "ours":
            continue
        if name not in cfgs:
            raise ValueError(f"method {name!r} needs torch (pip install -e '.[train]'), which does not import")
        m, record = train_or_load(name, cfgs[name], roles.train, roles.val, work, progress)
        methods[name] = m
        docs[name] = {"metric": m.metric, "config": asdict(cfgs[name]), "training": record}
    return methods, docs


def graph_methods(
    names: list[str], model: Path | None, segmenter: Path | None
) -> tuple[dict[str, ImageDescriptor], dict[str, dict]]:
    """The graph model's rows: ground-truth labels if ``ours`` is asked for, predicted labels with a
    segmenter; ``model`` None is the shipped model."""
    if "ours" not in names and segmenter is None:
        return {}, {}
    from vpr.runtime import default_model_path

    methods: dict[str, ImageDescriptor] = {}
    docs: dict[str, dict] = {}
    for seg in ([None] if "ours" in names else []) + ([segmenter] if segmenter else []):
        g = GraphMethod(model or default_model_path(), seg)
        methods[g.name] = g
        docs[g.name] = {"metric": g.metric, "config": None, "training": None} | g.info()
    return methods, docs


def single_thread_torch() -> None:
    """Descriptions and searches are timed on one thread: torch's too, where torch is installed."""
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


# ------------------------------------------------------------------------------------------ evaluation


def describe_timed(
    methods: dict[str, ImageDescriptor], frames: FrameList, what: str, progress: bool
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every method's descriptors of the frames, one frame at a time (each frame is read once), and
    the milliseconds each description took: ``{name: (descriptors [N, D], ms [N])}``."""
    out: dict[str, tuple[list[np.ndarray], list[float]]] = {n: ([], []) for n in methods}
    for frame in tqdm(frames, total=len(frames), desc=what, unit="frame", disable=not progress):
        for name, m in methods.items():
            t0 = time.perf_counter()
            d = m.describe([frame])
            out[name][1].append(1e3 * (time.perf_counter() - t0))
            out[name][0].append(d[0])
    return {n: (np.stack(d).astype(np.float32), np.array(t)) for n, (d, t) in out.items()}


def search_ms(method: ImageDescriptor, query: np.ndarray, db: np.ndarray, k: int = max(KS)) -> np.ndarray:
    """Milliseconds of each query's database search: its scores against every entry (from the method's
    index of the database, built once beforehand) and its top ``k``, best first."""
    index = method.index(db)
    k = min(k, len(db))
    times = []
    for q in query:
        t0 = time.perf_counter()
        top_k_scores(index.scores(q[None]), k)
        times.append(1e3 * (time.perf_counter() - t0))
    return np.array(times)


def evaluate(
    method: ImageDescriptor, query: np.ndarray, qp: np.ndarray, db: np.ndarray, dbp: np.ndarray
) -> tuple[dict, PRCurve]:
    """Recall@K, PR area and recall at 100% precision (``vpr.runtime.metrics.evaluate_retrieval``). A
    method whose score is not the cosine goes in as its score matrix against the identity, whose
    products are the scores exactly."""
    if method.metric == "cosine":
        return evaluate_retrieval(query, qp, db, dbp, KS)
    scores = method.index(db).scores(query).astype(np.float32)
    return evaluate_retrieval(scores, qp, np.eye(len(db), dtype=np.float32), dbp, KS)


def method_result(
    method: ImageDescriptor, query: tuple[np.ndarray, np.ndarray], qp: np.ndarray, dd: np.ndarray, dbp: np.ndarray
) -> tuple[dict, PRCurve]:
    """One method's figures in one setting: ``query`` is its descriptors and description times, ``dd``
    its database descriptors."""
    qd, describe_ms = query
    metrics, curve = evaluate(method, qd, qp, dd, dbp)
    s_ms = search_ms(method, qd, dd)
    floats = np.count_nonzero(dd, axis=1).mean() if method.metric == "dbow-l1" else dd.shape[1]
    return metrics | {
        "descriptor_floats": float(floats),
        "descriptor_dim": int(dd.shape[1]),
        "descriptor_bytes": float(method.descriptor_bytes(dd)),
        "describe_ms_median": float(np.median(describe_ms)),
        "search_ms_median": float(np.median(s_ms)),
        "query_ms_median": float(np.median(describe_ms + s_ms)),
        "pr_curve": {"recall": curve.recall.tolist(), "precision": curve.precision.tolist()},
    }, curve


def thin_curve(curve: PRCurve, max_points: int) -> PRCurve:
    """The curve at no more than ``max_points`` points (about), spaced evenly along its path in the
    (recall, precision) plane with the first and last kept, for a JSON file or a figure; its area and
    summaries stay the full curve's."""
    n = len(curve.recall)
    if n <= max_points:
        return curve
    path = np.r_[0.0, np.cumsum(np.abs(np.diff(curve.recall)) + np.abs(np.diff(curve.precision)))]
    keep = np.unique(np.r_[np.searchsorted(path, np.linspace(0.0, path[-1], max_points)).clip(0, n - 1), n - 1])
    return replace(curve, precision=curve.precision[keep], recall=curve.recall[keep], thresholds=curve.thresholds[keep])


def has_pairs(places: np.ndarray) -> bool:
    """Whether some place has two of ``places``: the paper's protocol needs a same-place pair."""
    return len(np.unique(places)) < len(places)


def paper_curve(method: ImageDescriptor, query: np.ndarray, qp: np.ndarray) -> PairwisePR:
    """The paper's protocol (section 4.2) within one setting's queries: every unordered pair of their
    descriptors, same place positive, ranked by the Euclidean distance (``pairwise_pr``; for unit
    descriptors the cosine's ranking) or, for a method with a score of its own (the bag of words' L1),
    by that score of one query against the other (``pairwise_pr_scores`` of the queries' own index)."""
    if method.metric == "cosine":
        return pairwise_pr(query, qp)
    return pairwise_pr_scores(method.index(query).scores(query), qp)


def paper_result(curve: PairwisePR | None) -> dict:
    """A method's fields of the paper's protocol (None where the queries hold no same-place pair)."""
    if curve is None:
        return {"paper_pr_auc": None, "paper_ap": None, "paper_recall@100%precision": None, "paper_pr_curve": None}
    thin = thin_curve(curve, JSON_CURVE_POINTS)
    return {
        "paper_pr_auc": curve.auc,
        "paper_ap": curve.average_precision,
        "paper_recall@100%precision": curve.recall_at_100_precision,
        "paper_pr_curve": {"recall": thin.recall.tolist(), "precision": thin.precision.tolist()},
    }


def figure_paths(opts: Options, q: Traversal) -> tuple[Path, Path]:
    """Where a setting's two figures go: ours (map vs queries) and the paper's (all pairs)."""
    ours, paper = (opts.figures / name.format(slug=q.slug) for name in opts.figure_names)
    return ours, paper


def plot_setting(
    curves: dict[str, PRCurve], paper: dict[str, PairwisePR], q: Traversal, database: Traversal, n: int, opts: Options
) -> tuple[Path, Path | None]:
    """A setting's two figures, their titles naming the protocol; no paper figure without a same-place
    pair among the queries."""
    ours_path, paper_path = figure_paths(opts, q)
    kind = q.kind(database)
    title = f"ours: {n} queries {q} vs database {database} ({kind})\neach query's top-1 match (VPR-Bench)"
    fig = plot_pr({k: thin_curve(c, PLOT_CURVE_POINTS) for k, c in curves.items()}, ours_path, title)
    if not paper:
        return fig, None
    c = next(iter(paper.values()))
    title = (
        f"paper's: all {c.pairs} pairs among the {n} queries {q}, no map\n"
        f"by distance (dbow: L1 score), same place positive: {100 * c.chance:.1f}% of pairs"
    )
    return fig, plot_pr({k: thin_curve(v, PLOT_CURVE_POINTS) for k, v in paper.items()}, paper_path, title)


def relative(path: Path, start: Path) -> str:
    """``path`` relative to ``start`` where it is below it, else absolute."""
    try:
        return str(path.resolve().relative_to(start.resolve()))
    except ValueError:
        return str(path.resolve())


def evaluate_settings(
    methods: dict[str, ImageDescriptor], roles: Roles, database: Traversal, opts: Options
) -> list[dict]:
    """Every setting's figures for every method under both protocols, and its two PR figures in
    ``opts.figures``."""
    progress = not opts.quiet
    db_desc = describe_timed(methods, roles.database, f"database {database}", progress)
    dbp = roles.database.places()
    out = []
    for q, frames in roles.queries.items():
        qdesc = describe_timed(methods, frames, f"queries {q}", progress)
        qp = frames.places()
        results, curves, paper = {}, {}, {}
        for name, m in methods.items():
            results[name], curves[name] = method_result(m, qdesc[name], qp, db_desc[name][0], dbp)
            if has_pairs(qp):
                paper[name] = paper_curve(m, qdesc[name][0], qp)
            results[name] |= paper_result(paper.get(name))
        fig, paper_fig = plot_setting(curves, paper, q, database, len(frames), opts)
        first = next(iter(paper.values()), None)
        out.append(
            {
                "queries": str(q),
                "kind": q.kind(database),
                "num_queries": len(frames),
                "figure": relative(fig, opts.out.parent),
                "paper_figure": relative(paper_fig, opts.out.parent) if paper_fig else None,
                "pairs": first.pairs if first else len(qp) * (len(qp) - 1) // 2,
                "positive_pairs": first.positives if first else 0,
                "results": results,
            }
        )
    return out


# ------------------------------------------------------------------------------------------ the run


def run(opts: Options, command: str) -> dict:
    """The whole comparison; returns the result document (``write_report`` writes it)."""
    names, n_places = checked_methods(opts)
    ds = open_dataset(opts.dataset)
    database = Traversal.parse(opts.database)
    settings = [Traversal.parse(q) for q in comma_list(opts.queries, "queries")]
    if len(settings) > 1 and not all("{slug}" in name for name in opts.figure_names):
        raise ValueError(f"figure names {opts.figure_names} without {{slug}} fit one setting, got {len(settings)}")
    roles = select_roles(ds, database, settings, opts.split, opts.split_seed, n_places)
    cv2.setNumThreads(1)
    methods, docs = train_baselines(
        names, configs(opts.quick, opts.seed, opts.threads), roles, opts.work, not opts.quiet
    )
    graphs, graph_docs = graph_methods(names, opts.model, opts.segmenter)
    methods, docs = methods | graphs, docs | graph_docs
    notes = [SHIPPED_MODEL_NOTE] if graphs and opts.model is None else []
    single_thread_torch()
    result_settings = evaluate_settings(methods, roles, database, opts)
    if "dbow" in methods:
        notes.append(
            "dbow floats: the mean number of non-zero words of a database vector (a sparse vector over the "
            f"{methods['dbow'].dim}-word vocabulary); bytes: 8 per word (uint32 id + float32 weight)."
        )
    sp = roles.split
    return {
        "command": command,
        "dataset": str(opts.dataset),
        "database": str(database),
        "split": {
            "kind": sp.kind,
            "seed": opts.split_seed,
            "train": len(roles.train),
            "val": len(roles.val),
            "database": len(roles.database),
        },
        "places": n_places,
        "quick": opts.quick,
        "machine": machine(),
        "methods": docs,
        "settings": result_settings,
        "notes": notes,
    }


# ------------------------------------------------------------------------------------------ report


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _auc(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def _summary(result: dict, title: str = TITLE) -> list[str]:
    """The report's head: the command, the split, the Recall@1 table and the PR areas of both protocols."""
    sp = result["split"]
    lines = [
        f"# {title}",
        "",
        "```sh",
        result["command"],
        "```",
        "",
        f"Dataset `{result['dataset']}`; database traversal `{result['database']}`; split `{sp['kind']}`"
        + (f" (seed {sp['seed']})" if sp["kind"] == "positions" else "")
        + f": {sp['train']} training, {sp['val']} validation and {sp['database']} database frames"
        + (f" (only the first {result['places']} places)" if result.get("places") else "")
        + ". Learnt baselines trained from scratch on the training frames only (no pretrained weights); "
        + SPLIT_NOTES[sp["kind"]]
        + " (bench/vpr_compare.py's docstring has the protocol).",
        "",
        f"Time per query: median ms of describing one decoded frame + searching the database, one thread; "
        f"machine: {result['machine']}.",
        "",
        "## Recall@1 (%) per setting",
        "",
        "| method | " + " | ".join(f"{s['queries']} ({s['kind']})" for s in result["settings"]) + " |",
        "|---|" + "---|" * len(result["settings"]),
    ]
    for n in result["methods"]:
        cells = [_pct(s["results"][n]["recall@1"]) for s in result["settings"]]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## PR AUC per setting: ours / the paper's",
        "",
        "Ours: each query's top-1 match in the database map, its score against its correctness (VPR-Bench, "
        "what a user matching queries against a map gets). The paper's (its section 4.2): every pair of "
        "the setting's queries among themselves, ranked by the Euclidean distance of their descriptors "
        "(dbow: its L1 score), a pair of the same place positive; no map. The two areas are on different "
        "scales: the paper's chance level is the share of same-place pairs (in each setting's section).",
        "",
        "| method | " + " | ".join(f"{s['queries']} ({s['kind']})" for s in result["settings"]) + " |",
        "|---|" + "---|" * len(result["settings"]),
    ]
    for n in result["methods"]:
        rs = [s["results"][n] for s in result["settings"]]
        cells = [f"{_auc(r['pr_auc'])} / {_auc(r.get('paper_pr_auc'))}" for r in rs]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def _setting_table(result: dict, s: dict) -> list[str]:
    """One setting's section: its two figures and every method's row."""
    pairs = s.get("pairs")
    paper = s.get("paper_figure")
    lines = [
        "",
        f"## {s['queries']} against {result['database']} ({s['kind']}, {s['num_queries']} queries)",
        "",
        f"![PR curves, queries against the map]({s['figure']})"
        + (f" ![PR curves, all pairs of the queries (the paper's)]({paper})" if paper else ""),
        "",
    ]
    if pairs is not None and paper:
        share = s["positive_pairs"] / pairs
        lines += [
            f"All pairs (the paper's protocol): {s['positive_pairs']} of the {pairs} pairs of queries show one "
            f"place (chance precision {100 * share:.2f}%).",
            "",
        ]
    elif pairs is not None:
        lines += ["All pairs (the paper's protocol): no place has two queries, so no paper figure.", ""]
    lines += [
        "| method | R@1 % | R@5 % | R@10 % | PR AUC | R@100%P % | paper PR AUC (all pairs) | paper AP "
        "| floats | bytes | ms/query (describe + search) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n in result["methods"]:
        r = s["results"][n]
        lines.append(
            f"| {n} | {_pct(r['recall@1'])} | {_pct(r['recall@5'])} | {_pct(r['recall@10'])} "
            f"| {r['pr_auc']:.3f} | {_pct(r['recall@100%precision'])} "
            f"| {_auc(r.get('paper_pr_auc'))} | {_auc(r.get('paper_ap'))} | {r['descriptor_floats']:.0f} "
            f"| {r['descriptor_bytes']:.0f} | {r['query_ms_median']:.2f} "
            f"({r['describe_ms_median']:.2f} + {r['search_ms_median']:.2f}) |"
        )
    return lines


def _training(m: dict) -> str:
    train = m.get("training")
    if train is None:
        return "not trained here (ONNX model)"
    how = f"{train['train_seconds']:.0f} s on {train['train_frames']} frames"
    how += f" (+{train['val_frames']} val)" if train["val_frames"] else ""
    return how + (", cached" if train["reused"] else "")


def write_report(result: dict, out: Path, title: str = TITLE) -> tuple[Path, Path]:
    """``OUT.md`` (headed ``title``) and ``OUT.json`` of a run."""
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = _summary(result, title)
    for s in result["settings"]:
        lines += _setting_table(result, s)
    lines += ["", "## Methods", "", "| method | ranking | training | config |", "|---|---|---|---|"]
    for n, m in result["methods"].items():
        cfg = ", ".join(f"{k}={v}" for k, v in (m.get("config") or {}).items())
        lines.append(f"| {n} | {m['metric']} | {_training(m)} | {cfg or m.get('model_id', '')} |")
    notes = result.get("notes", [])
    if notes:
        lines += ["", "## Notes", ""] + [f"- {x}" for x in notes]
    md = out.with_suffix(".md")
    md.write_text("\n".join(lines) + "\n")
    js = out.with_suffix(".json")
    js.write_text(json.dumps(result, indent=2) + "\n")
    return md, js
