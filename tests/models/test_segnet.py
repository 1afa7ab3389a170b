"""The segmenter network: full-resolution logits, config checks, the size budget of the shipped preset."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from vpr.models.segnet import (  # noqa: E402
    SEG_PRESETS,
    SegConfig,
    SegNet,
    count_macs,
    count_parameters,
    seg_preset,
)
from vpr.runtime.classes import NUM_CLASSES  # noqa: E402


@pytest.mark.parametrize(("preset", "channels", "h", "w"), [("tiny", 3, 240, 320), ("tiny", 4, 64, 96)])
def test_logits_come_at_the_input_resolution(preset, channels, h, w):
    torch.manual_seed(0)
    net = SegNet(seg_preset(preset, in_channels=channels)).eval()
    with torch.no_grad():
        out = net(torch.randn(2, channels, h, w))
    assert out.shape == (2, NUM_CLASSES, h, w) and out.dtype == torch.float32
    assert torch.isfinite(out).all()
    # pixels see different things: the logits are not one broadcast vector
    assert out[0].std(dim=(1, 2)).max() > 0


def test_the_shipped_preset_runs_on_a_frame_and_trains():
    net = SegNet(SEG_PRESETS["small"])
    x = torch.randn(2, 3, 240, 320)
    out = net(x)  # train mode: BatchNorm on batch statistics
    assert out.shape == (2, NUM_CLASSES, 240, 320)
    out.mean().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_small_fits_the_speed_budget():
    net = SegNet(SEG_PRESETS["small"])
    params, macs = count_parameters(net), count_macs(net, 240, 320)
    assert 150_000 <= params <= 600_000  # a few hundred thousand parameters
    assert 0.3e9 <= 2 * macs <= 0.6e9  # 0.3-0.6 GFLOPs at 320x240
    tiny = SegNet(SEG_PRESETS["tiny"])
    assert count_parameters(tiny) < params / 10


def test_bad_configs_and_inputs_are_refused():
    with pytest.raises(ValueError, match="unknown segmenter preset 'huge'; valid: tiny, small"):
        seg_preset("huge")
    with pytest.raises(ValueError, match=r"in_channels must be 3 .* or 4"):
        SegConfig(in_channels=2)
    with pytest.raises(ValueError, match="output strides 4 and 8 to 16"):
        SegConfig(stages=((1, 16, 1, 1), (4, 24, 2, 2), (4, 32, 3, 2)))
    with pytest.raises(ValueError, match="stride 1 or 2"):
        SegConfig(stages=((1, 16, 1, 4), (4, 32, 3, 2), (4, 64, 3, 1)))
    net = SegNet(seg_preset("tiny")).eval()
    with pytest.raises(ValueError, match="multiples of 16, got 40x64"):
        net(torch.zeros(1, 3, 40, 64))
    with pytest.raises(ValueError, match=r"expected an image batch \[B, 3, H, W\]"):
        net(torch.zeros(1, 4, 64, 64))


def test_config_round_trips_through_plain_types():
    cfg = seg_preset("tiny", in_channels=4, width=0.75)
    d = cfg.to_dict()
    assert isinstance(d["stages"], list) and all(isinstance(s, list) for s in d["stages"])
    assert SegConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown SegConfig fields depth"):
        SegConfig.from_dict(d | {"depth": 3})
