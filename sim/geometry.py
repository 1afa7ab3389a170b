"""Primitive instancing: boxes, upright cylinders and spheres into one triangle soup with attributes.

``trimesh`` builds the unit meshes once; instances are scaled, turned about the vertical axis and moved
in numpy, kind by kind, so a street of tens of thousands of primitives builds in well under a second.
Each triangle carries its class id, base colour (linear RGB), material and object id.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import cache

import numpy as np


class Material(IntEnum):
    """Surface kinds: each has its own procedural texture and behaviour under light."""

    PLAIN = 0
    BRICK = 1
    ASPHALT = 2
    GLASS = 3  # windows: reflect the sky by day, may be lit from inside at night, no depth reading
    LAMP = 4  # street-lamp heads: emissive at night
    FOLIAGE = 5
    PAINT = 6  # car bodies, lane markings
    CONCRETE = 7  # sidewalk tiles
    GRASS = 8


class Kind(IntEnum):
    BOX = 0
    CYLINDER = 1
    SPHERE = 2


@cache
def _unit_mesh(kind: Kind) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and faces (F, 3) of a unit primitive centred at the origin, extents 1."""
    import trimesh

    if kind is Kind.BOX:
        m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    elif kind is Kind.CYLINDER:
        m = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=10)
    else:
        m = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


@dataclass
class Mesh:
    """A triangle soup with per-triangle attributes."""

    triangles: np.ndarray  # (F, 3, 3) float32
    normals: np.ndarray  # (F, 3) float32, unit
    label: np.ndarray  # (F,) uint8, class id
    color: np.ndarray  # (F, 3) float32, linear RGB albedo
    material: np.ndarray  # (F,) uint8, Material
    obj: np.ndarray  # (F,) int32, object id (windows light up per object)

    @property
    def num_triangles(self) -> int:
        return len(self.triangles)


class SceneBuilder:
    """Collects primitives; ``build`` instances them all at once."""

    def __init__(self) -> None:
        self._rows: list[tuple] = []

    def __len__(self) -> int:
        return len(self._rows)

    def add(
        self,
        kind: Kind,
        center: tuple[float, float, float],
        size: tuple[float, float, float],
        label: int,
        color: tuple[float, float, float],
        material: Material = Material.PLAIN,
        yaw: float = 0.0,
    ) -> int:
        """Add one primitive; ``center`` is the centre of its bounding box, ``size`` its extents
        before the turn by ``yaw`` radians about the vertical. Returns its object id."""
        self._rows.append((int(kind), *center, *size, yaw, label, *color, int(material)))
        return len(self._rows) - 1

    def box_on(
        self,
        x: float,
        y: float,
        z0: float,
        sx: float,
        sy: float,
        sz: float,
        label: int,
        color: tuple[float, float, float],
        material: Material = Material.PLAIN,
        yaw: float = 0.0,
    ) -> int:
        """A box standing on height ``z0``."""
        return self.add(Kind.BOX, (x, y, z0 + sz / 2), (sx, sy, sz), label, color, material, yaw)

    def keep_near(self, points_xy: np.ndarray, radius: float) -> None:
        """Drop primitives whose centre is farther than ``radius`` (horizontally) from every point."""
        if not self._rows:
            return
        rows = np.array(self._rows, dtype=np.float64)
        c = rows[:, 1:3]
        keep = np.zeros(len(rows), dtype=bool)
        big = np.maximum(rows[:, 4], rows[:, 5]) > radius  # ground planes and roads always stay
        for s in range(0, len(points_xy), 256):
            p = points_xy[s : s + 256]
            d2 = ((c[:, None, :] - p[None, :, :]) ** 2).sum(axis=2).min(axis=1)
            keep |= d2 <= radius * radius
        keep |= big
        self._rows = [r for r, k in zip(self._rows, keep, strict=True) if k]

    def build(self) -> Mesh:
        if not self._rows:
            raise ValueError("the scene is empty")
        rows = np.array(self._rows, dtype=np.float64)
        parts = []
        for kind in Kind:
            sel = np.flatnonzero(rows[:, 0] == int(kind))
            if len(sel) == 0:
                continue
            verts, faces = _unit_mesh(kind)
            r = rows[sel]
            center, size, yaw = r[:, 1:4], r[:, 4:7], r[:, 7]
            v = verts[None, :, :] * size[:, None, :]  # (P, V, 3)
            c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
            x = v[..., 0] * c - v[..., 1] * s
            y = v[..., 0] * s + v[..., 1] * c
            v = np.stack([x, y, v[..., 2]], axis=-1) + center[:, None, :]
            tris = v[:, faces]  # (P, F, 3, 3)
            nf = len(faces)
            parts.append(
                (
                    tris.reshape(-1, 3, 3),
                    np.repeat(r[:, 8], nf),
                    np.repeat(r[:, 9:12], nf, axis=0),
                    np.repeat(r[:, 12], nf),
                    np.repeat(sel, nf),
                )
            )
        tris = np.concatenate([p[0] for p in parts]).astype(np.float32)
        n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = n / np.where(norm > 0, norm, 1.0)
        return Mesh(
            triangles=tris,
            normals=n.astype(np.float32),
            label=np.concatenate([p[1] for p in parts]).astype(np.uint8),
            color=np.concatenate([p[2] for p in parts]).astype(np.float32),
            material=np.concatenate([p[3] for p in parts]).astype(np.uint8),
            obj=np.concatenate([p[4] for p in parts]).astype(np.int32),
        )
