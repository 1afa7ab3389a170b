"""``vpr-recipe``: rebuild the shipped defaults from nothing: worlds, segmenter, graph model, calibration,
demo database (``docs/default-model.md``).

    vpr-recipe --work data/recipe --out runtime/data

Each step is a function that returns what it wrote and skips its work when that already exists (so an
interrupted run resumes; ``--force`` redoes everything):

1. ``make_worlds``: the training worlds (``Recipe.train_worlds``: ``small`` preset, seeds 201-204, with
   label images, the forward and left cameras and two turned ones each), the calibration world and the
   demo world.
2. ``train_default_segmenter``: the segmenter on every ``seg_every``-th frame of the training worlds
   (RGB-D input, its appearance augmentation), exported to ONNX; then ``finetune_default_segmenter``:
   that one fine-tuned by each of ``seg_finetunes`` in turn (a config and a frame step each), the last
   the shipped one.
3. ``build_training_graphs``: one graph file per training world, of a fine-tuned segmenter's labels
   (``graph_labels``: the first fine-tune's by default), so that the model learns on the kind of labels
   it will see at run time.
4. ``train_default_model``: the graph model on all of them (places kept apart per world), then
   (``finetune``) trained on from its weights (``vpr-train --init``) for epochs whose weights are averaged
   (``--swa-epochs``), with ``finetune_labels`` on each world's graphs of several segmenters' labels joined
   (``GraphDataset.union``), exported with the real-graph parity check and the match-score calibration.
5. ``calibrate_default``: the verified-match confidence (``vpr-calibrate``) on the calibration world.
6. ``build_demo_db``: the demo database of the ``tiny`` world's ``day``/``forward`` frames, RGB-D only.
7. With ``ensemble_labels`` (``--ensemble-labels``), ``train_ensemble``: more graph models on graphs of
   other segmenters of the chain, exported with the shipped model as one ensemble, then calibrated
   (``work/ensemble-calibrated.onnx``; not shipped: one forward pass per member).

The defaults of ``Recipe`` are what made the shipped files; the seeds used are kept out of every
evaluation (``bench/generalisation.py`` refuses them).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

from vpr.export.calibrate import calibrate
from vpr.export.exporter import export_model
from vpr.export.segmenter import export_segmenter
from vpr.models.seg_config import SegTrainConfig
from vpr.models.train import TrainConfig, train
from vpr.models.train_seg import train_segmenter
from vpr.runtime.db_cli import build_db
from vpr.runtime.graph import GraphConfig
from vpr.runtime.graph_dataset import build_graph_dataset
from vpr.sim.config import SimConfig
from vpr.sim.config import preset as sim_preset
from vpr.sim.generate import generate_dataset

SEGMENTER, MODEL, DATABASE, ENSEMBLE = "segmenter.onnx", "default.onnx", "places.npz", "ensemble.onnx"
#: a label source of ``Recipe.finetune_labels`` beside the chain's segmenters: the training worlds' own
#: label images (exact labels; graphs in ``work/graphs-frame``)
FRAME_LABELS = "frame"
#: a label source: a segmenter of the chain (0 the first, i its i-th fine-tune, -1 the shipped one) or
#: ``FRAME_LABELS``
LabelSource = int | str


def _training_worlds() -> tuple[SimConfig, ...]:
    # The turned cameras differ between worlds so that the model sees headings from -40 to 40 degrees.
    cams = (("forward", "left", "yaw20", "yaw-40"), ("forward", "left", "yaw40", "yaw-20"))
    return tuple(sim_preset("small", seed=s, cameras=cams[i % 2]) for i, s in enumerate((201, 202, 203, 204)))


#: the graph model's training (``Recipe.train``)
TRAIN = TrainConfig(epochs=30, patience=6, node_drop=0.1, scale_jitter=0.05, turn_deg=30.0)
#: the shipped model's fine-tune (``Recipe.finetune``): 10 more epochs of ``TRAIN`` (its learning rate, loss and
#: augmentation) and the mean of their weights (stochastic weight averaging, ``vpr-train --swa-epochs``)
FINETUNE = replace(TRAIN, epochs=10, patience=10, swa_epochs=10)
#: the fine-tune tried as ``Recipe.finetune`` on 2026-12-16 (``replace(Recipe(), finetune=FINETUNE_TRIAL)``):
#: ``TRAIN``'s loss and augmentation, 10 epochs at lr 3e-4, the best epoch's weights; not shipped
FINETUNE_TRIAL = replace(TRAIN, epochs=10, lr=3e-4)


@dataclass(frozen=True)
class Recipe:
    """Everything that decides the shipped defaults (the defaults are what made the shipped files)."""

    #: training worlds of the segmenter and the graph model: ``small``, seeds 201-204, label images
    train_worlds: tuple[SimConfig, ...] = field(default_factory=_training_worlds)
    #: the verified-match confidence is fitted here (a ``dawn``/``forward`` map, the rest as queries)
    calibration_world: SimConfig = field(default_factory=lambda: sim_preset("small", seed=31))
    calibration_map: str = "dawn"
    #: the demo database: this world's ``demo_condition``/``forward`` frames, RGB-D only
    demo_world: SimConfig = field(default_factory=lambda: sim_preset("tiny", seed=1, labels=False))
    demo_condition: str = "day"
    seg_every: int = 5  # the segmenter holds its training frames in memory: every 5th frame only
    seg: SegTrainConfig = field(default_factory=lambda: SegTrainConfig(input="rgbd", epochs=5, threads=1))
    #: the shipped segmenter: ``seg``'s fine-tuned by each ``(config, every)`` in turn, each from the one
    #: before, on every ``every``-th frame (empty: ``seg``'s). The third (2026-12-17) was run from the second's
    #: exported file (``vpr-train-seg --init segmenter.onnx``: its checkpoint was gone), which computes the
    #: network the checkpoint held; the recipe chains the checkpoints.
    seg_finetunes: tuple[tuple[SegTrainConfig, int], ...] = field(
        default_factory=lambda: (
            (SegTrainConfig(input="rgbd", epochs=3, lr=5e-4, threads=1), 4),
            (SegTrainConfig(input="rgbd", epochs=4, lr=5e-4, threads=2), 2),
            (SegTrainConfig(input="rgbd", epochs=3, lr=5e-4, threads=2), 2),
        )
    )
    #: which segmenter of the chain labels the graph model's training graphs: 0 ``seg``'s, i the i-th
    #: fine-tune's, -1 the shipped one's. The shipped model was trained on the first fine-tune's graphs;
    #: ones trained on the second's and on the shipped one's measured no better on worlds they never saw
    #: (``docs/default-model.md``).
    graph_labels: int = 1
    #: more graph models, each trained as the shipped one on graphs of the chain's segmenter at that index
    #: (as ``graph_labels``), exported with it as one ensemble (``vpr-export --ensemble``) and calibrated:
    #: ``work/ensemble-calibrated.onnx``, not shipped (one forward pass per member: twice the embedding
    #: time for two). ``(2,)`` rebuilds the ensemble of ``bench/generalisation.md``.
    ensemble_labels: tuple[int, ...] = ()
    features: str = "full"
    train: TrainConfig = field(default_factory=lambda: TRAIN)
    #: ``train``'s model fine-tuned from its weights with this (its ``init`` is set by the recipe) is shipped
    #: instead; None ships ``train``'s. The default (``FINETUNE``, weight averaging) made the shipped model;
    #: a 10-epoch fine-tune at lr 3e-4 (``FINETUNE_TRIAL``) was tried and not shipped (``docs/default-model.md``).
    finetune: TrainConfig | None = field(default_factory=lambda: FINETUNE)
    #: the fine-tune's training graphs: each world's graphs of these segmenters of the chain (indices as
    #: ``graph_labels``), joined as one world of several label sources (``GraphDataset.union``: the versions
    #: of a frame are one place); empty: ``graph_labels``' graphs, as the first training's. The shipped model
    #: (2026-12-17) was fine-tuned on the first fine-tune's and the shipped segmenter's graphs of each world,
    #: better on the unseen worlds than the fine-tune on the first's alone (``docs/default-model.md``).
    #: ``FRAME_LABELS`` adds the worlds' label images: ``(1, -1, "frame")`` was tried and not shipped (better
    #: with exact labels only).
    finetune_labels: tuple[LabelSource, ...] = (1, -1)
    workers: int | None = None  # processes for rendering and graphs (default: one per core)

    def __post_init__(self) -> None:
        n = len(self.seg_finetunes)
        for name, index in [("graph_labels", self.graph_labels)] + [
            ("ensemble_labels", i) for i in self.ensemble_labels
        ]:
            if not -1 <= index <= n:
                raise ValueError(
                    f"{name} must be -1 (the shipped segmenter) or 0..{n} (the first segmenter or one of its "
                    f"fine-tunes), got {index}"
                )
        for index in self.finetune_labels:
            if index != FRAME_LABELS and not (isinstance(index, int) and -1 <= index <= n):
                raise ValueError(
                    f"finetune_labels must be -1 or 0..{n}, as graph_labels, or {FRAME_LABELS!r} (the label "
                    f"images), got {index!r}"
                )
        if self.finetune_labels and self.finetune is None:
            raise ValueError("finetune_labels choose the fine-tune's graphs: set finetune too")
        tuned = [self.position(i) for i in self.finetune_labels]
        if len(set(tuned)) != len(tuned):
            raise ValueError(f"finetune_labels must name each label source once, got {self.finetune_labels}")
        used = [self.position(i) for i in (self.graph_labels, *self.ensemble_labels)]
        if len(set(used)) != len(used):
            raise ValueError(
                f"ensemble_labels must name segmenters other than graph_labels', each once: got graph_labels "
                f"{self.graph_labels} and ensemble_labels {self.ensemble_labels}"
            )

    def position(self, index: LabelSource) -> LabelSource:
        """Where a segmenter index of ``graph_labels`` and the like falls in the chain: 0 the first
        segmenter, i its i-th fine-tune (-1, the shipped one, is the last); ``FRAME_LABELS`` stays itself."""
        return index if index == FRAME_LABELS else index % (len(self.seg_finetunes) + 1)

    def to_json(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


def _done(path: Path, force: bool) -> bool:
    return path.exists() and not force


def _unless_done(path: Path, force: bool, make: Callable[[Path], object]) -> Path:
    """``path``, written by ``make(path)`` unless it exists already (and ``force`` is off)."""
    if not _done(path, force):
        make(path)
    return path


def make_worlds(recipe: Recipe, work: Path, force: bool = False, progress: bool = True) -> dict[str, list[Path]]:
    """The training, calibration and demo worlds under ``work/worlds``."""
    root = work / "worlds"
    out: dict[str, list[Path]] = {"train": [], "calibration": [], "demo": []}
    jobs = [("train", root / f"train{c.seed}", c) for c in recipe.train_worlds]
    jobs.append(("calibration", root / f"calibration{recipe.calibration_world.seed}", recipe.calibration_world))
    jobs.append(("demo", root / f"demo{recipe.demo_world.seed}", recipe.demo_world))
    for kind, path, cfg in jobs:
        if not _done(path / "manifest.csv", force):
            generate_dataset(cfg, path, workers=recipe.workers, progress=progress)
        out[kind].append(path)
    return out


def train_default_segmenter(
    recipe: Recipe, worlds: list[Path], work: Path, force: bool = False, progress: bool = True
) -> Path:
    """The segmenter, trained on the training worlds and exported: ``work/segmenter.onnx``."""
    make = partial(_train_and_export_segmenter, worlds, work / "seg", recipe.seg, recipe.seg_every, progress=progress)
    return _unless_done(work / SEGMENTER, force, make)


def _train_and_export_segmenter(
    worlds: list[Path], run: Path, cfg: SegTrainConfig, every: int, onnx: Path, progress: bool
) -> None:
    ckpt = train_segmenter([str(w) for w in worlds], run, cfg, every=every, progress=progress)
    export_segmenter(ckpt, onnx)


def finetune_default_segmenter(
    recipe: Recipe, worlds: list[Path], work: Path, force: bool = False, progress: bool = True
) -> list[Path]:
    """``seg_finetunes`` in turn: the first segmenter (``work/seg``) fine-tuned (``work/seg-finetune``,
    ``work/seg-finetune2``, ...), each from the checkpoint before, and exported
    (``work/segmenter-finetuned.onnx``, ``segmenter-finetuned2.onnx``, ...). Returns them in that order;
    the last is the shipped segmenter."""
    init, done = work / "seg", []
    for i, (cfg, every) in enumerate(recipe.seg_finetunes, 1):
        suffix = "" if i == 1 else str(i)
        run = work / f"seg-finetune{suffix}"
        make = partial(
            _train_and_export_segmenter,
            worlds,
            run,
            replace(cfg, init=str(init / "checkpoint.pt")),
            every,
            progress=progress,
        )
        done.append(_unless_done(work / f"segmenter-finetuned{suffix}.onnx", force, make))
        init = run
    return done


def build_training_graphs(
    recipe: Recipe,
    worlds: list[Path],
    segmenter: Path | None,
    work: Path,
    force: bool = False,
    progress: bool = True,
    folder: str = "graphs",
) -> list[Path]:
    """One graph file per training world, of the segmenter's labels (None: of the worlds' label images):
    ``work/FOLDER/<world>.npz``."""
    cfg = GraphConfig(features=recipe.features)
    options = {"config": cfg, "workers": recipe.workers, "segmenter": segmenter, "progress": progress}
    return [
        _unless_done(work / folder / f"{w.name}.npz", force, partial(build_graph_dataset, w, **options)) for w in worlds
    ]


def labelled_graphs(
    recipe: Recipe,
    worlds: list[Path],
    chain: list[Path],
    index: LabelSource,
    work: Path,
    force: bool = False,
    progress: bool = True,
) -> list[Path]:
    """The training worlds' graphs of the labels of ``chain[index]``: ``work/graphs`` for
    ``graph_labels``' segmenter, ``work/graphs-seg<i>`` for another; of their label images for
    ``FRAME_LABELS``: ``work/graphs-frame``."""
    i = recipe.position(index)
    if i == FRAME_LABELS:
        return build_training_graphs(recipe, worlds, None, work, force, progress, "graphs-frame")
    folder = "graphs" if i == recipe.position(recipe.graph_labels) else f"graphs-seg{i}"
    return build_training_graphs(recipe, worlds, chain[i], work, force, progress, folder)


def train_default_model(
    recipe: Recipe,
    graphs: list[Path],
    work: Path,
    force: bool = False,
    progress: bool = True,
    finetune_graphs: list[list[Path]] | None = None,
) -> Path:
    """The graph model, trained on every training world (``work/model``), fine-tuned from its weights
    when ``recipe.finetune`` is set (``work/model-finetune``; on ``finetune_graphs`` when given: per world,
    its graph files of several label sources) and exported: ``work/default.onnx``."""

    def make(onnx: Path) -> None:
        files = [str(g) for g in graphs]
        ckpt = _unless_done(
            work / "model" / "checkpoint.pt",
            force,
            lambda _: train(files, work / "model", replace(recipe.train, features=recipe.features), progress=progress),
        )
        if recipe.finetune is not None:
            cfg = replace(recipe.finetune, features=recipe.features, init=str(ckpt))
            if finetune_graphs is not None:
                files = [tuple(str(g) for g in world) for world in finetune_graphs]
            ckpt = _unless_done(
                work / "model-finetune" / "checkpoint.pt",
                force,
                lambda _: train(files, work / "model-finetune", cfg, progress=progress),
            )
        export_model(ckpt, onnx, graphs=files)

    return _unless_done(work / MODEL, force, make)


def train_ensemble(
    recipe: Recipe,
    labelled: dict[LabelSource, list[Path]],
    graphs: list[Path],
    work: Path,
    force: bool = False,
    progress: bool = True,
) -> Path:
    """``ensemble_labels``' members, each trained as the shipped model on graphs of that segmenter of
    the chain (``labelled``: ``labelled_graphs`` by chain position; ``work/model-seg<i>``), exported with
    the shipped model's checkpoint before its fine-tune (``work/model``, trained on ``graphs`` as the members are: the
    ensemble measured in ``bench/generalisation.md``) as one ensemble: ``work/ensemble.onnx``."""
    cfg = replace(recipe.train, features=recipe.features)
    members = []
    for index in recipe.ensemble_labels:
        i = recipe.position(index)
        files = [str(g) for g in labelled[i]]
        run = work / f"model-seg{i}"
        members.append(
            _unless_done(run / "checkpoint.pt", force, lambda _, f=files, r=run: train(f, r, cfg, progress=progress))
        )
    files = [str(g) for g in graphs]
    make = partial(export_model, work / "model" / "checkpoint.pt", graphs=files, ensemble=members)
    return _unless_done(work / "ensemble.onnx", force, lambda out: make(out=out))


def calibrate_default(
    recipe: Recipe,
    model: Path,
    segmenter: Path,
    world: Path,
    work: Path,
    force: bool = False,
    progress: bool = True,
    name: str = "default-calibrated.onnx",
) -> Path:
    """The model with its verified-match confidence fitted on the calibration world (RGB-D only):
    ``work/NAME``."""
    options = {"map_conditions": (recipe.calibration_map,), "labels": "segmenter", "segmenter": segmenter}
    make = partial(calibrate, model, world, progress=progress, **options)
    return _unless_done(work / name, force, make)


def build_demo_db(
    recipe: Recipe, model: Path, segmenter: Path, world: Path, work: Path, force: bool = False, progress: bool = True
) -> Path:
    """The demo database: the demo world's ``day``/``forward`` frames, RGB-D only: ``work/places.npz``."""
    options = {"conditions": [recipe.demo_condition], "cameras": ["forward"], "segmenter": segmenter, "force": True}
    return _unless_done(work / DATABASE, force, partial(build_db, world, model=model, progress=progress, **options))


def rebuild_defaults(
    recipe: Recipe, work: Path, out: Path | None = None, force: bool = False, progress: bool = True
) -> dict[str, Path]:
    """Every step in order; copies the three shipped files into ``out`` when given. Writes
    ``work/recipe.json`` (the recipe and each step's minutes) and returns the files."""
    work.mkdir(parents=True, exist_ok=True)
    minutes: dict[str, float] = {}

    def step(name: str, fn: Callable[[], object]):
        t0 = time.perf_counter()
        print(f"vpr-recipe: {name} ...", file=sys.stderr, flush=True)
        result = fn()
        minutes[name] = round((time.perf_counter() - t0) / 60, 2)
        print(f"vpr-recipe: {name} done in {minutes[name]:.1f} min", file=sys.stderr, flush=True)
        return result

    worlds = step("worlds", lambda: make_worlds(recipe, work, force, progress))
    seg = step("segmenter", lambda: train_default_segmenter(recipe, worlds["train"], work, force, progress))
    tuned = step(
        "segmenter fine-tune", lambda: finetune_default_segmenter(recipe, worlds["train"], work, force, progress)
    )
    chain = [seg, *tuned]
    seg = chain[-1]  # the shipped segmenter: calibration and the demo database use it
    train_worlds = worlds["train"]

    # every segmenter's graphs once, by chain position (a position named twice, for example by graph_labels
    # and finetune_labels, is built once, also with --force)
    positions = (recipe.graph_labels, *recipe.finetune_labels, *recipe.ensemble_labels)
    wanted = dict.fromkeys(recipe.position(i) for i in positions)
    labelled = step(
        "graphs", lambda: {i: labelled_graphs(recipe, train_worlds, chain, i, work, force, progress) for i in wanted}
    )
    graphs = labelled[recipe.position(recipe.graph_labels)]
    sources = [labelled[recipe.position(i)] for i in recipe.finetune_labels]
    finetune_graphs = [list(world) for world in zip(*sources, strict=True)] or None
    model = step("model", lambda: train_default_model(recipe, graphs, work, force, progress, finetune_graphs))
    model = step(
        "calibration", lambda: calibrate_default(recipe, model, seg, worlds["calibration"][0], work, force, progress)
    )
    db = step("demo database", lambda: build_demo_db(recipe, model, seg, worlds["demo"][0], work, force, progress))
    files = {SEGMENTER: seg, MODEL: model, DATABASE: db}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for name, path in files.items():
            shutil.copyfile(path, out / name)
        files = {name: out / name for name in files}
    if recipe.ensemble_labels:  # not shipped: it stays in work
        ens = step("ensemble", lambda: train_ensemble(recipe, labelled, graphs, work, force, progress))
        calibration = worlds["calibration"][0]
        files[ENSEMBLE] = step(
            "ensemble calibration",
            lambda: calibrate_default(recipe, ens, seg, calibration, work, force, progress, "ensemble-calibrated.onnx"),
        )
    (work / "recipe.json").write_text(
        json.dumps(
            {"recipe": recipe.to_json(), "minutes": minutes, "files": {k: str(v) for k, v in files.items()}}, indent=2
        )
        + "\n"
    )
    return files


def _label_source(text: str) -> LabelSource:
    """``--finetune-labels``' items: a segmenter index or ``FRAME_LABELS``."""
    if text == FRAME_LABELS:
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a label source is a segmenter index (0, 1, ..., -1) or {FRAME_LABELS!r}, got {text!r}"
        ) from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="vpr-recipe",
        description="Rebuild the shipped segmenter, graph model and demo database from nothing (module docstring).",
    )
    p.add_argument("--work", type=Path, required=True, help="folder for the worlds, runs and files (resumable)")
    p.add_argument("--out", type=Path, help="copy segmenter.onnx, default.onnx and places.npz here (e.g. runtime/data)")
    p.add_argument("--force", action="store_true", help="redo every step, even those whose output exists")
    p.add_argument(
        "--workers", type=int, default=None, help="processes for rendering and graphs (default: one per core)"
    )
    p.add_argument(
        "--ensemble-labels",
        type=int,
        nargs="+",
        default=[],
        help="also train a model on graphs of each of these segmenters of the chain (0 the first, -1 the shipped) "
        "and export it with the shipped model as an ensemble (work/ensemble-calibrated.onnx; 2 rebuilds "
        "bench/generalisation.md's)",
    )
    p.add_argument(
        "--finetune-labels",
        type=_label_source,
        nargs="*",
        default=None,
        help=f"fine-tune the model on each world's graphs of these label sources joined as one world: "
        f"segmenters of the chain (0 the first, -1 the shipped) or {FRAME_LABELS} (the worlds' label images); "
        "default: the recipe's, Recipe.finetune_labels; none given: on the model's own training graphs, as the "
        "model shipped before 2026-12-17",
    )
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        recipe = replace(Recipe(), workers=args.workers, ensemble_labels=tuple(args.ensemble_labels))
        if args.finetune_labels is not None:
            recipe = replace(recipe, finetune_labels=tuple(args.finetune_labels))
        files = rebuild_defaults(recipe, args.work, args.out, args.force)
    except (ValueError, FileNotFoundError) as exc:
        p.error(str(exc))
    print(json.dumps({k: str(v) for k, v in files.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
