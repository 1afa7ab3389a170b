"""The steps of ``bench/figure7.py`` (its docstring has the protocol): the graph model trained on the
downward view and exported to ONNX (both cached), then ``vpr.baselines.compare``'s comparison with the
downward view as the map and the forward view as the queries, written as the paper's Figure 7 both ways.

``run`` is the whole of it (the result document), ``write_report`` its ``OUT.md`` and ``OUT.json``.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vpr.baselines import compare
from vpr.baselines.protocol import Traversal
from vpr.models.data import SplitConfig
from vpr.models.train import TrainConfig, train

#: The AirSim world's condition and its two views (``vpr-sim --preset airsim``): the map and training
#: view, and the query view.
CONDITION = "day"
TRAIN_CAMERA = "down"
TEST_CAMERA = "forward"
#: At most this many epochs of the graph model in a ``--quick`` run.
QUICK_EPOCHS = 2
CACHE_VERSION = 1
TITLE = "Figure 7: trained on the downward view, forward-view queries (paper sections 4.3 and 4.5)"


@dataclass(frozen=True)
class Figure7Options:
    """What ``bench/figure7.py`` is asked to do (its options)."""

    dataset: Path
    graphs: Path
    epochs: int = TrainConfig.epochs
    patience: int = TrainConfig.patience
    lr: float = TrainConfig.lr
    seed: int = 0
    threads: int = 1
    work: Path = Path("runs/figure7")
    out: Path = Path("bench/figure7")
    quick: bool = False
    quiet: bool = False

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.patience < 1:
            raise ValueError(f"--epochs and --patience must be >= 1, got {self.epochs} and {self.patience}")
        if self.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {self.threads}")

    @property
    def database(self) -> Traversal:
        return Traversal(CONDITION, TRAIN_CAMERA)

    @property
    def queries(self) -> Traversal:
        return Traversal(CONDITION, TEST_CAMERA)


def split_config(seed: int) -> SplitConfig:
    """The paper's section 4.3 for the graph model: both views' route positions cut 6:2:2 with one seed,
    training on the downward view's first part, validation on its second, test on the forward view's third."""
    return SplitConfig(setting="cross-view", seed=seed, train_cameras=(TRAIN_CAMERA,), test_cameras=(TEST_CAMERA,))


def train_config(opts: Figure7Options) -> TrainConfig:
    """The graph model's training: ``vpr-train``'s defaults with the options' epochs, patience, learning
    rate and seed (at most ``QUICK_EPOCHS`` epochs with ``--quick``)."""
    epochs = min(opts.epochs, QUICK_EPOCHS) if opts.quick else opts.epochs
    return TrainConfig(seed=opts.seed, epochs=epochs, patience=opts.patience, lr=opts.lr)


def model_key(graphs: Path, cfg: TrainConfig, split_cfg: SplitConfig) -> str:
    """What a trained graph model is cached under: the graph file (path, size, modification time) and
    the training and split configs."""
    st = graphs.stat()
    doc = {
        "cache_version": CACHE_VERSION,
        "graphs": str(graphs.resolve()),
        "size": st.st_size,
        "mtime_ns": st.st_mtime_ns,
        "train": asdict(cfg),
        "split": asdict(split_cfg),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def check_positions(dataset: Path, graphs: Path) -> None:
    """The graph file must cover the dataset's route positions, so that the graph model's 6:2:2 cut
    (``vpr.models.data.split``) is the comparison's (``vpr.baselines.protocol.position_parts``)."""
    from vpr.runtime.graph_dataset import GraphDataset
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(dataset)
    have = {r.meta.index for r in ds.records if r.meta.place >= 0}
    gd = GraphDataset.load(graphs)
    got = {int(i) for i in np.unique(gd.frame_index)}
    if got != have:
        raise ValueError(
            f"{graphs} covers {len(got)} route positions, {dataset} has {len(have)} others: build the graphs "
            f"of this dataset (vpr-graphs {dataset} --out GRAPHS)"
        )


def graph_model(opts: Figure7Options) -> tuple[Path, dict]:
    """The graph model trained on the downward view (``vpr.models.train``, early stopping on the
    validation part) and exported to ONNX with its parity checks and calibration: from ``work`` if the
    same graphs and configs were trained there, else trained and saved there. Returns the ONNX file and
    its training record."""
    import torch

    from vpr.export.exporter import export_model  # onnx and onnxscript: only to export

    cfg, split_cfg = train_config(opts), split_config(opts.seed)
    folder = opts.work / f"gsap-{TRAIN_CAMERA}-{model_key(opts.graphs, cfg, split_cfg)}"
    onnx, record_path = folder / "model.onnx", folder / "record.json"
    if onnx.is_file() and record_path.is_file():
        return onnx, json.loads(record_path.read_text()) | {"reused": True}
    torch.set_num_threads(opts.threads)
    t0 = time.perf_counter()
    ckpt = train(opts.graphs, folder / "run", cfg, split_cfg, progress=not opts.quiet)
    seconds = time.perf_counter() - t0
    report = export_model(ckpt, onnx, graphs=opts.graphs)
    metrics = json.loads((folder / "run" / "metrics.json").read_text())["metrics"]
    record = {
        "train_seconds": seconds,
        "train_frames": metrics["sizes"]["train"],
        "val_frames": metrics["sizes"]["val"],
        "test_graphs": metrics["sizes"]["test"],
        "best_epoch": metrics["best_epoch"],
        "epochs_run": metrics["epochs_run"],
        "test_accuracy": metrics["test_accuracy"],
        "graph_recall@1": metrics["recall@1"],
        "model_id": report.model_id,
        "export_seconds": report.seconds,
        "train_config": asdict(cfg),
        "split_config": asdict(split_cfg),
        "file": str(onnx.relative_to(opts.work)),
    }
    record_path.write_text(json.dumps(record, indent=2) + "\n")
    return onnx, record | {"reused": False}


def compare_options(opts: Figure7Options, model: Path) -> compare.Options:
    """The comparison of Figure 7: the downward view as the training traversal and map, the forward
    view's third part as the queries, the graph model ``model``; figures ``OUT-map.png`` and
    ``OUT-paper.png`` beside ``OUT.md``."""
    return compare.Options(
        dataset=opts.dataset,
        database=str(opts.database),
        queries=str(opts.queries),
        methods=",".join(compare.METHODS),
        split="positions",
        split_seed=opts.seed,
        model=model,
        seed=opts.seed,
        threads=opts.threads,
        work=opts.work / "baselines",
        out=opts.out,
        figures=opts.out.parent,
        quick=opts.quick,
        quiet=opts.quiet,
        figure_names=(f"{opts.out.name}-map.png", f"{opts.out.name}-paper.png"),
    )


def note(record: dict, opts: Figure7Options) -> str:
    """The report's note on the graph model: how it was trained, and what each protocol compares."""
    return (
        f"ours: GSAP trained here (vpr.models.train, `cross-view` split, seed {opts.seed}) on the "
        f"{record['train_frames']} downward graphs of the first part, early stopping on the "
        f"{record['val_frames']} of the second (best epoch {record['best_epoch'] + 1} of "
        f"{record['epochs_run']} run, at most {record['train_config']['epochs']}, patience "
        f"{record['train_config']['patience']}, lr {record['train_config']['lr']:g}), exported to ONNX "
        f"(model {record['model_id']}) and run through the lean runtime on ground-truth labels; its test "
        f"accuracy (the paper's AirSim metric: the {record['test_graphs']} forward graphs of the third part "
        f"classified among the training places) is {100 * record['test_accuracy']:.1f}%. The baselines "
        "train on the same downward frames. The map is the downward frames of the second and third parts; "
        "the queries the forward frames of the third. The paper's protocol pairs the forward queries only "
        "with each other: it measures how well a model trained on the downward view tells forward-view "
        "places apart, not how well a forward frame finds its place in a downward map, which ours measures."
    )


def run(opts: Figure7Options, command: str) -> dict:
    """The graph model (trained or cached), then the comparison; returns the result document."""
    check_positions(opts.dataset, opts.graphs)
    model, record = graph_model(opts)
    result = compare.run(compare_options(opts, model), command)
    ours = [n for n in result["methods"] if n.startswith("ours")]
    assert len(ours) == 1, ours
    result["methods"][ours[0]]["training"] = {
        k: record[k] for k in ("train_seconds", "train_frames", "val_frames", "reused")
    } | {"train_info": {"best_epoch": record["best_epoch"], "epochs_run": record["epochs_run"]}}
    result["graph_model"] = record
    result["notes"] = [note(record, opts), *result["notes"]]
    return result


def write_report(result: dict, out: Path) -> tuple[Path, Path]:
    """``OUT.md`` and ``OUT.json`` (``compare.write_report`` under Figure 7's title)."""
    return compare.write_report(result, out, TITLE)
