"""Turning the camera about the vertical axis, on padded graphs (numpy): what a robot that comes back with
another heading would see.

Two users: the place database's *turned views* (``PlaceDB(turns=...)``: each map frame is also embedded as
seen from cameras turned by a few angles, and a query matches an entry by its best view), and the training
augmentation (``vpr.models.turn``, the same function on torch tensors).

A camera turned by :math:`\\theta` (to the left, positive) sees the same blobs at azimuths
:math:`\\phi + \\theta`. For a level pinhole camera of focal length :math:`f` and principal point
:math:`c` (both in image widths; :math:`c_v` in image heights), each node's features move as

.. math::
    \\begin{pmatrix} X' \\\\ Z' \\end{pmatrix} =
    \\begin{pmatrix} \\cos\\theta & \\sin\\theta \\\\ -\\sin\\theta & \\cos\\theta \\end{pmatrix}
    \\begin{pmatrix} X \\\\ Z \\end{pmatrix}, \\qquad Y' = Y,

    u' = c + f \\tan(\\arctan((u - c)/f) + \\theta) \\quad \\text{for both box edges } u = x, x + w,

    v' = c_v + (v - c_v)\\,\\frac{\\cos\\phi_c}{\\cos(\\phi_c + \\theta)} \\quad \\text{for } v = y, y + h,

with :math:`\\phi_c` the azimuth of the box's centre (a pure rotation scales a row's offset from the
centre by :math:`Z / Z'`). Box edges are clipped to the image, the area ``a`` scales with the visible
box, and a node whose centre leaves the field of view (the azimuths between the image's edges) leaves the
graph with its edges. What the turned camera would newly see on the other side is not invented.

This is exact for the positions and approximate for the boxes (a blob's box is not the image of one
point). The columns follow ``vpr.runtime.graph`` (``docs/graph-contract.md``): ``X, Y, Z`` in
``xyz_scale`` metres, ``x, w`` in image widths, ``y, h`` in heights, ``a`` in width * height. Feature sets
without ``X, Z`` or ``x, w`` (``invariant``) do not move (``TurnColumns.moves``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vpr.runtime.frame import Intrinsics

_HALF_PI = math.pi / 2 - 1e-3


@dataclass(frozen=True)
class TurnColumns:
    """Where the columns a turn moves sit in a feature row (``None``: the set has no such column)."""

    X: int | None = None
    Z: int | None = None
    x: int | None = None
    y: int | None = None
    w: int | None = None
    h: int | None = None
    a: int | None = None

    @classmethod
    def of(cls, names: list[str] | tuple[str, ...]) -> TurnColumns:
        """The layout of feature columns ``names`` (``feature_columns``' names)."""
        names = list(names)
        return cls(**{k: names.index(k) for k in ("X", "Z", "x", "y", "w", "h", "a") if k in names})

    @property
    def moves(self) -> bool:
        """Whether a turn changes anything in this layout (``invariant`` features do not move)."""
        return (self.X is not None and self.Z is not None) or (self.x is not None and self.w is not None)


@dataclass(frozen=True)
class Lens:
    """The pinhole a graph's boxes were measured through, in image units: focal length ``f`` and principal
    point ``c`` in image widths, principal row ``cv`` in image heights."""

    f: float
    c: float = 0.5
    cv: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.f) and self.f > 0):
            raise ValueError(f"the focal length must be positive, got {self.f}")

    @classmethod
    def of_fov(cls, hfov_deg: float) -> Lens:
        """A centred pinhole of horizontal field of view ``hfov_deg`` (``vpr-sim``'s cameras: 90)."""
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError(f"hfov_deg must be between 0 and 180 degrees, got {hfov_deg}")
        return cls(0.5 / math.tan(math.radians(hfov_deg) / 2))

    @classmethod
    def of_intrinsics(cls, k: Intrinsics, image_size: tuple[int, int]) -> Lens:
        """The pinhole of a frame's intrinsics and ``(width, height)`` (pixel centres at integers, as
        ``vpr.runtime.graph`` measures boxes: a box's outer edge is half a pixel out)."""
        w, h = image_size
        return cls(k.fx / w, (k.cx + 0.5) / w, (k.cy + 0.5) / h)


def turn_graphs(
    x: np.ndarray,
    m: np.ndarray,
    a: np.ndarray,
    theta: np.ndarray,
    cols: TurnColumns,
    lens: Lens,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The padded batch seen from cameras turned by ``theta`` radians (left positive), one angle per graph.

    Args:
        x: node features, padded (float32).
        m: node mask, 1 for real nodes.
        a: dense adjacency.
        theta: the turn of each graph.
        cols: where ``X, Z, x, y, w, h, a`` sit (``TurnColumns.of``).
        lens: the camera the graphs came from (``Lens.of_intrinsics``, ``Lens.of_fov``).

    Shapes:
        x: [B, K, F]; m: [B, K]; a: [B, K, K]; theta: [B]. Returns arrays of the same shapes and dtype; a graph
        whose every node would leave the view is returned unturned.
    """
    dtype = x.dtype
    orig = x
    x = x.astype(np.float64)
    t = np.asarray(theta, np.float64)[:, None]
    keep = np.asarray(m, np.float64).copy()
    if cols.X is not None and cols.Z is not None:
        X, Z = x[..., cols.X].copy(), x[..., cols.Z].copy()
        c, s = np.cos(t), np.sin(t)
        x[..., cols.X], x[..., cols.Z] = X * c + Z * s, Z * c - X * s
    if cols.x is not None and cols.w is not None:
        f, c0 = lens.f, lens.c
        left, right = math.atan(-c0 / f), math.atan((1.0 - c0) / f)  # the azimuths of the image's edges
        u0, u1 = x[..., cols.x], x[..., cols.x] + x[..., cols.w]
        p0, p1 = np.arctan((u0 - c0) / f) + t, np.arctan((u1 - c0) / f) + t
        pc = (p0 + p1) / 2
        keep = keep * ((pc > left) & (pc < right))
        n0 = np.clip(c0 + f * np.tan(np.clip(p0, -_HALF_PI, _HALF_PI)), 0.0, 1.0)
        n1 = np.clip(c0 + f * np.tan(np.clip(p1, -_HALF_PI, _HALF_PI)), 0.0, 1.0)
        old_w = np.maximum(x[..., cols.w], 1e-6)
        x[..., cols.x], x[..., cols.w] = n0, n1 - n0
        area = (n1 - n0) / old_w
        if cols.y is not None and cols.h is not None:
            cv = lens.cv
            scale = np.cos(pc - t) / np.cos(np.clip(pc, -_HALF_PI, _HALF_PI))
            v0 = np.clip(cv + (x[..., cols.y] - cv) * scale, 0.0, 1.0)
            v1 = np.clip(cv + (x[..., cols.y] + x[..., cols.h] - cv) * scale, 0.0, 1.0)
            old_h = np.maximum(x[..., cols.h], 1e-6)
            area = area * (v1 - v0) / old_h
            x[..., cols.y], x[..., cols.h] = v0, v1 - v0
        if cols.a is not None:
            x[..., cols.a] = x[..., cols.a] * area
    lost = keep.sum(1) == 0
    keep = np.where(lost[:, None], m, keep)
    out = np.where(lost[:, None, None], orig, x) * keep[..., None]
    return out.astype(dtype), keep.astype(m.dtype), (a * keep[:, :, None] * keep[:, None, :]).astype(a.dtype)
