from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vpr.models.turn import TurnColumns, turn_graphs

NAMES = ["onehot:a", "X", "Y", "Z", "x", "y", "w", "h", "a"]
COLS = TurnColumns.of(NAMES)
F = 0.5 / math.tan(math.radians(45))  # 90-degree camera, in image widths
FY = F / 0.75  # 320x240, square pixels: the focal length in image heights


def _points(rng, n):
    """Points in front of the camera and inside its view, as nodes whose box is a tiny square around
    the point's projection (x, w in widths; y, h in heights), area w * h."""
    Z = rng.uniform(4, 30, n)
    X = Z * np.tan(rng.uniform(-0.7, 0.7, n))
    Y = rng.uniform(-1.5, 1.5, n)  # rows stay inside the image after any turn that keeps the point
    return X, Y, Z


def _nodes(X, Y, Z, eps=1e-3):
    u, v = 0.5 + F * X / Z, 0.5 + FY * Y / Z
    rows = np.stack(
        [
            np.ones_like(X),
            X / 20,
            Y / 20,
            Z / 20,
            u - eps,
            v - eps,
            2 * eps + 0 * u,
            2 * eps + 0 * v,
            4 * eps * eps + 0 * u,
        ],
        axis=1,
    )
    return torch.tensor(rows, dtype=torch.float32)


def test_turned_nodes_are_the_projections_of_the_turned_points():
    rng = np.random.default_rng(0)
    X, Y, Z = _points(rng, 40)
    x = _nodes(X, Y, Z)[None].repeat(3, 1, 1)
    m = torch.ones(3, 40)
    a = torch.ones(3, 40, 40) - torch.eye(40)
    thetas = [0.0, math.radians(30), math.radians(-20)]
    x2, m2, a2 = turn_graphs(x, m, a, torch.tensor(thetas), COLS)
    for g, t in enumerate(thetas):
        # the slow reference: the camera turned left by t sees the point at azimuth phi + t
        Xr, Zr = X * math.cos(t) + Z * math.sin(t), Z * math.cos(t) - X * math.sin(t)
        seen = (Zr > 0) & (np.abs(np.arctan2(Xr, Zr)) < math.pi / 4)
        assert m2[g].numpy().astype(bool).tolist() == seen.tolist()
        want = _nodes(Xr[seen], Y[seen], Zr[seen])
        got = x2[g][m2[g] == 1]
        torch.testing.assert_close(got[:, :4], want[:, :4], atol=1e-5, rtol=0)  # positions exact
        torch.testing.assert_close(got[:, 4:6], want[:, 4:6], atol=3e-3, rtol=0)  # boxes move with them
        lost = m2[g] == 0
        assert not x2[g][lost].any() and not a2[g][lost].any() and not a2[g][:, lost].any()
    torch.testing.assert_close(x2[0], x[0], atol=1e-6, rtol=0)  # no turn, no change


def test_a_turn_and_its_inverse_give_back_the_graph_and_boxes_are_clipped_to_the_image():
    rng = np.random.default_rng(1)
    X, Y, Z = _points(rng, 30)
    x = _nodes(X, Y, Z, eps=0.02)[None]
    m, a = torch.ones(1, 30), torch.zeros(1, 30, 30)
    t = torch.tensor([0.3])
    x1, m1, _ = turn_graphs(x, m, a, t, COLS)
    assert ((x1[..., 4] >= 0) & (x1[..., 4] + x1[..., 6] <= 1 + 1e-6)).all()
    x2, m2, _ = turn_graphs(x1, m1, a, -t, COLS)
    inside = m2[0] == 1  # nodes that stayed in view both ways
    far = (x1[0, :, 4] > 0) & (x1[0, :, 4] + x1[0, :, 6] < 1)  # and were not clipped on the way
    both = inside & far
    assert both.sum() > 10
    torch.testing.assert_close(x2[0][both], x[0][both], atol=1e-4, rtol=1e-4)


def test_a_graph_that_would_lose_every_node_stays_unturned_and_invariant_features_do_not_move():
    x = _nodes(np.array([-8.0, -6.0]), np.array([0.0, 1.0]), np.array([10.0, 9.0]))[None]
    m, a = torch.ones(1, 2), torch.ones(1, 2, 2)
    x2, m2, a2 = turn_graphs(x, m, a, torch.tensor([-1.2]), COLS)  # both points leave the view
    assert torch.equal(m2, m) and torch.equal(x2, x) and torch.equal(a2, a)
    assert not TurnColumns.of(["onehot:a", "Y", "R", "aw", "ah", "fill", "elen"]).moves
    assert COLS.moves and TurnColumns.of(["onehot:a", "X", "Y", "Z"]).moves
    with pytest.raises(ValueError, match="hfov_deg"):
        turn_graphs(x, m, a, torch.tensor([0.1]), COLS, hfov_deg=180)
