"""Training (``vpr-train``): place classification with NLL (the paper) plus a metric-learning term on the
compact embedding (normalised softmax over place proxies), early stopping on validation accuracy.

    vpr-train graphs.npz --pooling gsap --features full --seed 0 --out runs/gsap-s0
    vpr-train graphs.npz --setting cross-condition --train-conditions dawn --test-conditions night,day,fog ...

``train(...)`` returns the checkpoint it wrote (``OUT/checkpoint.pt``): weights, model and graph
configs, the feature layout and normalisation (the graph config), kmax, the class table, the class ->
place mapping and the code version. ``OUT/metrics.json`` and ``OUT/curves.png`` hold the figures.

An interrupted run goes on where it stopped: while it trains, ``OUT/training-state.pt`` holds the state
after its last finished epoch (weights, optimiser, best epoch so far, random generators), and the same
command with the same graphs continues from it, to the same result as a run never interrupted; the file
goes once the checkpoint is written. A state of other options or other graphs is not read (the run
starts afresh and replaces it).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from vpr.models.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, read_checkpoint, save_checkpoint
from vpr.models.config_cli import add_options, config_from_options, option
from vpr.models.data import SETTINGS, GraphSplit, PaddedSet, SplitConfig
from vpr.models.gsap import ORDERS, SCORES
from vpr.models.net import GraphVPRNet, ModelConfig
from vpr.models.pooling import POOLINGS
from vpr.models.swa import average_states, recompute_batchnorm
from vpr.models.turn import TurnColumns, turn_graphs
from vpr.runtime import code_version
from vpr.runtime.classes import class_table_json
from vpr.runtime.files import arrays_digest
from vpr.runtime.graph import FEATURE_SETS
from vpr.runtime.graph_dataset import GraphDataset, GraphFiles, graph_files
from vpr.runtime.metrics import recall_at_k
from vpr.runtime.readers.cli import comma_values

#: The paper's Table 2 search ranges.
TABLE2 = {
    "lr": (1e-4, 5e-3, 1e-3, 1e-2),
    "hidden": (128, 256, 512),
    "weight_decay": (0, 1e-2, 1e-3, 1e-4),
    "kmax": (50, 100),
}


@dataclass(frozen=True)
class TrainConfig:
    """How ``vpr-train`` trains: the model, the optimiser, early stopping and the augmentation."""

    pooling: str = field(default="gsap", metadata=option(help="global pooling of each unit", choices=POOLINGS))
    features: str = field(
        default="full", metadata=option(help="node features (paper section 4.4)", choices=FEATURE_SETS)
    )
    gsap_order: str = field(
        default="score",
        metadata=option(help="score: sort nodes by score (order-invariant); paper: as listed", choices=ORDERS),
    )
    gsap_scores: str = field(
        default="bounded", metadata=option(help="bounded s/(1+s), or the paper's raw", choices=SCORES)
    )
    seed: int = field(default=0, metadata=option(help="seed of the split, the weights and the batches"))
    lr: float = field(default=1e-3, metadata=option(help=f"learning rate (Table 2: {TABLE2['lr']})"))
    hidden: int = field(default=128, metadata=option(help=f"hidden size (Table 2: {TABLE2['hidden']})"))
    weight_decay: float = field(default=1e-4, metadata=option(help=f"Table 2: {TABLE2['weight_decay']}"))
    kmax: int = field(default=100, metadata=option(help="nodes kept per graph (Table 2: 50-100)"))
    gru_size: int = 32
    embedding_dim: int = 256
    batch_size: int = field(default=32, metadata=option(help="graphs per batch"))
    bucket: int = field(
        default=1,
        metadata=option(
            help="batches of similar node counts: each run of this many batches is sorted by size (1: plain shuffle)"
        ),
    )
    epochs: int = field(default=100, metadata=option(help="at most this many epochs"))
    patience: int = field(default=15, metadata=option(help="stop after this many epochs without a better val"))
    #: weight of the normalised-softmax term on the embedding
    metric_weight: float = field(
        default=1.0, metadata=option(help="weight of the embedding's metric loss (0: NLL only)")
    )
    metric_scale: float = 16.0
    # Augmentation of training batches (off by default: the paper trains without):
    #: chance that each real node leaves the graph, with its edges (missed blobs)
    node_drop: float = field(
        default=0.0, metadata=option(help="augmentation: chance that each node leaves a training graph")
    )
    #: deviation of a log-normal factor on each node's metric columns (depth noise)
    scale_jitter: float = field(
        default=0.0,
        metadata=option(
            help="augmentation: deviation of a log-normal factor on each node's metric features (depth noise)"
        ),
    )
    #: each graph seen from a camera turned by U(-turn_deg, turn_deg) (models/turn.py)
    turn_deg: float = field(
        default=0.0,
        metadata=option(help="augmentation: each training graph seen from a camera turned by up to this many degrees"),
    )
    #: horizontal field of view of the training camera, for turn_deg (vpr-sim: 90)
    turn_fov_deg: float = field(
        default=90.0, metadata=option(help="horizontal field of view of the training camera (vpr-sim: 90)")
    )
    #: the mean of the weights at the end of the last this many epochs run (models/swa.py), in place of
    #: the best epoch's; BatchNorm statistics recomputed on the training batches
    swa_epochs: int = field(
        default=0,
        metadata=option(
            help="stochastic weight averaging: keep the mean of the weights of the last this many epochs run "
            "instead of the best epoch's (0: the best epoch's)"
        ),
    )
    #: a checkpoint to start from (its weights; the metric loss's proxies start at its class means)
    init: str = field(
        default="",
        metadata=option(
            help="start from this vpr-train checkpoint's weights (a fine-tune): the same graphs' classes and "
            "features, the same network"
        ),
    )

    def __post_init__(self) -> None:
        for name, (ok, what) in _LIMITS.items():
            value = getattr(self, name)
            if not ok(value):
                raise ValueError(f"{name} is {what}, got {value}")


#: The valid ranges ``TrainConfig`` checks, and how its errors name them.
_LIMITS: dict[str, tuple[Callable[[float], bool], str]] = {
    "epochs": (lambda v: v >= 1, "a number of passes (at least 1)"),
    "bucket": (lambda v: v >= 1, "a number of batches (at least 1)"),
    "swa_epochs": (lambda v: v >= 0, "a number of epochs (0: off)"),
    "node_drop": (lambda v: 0.0 <= v < 1.0, "a probability below 1"),
    "scale_jitter": (lambda v: v >= 0.0, "a deviation (>= 0)"),
    "turn_deg": (lambda v: 0.0 <= v < 90.0, "an angle from 0 to below 90 degrees"),
    "turn_fov_deg": (lambda v: 0.0 < v < 180.0, "a field of view between 0 and 180 degrees"),
}


#: Feature columns in metres (divided by ``xyz_scale``): what a depth error scales.
METRIC_COLUMNS = ("X", "Y", "Z", "R", "elen")


def augment(
    x: torch.Tensor,
    m: torch.Tensor,
    a: torch.Tensor,
    cfg: TrainConfig,
    metric: list[int],
    gen: torch.Generator,
    turn: TurnColumns | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A training batch seen from turned cameras (``turn_deg``, where the layout ``turn`` has columns
    that move), with nodes dropped (``node_drop``; each graph keeps at least one node) and the metric
    columns ``metric`` of each node scaled by ``exp(N(0, scale_jitter))``."""
    if cfg.turn_deg > 0 and turn is not None and turn.moves:
        theta = (torch.rand(len(m), generator=gen) * 2 - 1) * math.radians(cfg.turn_deg)
        x, m, a = turn_graphs(x, m, a, theta, turn, cfg.turn_fov_deg)
    if cfg.node_drop > 0:
        keep = (torch.rand(m.shape, generator=gen) >= cfg.node_drop).float() * m
        empty = keep.sum(1) == 0
        keep[empty] = m[empty]  # a graph that would lose every node keeps them all
        m, x = keep, x * keep[..., None]
        a = a * keep[:, :, None] * keep[:, None, :]
    if cfg.scale_jitter > 0 and metric:
        f = torch.exp(torch.randn((*m.shape, 1), generator=gen) * cfg.scale_jitter)
        x = x.clone()
        x[..., metric] = x[..., metric] * f
    return x, m, a


def batch_indices(
    nodes: np.ndarray, size: int, rng: np.random.Generator | None = None, bucket: int = 1
) -> list[np.ndarray]:
    """The graphs of each batch of ``size``, shuffled with ``rng`` (in order without).

    With ``bucket > 1`` the batches hold graphs of similar node counts (``nodes``), so that less of each
    batch is padding: every run of ``bucket * size`` shuffled graphs is sorted by node count (ties in
    shuffled order) and cut into batches, and the batches are shuffled again (in order without ``rng``).
    ``bucket=1`` gives the plain shuffled batches.
    """
    order = rng.permutation(len(nodes)) if rng is not None else np.arange(len(nodes))
    if bucket > 1:
        run = size * bucket
        order = np.concatenate(
            [r[np.argsort(nodes[r], kind="stable")] for r in np.split(order, range(run, len(order), run))]
        )
    cuts = np.split(order, range(size, len(order), size))
    if bucket > 1 and rng is not None:
        cuts = [cuts[j] for j in rng.permutation(len(cuts))]
    return [c for c in cuts if len(c)]


def batch_tensors(data: PaddedSet, i: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The graphs ``i`` of the set as torch tensors ``(features, mask, adjacency, target)``, padded to
    the batch's largest graph rather than ``kmax`` (the nodes past it are padding in every graph of the
    batch; the network gives the same outputs, ``models/net.py``)."""
    used = np.flatnonzero(data.mask[i].any(axis=0))
    k = int(used[-1]) + 1 if len(used) else 1
    return (
        torch.from_numpy(np.ascontiguousarray(data.features[i, :k])),
        torch.from_numpy(np.ascontiguousarray(data.mask[i, :k])),
        torch.from_numpy(data.adjacency[i, :k, :k].astype(np.float32)),
        torch.from_numpy(data.target[i]),
    )


def batches(data: PaddedSet, size: int, rng: np.random.Generator | None = None, bucket: int = 1):
    """The set as torch batches ``(features, mask, adjacency, target)`` (``batch_tensors``) of ``size``
    graphs, shuffled with ``rng`` and bucketed by node count (``batch_indices``): the runtime's padded
    inputs (``pad_batch``) as tensors, each batch cut to its largest graph."""
    for i in batch_indices(data.mask.sum(axis=1), size, rng, bucket):
        yield batch_tensors(data, i)


#: What retrieval compares: the compact L2-normalised head (``embedding_dim``), or the paper's full
#: descriptor x_gd (eq. 10), L2-normalised here so that both are compared by cosine similarity.
EMBEDDINGS = ("compact", "x_gd")


@torch.no_grad()
def predict(
    net: GraphVPRNet, data: PaddedSet, batch_size: int = 256, embedding: str = "compact"
) -> tuple[np.ndarray, np.ndarray]:
    """Embeddings [G, D] (``embedding``: one of ``EMBEDDINGS``) and log-probabilities [G, C] of a set,
    in eval mode."""
    if embedding not in EMBEDDINGS:
        raise ValueError(f"unknown embedding {embedding!r}; valid: {', '.join(EMBEDDINGS)}")
    net.eval()
    embs, logps = [], []
    # batches of similar sizes (every graph is embedded alone in eval mode), put back in order after
    parts = batch_indices(data.mask.sum(axis=1), batch_size, bucket=len(data))
    for i in parts:
        x, m, a, _ = batch_tensors(data, i)
        e, lp = net(x, m, a)
        if embedding == "x_gd":
            e = F.normalize(net.descriptor(x, m, a), dim=-1)
        embs.append(e.numpy())
        logps.append(lp.numpy())
    if not parts:
        return np.zeros((0, net.config.embedding_dim), np.float32), np.zeros((0, net.config.num_classes), np.float32)
    inverse = np.argsort(np.concatenate(parts))
    return np.concatenate(embs)[inverse], np.concatenate(logps)[inverse]


def train(
    graphs: GraphFiles,
    out: str | Path,
    cfg: TrainConfig,
    split_cfg: SplitConfig | None = None,
    progress: bool = True,
) -> Path:
    """Train on a graph file, or on several as separate worlds (``GraphDataset.concat``: places and
    route positions kept apart); returns the checkpoint written to ``out/checkpoint.pt``."""
    out = Path(out)
    split_cfg = split_cfg or SplitConfig(seed=cfg.seed)
    torch.manual_seed(cfg.seed)
    gd = GraphDataset.load_many(graphs)
    data = GraphSplit.of(gd, split_cfg, cfg.features, cfg.kmax)
    sets = data.padded_parts()
    mcfg = ModelConfig(
        in_channels=len(data.columns),
        num_classes=len(data.class_to_place),
        kmax=cfg.kmax,
        hidden=cfg.hidden,
        gru_size=cfg.gru_size,
        pooling=cfg.pooling,
        gsap_order=cfg.gsap_order,
        gsap_scores=cfg.gsap_scores,
        embedding_dim=cfg.embedding_dim,
    )
    net = GraphVPRNet(mcfg)
    if cfg.init:
        _start_from(net, Path(cfg.init), data)
    history, best_epoch = fit(net, sets, cfg, data.names, progress, state=out / TRAINING_STATE)
    t0 = time.perf_counter()
    metrics = evaluate(net, sets, data)
    epochs = [h for h in history if "epoch" in h]
    metrics |= {
        "best_epoch": best_epoch,
        "epochs_run": len(epochs),
        "diverged": any(h.get("diverged", False) for h in epochs),
        "seconds": history[-1]["seconds"] + time.perf_counter() - t0,  # training (any earlier part too) and the test
        "chance": 1.0 / mcfg.num_classes,
        "sizes": {k: len(v) for k, v in sets.items()},
    }
    if "swa_epochs" in history[-1]:  # the weights are the mean of the last epochs' (none after a divergence)
        metrics |= {"swa_epochs": history[-1]["swa_epochs"], "swa_val_accuracy": history[-1]["val_accuracy"]}
    out.mkdir(parents=True, exist_ok=True)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "code_version": code_version(),
        "state_dict": net.state_dict(),
        "model_config": mcfg.to_json(),
        "train_config": asdict(cfg),
        "split_config": asdict(split_cfg),
        "graph_config": gd.config.to_json(),
        "feature_names": data.names,
        "kmax": cfg.kmax,
        "classes": class_table_json(),
        "class_to_place": data.class_to_place,
        "metrics": metrics,
    }
    path = save_checkpoint(ckpt, out / "checkpoint.pt")
    (out / "metrics.json").write_text(json.dumps({"metrics": metrics, "history": history}, indent=2) + "\n")
    _plot_curves(epochs, out / "curves.png")
    (out / TRAINING_STATE).unlink(missing_ok=True)  # the run is done: nothing to resume
    return path


def _start_from(net: GraphVPRNet, path: Path, data: GraphSplit) -> None:
    """Load ``path``'s weights into ``net`` (``TrainConfig.init``); ValueError naming what differs if the
    checkpoint is of another network, other feature columns or other classes."""
    ckpt = read_checkpoint(path)
    if list(ckpt["feature_names"]) != list(data.names):
        raise ValueError(f"{path} was trained on other feature columns: {ckpt['feature_names']} against {data.names}")
    theirs = ModelConfig(**ckpt["model_config"])
    if theirs != net.config:
        diff = {k: (v, getattr(net.config, k)) for k, v in asdict(theirs).items() if v != getattr(net.config, k)}
        raise ValueError(f"{path} is another network (checkpoint, this run): {diff}")
    if list(ckpt["class_to_place"]) != list(data.class_to_place):
        raise ValueError(f"{path} was trained on other classes (places or split): retrain it on these graphs")
    net.load_state_dict(ckpt["state_dict"])


def _initial_proxies(net: GraphVPRNet, train: PaddedSet, cfg: TrainConfig) -> torch.Tensor:
    """The metric loss's class proxies to start with: random, or for a fine-tune (``init``) the unit means
    of each class's embeddings by the starting weights (random proxies would first pull a trained
    embedding apart)."""
    if not cfg.init:
        return torch.randn(net.config.num_classes, cfg.embedding_dim) * 0.1
    emb, _ = predict(net, train)
    sums = torch.zeros(net.config.num_classes, cfg.embedding_dim).index_add_(
        0, torch.from_numpy(train.target), torch.from_numpy(emb)
    )
    return F.normalize(sums, dim=-1)


#: Beside a run's checkpoint while it trains: the state after its last finished epoch (``fit``'s ``state``)
TRAINING_STATE = "training-state.pt"


def _sets_digest(sets: dict[str, PaddedSet]) -> str:
    """A digest of the padded sets' arrays (what training reads): a training state is of these graphs."""
    fields = ("features", "mask", "adjacency", "target")
    return arrays_digest((f"{name}.{f}", getattr(sets[name], f)) for name in sorted(sets) for f in fields)


def _read_state(path: Path, key: dict) -> dict | None:
    """The training state at ``path`` if it is of the run ``key`` describes, else None (with a line on
    stderr saying why it is not read)."""
    if not path.is_file():
        return None
    try:
        saved = read_checkpoint(path)
    except ValueError as exc:
        print(f"not resuming: {exc}", file=sys.stderr)
        return None
    if saved.get("key") != key:
        print(f"not resuming from {path}: it is of other options or other graphs", file=sys.stderr)
        return None
    print(f"resuming from {path} after epoch {len(saved['history']) - 1}", file=sys.stderr)
    return saved


@dataclass
class _Run:
    """What ``fit`` carries from epoch to epoch: the network, its optimiser and the metric loss's proxies,
    the random generators of the batches (``rng``) and of the augmentation (``gen``), the history and the
    best epoch so far; all of it is what an interrupted run writes (``doc``) and a resumed one reads again
    (``restore``), with the global torch generator (dropout)."""

    net: GraphVPRNet
    opt: torch.optim.Optimizer
    proxies: torch.nn.Parameter
    rng: np.random.Generator
    gen: torch.Generator
    recent: deque[dict[str, torch.Tensor]]  # the last epochs' weights, for averaging (swa_epochs)
    history: list[dict[str, float]] = field(default_factory=list)
    best: float = -1.0
    # before any epoch, the initial weights (epoch -1): what a run that diverges in its first is left with
    best_state: dict[str, torch.Tensor] = field(init=False)
    best_epoch: int = -1
    before: float = 0.0  # seconds of training in the processes before this one

    def __post_init__(self) -> None:
        self.best_state = {k: v.clone() for k, v in self.net.state_dict().items()}

    def doc(self, key: dict, seconds: float) -> dict:
        """The state after an epoch, as a dict of tensors and plain values (``read_checkpoint`` reads it)."""
        return {
            "key": key,
            "net": self.net.state_dict(),
            "optimizer": self.opt.state_dict(),
            "proxies": self.proxies.detach(),
            "rng": self.rng.bit_generator.state,
            "generator": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "recent": list(self.recent),
            "history": self.history,
            "best": self.best,
            "best_state": self.best_state,
            "best_epoch": self.best_epoch,
            "seconds": seconds,
        }

    def restore(self, saved: dict) -> None:
        """Go on from a state ``doc`` wrote."""
        self.net.load_state_dict(saved["net"])
        self.opt.load_state_dict(saved["optimizer"])
        with torch.no_grad():
            self.proxies.copy_(saved["proxies"])
        self.rng.bit_generator.state = saved["rng"]
        self.gen.set_state(saved["generator"])
        torch.set_rng_state(saved["torch_rng"])
        self.recent.extend(saved["recent"])
        self.history, self.best, self.best_state = saved["history"], saved["best"], saved["best_state"]
        self.best_epoch, self.before = saved["best_epoch"], saved["seconds"]

    def train_epoch(
        self, data: PaddedSet, cfg: TrainConfig, metric: list[int], turn: TurnColumns
    ) -> tuple[float, float]:
        """One pass over the training set's batches: the mean loss and the accuracy of the augmented
        batches (in training mode)."""
        self.net.train()
        total, count, correct = 0.0, 0, 0
        for x, m, a, y in batches(data, cfg.batch_size, self.rng, cfg.bucket):
            if len(y) < 2:  # BatchNorm needs two graphs' worth of statistics
                continue
            emb, logp = self.net(*augment(x, m, a, cfg, metric, self.gen, turn))
            loss = F.nll_loss(logp, y)
            if cfg.metric_weight > 0:
                cos = emb @ F.normalize(self.proxies, dim=-1).T
                loss = loss + cfg.metric_weight * F.cross_entropy(cfg.metric_scale * cos, y)
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
            total += float(loss.detach()) * len(y)
            count += len(y)
            correct += int((logp.detach().argmax(1) == y).sum())
        return total / max(count, 1), correct / max(count, 1)


def fit(
    net: GraphVPRNet,
    sets: dict[str, PaddedSet],
    cfg: TrainConfig,
    names: list[str],
    progress: bool = True,
    state: Path | None = None,
) -> tuple[list[dict[str, float]], int]:
    """Train ``net`` on ``sets["train"]`` (feature columns ``names``) until validation accuracy has not
    improved for ``cfg.patience`` epochs, and leave it with the weights of its best epoch, or with
    ``cfg.swa_epochs`` the mean of the last epochs' (``models/swa.py``). Returns the history (loss,
    training and validation accuracy per epoch, and ``seconds`` of training so far at its end; with
    averaging a last entry ``{"swa_epochs": n, "val_accuracy": ..., "seconds": ...}`` for the averaged
    weights) and the best epoch.

    A run whose mean training loss is not finite (NaN or inf: it diverged, and its weights with it) stops
    at that epoch, whose entry says ``"diverged": True``; the network is left with the best epoch before
    it, or with the weights it started from (best epoch -1) where there is none, and with
    ``cfg.swa_epochs`` too (nothing is averaged, and the history has no averaging entry). Nothing later
    could do better: the weights stay NaN.

    With ``state``, the state after each epoch that does not stop the run is written there, and a state
    already there of the same network, options and sets is gone on from: the same result as a run not
    interrupted (the random generators are restored with the weights), ``seconds`` counting the earlier
    time too."""
    t0 = time.perf_counter()
    metric = [i for i, n in enumerate(names) if n in METRIC_COLUMNS]
    turn = TurnColumns.of(names)
    proxies = torch.nn.Parameter(_initial_proxies(net, sets["train"], cfg))
    # fused: one kernel for every tensor's update (the default on a CPU loops over the ~60 tensors, and
    # took a third of a GSAP step; bench/training_speed.md)
    opt = torch.optim.Adam([*net.parameters(), proxies], lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    rng, gen = np.random.default_rng(cfg.seed), torch.Generator().manual_seed(cfg.seed)
    run = _Run(net, opt, proxies, rng, gen, deque(maxlen=max(cfg.swa_epochs, 1)))
    if state is not None:  # what a state must be of to be gone on from
        key = {"train_config": asdict(cfg), "model": net.config.to_json(), "names": list(names)}
        key["sets"] = _sets_digest(sets)
        if (saved := _read_state(state, key)) is not None:
            run.restore(saved)
    history, start = run.history, len(run.history)
    bar = tqdm(
        range(start, cfg.epochs), initial=start, total=cfg.epochs, desc="training", unit="epoch", disable=not progress
    )
    for epoch in bar:
        loss, train_acc = run.train_epoch(sets["train"], cfg, metric, turn)
        val_acc = _accuracy(net, sets["val"])
        # train_accuracy: of the augmented batches, in training mode
        record = {"epoch": epoch, "loss": loss, "train_accuracy": train_acc, "val_accuracy": val_acc}
        history.append(record | {"seconds": run.before + time.perf_counter() - t0})
        bar.set_postfix(loss=f"{loss:.3f}", val=f"{val_acc:.3f}")
        if not math.isfinite(loss):  # diverged: this epoch's weights are never the best, and the run ends
            history[-1]["diverged"] = True
            break
        if cfg.swa_epochs:
            run.recent.append({k: v.detach().clone() for k, v in net.state_dict().items()})
        if val_acc > run.best:
            run.best, run.best_epoch = val_acc, epoch
            run.best_state = {k: v.clone() for k, v in net.state_dict().items()}
        elif epoch - run.best_epoch >= cfg.patience:
            break
        if state is not None:  # an epoch that does not stop the run: where a resumed one goes on
            save_checkpoint(run.doc(key, run.before + time.perf_counter() - t0), state)
    bar.close()
    diverged = bool(history) and history[-1].get("diverged", False)
    if cfg.swa_epochs and not diverged:  # a diverged run is not averaged: it keeps its best state, as below
        net.load_state_dict(average_states(list(run.recent)))
        # the statistics of the batches as training saw them (augmented), as a run's own running ones are
        train_batches = batches(sets["train"], cfg.batch_size, run.rng, cfg.bucket)
        recompute_batchnorm(net, (augment(x, m, a, cfg, metric, run.gen, turn) for x, m, a, _ in train_batches))
        val_acc = _accuracy(net, sets["val"])
        history.append(
            {"swa_epochs": len(run.recent), "val_accuracy": val_acc, "seconds": run.before + time.perf_counter() - t0}
        )
        return history, run.best_epoch
    net.load_state_dict(run.best_state)
    return history, run.best_epoch


def _accuracy(net: GraphVPRNet, data: PaddedSet) -> float:
    """Place-class accuracy of ``net`` on a set, in eval mode."""
    _, logp = predict(net, data)
    return float((logp.argmax(1) == data.target).mean())


def evaluate(net: GraphVPRNet, sets: dict[str, PaddedSet], data: GraphSplit) -> dict[str, float]:
    """Test accuracy on places seen in training (NaN in the open-set setting), and Recall@K of the
    queries against the database (``GraphSplit.retrieval_parts``)."""
    test = sets["test"]
    _, logp = predict(net, test)
    known = test.target >= 0
    acc = float((logp.argmax(1)[known] == test.target[known]).mean()) if known.any() else float("nan")
    out = {"test_accuracy": acc, "test_graphs_with_unseen_place": int((~known).sum())}
    if data.setting == "open-set":
        db, q = (data.pad(idx) for idx in data.retrieval_parts())
    else:
        db, q = sets["train"], test
    db_emb, _ = predict(net, db)
    q_emb, _ = predict(net, q)
    return out | recall_at_k(q_emb, q.place, db_emb, db.place)


def _plot_curves(history: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(8, 3))
    ax[0].plot(ep, [h["loss"] for h in history])
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("training loss")
    ax[1].plot(ep, [h["val_accuracy"] for h in history])
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("validation accuracy")
    fig.tight_layout()
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)


#: ``vpr-train``'s flags for ``SplitConfig``'s name lists (comma-separated, may be repeated; default the config's).
SPLIT_FLAGS = {
    "train_cameras": "cross-view: training cameras",
    "test_cameras": "cross-view: test cameras",
    "train_conditions": "cross-condition: training conditions",
    "test_conditions": "cross-condition: test",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vpr-train",
        description="Train the graph place-recognition network "
        "on a graph dataset (vpr-graphs); writes OUT/checkpoint.pt, metrics.json, curves.png.",
    )
    p.add_argument(
        "graphs",
        type=graph_files,
        nargs="+",
        help="graph dataset (.npz) from vpr-graphs; several files train on several worlds, their places kept apart; "
        "A.npz+B.npz is one world's graphs from two label sources (for example two segmenters), its places shared",
    )
    p.add_argument("--out", type=Path, required=True, help="run folder to write")
    add_options(p, TrainConfig)
    p.add_argument("--setting", choices=SETTINGS, default="mixed", help="how train and test differ (section 4.3)")
    for name, text in SPLIT_FLAGS.items():
        p.add_argument("--" + name.replace("_", "-"), action="append", metavar="A,B", help=text)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        cfg = config_from_options(TrainConfig, args)
        lists = {name: tuple(v) for name in SPLIT_FLAGS if (v := comma_values(getattr(args, name)))}
        split_cfg = SplitConfig(setting=args.setting, seed=args.seed, **lists)
        ckpt = train(args.graphs, args.out, cfg, split_cfg, progress=not args.quiet)
    except (ValueError, FileNotFoundError) as exc:
        p.error(str(exc))
    m = read_checkpoint(ckpt)["metrics"]
    keys = ("test_accuracy", "recall@1", "recall@5", "chance", "best_epoch", "epochs_run", "diverged", "seconds")
    print(json.dumps({"checkpoint": str(ckpt), **{k: m[k] for k in keys}}))
    if m["diverged"]:
        kept = f"epoch {m['best_epoch']}'s weights" if m["best_epoch"] >= 0 else "the initial weights"
        print(
            f"vpr-train: training diverged in epoch {m['epochs_run'] - 1} (the loss is not finite); the checkpoint "
            f"holds {kept}. A smaller --lr (this run: {cfg.lr:g}) or --gsap-scores bounded may train.",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
