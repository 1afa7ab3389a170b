"""How ``vpr-train-seg`` trains: ``SegTrainConfig``, each field written once with its default and, for
those on the command line, its option and help text (``field(metadata=option(...))``, from
``vpr.models.config_cli``); the augmentation's own settings are ``vpr.models.seg_augment.AugmentConfig``."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from vpr.models.config_cli import check_choices, option
from vpr.models.seg_augment import NO_AUGMENT, AugmentConfig
from vpr.models.seg_input import INPUTS
from vpr.models.segnet import SEG_PRESETS, STRIDE, SegConfig, seg_preset
from vpr.runtime.classes import NUM_CLASSES
from vpr.runtime.readers.cli import comma_values

CLASS_WEIGHTINGS = ("inverse-sqrt", "none")


def crop_size(text: str) -> tuple[int, int]:
    """``"256x192"`` -> ``(256, 192)``; ``argparse.ArgumentTypeError`` for anything else."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 256x192, got {text!r}") from None
    return w, h


def _path_text(text: str) -> str:
    return str(Path(text))


def _sequence_names(option_values: list[str] | None) -> tuple[str, ...]:
    return tuple(comma_values(option_values) or ())


@dataclass(frozen=True)
class SegTrainConfig:
    """How ``train_segmenter`` trains.

    ``preset`` names the architecture (``SEG_PRESETS``); ``input`` the channels (``INPUTS``). Every epoch
    shows each training frame once, as a random ``crop_width x crop_height`` crop (multiples of 16, at
    most the frame size). AdamW with linear warm-up over the first ``warmup`` fraction of the steps,
    then a cosine decay to 0. Validation (``validation_split``): ``val_sequences`` or the automatic
    choice; during training every ``eval_every`` epochs on at most ``val_frames`` validation frames
    (spread evenly over each condition), at the end on all of them with the best weights. ``patience``
    > 0 stops after that many evaluations without a better mIoU. ``threads`` is torch's thread count.
    ``init``, for fine-tuning: start from this vpr-train-seg checkpoint's weights (or an exported
    segmenter's, ``vpr.models.seg_unfold``) and keep its input normalisation; its architecture and input
    must be this config's.
    """

    preset: str = field(
        default="small", metadata=option(choices=tuple(SEG_PRESETS), help="network size (small is shipped)")
    )
    input: str = field(default="rgb", metadata=option(choices=tuple(INPUTS), help="rgb, or rgbd (RGB + depth channel)"))
    epochs: int = field(default=18, metadata=option(help="passes over the training frames"))
    batch_size: int = field(default=16, metadata=option(help="crops per step"))
    lr: float = field(default=2e-3, metadata=option(help="peak AdamW learning rate (cosine decay)"))
    weight_decay: float = field(default=1e-4, metadata=option(help="AdamW weight decay"))
    warmup: float = 0.03
    crop_width: int = field(
        default=256,
        metadata=option(
            flag="--crop",
            fields=("crop_width", "crop_height"),
            type=crop_size,
            metavar="WxH",
            help="training crop, width x height, multiples of 16 (default %(default)s)",
        ),
    )
    crop_height: int = 192  # --crop sets it with crop_width
    seed: int = field(default=0, metadata=option(help="seed of the weights, batches and augmentation"))
    init: str | None = field(
        default=None,
        metadata=option(
            type=_path_text,
            help="fine-tune: start from this vpr-train-seg checkpoint or vpr-export-ed segmenter (.onnx, the "
            "shipped one for instance; same --preset and --input; keeps its normalisation)",
        ),
    )
    val_sequences: tuple[str, ...] = field(
        default=(),
        metadata=option(
            append=True,
            convert=_sequence_names,
            metavar="A,B",
            help="hold out these sequence/camera units (or whole sequences) for validation; default: one unit "
            "per condition",
        ),
    )
    val_fraction: float = field(
        default=0.2,
        metadata=option(
            help="share held out when no condition has two sequence/camera units (units, or the last frames "
            "of a single one)",
        ),
    )
    val_frames: int = field(
        default=200,
        metadata=option(help="validation frames scored at each evaluation during training (the final score uses all)"),
    )
    eval_every: int = field(default=1, metadata=option(help="evaluate every this many epochs"))
    patience: int = field(default=0, metadata=option(help="stop after this many evaluations without gain"))
    threads: int = field(default=2, metadata=option(help="torch threads"))
    ignore_void: bool = field(
        default=True,
        metadata=option(flag="--keep-void", const=False, help="train and score class 0 (void) like any other class"),
    )
    class_weighting: str = field(
        default="inverse-sqrt",
        metadata=option(flag="--no-class-weights", const="none", help="plain cross-entropy (no frequency weights)"),
    )
    augment: AugmentConfig = field(
        default_factory=AugmentConfig,
        metadata=option(
            flag="--no-augment",
            const=NO_AUGMENT,
            help="crops only: no scaling, mirroring or appearance change",
        ),
    )

    def __post_init__(self) -> None:
        check_choices(
            ("segmenter preset", self.preset, SEG_PRESETS),
            ("input", self.input, INPUTS),
            ("class weighting", self.class_weighting, CLASS_WEIGHTINGS),
        )
        for name in ("epochs", "batch_size", "val_frames", "eval_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be at least 2 (BatchNorm), got {self.batch_size}")
        if self.patience < 0:
            raise ValueError(f"patience must be >= 0 (0: no early stop), got {self.patience}")
        if not (self.lr > 0 and self.weight_decay >= 0 and 0 <= self.warmup < 1):
            raise ValueError("lr must be positive, weight_decay >= 0 and warmup in [0, 1)")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("crop_width", "crop_height"):
            v = getattr(self, name)
            if v < STRIDE or v % STRIDE:
                raise ValueError(f"{name} must be a positive multiple of {STRIDE}, got {v}")

    @property
    def channels(self) -> tuple[str, ...]:
        return INPUTS[self.input]

    def model_config(self) -> SegConfig:
        return seg_preset(self.preset, in_channels=len(self.channels), num_classes=NUM_CLASSES)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (tuples as lists), as stored in the checkpoint."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SegTrainConfig:
        """The inverse of ``to_dict``; unknown keys raise ``ValueError`` naming the known ones."""
        known = {f.name for f in fields(cls)} | {f.name for f in fields(AugmentConfig)}
        unknown = sorted((set(d) | set(d.get("augment", {}))) - known)
        if unknown:
            raise ValueError(f"unknown training config fields {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        d = dict(d)
        aug = d.pop("augment", {})
        d["val_sequences"] = tuple(d.get("val_sequences", ()))
        return cls(**d, augment=AugmentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in aug.items()}))
