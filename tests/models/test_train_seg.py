"""vpr-train-seg: input transform, augmentation, split, metrics, and a short run on the tiny world."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import cv2  # noqa: E402

from vpr.models.train_seg import (  # noqa: E402
    NO_AUGMENT,
    SKY_DISTANCE,
    AugmentConfig,
    SegTrainConfig,
    add_fog,
    augment,
    class_weights,
    confusion,
    depth_from_mm,
    depth_to_mm,
    evaluate_segmenter,
    fog_distance,
    geometric,
    input_statistics,
    iou_from_confusion,
    load_segmenter,
    main,
    mean_iou,
    network_input,
    summarise_confusions,
    torch_predictor,
    train_segmenter,
    unit_name,
    validation_split,
)
from vpr.runtime.classes import CLASS_IDS, CLASS_NAMES, NUM_CLASSES, palette  # noqa: E402
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics  # noqa: E402
from vpr.runtime.readers import Dataset, open_dataset  # noqa: E402

#: A run of a few steps: the tiny network, small crops, 4 frames scored per evaluation.
QUICK = SegTrainConfig(preset="tiny", epochs=1, batch_size=4, crop_width=128, crop_height=96, threads=1, val_frames=4)


# ------------------------------------------------------------------ network_input
def test_normalise_follows_its_formula_on_literal_pixels():
    rgb = np.array([[[0, 255, 51], [255, 0, 102], [51, 51, 51], [0, 0, 0]]], np.uint8)  # 1x4
    depth = np.array([[np.nan, 100.0, 25.0, -1.0]], np.float32)
    norm = {
        "channels": ["r", "g", "b", "depth"],
        "mean": [0.5, 0.5, 0.5, 0.5],
        "std": [0.25, 0.5, 1.0, 0.5],
        "scale": 1 / 255,
        "max_depth": 50.0,
    }
    x = network_input(rgb, depth, norm)
    assert x.shape == (4, 1, 4) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, 0], [-2.0, 2.0, -1.2, -2.0], atol=1e-6)  # (r/255 - 0.5) / 0.25
    np.testing.assert_allclose(x[1, 0], [1.0, -1.0, -0.6, -1.0], atol=1e-6)
    np.testing.assert_allclose(x[2, 0], [-0.3, -0.1, -0.3, -0.5], atol=1e-6)
    # depth: NaN -> 0, 100 m clipped to 50, 25 m -> 0.5, negative -> 0
    np.testing.assert_allclose(x[3, 0], [-1.0, 1.0, 0.0, -1.0], atol=1e-6)
    rgb_only = network_input(rgb, None, norm | {"channels": ["r", "g", "b"], "mean": [0.5] * 3, "std": [0.25, 0.5, 1]})
    np.testing.assert_array_equal(rgb_only, x[:3])
    with pytest.raises(ValueError, match="depth channel: pass the frame's depth"):
        network_input(rgb, None, norm)
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        network_input(rgb.astype(np.float32), depth, norm)
    with pytest.raises(ValueError, match="input channels must be"):
        network_input(rgb, depth, norm | {"channels": ["b", "g", "r", "depth"]})


def test_input_statistics_of_constant_frames():
    rgb = np.zeros((2, 2, 3, 3), np.uint8)
    rgb[0] = 255  # half the pixels white, half black
    mm = np.zeros((2, 2, 3), np.uint16)
    mm[1] = 25_000  # 25 m in half the pixels, no reading in the rest
    mean, std = input_statistics(rgb, mm)
    np.testing.assert_allclose(mean, [0.5, 0.5, 0.5, 0.25], atol=1e-6)
    np.testing.assert_allclose(std, [0.5, 0.5, 0.5, 0.25], atol=1e-6)
    mean1, std1 = input_statistics(rgb, None, idx=[0])
    assert mean1 == [1.0, 1.0, 1.0] and std1 == [1e-3] * 3  # a constant channel keeps std 1e-3


def test_depth_survives_millimetres():
    d = np.array([[np.nan, 0.0004, 1.2345, 80.0]], np.float32)
    mm = depth_to_mm(d)
    assert mm.tolist() == [[0, 0, 1234, 65535]] or mm.tolist() == [[0, 0, 1235, 65535]]
    back = depth_from_mm(mm)
    assert np.isnan(back[0, :2]).all() and abs(back[0, 2] - 1.2345) < 1e-3


# ------------------------------------------------------------------ augmentation
def _blocks(h: int = 96, w: int = 128, block: int = 16, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Labels in random blocks and an image whose colour is each pixel's class colour."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(1, NUM_CLASSES, (h // block, w // block)).astype(np.uint8)
    labels = np.kron(coarse, np.ones((block, block), np.uint8))
    return palette()[labels], labels


def _colour_matches(rgb: np.ndarray, labels: np.ndarray) -> float:
    return float((rgb == palette()[labels]).all(axis=2).mean())


def test_geometric_transforms_keep_labels_on_their_pixels():
    rgb, labels = _blocks()
    depth = np.full(labels.shape, 5000, np.uint16)
    for seed in range(4):
        for flip in (0.0, 1.0):
            cfg = replace(NO_AUGMENT, scale=(1.0, 1.6), flip=flip)
            out_rgb, out_depth, out_labels = geometric(rgb, depth, labels, (80, 64), np.random.default_rng(seed), cfg)
            assert out_rgb.shape == (64, 80, 3) and out_labels.shape == out_depth.shape == (64, 80)
            assert (out_depth == 5000).all()  # nearest: no blended depths
            # bilinear colours agree with the nearest label away from block edges
            assert _colour_matches(out_rgb, out_labels) > 0.85
            # a label image mirrored against its image would not
            assert _colour_matches(out_rgb, out_labels[:, ::-1]) < 0.5
    # the mirrored crop is the mirror image of the unmirrored one (same scale and window)
    plain = geometric(rgb, depth, labels, (80, 64), np.random.default_rng(7), replace(NO_AUGMENT, scale=(1, 1.6)))
    mirrored = geometric(
        rgb, depth, labels, (80, 64), np.random.default_rng(7), replace(NO_AUGMENT, scale=(1, 1.6), flip=1.0)
    )
    assert (mirrored[2] == plain[2][:, ::-1]).mean() > 0.99
    with pytest.raises(ValueError, match="crop 160x64 is larger than the frame 128x96"):
        geometric(rgb, depth, labels, (160, 64), np.random.default_rng(0), NO_AUGMENT)


def test_the_full_augmentation_keeps_labels_aligned_and_is_seeded():
    rgb, labels = _blocks(seed=1)
    depth = np.full(labels.shape, 8000, np.uint16)
    cfg = AugmentConfig()
    a = augment(rgb, depth, labels, (96, 64), np.random.default_rng(3), cfg)
    b = augment(rgb, depth, labels, (96, 64), np.random.default_rng(3), cfg)
    c = augment(rgb, depth, labels, (96, 64), np.random.default_rng(4), cfg)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])
    assert a[0].dtype == np.uint8 and a[1].dtype == np.float32 and a[2].dtype == np.uint8
    # the geometric part of the same draw, without appearance change, gives the same labels
    geo = geometric(rgb, depth, labels, (96, 64), np.random.default_rng(3), cfg)
    np.testing.assert_array_equal(geo[2], a[2])


def test_fog_with_zero_density_is_the_identity_and_thick_fog_is_the_airlight():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (12, 16, 3)).astype(np.uint8)
    x = image.astype(np.float32) / 255
    distance = rng.uniform(0, 100, (12, 16)).astype(np.float32)
    same = add_fog(x, distance, beta=0.0, airlight=0.7)
    np.testing.assert_allclose(same, x, atol=1e-6)
    np.testing.assert_array_equal(np.rint(same * 255).astype(np.uint8), image)
    near, far = np.zeros((12, 16), np.float32), np.full((12, 16), SKY_DISTANCE, np.float32)
    np.testing.assert_allclose(add_fog(x, near, 0.1, 0.7), x, atol=1e-6)
    np.testing.assert_allclose(add_fog(x, far, 0.1, 0.7), 0.7, atol=1e-6)
    # denser fog pulls every pixel closer to the airlight
    d1 = np.abs(add_fog(x, distance, 0.02, 0.7) - 0.7)
    d2 = np.abs(add_fog(x, distance, 0.2, 0.7) - 0.7)
    assert (d2 <= d1 + 1e-6).all() and (d2 < d1).mean() > 0.9


def test_fog_distance_fills_holes_and_sends_the_sky_far():
    depth = np.full((20, 20), 10.0, np.float32)
    depth[10, 10] = np.nan  # a sensor hole in a wall 10 m away
    depth[:3] = np.nan  # sky
    labels = np.full((20, 20), CLASS_IDS["building"], np.uint8)
    labels[:3] = CLASS_IDS["sky"]
    d = fog_distance(depth, labels)
    assert np.isfinite(d).all()
    assert d[10, 10] == pytest.approx(10.0) and d[15, 15] == 10.0
    assert (d[:3] == SKY_DISTANCE).all()


def test_augment_config_refuses_bad_values():
    with pytest.raises(ValueError, match="probability fog must be in"):
        AugmentConfig(fog=1.5)
    with pytest.raises(ValueError, match="range fog_beta must be 0 <= lo <= hi"):
        AugmentConfig(fog_beta=(0.2, 0.1))


# ------------------------------------------------------------------ metrics
def test_confusion_and_iou_on_a_literal_example():
    gt = np.array([0, 1, 1, 2, 2, 2])
    pred = np.array([0, 1, 2, 2, 2, 1])
    conf = confusion(pred, gt, 4)
    np.testing.assert_array_equal(conf[:3, :3], [[1, 0, 0], [0, 1, 1], [0, 1, 2]])
    iou = iou_from_confusion(conf)
    np.testing.assert_allclose(iou[:3], [1.0, 1 / 3, 0.5])
    assert np.isnan(iou[3])  # class 3 neither present nor predicted: left out of the mean
    assert mean_iou(conf) == pytest.approx((1 + 1 / 3 + 0.5) / 3)
    # void ignored: its pixel leaves the matrix, void leaves the mean
    conf0 = confusion(pred, gt, 4, ignore=(0,))
    assert conf0.sum() == 5 and conf0[0].sum() == 0
    assert mean_iou(conf0, ignore=(0,)) == pytest.approx((1 / 3 + 0.5) / 2)
    # predicting an ignored class on a labelled pixel is an error of the true class
    c = confusion(np.array([0, 1]), np.array([1, 1]), 4, ignore=(0,))
    assert iou_from_confusion(c)[1] == 0.5
    with pytest.raises(ValueError, match=r"outside 0\.\.3"):
        confusion(np.array([4]), np.array([1]), 4)


def test_summaries_per_condition():
    day = confusion(np.array([1, 1, 2, 2]), np.array([1, 1, 2, 2]), 3)
    night = confusion(np.array([1, 1, 1, 2]), np.array([1, 1, 2, 2]), 3)
    s = summarise_confusions({"night": night, "day": day}, ignore=(0,))
    assert s["per_condition"]["day"] == {"miou": 1.0, "pixel_accuracy": 1.0}
    assert s["per_condition"]["night"]["miou"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert s["pixel_accuracy"] == pytest.approx(7 / 8)
    assert s["per_class_iou"] == {"void": None, "sky": pytest.approx(4 / 5), "building": pytest.approx(3 / 4)}
    json.dumps(s, allow_nan=False)  # JSON-ready


def _synthetic_frames() -> list[Frame]:
    frames = []
    for k, cond in enumerate(("day", "night", "night")):
        rgb, labels = _blocks(32, 48, 8, seed=k)
        frames.append(
            Frame(
                rgb=rgb,
                depth=np.full(labels.shape, 3.0, np.float32),
                labels=labels,
                intrinsics=Intrinsics(40, 40, 24, 16),
                meta=FrameMeta(condition=cond, index=k),
            )
        )
    return frames


def _decode_colours(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """A perfect 'segmenter' of the synthetic frames: each colour back to its class."""
    lut = {tuple(c): i for i, c in enumerate(palette())}
    return np.array([[lut[tuple(p)] for p in row] for row in rgb], np.uint8)


def test_evaluate_segmenter_scores_any_predict_function():
    frames = _synthetic_frames()
    perfect = evaluate_segmenter(_decode_colours, frames)
    assert perfect["miou"] == 1.0 and perfect["pixel_accuracy"] == 1.0 and perfect["frames"] == 3
    assert perfect["per_condition"]["night"]["frames"] == 2
    road = evaluate_segmenter(lambda rgb, depth: np.full(rgb.shape[:2], CLASS_IDS["road"], np.uint8), frames)
    gt = np.concatenate([f.labels.ravel() for f in frames])
    share = float((gt == CLASS_IDS["road"]).mean())
    assert road["pixel_accuracy"] == pytest.approx(share)
    present = len(set(gt.tolist()) | {CLASS_IDS["road"]})
    assert road["miou"] == pytest.approx(share / present)  # road's IoU is its share; every other class 0
    with pytest.raises(ValueError, match="returned shape"):
        evaluate_segmenter(lambda rgb, depth: np.zeros((2, 2), np.uint8), frames)


# ------------------------------------------------------------------ split, weights, config
def test_validation_takes_one_unit_per_condition_in_camera_turns():
    seqs = ["t00-dawn"] * 4 + ["t01-day"] * 4 + ["t02-night"] * 4
    cams = ["forward", "forward", "left", "left"] * 3
    conds = [s.split("-")[1] for s in seqs]
    split = validation_split(seqs, cams, conds)
    assert split.val_units == ("t00-dawn/forward", "t01-day/left", "t02-night/forward")
    assert len(split.train) + len(split.val) == 12 and not set(split.train) & set(split.val)
    units = {unit_name(seqs[i], cams[i]) for i in split.val}
    assert units == set(split.val_units)
    given = validation_split(seqs, cams, conds, val_sequences=("t01-day",))
    assert given.val.tolist() == [4, 5, 6, 7]
    with pytest.raises(ValueError, match=r"unknown validation sequence 't09'; the units .* t00-dawn/forward"):
        validation_split(seqs, cams, conds, val_sequences=("t09",))
    with pytest.raises(ValueError, match="nothing left to train"):
        validation_split(seqs, cams, conds, val_sequences=("t00-dawn", "t01-day", "t02-night"))
    # one unit per condition: whole units chosen by the seed; a single unit: its last frames
    one_cam = validation_split(seqs, ["forward"] * 12, conds, val_fraction=0.34, seed=1)
    assert len(one_cam.val_units) == 1 and len(one_cam.val) == 4
    single = validation_split(["s"] * 10, ["c"] * 10, ["day"] * 10, val_fraction=0.25)
    assert single.val.tolist() == [7, 8, 9] and single.train.tolist() == list(range(7))


def test_class_weights_favour_rare_classes():
    labels = np.zeros((1, 10, 10), np.uint8)
    labels[0, :8] = 3  # 80 road pixels
    labels[0, 8, :5] = 7  # 5 pole pixels
    labels[0, 9] = 1  # 10 sky pixels, 5 void
    w = class_weights(labels, NUM_CLASSES, ignore=(0,))
    f = {3: 80 / 95, 7: 5 / 95, 1: 10 / 95}
    median = f[1]
    for c, share in f.items():
        assert w[c] == pytest.approx(np.clip(np.sqrt(median / share), 0.2, 5.0))
    assert w[7] > w[1] > w[3] and w[0] == 1.0 and w[12] == 1.0


def test_train_config_checks_and_round_trip():
    with pytest.raises(ValueError, match="unknown input 'rgbx'; valid: rgb, rgbd"):
        SegTrainConfig(input="rgbx")
    with pytest.raises(ValueError, match="unknown segmenter preset 'big'; valid: tiny, small"):
        SegTrainConfig(preset="big")
    with pytest.raises(ValueError, match="crop_width must be a positive multiple of 16"):
        SegTrainConfig(crop_width=100)
    cfg = replace(QUICK, val_sequences=("a/b",), input="rgbd")
    assert SegTrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown training config fields crop"):
        SegTrainConfig.from_dict(cfg.to_dict() | {"crop": 3})
    assert cfg.model_config().in_channels == 4 and cfg.model_config().num_classes == NUM_CLASSES


# ------------------------------------------------------------------ training on the tiny world
def test_a_short_run_writes_a_checkpoint_metrics_and_predictions(tiny_world, tmp_path):
    ckpt_path = train_segmenter(tiny_world, tmp_path / "run", QUICK, progress=False)
    assert ckpt_path == tmp_path / "run" / "checkpoint.pt"
    ckpt = torch.load(ckpt_path, weights_only=True)  # plain types and tensors only
    assert ckpt["kind"] == "segmenter" and ckpt["format_version"] == 1
    for key in ("config", "train_config", "state_dict", "input", "classes", "class_names", "metrics", "code_version"):
        assert key in ckpt
    norm = ckpt["input"]
    assert norm["channels"] == ["r", "g", "b"] and len(norm["mean"]) == len(norm["std"]) == 3
    assert norm["scale"] == 1 / 255 and norm["max_depth"] == 50.0 and (norm["height"], norm["width"]) == (240, 320)
    assert all(0 < m < 1 for m in norm["mean"]) and all(s > 0 for s in norm["std"])
    assert ckpt["classes"] == list(range(NUM_CLASSES)) and ckpt["class_names"] == list(CLASS_NAMES)
    m = ckpt["metrics"]
    assert m["val_rule"] == "one sequence/camera unit per condition" and m["train_frames"] == m["val_frames"] == 16
    assert set(m["per_condition"]) == {"day", "night"} and 0 <= m["val_miou"] <= 1
    assert m["per_class_iou"]["void"] is None  # ignored by default
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["metrics"] == m and len(saved["history"]) == 1
    png = cv2.imread(str(tmp_path / "run" / "predictions.png"))
    assert png is not None and png.shape[0] > png.shape[1]  # one row per shown frame (4), three columns
    # the stored metrics are what evaluate_segmenter gives the loaded model on the validation frames
    net, loaded = load_segmenter(ckpt_path)
    ds = open_dataset(tiny_world)
    val = [ds[i] for i, r in enumerate(ds.records) if unit_name(r.meta.sequence, r.meta.camera) in m["val_units"]]
    again = evaluate_segmenter(torch_predictor(net, loaded["input"]), val)
    assert again["miou"] == pytest.approx(m["val_miou"], abs=1e-9)
    assert again["per_class_iou"] == pytest.approx(m["per_class_iou"])


def test_the_cli_trains_with_filters_and_reports_json(tiny_world, tmp_path, capsys):
    quick = ["--preset", "tiny", "--epochs", "1", "--batch-size", "4", "--crop", "96x64", "--threads", "1", "--quiet"]
    rc = main([str(tiny_world), "--out", str(tmp_path / "r"), *quick, "--val-frames", "2", "--camera", "forward"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["checkpoint"] == str(tmp_path / "r" / "checkpoint.pt")
    m = torch.load(report["checkpoint"], weights_only=True)["metrics"]
    # forward only: each condition has one unit, so one whole unit validates
    assert m["val_units"] in (["t00-day-summer/forward"], ["t01-night-autumn/forward"])
    assert m["train_frames"] == m["val_frames"] == 8
    assert main([str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 2
    assert "vpr-train-seg: error: dataset folder not found" in capsys.readouterr().err
    assert main([str(tiny_world), "--out", str(tmp_path / "x"), "--camera", "up"]) == 2
    assert "unknown camera 'up'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(tiny_world), "--out", str(tmp_path / "x"), "--crop", "256"])


class _Unlabelled(Dataset):
    """The tiny world's records without their label images."""

    def __init__(self, base: Dataset) -> None:
        super().__init__(base.root, [replace(r, labels=None) for r in base.records])

    def load(self, record):
        raise AssertionError("a dataset without labels must be refused before any frame is read")


def test_fine_tuning_starts_from_the_given_weights_and_keeps_their_normalisation(tiny_world, tmp_path):
    base = train_segmenter(tiny_world, tmp_path / "base", QUICK, progress=False)
    before = torch.load(base, weights_only=True)
    still = replace(QUICK, init=str(base), lr=1e-12)
    tuned = torch.load(
        train_segmenter(tiny_world, tmp_path / "tuned", still, conditions=["day"], progress=False), weights_only=True
    )
    assert tuned["input"]["mean"] == before["input"]["mean"] and tuned["input"]["std"] == before["input"]["std"]
    for key, value in before["state_dict"].items():  # a learning rate of ~0 leaves the start where it was
        if value.is_floating_point() and "running" not in key:
            torch.testing.assert_close(tuned["state_dict"][key], value, atol=1e-6, rtol=0)
    assert tuned["train_config"]["init"] == str(base)
    with pytest.raises(ValueError, match="give the same --preset and --input"):
        train_segmenter(tiny_world, tmp_path / "other", replace(QUICK, init=str(base), input="rgbd"), progress=False)


def test_a_dataset_without_labels_is_refused(tiny_world, tmp_path):
    with pytest.raises(ValueError, match=r"32 of 32 frames have no label image .* trains on labelled frames"):
        train_segmenter(_Unlabelled(open_dataset(tiny_world)), tmp_path / "run", QUICK, progress=False)


def test_an_rgbd_only_folder_is_refused(tiny_world, tmp_path):
    root = tmp_path / "nolabels"
    root.mkdir()
    shutil.copy(tiny_world / "dataset.json", root / "dataset.json")
    for seq in {p.parent.parent.name for p in tiny_world.glob("*/*/rgb")}:
        (root / seq).symlink_to(tiny_world / seq)
    with (tiny_world / "manifest.csv").open(newline="") as f:
        rows = list(csv.reader(f))
    col = rows[0].index("labels")
    for row in rows[1:]:
        row[col] = ""
    with (root / "manifest.csv").open("w", newline="") as f:
        csv.writer(f).writerows(rows)
    try:
        ds = open_dataset(root)
    except ValueError as exc:
        pytest.skip(f"the reader does not read RGB-D-only datasets yet: {exc}")
    assert all(r.labels is None for r in ds.records)
    with pytest.raises(ValueError, match="have no label image"):
        train_segmenter(root, tmp_path / "run", QUICK, progress=False)
