"""The segmenter's input transform (``vpr.models.seg_input``): network_input's formula, input statistics."""

from __future__ import annotations

import numpy as np
import pytest

from vpr.models.seg_input import input_statistics, network_input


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
