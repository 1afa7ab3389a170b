r"""The semantic segmenter: a MobileNetV2-style encoder and a light FPN decoder, RGB or RGB-D in,
per-pixel logits of our class table (``vpr.runtime.classes``) out, at the input's full resolution.

The encoder is a 3x3 stride-2 stem followed by stages of inverted residual blocks (MobileNetV2,
Sandler et al. 2018); a block with expansion :math:`t`, stride :math:`s` and input :math:`x` computes

.. math::
    h = \delta(\mathrm{BN}(W_e x)), \quad
    h' = \delta(\mathrm{BN}(D_s * h)), \quad
    y = \mathrm{BN}(W_p h') + [s = 1 \wedge C_{in} = C_{out}]\, x

with :math:`W_e` a 1x1 expansion to :math:`t C_{in}` channels (left out when :math:`t = 1`),
:math:`D_s` a depthwise 3x3 convolution of stride :math:`s`, :math:`W_p` a linear 1x1 projection and
:math:`\delta` ReLU6. The stages leave the encoder at output strides 2, 4, 8 and 16.

The decoder gates the stride-16 features with a global-context vector (LR-ASPP, Howard et al. 2019:
:math:`p_{16} = \mathrm{ReLU}(\mathrm{BN}(W_{16} c_{16})) \odot \sigma(W_g\, \mathrm{avg}(c_{16}))`),
then, FPN-style, upsamples bilinearly to stride 8 and 4, adding a 1x1 lateral projection of the encoder
features of that stride and refining with a depthwise-separable 3x3 convolution. A 1x1 classifier at
stride 4 gives the logits, upsampled bilinearly (``align_corners=False``) to the input size.

Trained from scratch (``vpr.models.train_seg``); exported to ONNX by ``vpr.export.segmenter``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from vpr.runtime.classes import NUM_CLASSES

#: Height and width of an input must be multiples of this (the encoder's deepest output stride).
STRIDE = 16

#: One encoder stage: (expansion t, output channels before the width multiplier, blocks, stride of
#: the first block).
Stage = tuple[int, int, int, int]


def _divisible(channels: float, divisor: int = 8) -> int:
    """``channels`` rounded to the nearest multiple of ``divisor``, never below ``divisor`` and never
    more than 10% below ``channels`` (MobileNet's ``_make_divisible``)."""
    out = max(divisor, int(channels + divisor / 2) // divisor * divisor)
    if out < 0.9 * channels:
        out += divisor
    return out


@dataclass(frozen=True)
class SegConfig:
    """The segmenter's architecture.

    ``stages`` are MobileNetV2 rows ``(t, c, n, s)``; channel counts (and ``stem_channels``) are scaled
    by ``width`` and rounded to multiples of 8. The stem has stride 2 and the stage strides must bring
    the total to 16, passing through strides 4 and 8 (the decoder's skips). ``decoder_channels`` is the
    width of every decoder level; ``context`` switches the global-context gate at stride 16.
    """

    num_classes: int = NUM_CLASSES
    in_channels: int = 3
    width: float = 1.0
    stem_channels: int = 16
    stages: tuple[Stage, ...] = ((1, 16, 1, 1), (4, 24, 2, 2), (4, 32, 3, 2), (4, 64, 3, 2), (4, 96, 2, 1))
    decoder_channels: int = 64
    context: bool = True

    def __post_init__(self) -> None:
        if self.num_classes < 2:
            raise ValueError(f"num_classes must be at least 2, got {self.num_classes}")
        if self.in_channels not in (3, 4):
            raise ValueError(f"in_channels must be 3 (RGB) or 4 (RGB + depth), got {self.in_channels}")
        if not self.width > 0:
            raise ValueError(f"width multiplier must be positive, got {self.width}")
        if self.stem_channels < 1 or self.decoder_channels < 8:
            raise ValueError(
                f"stem_channels must be positive and decoder_channels at least 8, got "
                f"{self.stem_channels} and {self.decoder_channels}"
            )
        stride, seen = 2, {2}
        for k, stage in enumerate(self.stages):
            if len(stage) != 4:
                raise ValueError(f"stage {k} must be (expansion, channels, blocks, stride), got {stage!r}")
            t, c, n, s = stage
            if t < 1 or c < 1 or n < 1 or s not in (1, 2):
                raise ValueError(
                    f"stage {k} {stage!r}: expansion, channels and blocks must be positive and the stride 1 or 2"
                )
            stride *= s
            seen.add(stride)
        if stride != STRIDE or not {4, 8} <= seen:
            raise ValueError(
                f"the stage strides must take the encoder through output strides 4 and 8 to {STRIDE} "
                f"(the stem gives 2), got a final stride of {stride} from {self.stages!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready types (stages as lists), as stored in checkpoints."""
        d = asdict(self)
        d["stages"] = [list(s) for s in self.stages]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SegConfig:
        """The inverse of ``to_dict``; unknown keys raise ``ValueError`` naming the known ones."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown SegConfig fields {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        d = dict(d)
        if "stages" in d:
            d["stages"] = tuple(tuple(int(v) for v in s) for s in d["stages"])
        return cls(**d)


#: Named architectures. ``small`` is the shipped one (about 0.45 GFLOPs and 0.3 M parameters at
#: 320x240); ``tiny`` is for tests.
SEG_PRESETS: dict[str, SegConfig] = {
    "tiny": SegConfig(
        width=0.5,
        stem_channels=8,
        stages=((1, 16, 1, 1), (3, 24, 1, 2), (3, 32, 1, 2), (3, 64, 1, 2)),
        decoder_channels=16,
    ),
    "small": SegConfig(),
}


def seg_preset(name: str, **overrides: Any) -> SegConfig:
    """The preset ``name`` with fields replaced by ``overrides`` (e.g. ``in_channels=4``)."""
    if name not in SEG_PRESETS:
        raise ValueError(f"unknown segmenter preset {name!r}; valid: {', '.join(SEG_PRESETS)}")
    return replace(SEG_PRESETS[name], **overrides)


class ConvBNAct(nn.Sequential):
    """Convolution (no bias), BatchNorm, then ReLU6 unless ``act`` is False."""

    def __init__(self, cin: int, cout: int, kernel: int = 1, stride: int = 1, groups: int = 1, act: bool = True):
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cout, kernel, stride, kernel // 2, groups=groups, bias=False),
            nn.BatchNorm2d(cout),
        ]
        if act:
            layers.append(nn.ReLU6(inplace=True))
        super().__init__(*layers)


class InvertedResidual(nn.Module):
    """MobileNetV2's block (module docstring): 1x1 expansion, depthwise 3x3, linear 1x1 projection,
    with an identity shortcut when the stride is 1 and the channel counts agree.

    Args:
        cin: input channels.
        cout: output channels.
        stride: of the depthwise convolution, 1 or 2.
        expansion: hidden channels are ``expansion * cin``; 1 leaves the expansion out.

    Shapes:
        ``[B, cin, H, W] -> [B, cout, H / stride, W / stride]`` (``H``, ``W`` even when the stride is 2).
    """

    def __init__(self, cin: int, cout: int, stride: int, expansion: int) -> None:
        super().__init__()
        hidden = cin * expansion
        layers: list[nn.Module] = []
        if expansion != 1:
            layers.append(ConvBNAct(cin, hidden, 1))
        layers += [ConvBNAct(hidden, hidden, 3, stride, groups=hidden), ConvBNAct(hidden, cout, 1, act=False)]
        self.body = nn.Sequential(*layers)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.body(x)
        return x + y if self.residual else y


class Encoder(nn.Module):
    """The stem and the inverted-residual stages of a ``SegConfig``.

    Args:
        config: the architecture; ``in_channels``, ``width``, ``stem_channels`` and ``stages`` are used.

    Shapes:
        ``[B, in_channels, H, W]`` -> ``{4: [B, C4, H/4, W/4], 8: [B, C8, H/8, W/8],
        16: [B, C16, H/16, W/16]}``, the last output at each stride (``channels[stride]`` gives ``C``).
    """

    def __init__(self, config: SegConfig) -> None:
        super().__init__()
        c = _divisible(config.stem_channels * config.width)
        self.stem = ConvBNAct(config.in_channels, c, 3, 2)
        blocks: list[nn.Module] = []
        self.taps: dict[int, int] = {}  # output stride -> index of the last block at that stride
        self.channels: dict[int, int] = {}
        stride = 2
        for t, ch, n, s in config.stages:
            cout = _divisible(ch * config.width)
            for i in range(n):
                blocks.append(InvertedResidual(c, cout, s if i == 0 else 1, t))
                c = cout
            stride *= s
            self.taps[stride] = len(blocks) - 1
            self.channels[stride] = cout
        self.blocks = nn.ModuleList(blocks)
        self._emit = {i: s for s, i in self.taps.items() if s in (4, 8, 16)}

    def forward(self, x: torch.Tensor) -> dict[int, torch.Tensor]:
        x = self.stem(x)
        out: dict[int, torch.Tensor] = {}
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in self._emit:
                out[self._emit[i]] = x
        return out


class _Refine(nn.Sequential):
    """Depthwise 3x3 then pointwise 1x1, each with BatchNorm and ReLU."""

    def __init__(self, channels: int) -> None:
        super().__init__(
            nn.Conv2d(channels, channels, 3, 1, 1, groups=channels, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )


class Decoder(nn.Module):
    """The global-context gate at stride 16 and the FPN path down to stride 4 (module docstring).

    Args:
        channels: encoder channels at strides 4, 8 and 16 (``Encoder.channels``).
        width: decoder channels.
        num_classes: classifier outputs.
        context: use the global-context gate.

    Shapes:
        ``{4: [B, C4, H/4, W/4], 8: ..., 16: ...} -> [B, num_classes, H/4, W/4]``.
    """

    def __init__(self, channels: dict[int, int], width: int, num_classes: int, context: bool) -> None:
        super().__init__()
        self.top = nn.Sequential(nn.Conv2d(channels[16], width, 1, bias=False), nn.BatchNorm2d(width), nn.ReLU())
        self.gate = (
            nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(channels[16], width, 1), nn.Sigmoid()) if context else None
        )
        self.lateral8 = nn.Sequential(nn.Conv2d(channels[8], width, 1, bias=False), nn.BatchNorm2d(width))
        self.lateral4 = nn.Sequential(nn.Conv2d(channels[4], width, 1, bias=False), nn.BatchNorm2d(width))
        self.refine8 = _Refine(width)
        self.refine4 = _Refine(width)
        self.classifier = nn.Conv2d(width, num_classes, 1)

    def forward(self, feats: dict[int, torch.Tensor]) -> torch.Tensor:
        c4, c8, c16 = feats[4], feats[8], feats[16]
        p = self.top(c16)
        if self.gate is not None:
            p = p * self.gate(c16)
        p = F.interpolate(p, size=c8.shape[-2:], mode="bilinear", align_corners=False) + self.lateral8(c8)
        p = self.refine8(p)
        p = F.interpolate(p, size=c4.shape[-2:], mode="bilinear", align_corners=False) + self.lateral4(c4)
        p = self.refine4(p)
        return self.classifier(p)


class SegNet(nn.Module):
    """The segmenter (module docstring): normalised image in, logits of every class at every pixel out.

    Args:
        config: the architecture (``SEG_PRESETS`` or a ``SegConfig``).

    Shapes:
        ``image [B, in_channels, H, W]`` float32, already normalised (``vpr.models.seg_input.network_input``),
        ``H`` and ``W`` multiples of 16 -> ``logits [B, num_classes, H, W]`` float32. Output channel
        ``k`` is class id ``k`` of ``vpr.runtime.classes``.
    """

    def __init__(self, config: SegConfig | None = None) -> None:
        super().__init__()
        self.config = config or SegConfig()
        self.encoder = Encoder(self.config)
        self.decoder = Decoder(
            self.encoder.channels, self.config.decoder_channels, self.config.num_classes, self.config.context
        )
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        for m in self.modules():  # residual branches start as identities (zero-gamma projection)
            if isinstance(m, InvertedResidual) and m.residual:
                nn.init.zeros_(m.body[-1][1].weight)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.shape[1] != self.config.in_channels:
            raise ValueError(
                f"expected an image batch [B, {self.config.in_channels}, H, W], got shape {tuple(image.shape)}"
            )
        h, w = image.shape[-2], image.shape[-1]
        if h % STRIDE or w % STRIDE:
            raise ValueError(f"image height and width must be multiples of {STRIDE}, got {h}x{w} (H x W)")
        logits = self.decoder(self.encoder(image))
        return F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)


def count_parameters(net: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in net.parameters() if p.requires_grad)


@torch.no_grad()
def count_macs(net: SegNet, height: int, width: int) -> int:
    """Multiply-accumulates of the convolutions for one ``height x width`` image (BatchNorm, activations
    and resizes left out; FLOPs are about twice this)."""
    total = 0

    def hook(module: nn.Module, _inputs: tuple, output: torch.Tensor) -> None:
        nonlocal total
        assert isinstance(module, nn.Conv2d)
        k = module.kernel_size[0] * module.kernel_size[1] * module.in_channels // module.groups
        total += output.numel() * k

    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, nn.Conv2d)]
    was_training = net.training
    try:
        net.eval()
        net(torch.zeros(1, net.config.in_channels, height, width))
    finally:
        for h in handles:
            h.remove()
        net.train(was_training)
    return total


__all__ = [
    "SEG_PRESETS",
    "STRIDE",
    "Decoder",
    "Encoder",
    "InvertedResidual",
    "SegConfig",
    "SegNet",
    "count_macs",
    "count_parameters",
    "seg_preset",
]
