"""The segmenter's training config (``vpr.models.seg_config``) and the command-line options made from a
config dataclass (``vpr.models.config_cli``)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace

import pytest

pytest.importorskip("torch")

from vpr.models.config_cli import add_options, config_from_options, option
from vpr.models.seg_augment import NO_AUGMENT
from vpr.models.seg_config import SegTrainConfig
from vpr.models.train_seg import build_parser
from vpr.runtime.classes import NUM_CLASSES


def test_train_config_checks_and_round_trip():
    with pytest.raises(ValueError, match="unknown input 'rgbx'; valid: rgb, rgbd"):
        SegTrainConfig(input="rgbx")
    with pytest.raises(ValueError, match="unknown segmenter preset 'big'; valid: tiny, small"):
        SegTrainConfig(preset="big")
    with pytest.raises(ValueError, match="unknown class weighting 'log'; valid: inverse-sqrt, none"):
        SegTrainConfig(class_weighting="log")
    with pytest.raises(ValueError, match="crop_width must be a positive multiple of 16"):
        SegTrainConfig(crop_width=100)
    cfg = SegTrainConfig(preset="tiny", crop_width=128, crop_height=96, val_sequences=("a/b",), input="rgbd")
    assert SegTrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown training config fields crop"):
        SegTrainConfig.from_dict(cfg.to_dict() | {"crop": 3})
    assert cfg.model_config().in_channels == 4 and cfg.model_config().num_classes == NUM_CLASSES


def _pair(text: str) -> tuple[int, int]:
    w, h = text.split("x")
    return int(w), int(h)


@dataclass(frozen=True)
class Toy:
    name: str = field(default="a", metadata=option(choices=("a", "b"), help="the name"))
    count: int = field(default=3, metadata=option(help="how many"))
    hidden: float = 0.5
    size_w: int = field(
        default=4,
        metadata=option(flag="--size", fields=("size_w", "size_h"), type=_pair, metavar="WxH", help="(%(default)s)"),
    )
    size_h: int = 5
    loud: bool = field(default=False, metadata=option(flag="--loud", const=True, help="louder"))
    tags: tuple[str, ...] = field(default=(), metadata=option(append=True, convert=lambda v: tuple(v or ()), help="t"))


def test_options_come_from_the_dataclass_fields_in_their_order():
    p = argparse.ArgumentParser()
    add_options(p, Toy)
    assert [a.option_strings[0] for a in p._actions[1:]] == ["--name", "--count", "--size", "--loud", "--tags"]
    assert config_from_options(Toy, p.parse_args([])) == Toy()
    given = p.parse_args(["--name", "b", "--count", "7", "--size", "8x9", "--loud", "--tags", "x", "--tags", "y"])
    assert config_from_options(Toy, given) == Toy("b", 7, 0.5, 8, 9, True, ("x", "y"))
    assert "(4x5)" in p.format_help()  # a several-field option's default is its fields' joined
    with pytest.raises(SystemExit):
        p.parse_args(["--name", "c"])


def test_the_training_options_are_the_config_fields():
    p = build_parser()
    flags = [a.option_strings[0] for a in p._actions if a.option_strings][1:]
    assert flags == [
        "--every",
        "--out",
        "--preset",
        "--input",
        "--epochs",
        "--batch-size",
        "--lr",
        "--weight-decay",
        "--crop",
        "--seed",
        "--init",
        "--val-sequences",
        "--val-fraction",
        "--val-frames",
        "--eval-every",
        "--patience",
        "--threads",
        "--keep-void",
        "--no-class-weights",
        "--no-augment",
        "--condition",
        "--camera",
        "--sequence",
        "--quiet",
    ]
    assert config_from_options(SegTrainConfig, p.parse_args(["w", "--out", "o"])) == SegTrainConfig()
    args = ["w", "--out", "o", "--crop", "128x96", "--keep-void", "--no-class-weights", "--no-augment"]
    args += ["--val-sequences", "a,b", "--val-sequences", "c", "--init", "runs/base/checkpoint.pt", "--lr", "0.1"]
    expected = replace(
        SegTrainConfig(),
        crop_width=128,
        crop_height=96,
        ignore_void=False,
        class_weighting="none",
        augment=NO_AUGMENT,
        val_sequences=("a", "b", "c"),
        init="runs/base/checkpoint.pt",
        lr=0.1,
    )
    assert config_from_options(SegTrainConfig, p.parse_args(args)) == expected
