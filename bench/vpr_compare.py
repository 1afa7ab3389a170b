"""The paper's comparison (sections 4.4-4.5, Figures 6 and 7) on our world: the graph model against
image-based baselines trained from scratch on the same frames, under condition and camera change.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/vpr_compare.py /tmp/paper \\
        --work runs/vpr-compare --out bench/vpr_compare --figures bench/compare

Methods (``vpr.baselines``; every learnt one trained here, from scratch, on the same training frames):

- ``dbow``: DBoW2-style bag of binary words (Galvez-Lopez & Tardos 2012): ORB, a k=10, L=4 vocabulary
  tree by k-majority clustering, tf-idf, ranked by DBoW2's L1 score (``vpr.baselines.bow``).
- ``amosnet``: a small CNN trained to classify the training places, grid-pooled conv5 features as the
  descriptor (after Chen et al. 2017; ``vpr.baselines.cnn``).
- ``netvlad``: a small CNN with a NetVLAD layer trained with NetVLAD's triplet ranking loss on the place
  ids (after Arandjelovic et al. 2016). No pretrained ImageNet weights can be downloaded here: both
  CNNs start from random weights.
- ``ours``: the graph model (ONNX, ``--model``, default the shipped one) through the lean runtime:
  ``build_graph`` of the frame's ground-truth labels and depth, ``Embedder.embed``. With ``--segmenter``
  a second row, ``ours (predicted labels)``, builds the graphs from the segmenter's labels instead.
  The graph model is not trained by this script (its own training is ``vpr-train``).

Protocol. The database traversal (``--database``, default ``dawn/forward``: condition/camera) is the
one the learnt baselines train on, as the paper trains on its dawn sequence. Each setting
(``--queries``; default ``night``, ``day``, ``fog`` from the forward camera: cross-condition; ``dawn/left``:
cross-camera; ``night/left``: both) queries another traversal against it. ``--split`` says which frames
do what, the same for every method:

- ``positions`` (default): route positions (the frame index, shared by every traversal and camera) cut
  6:2:2 with ``--split-seed`` exactly as ``vpr.models.data.split`` cuts them for ``vpr-train`` (the
  paper's section 4.3). Training: the database traversal's frames at the first part's positions;
  validation (epoch selection of the CNNs): the second part's; database: the second and third parts'
  (no frame any method trained on; the second part's did pick the CNNs' epoch); queries: the query
  traversal's frames at the third part's positions only. Training sees the database *places* (every
  place spans several positions) but never a database or query frame. A graph model trained by
  ``vpr-train`` with the same seed (the shipped default: ``mixed`` setting, seed 0) has not trained at
  any database or query position either (its validation part is the second part, as here), but unlike
  the baselines it has seen the query conditions and cameras at its own training positions
  (docs/default-model.md).
- ``alternate``: training on the database traversal's even frames, database its odd frames, queries
  every frame of the query traversal; no validation (the CNNs keep their last epoch).
- ``all``: training and database both every frame of the database traversal, queries every frame of
  the query traversal (for tiny worlds; the database then holds the training frames).

Figures per setting and method: Recall@1/5/10 (a query is right at K if one of its K nearest database
entries shows its place), the precision-recall curve of VPR-Bench (each query's top-1 score against its
correctness), its area and the recall at 100% precision, all from ``vpr.runtime.metrics``; ranking is
by the cosine, for ``dbow`` by DBoW2's L1 score (fed to the same metric code as a score matrix against
the identity). Descriptor size: floats per descriptor and bytes as the method stores it (``dbow``:
sparse word id + weight pairs, the mean number of non-zero words times 8 bytes). Time per query: the
median over the queries of describing the frame (from the decoded frame: ORB and quantisation, CNN
resize and forward, segmentation + graph + embedding) plus searching the database (scores and the top
10), on one thread: torch, OpenCV and onnxruntime are set to one thread here; numpy's BLAS follows
``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS``, hence the 1s in the command. Training time: wall time of
``fit`` with ``--threads`` torch threads (read back from the cache on a re-run).

Outputs: ``OUT.md`` (the command at the top, then the tables), ``OUT.json``, and one PNG per setting in
``--figures`` with every method's PR curve. Trained baselines are cached in ``--work``, keyed by the
method's config and the exact training frames, and reused by a re-run. ``--quick`` is a smoke run:
tiny vocabulary, one epoch at 64x48, only the first ``--places`` (default 4) places. ``--places N`` alone
keeps the full configs on a small world: every role's frames of the N lowest place ids.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vpr.baselines.base import DenseCosine, ImageDescriptor
from vpr.baselines.bow import BagOfWords, BoWConfig
from vpr.runtime.frame import Frame
from vpr.runtime.metrics import PRCurve, evaluate_retrieval
from vpr.runtime.readers import Dataset, open_dataset

PROG = "vpr_compare"
DATABASE = "dawn/forward"
QUERIES = ("night/forward", "day/forward", "fog/forward", "dawn/left", "night/left")
METHODS = ("dbow", "amosnet", "netvlad", "ours")
SPLITS = ("positions", "alternate", "all")
SPLIT_NOTES = {
    "positions": "no method trained on a database or query frame (the CNNs pick their epoch by the loss on the "
    "database's validation-part frames), and no training frame is at a query's position",
    "alternate": "the database holds the traversal's other frames, none of which any method learnt from",
    "all": "the database holds the training frames themselves",
}
KS = (1, 5, 10)
CACHE_VERSION = 1
QUICK_PLACES = 4
#: Environment variables that set numpy's BLAS threads; the command written to the report repeats them.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class Traversal:
    """One condition seen from one camera."""

    condition: str
    camera: str

    @classmethod
    def parse(cls, text: str) -> Traversal:
        parts = text.strip().split("/")
        if len(parts) != 2 or not all(parts):
            raise ValueError(f"a traversal is CONDITION/CAMERA (e.g. night/forward), got {text!r}")
        return cls(parts[0], parts[1])

    def __str__(self) -> str:
        return f"{self.condition}/{self.camera}"

    def select(self, ds: Dataset) -> Dataset:
        """The dataset's frames of this traversal (``ValueError`` naming the values it has)."""
        out = ds.select(conditions=[self.condition], cameras=[self.camera])
        if len(out) == 0:
            raise ValueError(f"no frames of {self} in {ds.root}")
        return out

    def kind(self, database: Traversal) -> str:
        """cross-condition, cross-camera, both, or same."""
        cond, cam = self.condition != database.condition, self.camera != database.camera
        return {(True, False): "cross-condition", (False, True): "cross-camera", (True, True): "both"}.get(
            (cond, cam), "same"
        )

    @property
    def slug(self) -> str:
        return f"{self.condition}-{self.camera}"


class FrameList(Sequence[Frame]):
    """Frames ``rows`` of a dataset, read from disk on access."""

    def __init__(self, ds: Dataset, rows: Sequence[int]) -> None:
        self.ds, self.rows = ds, [int(r) for r in rows]

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return FrameList(self.ds, self.rows[i])
        return self.ds[self.rows[i]]

    def __iter__(self) -> Iterator[Frame]:
        for r in self.rows:
            yield self.ds[r]

    def places(self) -> np.ndarray:
        return np.array([self.ds.records[r].meta.place for r in self.rows], np.int64)

    def ids(self) -> list[tuple[str, str, int]]:
        """(sequence, camera, frame index) of each frame: what the cache key is made of."""
        return [(m.sequence, m.camera, m.index) for m in (self.ds.records[r].meta for r in self.rows)]


# ------------------------------------------------------------------------------------------ splits


@dataclass
class _PositionTable:
    """The fields of a graph dataset that ``vpr.models.data.split`` reads, from a dataset's records."""

    path: Path
    place: np.ndarray
    frame_index: np.ndarray
    camera: np.ndarray
    condition: np.ndarray

    def __len__(self) -> int:
        return len(self.place)


def position_parts(ds: Dataset, seed: int) -> tuple[set[int], set[int], set[int]]:
    """Route positions of the train, validation and test parts: ``vpr.models.data.split``'s 6:2:2 cut
    of the dataset's positions with ``seed`` (the ``mixed`` setting cuts every traversal the same)."""
    from vpr.models.data import SplitConfig, split

    recs = [r for r in ds.records if r.meta.place >= 0]
    if not recs:
        raise ValueError(f"no frame of {ds.root} has a place id")
    table = _PositionTable(
        ds.root,
        np.array([r.meta.place for r in recs]),
        np.array([r.meta.index for r in recs]),
        np.array([r.meta.camera for r in recs]),
        np.array([r.meta.condition for r in recs]),
    )
    parts = split(table, SplitConfig(setting="mixed", seed=seed))  # type: ignore[arg-type]
    train, val, test = ({int(i) for i in table.frame_index[parts[k]]} for k in ("train", "val", "test"))
    return train, val, test


@dataclass(frozen=True)
class Split:
    """Rows of the database traversal for training, validation and the database, and which query
    positions are used (None: all)."""

    kind: str
    train: list[int]
    val: list[int]
    database: list[int]
    query_positions: frozenset[int] | None = field(default=None)

    def queries(self, qds: Dataset) -> list[int]:
        return [
            i
            for i, r in enumerate(qds.records)
            if r.meta.place >= 0 and (self.query_positions is None or r.meta.index in self.query_positions)
        ]


def make_split(ds: Dataset, db_ds: Dataset, kind: str, seed: int) -> Split:
    """The frames of each role (module docstring). ``ds`` is the whole dataset (for the position cut),
    ``db_ds`` the database traversal."""
    rows = [i for i, r in enumerate(db_ds.records) if r.meta.place >= 0]
    if not rows:
        raise ValueError(f"no frame of the database traversal in {ds.root} has a place id")
    index = {i: db_ds.records[i].meta.index for i in rows}
    if kind == "positions":
        train, val, test = position_parts(ds, seed)
        return Split(
            kind,
            [i for i in rows if index[i] in train],
            [i for i in rows if index[i] in val],
            [i for i in rows if index[i] in val | test],
            frozenset(test),
        )
    if kind == "alternate":
        return Split(kind, rows[0::2], [], rows[1::2])
    if kind == "all":
        return Split(kind, rows, [], rows)
    raise ValueError(f"unknown split {kind!r}; valid: {', '.join(SPLITS)}")


def first_places(ds: Dataset, rows: list[int], places: set[int] | None) -> list[int]:
    """The rows whose place is in ``places`` (all when it is None)."""
    if places is None:
        return rows
    return [r for r in rows if ds.records[r].meta.place in places]


# ------------------------------------------------------------------------------------------ ours


class GraphMethod(DenseCosine):
    """The graph model through the lean runtime, as an ``ImageDescriptor`` (nothing to fit). Labels
    are the frame's own (ground truth) or, with a segmenter, the segmenter's."""

    def __init__(self, model: Path, segmenter: str | Path | object | None = None) -> None:
        """``segmenter``: an ONNX segmenter file (``vpr.runtime.segmenter.Segmenter``, one thread) or an
        object with its ``segment(rgb, depth) -> labels``."""
        from vpr.runtime.embedder import Embedder

        self.embedder = Embedder(model, threads=1)
        self.segmenter = None
        if isinstance(segmenter, (str, Path)):
            try:
                from vpr.runtime.segmenter import Segmenter
            except ImportError as exc:
                raise ValueError(f"--segmenter needs vpr.runtime.segmenter, which does not import: {exc}") from exc
            self.segmenter = Segmenter(segmenter, threads=1)
        elif segmenter is not None:
            if not callable(getattr(segmenter, "segment", None)):
                raise ValueError(f"a segmenter needs a segment(rgb, depth) method, got {type(segmenter).__name__}")
            self.segmenter = segmenter
        self.name = "ours (predicted labels)" if segmenter is not None else "ours (ground-truth labels)"

    @property
    def dim(self) -> int:
        return self.embedder.dim

    def fit(self, frames: Sequence[Frame], places: Sequence[int]) -> GraphMethod:
        return self

    def labels(self, frame: Frame) -> np.ndarray:
        if self.segmenter is not None:
            return self.segmenter.segment(frame.rgb, frame.depth)
        if frame.labels is None:
            raise ValueError(
                f"{frame.meta.source}: the frame has no label image; the ground-truth row needs labels "
                "(drop 'ours' from --methods and give --segmenter for predicted labels)"
            )
        return frame.labels

    def describe(self, frames: Sequence[Frame]) -> np.ndarray:
        from vpr.runtime.graph import build_graph

        cfg = self.embedder.graph_config
        graphs = [build_graph(self.labels(f), f.depth, f.intrinsics, cfg) for f in frames]
        return self.embedder.embed(graphs)

    def info(self) -> dict:
        raw = self.embedder.info.raw
        out = {
            "model": str(self.embedder.path),
            "model_id": self.embedder.model_id,
            "model_config": raw.get("model_config"),
            "train_metrics": raw.get("train_metrics"),
        }
        if self.segmenter is not None:
            info = getattr(self.segmenter, "info", None)
            out |= {
                "segmenter": str(getattr(self.segmenter, "path", type(self.segmenter).__name__)),
                "segmenter_id": getattr(info, "model_id", None),
            }
        return out


# ------------------------------------------------------------------------------------------ training


def configs(quick: bool, seed: int, threads: int) -> dict[str, object]:
    """Each baseline's hyper-parameters: the defaults on the components, or tiny ones for ``--quick``."""
    from_torch: dict[str, object] = {}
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


def _cache_key(name: str, config: object, train: FrameList, val: FrameList) -> str:
    doc = {
        "cache_version": CACHE_VERSION,
        "method": name,
        "config": asdict(config),  # type: ignore[call-overload]
        "dataset": str(train.ds.root.resolve()),
        "train": train.ids(),
        "val": val.ids(),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def train_or_load(
    name: str, config: object, train: FrameList, val: FrameList, work: Path, progress: bool
) -> tuple[ImageDescriptor, dict]:
    """A fitted baseline: from ``work`` if a run with the same config and frames is there, else trained
    (and saved there). Returns it and its training record (seconds, reused, the method's own info).
    The bag of words has no use for validation frames (DBoW2 has nothing to select)."""
    if name == "dbow":
        val = FrameList(train.ds, [])
    key = _cache_key(name, config, train, val)
    if name == "dbow":
        cls: Callable = BagOfWords
        suffix = ".npz"
    else:
        from vpr.baselines.cnn import method_classes

        cls, suffix = method_classes()[name], ".pt"
    path = work / f"{name}-{key}{suffix}"
    record_path = path.with_suffix(".json")
    if path.is_file() and record_path.is_file():
        method = cls.load(path)  # type: ignore[attr-defined]
        record = json.loads(record_path.read_text()) | {"reused": True}
        return method, record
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
        s = index.scores(q[None])[0]
        top = np.argpartition(-s, k - 1)[:k]
        top[np.argsort(-s[top], kind="stable")]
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


def plot_setting(curves: dict[str, PRCurve], path: Path, title: str) -> Path:
    """Every method's PR curve for one setting (the paper's Figures 6 and 7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4.2))
    for name, c in curves.items():
        ax.plot(c.recall, c.precision, label=f"{name} (AUC {c.auc:.2f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, metadata={"Software": None})
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------ report


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def write_report(result: dict, out: Path) -> tuple[Path, Path]:
    """``OUT.md`` and ``OUT.json`` of a run."""
    out.parent.mkdir(parents=True, exist_ok=True)
    sp = result["split"]
    lines = [
        "# Image baselines vs the graph model (paper sections 4.4-4.5, Figures 6-7)",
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
    names = list(result["methods"])
    for n in names:
        cells = [_pct(s["results"][n]["recall@1"]) for s in result["settings"]]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    for s in result["settings"]:
        lines += [
            "",
            f"## {s['queries']} against {result['database']} ({s['kind']}, {s['num_queries']} queries)",
            "",
            f"![PR curves]({s['figure']})",
            "",
            "| method | R@1 % | R@5 % | R@10 % | PR AUC | R@100%P % | floats | bytes | ms/query (describe + search) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for n in names:
            r = s["results"][n]
            lines.append(
                f"| {n} | {_pct(r['recall@1'])} | {_pct(r['recall@5'])} | {_pct(r['recall@10'])} "
                f"| {r['pr_auc']:.3f} | {_pct(r['recall@100%precision'])} | {r['descriptor_floats']:.0f} "
                f"| {r['descriptor_bytes']:.0f} | {r['query_ms_median']:.2f} "
                f"({r['describe_ms_median']:.2f} + {r['search_ms_median']:.2f}) |"
            )
    lines += ["", "## Methods", "", "| method | ranking | training | config |", "|---|---|---|---|"]
    for n, m in result["methods"].items():
        train = m.get("training")
        if train is None:
            how = "not trained here (ONNX model)"
        else:
            how = f"{train['train_seconds']:.0f} s on {train['train_frames']} frames"
            how += f" (+{train['val_frames']} val)" if train["val_frames"] else ""
            how += ", cached" if train["reused"] else ""
        cfg = ", ".join(f"{k}={v}" for k, v in (m.get("config") or {}).items())
        lines.append(f"| {n} | {m['metric']} | {how} | {cfg or m.get('model_id', '')} |")
    notes = result.get("notes", [])
    if notes:
        lines += ["", "## Notes", ""] + [f"- {x}" for x in notes]
    md = out.with_suffix(".md")
    md.write_text("\n".join(lines) + "\n")
    js = out.with_suffix(".json")
    js.write_text(json.dumps(result, indent=2) + "\n")
    return md, js


def _machine() -> str:
    import platform

    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


# ------------------------------------------------------------------------------------------ main


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Image baselines (DBoW2, AMOSNet, NetVLAD) vs the graph model under change."
    )
    p.add_argument("dataset", type=Path, help="dataset folder (any format the readers know), e.g. /tmp/paper")
    p.add_argument("--database", default=DATABASE, help=f"database and training traversal (default {DATABASE})")
    p.add_argument(
        "--queries",
        default=",".join(QUERIES),
        help="comma-separated query traversals CONDITION/CAMERA, one setting each (default: %(default)s)",
    )
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of: %(default)s")
    p.add_argument("--split", choices=SPLITS, default="positions", help="which frames train, enroll and query")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the position cut (vpr-train's --seed)")
    p.add_argument("--model", type=Path, help="ONNX graph model (default: the shipped one)")
    p.add_argument("--segmenter", type=Path, help="ONNX segmenter: adds the 'ours (predicted labels)' row")
    p.add_argument("--seed", type=int, default=0, help="seed of the baselines")
    p.add_argument("--threads", type=int, default=2, help="torch threads while training the CNNs")
    p.add_argument("--work", type=Path, default=Path("runs/vpr-compare"), help="cache of trained baselines")
    p.add_argument("--out", type=Path, default=Path("bench/vpr_compare"), help="prefix of the .md and .json")
    p.add_argument("--figures", type=Path, default=Path("bench/compare"), help="folder of the PR-curve PNGs")
    p.add_argument("--places", type=int, help="only the frames of this many places (the lowest place ids)")
    p.add_argument("--quick", action="store_true", help=f"smoke run: tiny configs, --places {QUICK_PLACES}")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _list(text: str, what: str) -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise ValueError(f"--{what} is empty")
    return items


def run(args: argparse.Namespace, command: str) -> dict:
    """The whole comparison; returns the result document (also written to ``--out``)."""
    progress = not args.quiet
    methods_wanted = _list(args.methods, "methods")
    bad = [m for m in methods_wanted if m not in METHODS]
    if bad:
        raise ValueError(f"unknown methods {', '.join(bad)}; valid: {', '.join(METHODS)}")
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    n_places = args.places if args.places is not None else (QUICK_PLACES if args.quick else None)
    if n_places is not None and n_places < 2:
        raise ValueError(f"--places must be >= 2, got {n_places}")
    ds = open_dataset(args.dataset)
    database = Traversal.parse(args.database)
    settings = [Traversal.parse(q) for q in _list(args.queries, "queries")]
    db_ds = database.select(ds)
    query_sets = {q: q.select(ds) for q in settings}  # fail early on an unknown condition or camera
    split = make_split(ds, db_ds, args.split, args.split_seed)
    keep = None
    if n_places is not None:
        keep = set(sorted({db_ds.records[r].meta.place for r in split.database + split.train})[:n_places])
    train = FrameList(db_ds, first_places(db_ds, split.train, keep))
    val = FrameList(db_ds, first_places(db_ds, split.val, keep))
    db = FrameList(db_ds, first_places(db_ds, split.database, keep))
    if len(train) == 0 or len(db) == 0:
        raise ValueError(f"the {args.split} split of {database} leaves no training or no database frames")

    cv2.setNumThreads(1)
    cfgs = configs(args.quick, args.seed, args.threads)
    methods: dict[str, ImageDescriptor] = {}
    method_docs: dict[str, dict] = {}
    for name in methods_wanted:
        if name == "ours":
            continue
        if name not in cfgs:
            raise ValueError(f"method {name!r} needs torch (pip install -e '.[train]'), which does not import")
        m, record = train_or_load(name, cfgs[name], train, val, args.work, progress)
        methods[name] = m
        method_docs[name] = {"metric": m.metric, "config": asdict(cfgs[name]), "training": record}  # type: ignore[call-overload]
    notes = []
    if "ours" in methods_wanted or args.segmenter is not None:
        from vpr.runtime import default_model_path

        model = args.model or default_model_path()
        graph_rows = ([None] if "ours" in methods_wanted else []) + ([args.segmenter] if args.segmenter else [])
        for seg in graph_rows:
            g = GraphMethod(model, seg)
            methods[g.name] = g
            method_docs[g.name] = {"metric": g.metric, "config": None, "training": None} | g.info()
        if args.model is None:
            notes.append(
                "ours: the shipped default model (docs/default-model.md), trained by vpr-train in the `mixed` "
                "setting (route positions 6:2:2, seed 0, all conditions and both cameras). With `--split "
                "positions --split-seed 0` no database or query frame is at a position it trained on, but it "
                "has seen the query conditions and the left camera at its training positions, which the "
                "baselines have not."
            )
    try:
        import torch

        torch.set_num_threads(1)  # descriptions and searches are timed on one thread
    except ImportError:
        pass

    db_desc = describe_timed(methods, db, f"database {database}", progress)
    dbp = db.places()
    result_settings = []
    for q, qds in query_sets.items():
        frames = FrameList(qds, first_places(qds, split.queries(qds), keep))
        if len(frames) == 0:
            raise ValueError(f"no query frames of {q} in the {args.split} split")
        qdesc = describe_timed(methods, frames, f"queries {q}", progress)
        qp = frames.places()
        results, curves = {}, {}
        for name, m in methods.items():
            qd, describe_ms = qdesc[name]
            dd = db_desc[name][0]
            metrics, curve = evaluate(m, qd, qp, dd, dbp)
            s_ms = search_ms(m, qd, dd)
            floats = np.count_nonzero(dd, axis=1).mean() if m.metric == "dbow-l1" else dd.shape[1]
            results[name] = metrics | {
                "descriptor_floats": float(floats),
                "descriptor_dim": int(dd.shape[1]),
                "descriptor_bytes": float(m.descriptor_bytes(dd)),
                "describe_ms_median": float(np.median(describe_ms)),
                "search_ms_median": float(np.median(s_ms)),
                "query_ms_median": float(np.median(describe_ms + s_ms)),
                "pr_curve": {"recall": curve.recall.tolist(), "precision": curve.precision.tolist()},
            }
            curves[name] = curve
        fig = plot_setting(
            curves,
            args.figures / f"{q.slug}.png",
            f"queries {q} vs database {database}\n{q.kind(database)}, {len(frames)} queries",
        )
        result_settings.append(
            {
                "queries": str(q),
                "kind": q.kind(database),
                "num_queries": len(frames),
                "figure": _relative(fig, args.out.parent),
                "results": results,
            }
        )
    if "dbow" in methods:
        notes.append(
            "dbow floats: the mean number of non-zero words of a database vector (a sparse vector over the "
            f"{methods['dbow'].dim}-word vocabulary); bytes: 8 per word (uint32 id + float32 weight)."
        )
    return {
        "command": command,
        "dataset": str(args.dataset),
        "database": str(database),
        "split": {
            "kind": split.kind,
            "seed": args.split_seed,
            "train": len(train),
            "val": len(val),
            "database": len(db),
        },
        "places": n_places,
        "quick": args.quick,
        "machine": _machine(),
        "methods": method_docs,
        "settings": result_settings,
        "notes": notes,
    }


def _relative(path: Path, start: Path) -> str:
    try:
        return str(path.resolve().relative_to(start.resolve()))
    except ValueError:
        return str(path.resolve())


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    env = [f"{k}={os.environ[k]}" for k in THREAD_VARIABLES if k in os.environ]
    command = " ".join([*env, "python", "bench/vpr_compare.py", shlex.join(argv)])
    try:
        result = run(args, command)
    except (ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    md, js = write_report(result, args.out)
    if not args.quiet:
        print(md.read_text())
    print(f"wrote {md}, {js} and {len(result['settings'])} figures in {args.figures}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
