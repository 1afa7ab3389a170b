"""``vpr-train-seg``: train the semantic segmenter (``vpr.models.segnet``) on labelled RGB-D frames, so
that the runtime can label frames that come as RGB-D only.

    vpr-train-seg /tmp/segworld --out runs/seg --preset small --input rgb --epochs 18 --crop 256x192

``train_segmenter(dataset, out, config)`` writes ``OUT/checkpoint.pt`` (the best validation mIoU;
``vpr.models.seg_checkpoint``), ``OUT/metrics.json`` and ``OUT/predictions.png`` and returns the
checkpoint's path. This module holds the training loop and the command line; its steps are modules of
their own:

- ``seg_config``: ``SegTrainConfig``, the settings and the command-line options they make;
- ``seg_data``: ``load_frames``, every frame into memory once (rgb and labels uint8, depth uint16
  millimetres); ``validation_split``, whole sequences (one traversal seen by one camera) held out;
  ``class_weights``, inverse-square-root frequency weights of the cross-entropy;
- ``seg_input``: ``input_statistics`` and ``network_input``, the input transform, stored in the
  checkpoint; the runtime re-implements ``network_input`` from the checkpoint's (and the ONNX file's)
  ``input`` metadata;
- ``seg_augment``: ``augment``, crop, scale, flip and appearance change (colour jitter, strong
  darkening, fog from depth, noise, blur), so that the segmenter holds up at night and in fog;
- ``seg_metrics``: ``confusion``, ``iou_from_confusion``, ``summarise_confusions`` and
  ``evaluate_segmenter``, the metrics, numpy only; ``evaluate_segmenter`` scores any
  ``(rgb, depth) -> labels`` function, for instance the exported ONNX model through the runtime;
- ``seg_checkpoint``: ``load_segmenter`` and the checkpoint's format;
- ``seg_unfold``: ``unfold_segmenter``, an exported segmenter (``.onnx``, the shipped one for instance)
  made trainable again, so that ``--init`` can fine-tune it without its checkpoint.

``void`` (class 0) is left out of the loss and of the metrics by default (``SegTrainConfig.ignore_void``):
it marks unlabelled pixels (SYNTHIA's void and reserved ids, AirSim's misc); our simulator labels every
pixel and never writes it.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from collections.abc import Collection, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from vpr.models.config_cli import add_options, config_from_options
from vpr.models.seg_augment import augment
from vpr.models.seg_checkpoint import load_segmenter, save_segmenter
from vpr.models.seg_config import SegTrainConfig
from vpr.models.seg_data import FrameArrays, Split, class_weights, load_frames, require_labels, spread, validation_split
from vpr.models.seg_input import MAX_DEPTH, RGB_SCALE, input_statistics, network_input
from vpr.models.seg_metrics import confusion, mean_iou, score_predictions
from vpr.models.seg_unfold import unfold_segmenter
from vpr.models.segnet import STRIDE, SegNet, count_macs, count_parameters
from vpr.runtime.classes import CLASS_IDS, CLASS_NAMES, NUM_CLASSES, colorize
from vpr.runtime.readers import Dataset, open_frames
from vpr.runtime.readers.cli import add_filter_arguments, filter_values

PROG = "vpr-train-seg"
#: Target value of pixels left out of the loss.
IGNORE_INDEX = 255


#: Training frames the BatchNorm statistics of an exported segmenter are taken on (``unfold_segmenter``).
UNFOLD_FRAMES = 64


def _initial_weights(cfg: SegTrainConfig, data: FrameArrays, split: Split) -> dict[str, Any] | None:
    """The checkpoint ``cfg.init`` names (None without one), checked against the config's network: a
    vpr-train-seg checkpoint, or an exported segmenter (``.onnx``) made trainable by ``unfold_segmenter``
    on some of the training frames."""
    if cfg.init is None:
        return None
    if Path(cfg.init).suffix.lower() == ".onnx":
        shown = spread(split.train, data.condition, UNFOLD_FRAMES)
        net, ckpt = unfold_segmenter(cfg.init, [(data.rgb[i], data.depth(i)) for i in shown])
    else:
        net, ckpt = load_segmenter(cfg.init)
    if net.config.to_dict() != cfg.model_config().to_dict() or ckpt["input"]["channels"] != list(cfg.channels):
        raise ValueError(
            f"{cfg.init} is a {ckpt['train_config'].get('preset')!r} segmenter on {ckpt['input']['channels']} "
            f"input; this run trains {cfg.preset!r} on {list(cfg.channels)}: give the same --preset and --input"
        )
    return ckpt


def _input_record(
    data: FrameArrays, split: Split, cfg: SegTrainConfig, start: Mapping[str, Any] | None
) -> dict[str, Any]:
    """The checkpoint's ``input`` record (``network_input``'s ``norm``): the statistics of the training
    frames, or those of the checkpoint ``start`` (its weights were learnt on inputs normalised that way)."""
    w, h = data.size
    if start is not None:
        return dict(start["input"]) | {"height": h, "width": w}
    mean, std = input_statistics(data.rgb, data.depth_mm if cfg.input == "rgbd" else None, split.train)
    return {
        "channels": list(cfg.channels),
        "mean": mean,
        "std": std,
        "scale": RGB_SCALE,
        "max_depth": MAX_DEPTH,
        "height": h,
        "width": w,
    }


@torch.no_grad()
def _predict_arrays(
    net: SegNet, data: FrameArrays, idx: np.ndarray, norm: Mapping[str, Any], batch: int = 8
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(frame index, predicted labels)`` over ``idx``, in eval mode."""
    net.eval()
    depth_needed = len(norm["channels"]) == 4
    for s in range(0, len(idx), batch):
        part = idx[s : s + batch]
        x = np.stack([network_input(data.rgb[i], data.depth(i) if depth_needed else None, norm) for i in part])
        pred = net(torch.from_numpy(x)).argmax(1).numpy().astype(np.uint8)
        yield from zip(part, pred, strict=True)


def _evaluate_arrays(
    net: SegNet, data: FrameArrays, idx: np.ndarray, norm: Mapping[str, Any], ignore: Collection[int]
) -> dict[str, Any]:
    predictions = ((data.condition[i], pred, data.labels[i]) for i, pred in _predict_arrays(net, data, idx, norm))
    return score_predictions(predictions, ignore, NUM_CLASSES)


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(total - warmup, 1)
    return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def _batch(
    data: FrameArrays,
    idx: np.ndarray,
    cfg: SegTrainConfig,
    norm: Mapping[str, Any],
    ignore: Collection[int],
    rng: np.random.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    xs, ys = [], []
    size = (cfg.crop_width, cfg.crop_height)
    with_depth = len(cfg.channels) == 4
    for i in idx:
        rgb, depth, labels = augment(data.rgb[i], data.depth_mm[i], data.labels[i], size, rng, cfg.augment)
        xs.append(network_input(rgb, depth if with_depth else None, norm))
        y = labels.astype(np.int64)
        for c in ignore:
            y[labels == c] = IGNORE_INDEX
        ys.append(y)
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys))


# ======================================================================== training
def train_segmenter(
    dataset: str | Path | Dataset | Sequence[str | Path | Dataset],
    out: str | Path,
    config: SegTrainConfig | None = None,
    conditions: Collection[str] | None = None,
    cameras: Collection[str] | None = None,
    sequences: Collection[str] | None = None,
    progress: bool = True,
    every: int = 1,
) -> Path:
    """Train a segmenter on the labelled frames of ``dataset`` (a folder any reader knows, or a
    ``Dataset``; several are joined as worlds of their own, their sequences named ``w0/...``, ``w1/...``),
    optionally narrowed by condition, camera and sequence and thinned to every ``every``-th frame of
    each sequence and camera (frames are held in memory: 0.46 MB each at 320x240); write ``out/checkpoint.pt``,
    ``out/metrics.json`` and ``out/predictions.png``; return the checkpoint's path.

    Raises ``ValueError`` for a dataset without label images, frames whose size is not a multiple of 16
    or smaller than the crop, and a split that leaves nothing to train or validate.
    """
    cfg = config or SegTrainConfig()
    t0 = time.perf_counter()
    out = Path(out)
    ds = open_frames(dataset, conditions, cameras, sequences)
    if every > 1:
        ds = ds.every(every, stagger=True)
    require_labels(ds)
    w, h = ds.records[0].size or (None, None)
    if w is not None and h is not None:
        _check_size(w, h, cfg, ds.root)
    split = validation_split(
        [r.meta.sequence for r in ds.records],
        [r.meta.camera for r in ds.records],
        [r.meta.condition for r in ds.records],
        cfg.val_sequences,
        cfg.val_fraction,
        cfg.seed,
    )
    if len(split.train) < 2:
        raise ValueError(f"only {len(split.train)} training frame(s) after the split ({split.rule}); need 2 or more")
    data = load_frames(ds, progress=progress)
    w, h = data.size
    _check_size(w, h, cfg, ds.root)
    ignore = (CLASS_IDS["void"],) if cfg.ignore_void else ()
    start = _initial_weights(cfg, data, split)
    norm = _input_record(data, split, cfg, start)
    weights = (
        class_weights(data.labels, NUM_CLASSES, ignore, idx=split.train)
        if cfg.class_weighting == "inverse-sqrt"
        else np.ones(NUM_CLASSES, np.float32)
    )
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        net, history, best_epoch, seconds = _fit(data, split, cfg, norm, ignore, weights, progress, start)
        val = _evaluate_arrays(net, data, split.val, norm, ignore)
        macs = count_macs(net, h, w)
        out.mkdir(parents=True, exist_ok=True)
        shown = spread(split.val, data.condition, 8, per_condition=2)
        plot_predictions(net, data, shown, norm, out / "predictions.png", ignore)
    finally:
        torch.set_num_threads(previous_threads)
    metrics: dict[str, Any] = {
        "val_miou": val["miou"],
        "val_pixel_accuracy": val["pixel_accuracy"],
        "per_class_iou": val["per_class_iou"],
        "per_condition": val["per_condition"],
        "ignored_classes": [CLASS_NAMES[c] for c in ignore],
        "val_frames": len(split.val),
        "train_frames": len(split.train),
        "val_rule": split.rule,
        "val_units": list(split.val_units),
        "best_epoch": best_epoch,
        "epochs_run": len(history),
        "seconds": seconds,
        "total_seconds": time.perf_counter() - t0,
        "parameters": count_parameters(net),
        "macs": macs,
        "class_weights": [float(v) for v in weights],
    }
    metrics = json.loads(json.dumps(metrics))  # plain types only (weights_only loading)
    ckpt_path = save_segmenter(out / "checkpoint.pt", net, cfg, norm, metrics)
    (out / "metrics.json").write_text(
        json.dumps({"metrics": metrics, "history": history, "train_config": cfg.to_dict()}, indent=2) + "\n"
    )
    return ckpt_path


def _check_size(w: int, h: int, cfg: SegTrainConfig, root: Path) -> None:
    if w % STRIDE or h % STRIDE:
        raise ValueError(
            f"{root}: frames are {w}x{h}; the segmenter needs a width and height that are multiples of {STRIDE}"
        )
    if cfg.crop_width > w or cfg.crop_height > h:
        raise ValueError(
            f"crop {cfg.crop_width}x{cfg.crop_height} is larger than the frames of {root} ({w}x{h}, width x height)"
        )


def _fit(
    data: FrameArrays,
    split: Split,
    cfg: SegTrainConfig,
    norm: Mapping[str, Any],
    ignore: Collection[int],
    weights: np.ndarray,
    progress: bool,
    start: Mapping[str, Any] | None = None,
) -> tuple[SegNet, list[dict[str, Any]], int, float]:
    """The training loop (from the weights of the checkpoint ``start`` if given); returns the network
    with the best validation mIoU loaded, the history, the best epoch and the seconds it took."""
    torch.manual_seed(cfg.seed)
    net = SegNet(cfg.model_config())
    if start is not None:
        net.load_state_dict(start["state_dict"])
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    batch = min(cfg.batch_size, len(split.train))
    steps_per_epoch = len(split.train) // batch
    total = steps_per_epoch * cfg.epochs
    warmup = max(1, round(cfg.warmup * total))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: _lr_factor(step, total, warmup))
    w = torch.from_numpy(weights)
    probe = spread(split.val, data.condition, cfg.val_frames)
    history: list[dict[str, Any]] = []
    best, best_state, best_epoch, stale = -1.0, None, -1, 0
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc="training", unit="step", disable=not progress)
    for epoch in range(cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(split.train)
        net.train()
        loss_sum = 0.0
        for s in range(steps_per_epoch):
            x, y = _batch(data, order[s * batch : (s + 1) * batch], cfg, norm, ignore, rng)
            bar.update(1)
            if not (y != IGNORE_INDEX).any():  # every pixel ignored: no loss to take
                continue
            loss = F.cross_entropy(net(x), y, weight=w, ignore_index=IGNORE_INDEX)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            loss_sum += float(loss.detach())
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}", best=f"{max(best, 0.0):.3f}")
        record: dict[str, Any] = {"epoch": epoch, "loss": loss_sum / max(steps_per_epoch, 1)}
        history.append(record)
        if (epoch + 1) % cfg.eval_every == 0 or epoch == cfg.epochs - 1:
            m = _evaluate_arrays(net, data, probe, norm, ignore)
            record["val_miou"] = m["miou"]
            record["val_pixel_accuracy"] = m["pixel_accuracy"]
            record["val_miou_per_condition"] = {k: v["miou"] for k, v in m["per_condition"].items()}
            miou = m["miou"] if m["miou"] is not None else 0.0
            if miou > best:
                best, best_epoch, stale = miou, epoch, 0
                best_state = copy.deepcopy(net.state_dict())
            else:
                stale += 1
            if cfg.patience and stale >= cfg.patience:
                break
    bar.close()
    assert best_state is not None
    net.load_state_dict(best_state)
    return net.eval(), history, best_epoch, time.perf_counter() - t0


def plot_predictions(
    net: SegNet,
    data: FrameArrays,
    idx: np.ndarray,
    norm: Mapping[str, Any],
    path: str | Path,
    ignore: Collection[int] = (0,),
) -> Path:
    """A PNG with one row per frame of ``idx``: RGB | ground truth | prediction (class colours), each
    prediction titled with its frame's mIoU (``ignore`` left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    rows = list(_predict_arrays(net, data, idx, norm))
    fig, axes = plt.subplots(len(rows), 3, figsize=(9, 2.3 * len(rows)), squeeze=False)
    for r, (i, pred) in enumerate(rows):
        gt = data.labels[i]
        miou = mean_iou(confusion(pred, gt, NUM_CLASSES, ignore), ignore)
        images = (data.rgb[i], colorize(gt), colorize(pred))
        titles = (
            f"{data.condition[i]}  {data.camera[i]}  #{data.index[i]}",
            "ground truth",
            f"prediction (mIoU {miou:.2f})",
        )
        for ax, image, title in zip(axes[r], images, titles, strict=True):
            ax.imshow(image, interpolation="nearest")
            ax.set_title(title, fontsize=8)
            ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)
    return path


# ======================================================================== CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Train the semantic segmenter (RGB or RGB-D in, our 18 classes out) on a labelled dataset; "
        "writes OUT/checkpoint.pt (best validation mIoU), metrics.json and predictions.png. Export it with "
        "vpr-export.",
    )
    p.add_argument(
        "dataset",
        type=Path,
        nargs="+",
        help="dataset folder with label images (any format the readers know); several folders train on "
        "several worlds (their sequences named w0/..., w1/...)",
    )
    p.add_argument(
        "--every", type=int, default=1, help="train on every N-th frame of each sequence and camera (memory)"
    )
    p.add_argument("--out", type=Path, required=True, help="run folder to write")
    add_options(p, SegTrainConfig)
    add_filter_arguments(p, lead="train on these")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vpr-train-seg``: prints one JSON line (checkpoint, mIoU, per condition); returns 0,
    or 2 after printing ``vpr-train-seg: error: <message>``."""
    p = build_parser()
    args = p.parse_args(sys.argv[1:] if argv is None else list(argv))
    try:
        cfg = config_from_options(SegTrainConfig, args)
        if args.every < 1:
            raise ValueError(f"--every must be at least 1, got {args.every}")
        ckpt = train_segmenter(
            args.dataset, args.out, cfg, *filter_values(args), progress=not args.quiet, every=args.every
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    m = json.loads((ckpt.parent / "metrics.json").read_text())["metrics"]
    summary = {
        "checkpoint": str(ckpt),
        "val_miou": m["val_miou"],
        "val_pixel_accuracy": m["val_pixel_accuracy"],
        "val_miou_per_condition": {k: v["miou"] for k, v in m["per_condition"].items()},
        "best_epoch": m["best_epoch"],
        "seconds": round(m["seconds"], 1),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
