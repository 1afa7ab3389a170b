"""The CNN baselines: shapes, the NetVLAD layer against a slow reference, the ranking loss on literal
values, and short seeded training runs on synthetic frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from vpr.baselines.base import ImageDescriptor  # noqa: E402
from vpr.baselines.cnn import (  # noqa: E402
    AMOSNetConfig,
    AMOSNetLike,
    AMOSNetModel,
    NetVLAD,
    NetVLADConfig,
    NetVLADLike,
    place_batches,
    ranking_loss,
)
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics  # noqa: E402

SMALL = {"width": 64, "height": 48, "threads": 1}


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _frames(places: int, per_place: int) -> list[Frame]:
    """Each place a blocky random texture; its frames shifted copies of it."""
    out = []
    for p in range(places):
        rng = np.random.default_rng(100 + p)
        big = cv2.resize(rng.integers(0, 256, (12, 18, 3), dtype=np.uint8), (72, 52), interpolation=cv2.INTER_NEAREST)
        for j in range(per_place):
            rgb = np.ascontiguousarray(big[j : j + 48, 2 * j : 2 * j + 64])
            depth = np.ones((48, 64), np.float32)
            out.append(Frame(rgb, depth, None, Intrinsics(32.0, 32.0, 31.5, 23.5), meta=FrameMeta(place=p)))
    return out


def test_amosnet_shapes_and_unit_descriptors():
    net = AMOSNetModel(7, AMOSNetConfig(**SMALL, grid=2)).eval()
    x = torch.randn(3, 3, 48, 64)
    assert net(x).shape == (3, 7)
    d = net.descriptor(x)
    assert d.shape == (3, 128 * 4)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(3))


def _slow_vlad(layer: NetVLAD, x: torch.Tensor) -> torch.Tensor:
    b, dim, h, w = x.shape
    logits = layer.assign(x).flatten(2)  # (B, K, N)
    a = torch.softmax(logits, dim=1)
    out = torch.zeros(b, layer.clusters, dim)
    for i in range(b):
        feats = x[i].flatten(1)  # (D, N)
        for k in range(layer.clusters):
            for n in range(h * w):
                out[i, k] += a[i, k, n] * (feats[:, n] - layer.centres[k])
    out = out / out.norm(dim=2, keepdim=True)
    out = out.flatten(1)
    return out / out.norm(dim=1, keepdim=True)


def test_netvlad_layer_matches_a_slow_reference_and_is_intra_and_l2_normalised():
    torch.manual_seed(0)
    layer = NetVLAD(clusters=3, dim=5, alpha=2.0)
    x = torch.nn.functional.normalize(torch.randn(2, 5, 3, 4), dim=1)
    with torch.no_grad():
        v = layer(x)
        torch.testing.assert_close(v, _slow_vlad(layer, x), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(v.norm(dim=1), torch.ones(2))
        blocks = v.view(2, 3, 5).norm(dim=2)  # every unit V_k, scaled by the global L2
        torch.testing.assert_close(blocks, torch.full((2, 3), 1 / np.sqrt(3)))
        a = layer.soft_assignment(x)
        torch.testing.assert_close(a.sum(1), torch.ones(2, 12))


def test_netvlad_initialisation_assigns_by_distance_to_the_centres():
    layer = NetVLAD(clusters=2, dim=2)
    centres = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    layer.init_from_centres(centres, alpha=3.0)
    x = torch.tensor([[0.8, 0.6], [0.2, -0.9]]).T.reshape(1, 2, 1, 2)  # two locations
    with torch.no_grad():
        a = layer.soft_assignment(x)[0]  # (K, N)
    pts = x[0].flatten(1).T
    want = torch.softmax(-3.0 * torch.cdist(pts, centres).pow(2), dim=1).T
    torch.testing.assert_close(a, want)


def test_ranking_loss_on_literal_distances():
    # anchor 0: positives at d2 0.3 and 0.5 (the best: 0.3), negatives at 0.35 and 1.0, margin 0.1:
    # terms max(0, 0.3 + 0.1 - 0.35) = 0.05 and max(0, 0.4 - 1.0) = 0
    d2 = torch.tensor([[0.3, 0.5, 0.35, 1.0], [0.2, 0.9, 0.1, 0.15]])
    pos = torch.tensor([[True, True, False, False], [True, False, False, False]])
    neg = ~pos
    # anchor 1: best positive 0.2; negatives 0.9 -> 0, 0.1 -> 0.2, 0.15 -> 0.15; the 2 hardest: 0.35
    loss = ranking_loss(d2, pos, neg, margin=0.1, hard=2)
    assert float(loss) == pytest.approx((0.05 + 0.35) / 2)
    no_pos = ranking_loss(d2, torch.zeros_like(pos), neg, 0.1, 2)
    assert float(no_pos) == 0.0


def test_place_batches_take_p_places_with_k_frames_each():
    places = np.repeat(np.arange(6), 3)
    batches = place_batches(places, per_batch=4, per_place=2, rng=np.random.default_rng(0))
    assert len(batches) == 3  # ceil(18 / (4 * 2))
    for b in batches:
        counts = np.unique(places[b], return_counts=True)[1]
        assert len(counts) == 4 and set(counts.tolist()) == {2}
    with pytest.raises(ValueError, match="two places"):
        place_batches(np.arange(5), 4, 2, np.random.default_rng(0))


def test_amosnet_training_lowers_the_loss_and_is_seeded(tmp_path):
    frames = _frames(4, 2)
    places = [f.meta.place for f in frames]
    cfg = AMOSNetConfig(**SMALL, epochs=12, augment=False, dropout=0.0, batch_size=8)
    m = AMOSNetLike(cfg).fit(frames, places)
    assert isinstance(m, ImageDescriptor)
    losses = [h["train_loss"] for h in m.history]
    assert losses[-1] < 0.5 * losses[0]
    d = m.describe(frames)
    assert d.dtype == np.float32 and d.shape == (8, m.dim)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    again = AMOSNetLike(cfg).fit(frames, places)
    np.testing.assert_allclose(again.describe(frames), d, atol=1e-5)
    loaded = AMOSNetLike.load(m.save(tmp_path / "amos.pt"))
    np.testing.assert_allclose(loaded.describe(frames), d, atol=1e-6)
    assert loaded.classes == [0, 1, 2, 3] and loaded.config == cfg
    with pytest.raises(ValueError, match="not 'netvlad'"):
        NetVLADLike.load(tmp_path / "amos.pt")


def test_netvlad_training_lowers_the_ranking_loss_and_keeps_the_best_validation_epoch():
    frames = _frames(4, 3)
    train = [f for i, f in enumerate(frames) if i % 3 != 2]
    val = [f for i, f in enumerate(frames) if i % 3 == 2]
    cfg = NetVLADConfig(**SMALL, epochs=6, clusters=4, places_per_batch=4, frames_per_place=2, augment=False)
    m = NetVLADLike(cfg).fit(train, [f.meta.place for f in train], val, [f.meta.place for f in val])
    assert "alpha" in m.train_info
    hist = m.history
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    lowest = min(h["val_loss"] for h in hist)
    best = max(i for i, h in enumerate(hist, 1) if h["val_loss"] == lowest)  # the later epoch on a tie
    assert m.train_info["best_epoch"] == best
    d = m.describe(frames)
    assert d.shape == (12, 4 * 128) == (12, m.dim)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)


def test_errors_name_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="not trained"):
        AMOSNetLike().describe(_frames(1, 1))
    with pytest.raises(ValueError, match="takes a NetVLADConfig"):
        NetVLADLike(AMOSNetConfig())
    with pytest.raises(ValueError, match="at least 32x32"):
        AMOSNetConfig(width=16)
    with pytest.raises(FileNotFoundError):
        AMOSNetLike.load(tmp_path / "none.pt")


# ------------------------------------------------------------------------ the appearance augmentation


def _scene_frames(places: int, per_place: int) -> list[Frame]:
    """``_frames`` with a depth ramp (invalid at the top rows) and, on every other frame, labels."""
    out = []
    for i, f in enumerate(_frames(places, per_place)):
        depth = np.tile(np.linspace(2.0, 60.0, 48, dtype=np.float32)[:, None], (1, 64))
        depth[:6] = np.nan
        labels = np.full((48, 64), 2, np.uint8) if i % 2 else None
        if labels is not None:
            labels[:6] = 1  # sky
        out.append(Frame(f.rgb, depth, labels, f.intrinsics, meta=f.meta))
    return out


def test_default_configs_are_unchanged_so_are_the_cached_baselines_keys():
    from dataclasses import asdict

    # vpr.baselines.compare.cache_key hashes asdict(config): a new field would retrain every cached baseline
    assert asdict(AMOSNetConfig()) == {
        "width": 128, "height": 96, "epochs": 30, "lr": 1e-3, "weight_decay": 1e-4, "input_norm": "fixed",
        "augment": True, "shift": 8, "threads": 2, "seed": 0, "batch_size": 32, "grid": 2, "hidden": 512,
        "dropout": 0.5,
    }  # fmt: skip
    assert set(asdict(NetVLADConfig())) - set(asdict(AMOSNetConfig())) == {
        "clusters", "margin", "places_per_batch", "frames_per_place", "hard_negatives", "init_descriptors",
    }  # fmt: skip
    assert NetVLADConfig(augment="appearance").augment == "appearance"
    with pytest.raises(ValueError, match="valid: False, True, 'appearance'"):
        AMOSNetConfig(augment="fog")


def test_appearance_changes_images_is_seeded_and_keeps_shape_and_dtype():
    from vpr.baselines.cnn_training import appearance, preprocess_rgbd

    frames = _scene_frames(4, 2)
    images, depth, labels = preprocess_rgbd(frames, 64, 48)
    assert images.shape == (8, 3, 48, 64) and images.dtype == torch.uint8
    assert depth.shape == labels.shape == (8, 48, 64) and depth.dtype == np.float32 and labels.dtype == np.uint8
    assert not labels[0].any() and (labels[1][:6] == 1).all()  # no labels: void everywhere, never sky
    a = appearance(images, depth, labels, np.random.default_rng(3))
    assert a.shape == images.shape and a.dtype == torch.uint8
    assert all((a[i] != images[i]).any() for i in range(len(a)))
    torch.testing.assert_close(appearance(images, depth, labels, np.random.default_rng(3)), a, rtol=0, atol=0)
    assert (appearance(images, depth, labels, np.random.default_rng(4)) != a).any()
    small = preprocess_rgbd(frames[:2], 32, 32)  # resized: depth and labels by nearest neighbour
    assert small[0].shape == (2, 3, 32, 32) and np.isnan(small[1][:, 0]).all() and (small[2][1, 0] == 1).all()
    with pytest.raises(ValueError, match="one depth and label image per image"):
        appearance(images, depth[:2], labels[:2], np.random.default_rng(0))


def test_the_off_switch_draws_exactly_the_old_batches():
    from vpr.baselines.cnn_training import augment

    images = torch.randint(0, 256, (6, 3, 48, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    idx = np.arange(6)
    for on in (True, False):
        m = AMOSNetLike(AMOSNetConfig(**SMALL, augment=on))
        looks = np.random.default_rng(9)
        before = looks.bit_generator.state
        got = m._augmented(images, idx, None, torch.Generator().manual_seed(5), looks)
        old = augment(images, 8, torch.Generator().manual_seed(5)) if on else images  # the expression it replaced
        torch.testing.assert_close(got, old, rtol=0, atol=0)
        assert looks.bit_generator.state == before  # the appearance stream is not touched


def test_training_with_the_appearance_augmentation_is_seeded_and_differs_from_the_generic_one():
    frames = _scene_frames(4, 2)
    places = [f.meta.place for f in frames]
    cfg = AMOSNetConfig(**SMALL, epochs=2, augment="appearance", dropout=0.0, batch_size=8)
    m = AMOSNetLike(cfg).fit(frames, places)
    d = m.describe(frames)
    np.testing.assert_allclose(AMOSNetLike(cfg).fit(frames, places).describe(frames), d, atol=1e-6)
    generic = AMOSNetLike(AMOSNetConfig(**SMALL, epochs=2, dropout=0.0, batch_size=8)).fit(frames, places)
    assert not np.allclose(generic.describe(frames), d, atol=1e-4)
    vcfg = NetVLADConfig(**SMALL, epochs=1, clusters=4, places_per_batch=4, frames_per_place=2, augment="appearance")
    v = NetVLADLike(vcfg).fit(frames, places)
    assert v.describe(frames).shape == (8, v.dim) and v.config.augment == "appearance"
