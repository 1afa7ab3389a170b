"""The lean runtime's camera turn (vpr.runtime.turn) for cameras whose principal point is off centre (the
centred 90-degree case, through the training wrapper, is tests/models/test_turn.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vpr.runtime.frame import Intrinsics
from vpr.runtime.turn import Lens, TurnColumns, turn_graphs

NAMES = ["onehot:a", "X", "Y", "Z", "x", "y", "w", "h", "a"]
COLS = TurnColumns.of(NAMES)
W, H = 640, 480
K = Intrinsics(fx=400.0, fy=400.0, cx=250.0, cy=260.0)  # off centre: the view is wider to the right


def nodes(X, Y, Z, eps=1e-3):
    """Tiny boxes around each point's projection, in the graph's units (a box's outer edge is half a pixel
    out of its pixel centre)."""
    u = (K.cx + 0.5 + K.fx * X / Z) / W
    v = (K.cy + 0.5 + K.fy * Y / Z) / H
    one = np.ones_like(X)
    rows = [one, X / 20, Y / 20, Z / 20, u - eps, v - eps, 2 * eps * one, 2 * eps * one, 4 * eps * eps * one]
    return np.stack(rows, axis=1).astype(np.float32)


def test_turned_nodes_are_the_projections_of_the_turned_points_through_the_real_lens():
    rng = np.random.default_rng(3)
    n = 50
    Z = rng.uniform(4, 30, n)
    left, right = math.atan(-(K.cx + 0.5) / K.fx), math.atan((W - K.cx - 0.5) / K.fx)
    X = Z * np.tan(rng.uniform(left + 0.02, right - 0.02, n))
    Y = rng.uniform(-1.0, 1.0, n)
    x = np.repeat(nodes(X, Y, Z)[None], 2, 0)
    m, a = np.ones((2, n), np.float32), np.ones((2, n, n), np.float32)
    thetas = np.radians([25.0, -35.0])
    x2, m2, a2 = turn_graphs(x, m, a, thetas, COLS, Lens.of_intrinsics(K, (W, H)))
    assert x2.dtype == np.float32 and m2.dtype == np.float32
    for g, t in enumerate(thetas):
        Xr, Zr = X * math.cos(t) + Z * math.sin(t), Z * math.cos(t) - X * math.sin(t)
        az = np.arctan2(Xr, Zr)
        seen = (Zr > 0) & (az > left) & (az < right)  # the asymmetric field of view of this lens
        assert 0 < seen.sum() < n
        assert m2[g].astype(bool).tolist() == seen.tolist()
        want = nodes(Xr[seen], Y[seen], Zr[seen])
        got = x2[g][m2[g] == 1]
        np.testing.assert_allclose(got[:, :4], want[:, :4], atol=1e-5)
        np.testing.assert_allclose(got[:, 4:6], want[:, 4:6], atol=3e-3)
        lost = m2[g] == 0
        assert not x2[g][lost].any() and not a2[g][lost].any() and not a2[g][:, lost].any()


def test_a_centred_lens_of_the_sims_camera_is_its_field_of_view():
    k = Intrinsics(fx=160.0, fy=160.0, cx=159.5, cy=119.5)  # vpr-sim: 320x240, 90 degrees
    lens = Lens.of_intrinsics(k, (320, 240))
    centred = Lens.of_fov(90.0)
    assert (lens.f, lens.c, lens.cv) == pytest.approx((centred.f, centred.c, centred.cv)) == (0.5, 0.5, 0.5)
    with pytest.raises(ValueError, match="hfov_deg"):
        Lens.of_fov(180.0)
    with pytest.raises(ValueError, match="focal length"):
        Lens(0.0)
