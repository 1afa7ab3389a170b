"""vpr.models.seg_unfold: an exported segmenter made trainable computes what the file computes, in eval
mode and (on the frames its statistics came from) in training mode; vpr-train-seg fine-tunes from it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from vpr.models.seg_config import SegTrainConfig  # noqa: E402
from vpr.models.seg_input import network_input  # noqa: E402
from vpr.models.seg_unfold import _conv_bn_pairs, _initializers, unfold_segmenter  # noqa: E402
from vpr.models.train_seg import train_segmenter  # noqa: E402
from vpr.runtime.readers import open_dataset  # noqa: E402
from vpr.runtime.segmenter import Segmenter  # noqa: E402


def _frames(world, start: int, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    ds = open_dataset(world)
    out = []
    for r in ds.records[start : start + count]:
        f = ds.load(r)
        out.append((f.rgb, f.depth))
    return out


def _logits_of_file(path, norm, frames) -> np.ndarray:
    seg = Segmenter(path, threads=1)
    name = seg.session.get_inputs()[0].name
    return np.concatenate([seg.session.run(None, {name: network_input(rgb, d, norm)[None]})[0] for rgb, d in frames])


def test_the_unfolded_network_computes_the_file_in_eval_and_in_training_mode(tiny_segmenter, tiny_world):
    stats = _frames(tiny_world, 0, 6)
    net, ckpt = unfold_segmenter(tiny_segmenter, stats)
    assert ckpt["train_config"]["preset"] == "tiny" and ckpt["input"]["channels"] == ["r", "g", "b", "depth"]
    norm = ckpt["input"]

    other = _frames(tiny_world, 12, 3)  # frames the statistics did not see
    x = torch.from_numpy(np.stack([network_input(rgb, d, norm) for rgb, d in other]))
    with torch.no_grad():
        ours = net.eval()(x).numpy()
    theirs = _logits_of_file(tiny_segmenter, norm, other)
    np.testing.assert_allclose(ours, theirs, atol=1e-4 * np.abs(theirs).max())

    # On the statistics' own frames, as one batch, batch statistics are those statistics: training mode
    # starts where the exported network is.
    x = torch.from_numpy(np.stack([network_input(rgb, d, norm) for rgb, d in stats]))
    with torch.no_grad():
        evaluated = net.eval()(x)
        trained = net.train()(x)
    torch.testing.assert_close(trained, evaluated, atol=1e-3 * float(evaluated.abs().max()), rtol=0)

    # ...which BatchNorms set to the identity (the folded weights as they are) would not do.
    for _, _, bn in _conv_bn_pairs(net):
        if bn is not None:
            with torch.no_grad():
                bn.bias.sub_(bn.running_mean)
                bn.weight.fill_(1.0)
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
    with torch.no_grad():
        assert (net.train()(x) - evaluated).abs().max() > 0.1 * evaluated.abs().max()


def test_frames_of_another_size_and_files_that_are_no_segmenter_are_refused(tiny_segmenter, tiny_model, tiny_world):
    rgb, depth = _frames(tiny_world, 0, 1)[0]
    with pytest.raises(ValueError, match=r"takes \d+x\d+ frames; these are 64x32"):
        unfold_segmenter(tiny_segmenter, [(rgb[:32, :64], depth[:32, :64])])
    with pytest.raises(ValueError, match="no frames"):
        unfold_segmenter(tiny_segmenter, [])
    with pytest.raises(ValueError):  # a graph model, not a segmenter
        unfold_segmenter(tiny_model, [(rgb, depth)])
    with pytest.raises(FileNotFoundError):
        unfold_segmenter(tiny_segmenter.with_name("missing.onnx"), [(rgb, depth)])


def test_vpr_train_seg_fine_tunes_an_exported_segmenter(tiny_segmenter, tiny_world, tmp_path):
    quick = SegTrainConfig(
        preset="tiny", input="rgbd", epochs=1, batch_size=4, crop_width=96, crop_height=64, threads=1, val_frames=2
    )
    still = replace(quick, init=str(tiny_segmenter), lr=1e-12)
    tuned = torch.load(train_segmenter(tiny_world, tmp_path / "tuned", still, progress=False), weights_only=True)
    meta = Segmenter(tiny_segmenter).info.raw["input"]
    assert tuned["input"]["mean"] == meta["mean"] and tuned["input"]["std"] == meta["std"]
    assert tuned["train_config"]["init"] == str(tiny_segmenter)
    inits = _initializers(tiny_segmenter)
    for key in ("encoder.stem.0.weight", "decoder.classifier.weight", "decoder.classifier.bias"):
        np.testing.assert_allclose(tuned["state_dict"][key].numpy(), inits[key], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="give the same --preset and --input"):
        train_segmenter(tiny_world, tmp_path / "other", replace(still, preset="small"), progress=False)
