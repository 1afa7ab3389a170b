"""The segmenter's training augmentation (``vpr.models.seg_augment``): labels stay on their pixels, seeded
draws, the fog, the config's checks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vpr.models.seg_augment import (
    NO_AUGMENT,
    SKY_DISTANCE,
    AugmentConfig,
    add_fog,
    augment,
    fog_distance,
    geometric,
)
from vpr.runtime.classes import CLASS_IDS, NUM_CLASSES, palette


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
