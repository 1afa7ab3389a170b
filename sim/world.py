"""The procedural street world: a grid of blocks, what stands on them, and what changes between drives.

``build_world(config, traversal)`` returns the scene of one traversal: the static world (the same for
every traversal of a seed: roads, sidewalks, lane markings and crossings, buildings with windows and
cornices, walls, fences, hedges, parks, trees, street lamps, signs, traffic lights, benches) plus what
changes between drives (parked and oncoming cars, pedestrians) and with the season (foliage colour and
size, bare trees in winter, the colour of grass and hedges).

Streets run along world x and y at multiples of ``block``; blocks lie between them. All randomness
comes from generators seeded by ``(seed, purpose[, traversal])``, so a seed always makes the same world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vpr.runtime.classes import CLASS_IDS as C
from vpr.sim.config import SimConfig, Traversal
from vpr.sim.geometry import Kind, Material, Mesh, SceneBuilder
from vpr.sim.route import ROW_BLOCKS, Route, build_route, grid_rows

# fmt: off
# Palettes, a few colours (r, g, b in [0, 1]) a line.
BUILDING_COLORS = (
    (0.55, 0.45, 0.35), (0.45, 0.2, 0.15), (0.6, 0.58, 0.55), (0.75, 0.72, 0.65), (0.35, 0.33, 0.32),
    (0.5, 0.52, 0.6), (0.62, 0.5, 0.3), (0.3, 0.22, 0.18), (0.7, 0.62, 0.55), (0.42, 0.45, 0.4),
)
CAR_COLORS = (
    (0.6, 0.05, 0.05), (0.05, 0.1, 0.4), (0.7, 0.7, 0.72), (0.05, 0.05, 0.05),
    (0.85, 0.85, 0.85), (0.1, 0.3, 0.12), (0.6, 0.45, 0.1), (0.3, 0.3, 0.33),
)
# fmt: on
CLOTHES = ((0.1, 0.1, 0.15), (0.5, 0.1, 0.1), (0.15, 0.25, 0.5), (0.6, 0.55, 0.4), (0.2, 0.35, 0.2), (0.7, 0.7, 0.7))
FOLIAGE = {  # season -> (colour, canopy scale)
    "spring": ((0.25, 0.5, 0.12), 0.9),
    "summer": ((0.1, 0.3, 0.06), 1.0),
    "autumn": ((0.6, 0.3, 0.05), 0.85),
    "winter": ((0.28, 0.22, 0.17), 0.55),  # bare branches
}
GRASS = {
    "spring": (0.3, 0.5, 0.15),
    "summer": (0.22, 0.38, 0.1),
    "autumn": (0.4, 0.35, 0.15),
    "winter": (0.8, 0.82, 0.85),
}
HEDGE = {
    "spring": (0.12, 0.35, 0.1),
    "summer": (0.08, 0.25, 0.06),
    "autumn": (0.2, 0.25, 0.08),
    "winter": (0.12, 0.18, 0.1),
}
WINDOW_GLASS = (0.06, 0.08, 0.1)
VISIBLE_RADIUS = 110.0  # primitives farther than this from the route are left out
CAR_CLEARANCE = 3.0  # metres between the route and the centre of any other car


@dataclass
class Scene:
    """What a renderer needs for one traversal."""

    mesh: Mesh
    lamps: np.ndarray  # (L, 3) street-lamp head positions (light sources at night)
    route: Route


@dataclass(frozen=True)
class _Side:
    """One side of a block facing a street: from ``a`` to ``b`` along the kerb; ``inward`` points
    into the block."""

    a: np.ndarray
    b: np.ndarray
    inward: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.b - self.a))

    @property
    def along(self) -> np.ndarray:
        return (self.b - self.a) / self.length

    @property
    def yaw(self) -> float:
        d = self.along
        return math.atan2(d[1], d[0])

    def point(self, t: float, depth: float) -> np.ndarray:
        """``t`` metres along the side, ``depth`` metres into the block from the kerb."""
        return self.a + self.along * t + self.inward * depth


def build_world(config: SimConfig, traversal: Traversal) -> Scene:
    """The scene of ``traversal``: the seed's static world plus this traversal's changes."""
    route = build_route(config.route_length, config.world)
    builder = SceneBuilder()
    lamps = _static_world(builder, config, traversal.season)
    every = max(1, len(route.xy) // 2000)
    samples = route.xy[::every]
    driven = samples
    if traversal.lane:  # keep the other lane clear too: the vehicle drives there on this traversal
        h = route.heading[::every]
        driven = np.concatenate([samples, samples - np.stack([h[:, 1], -h[:, 0]], axis=1) * traversal.lane])
    _dynamic_objects(builder, config, traversal, driven)
    builder.keep_near(samples, VISIBLE_RADIUS)
    return Scene(mesh=builder.build(), lamps=lamps, route=route)


def _grid(config: SimConfig) -> tuple[range, range]:
    rows = grid_rows(config.route_length, config.world)
    return range(-1, ROW_BLOCKS + 1), range(-1, rows + 1)  # blocks i (x) and j (y), with a ring outside


def _sides(config: SimConfig, i: int, j: int) -> list[_Side]:
    """The four kerb lines of block (i, j), counter-clockwise, each with its inward normal."""
    w = config.world
    hw = w.road_width / 2
    x0, x1 = i * w.block + hw, (i + 1) * w.block - hw
    y0, y1 = j * w.block + hw, (j + 1) * w.block - hw
    p = [np.array(v) for v in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
    inward = [np.array(v, dtype=float) for v in ((0, 1), (-1, 0), (0, -1), (1, 0))]
    return [_Side(p[k], p[(k + 1) % 4], inward[k]) for k in range(4)]


def _static_world(b: SceneBuilder, config: SimConfig, season: str) -> np.ndarray:
    w = config.world
    rng = np.random.default_rng([config.seed, 1])
    bi, bj = _grid(config)
    lamps: list[tuple[float, float, float]] = []
    # The road: one slab under the whole grid; beyond it, open ground.
    x_lo, x_hi = bi.start * w.block, bi.stop * w.block
    y_lo, y_hi = bj.start * w.block, bj.stop * w.block
    cx, cy, ex, ey = (x_lo + x_hi) / 2, (y_lo + y_hi) / 2, x_hi - x_lo, y_hi - y_lo
    b.box_on(cx, cy, -0.3, ex, ey, 0.3, C["road"], (0.16, 0.16, 0.17), Material.ASPHALT)
    b.box_on(cx, cy, -0.6, ex + 2000, ey + 2000, 0.25, C["terrain"], GRASS[season], Material.GRASS)
    _lane_markings(b, config, bi, bj)
    for i in bi:
        for j in bj:
            _block(b, config, rng, i, j, season, lamps)
    return np.array(lamps, dtype=np.float64).reshape(-1, 3)


def _lane_markings(b: SceneBuilder, config: SimConfig, bi: range, bj: range) -> None:
    """Dashed centre lines between intersections and zebra crossings before them."""
    w = config.world
    white = (0.85, 0.85, 0.8)
    clear = w.road_width / 2 + w.sidewalk_width + 1.0  # keep intersections free
    for horizontal in (True, False):
        lines, spans = (bj, bi) if horizontal else (bi, bj)
        for k in range(lines.start + 1, lines.stop):  # street centre lines strictly inside the grid
            c = k * w.block
            for m in range(spans.start, spans.stop):
                lo, hi = m * w.block + clear, (m + 1) * w.block - clear
                for t in np.arange(lo + 1.5, hi - 1.5, 7.0):
                    x, y = (t, c) if horizontal else (c, t)
                    sx, sy = (3.0, 0.15) if horizontal else (0.15, 3.0)
                    b.box_on(x, y, 0.0, sx, sy, 0.02, C["lane_marking"], white, Material.PAINT)
                for end in (lo - 0.6, hi + 0.6):  # zebra stripes across the street
                    for q in np.arange(-w.road_width / 2 + 0.6, w.road_width / 2 - 0.3, 1.0):
                        x, y = (end, c + q) if horizontal else (c + q, end)
                        sx, sy = (2.0, 0.5) if horizontal else (0.5, 2.0)
                        b.box_on(x, y, 0.0, sx, sy, 0.02, C["lane_marking"], white, Material.PAINT)


def _block(
    b: SceneBuilder, config: SimConfig, rng: np.random.Generator, i: int, j: int, season: str, lamps: list
) -> None:
    w = config.world
    kerb, sw = w.kerb_height, w.sidewalk_width
    inner = w.block - w.road_width
    cx, cy = (i + 0.5) * w.block, (j + 0.5) * w.block
    tile = tuple(float(v) for v in rng.uniform(0.45, 0.6) * np.array([1.0, 0.98, 0.95]))
    b.box_on(cx, cy, 0.0, inner, inner, kerb, C["sidewalk"], tile, Material.CONCRETE)
    core = inner - 2 * sw
    b.box_on(cx, cy, kerb, core, core, 0.05, C["terrain"], GRASS[season], Material.GRASS)
    for k, side in enumerate(_sides(config, i, j)):
        park = rng.random() < w.park_fraction
        if park:
            _park_side(b, config, rng, side, season)
        else:
            _building_side(b, config, rng, side, season)
        _furniture(b, config, rng, side, season, lamps, lamp_phase=(i + j + k) % 2)


def _building_side(b: SceneBuilder, config: SimConfig, rng: np.random.Generator, side: _Side, season: str) -> None:
    w = config.world
    z0 = w.kerb_height
    margin = w.sidewalk_width + 0.5
    t = margin + rng.uniform(0.0, 2.0)
    end = side.length - margin
    while t < end - 6.0:
        front = min(rng.uniform(*w.building_frontage), end - t)
        depth = rng.uniform(10.0, 18.0)
        height = rng.uniform(*w.building_height)
        setback = w.sidewalk_width + rng.choice([0.0, 0.0, 1.5, 3.0])
        color = BUILDING_COLORS[rng.integers(len(BUILDING_COLORS))]
        tint = rng.uniform(0.85, 1.15) * np.array(w.facade_tint)
        color = tuple(float(v) for v in np.clip(np.array(color) * tint, 0, 1))
        mat = Material.BRICK if rng.random() < w.brick_fraction else Material.PLAIN
        c = side.point(t + front / 2, setback + depth / 2)
        b.box_on(c[0], c[1], z0, front, depth, height, C["building"], color, mat, side.yaw)
        cornice = tuple(float(v) for v in np.array(color) * 0.7)
        c2 = side.point(t + front / 2, setback + depth / 2 - 0.2)
        b.box_on(
            c2[0], c2[1], z0 + height, front + 0.3, depth + 0.4, 0.4, C["building"], cornice, Material.PLAIN, side.yaw
        )
        _windows(b, rng, side, t, front, setback, z0, height)
        if setback > w.sidewalk_width:  # a low wall or fence in front of a set-back building
            fc = side.point(t + front / 2, w.sidewalk_width + 0.15)
            if rng.random() < 0.5:
                b.box_on(
                    fc[0], fc[1], z0, front - 0.4, 0.25, 1.0, C["wall"], (0.55, 0.5, 0.45), Material.BRICK, side.yaw
                )
            else:
                b.box_on(
                    fc[0], fc[1], z0, front - 0.4, 0.06, 1.3, C["fence"], (0.25, 0.25, 0.27), Material.PLAIN, side.yaw
                )
        t += front
        gap = rng.choice([0.2, 0.2, 3.0, 6.0])
        if gap > 1.0 and t + gap < end:
            _gap(b, config, rng, side, t, gap, season)
        t += gap


def _windows(
    b: SceneBuilder,
    rng: np.random.Generator,
    side: _Side,
    t0: float,
    front: float,
    setback: float,
    z0: float,
    height: float,
) -> None:
    """A grid of windows on the street facade, a shop front on the ground floor now and then."""
    floor_h, spacing = 3.2, rng.uniform(2.6, 3.6)
    win_w, win_h = rng.uniform(1.0, 1.6), rng.uniform(1.2, 1.8)
    n_cols = int((front - 1.0) // spacing)
    if n_cols < 1:
        return
    offset = (front - n_cols * spacing) / 2 + spacing / 2
    shop = rng.random() < 0.4
    for f in range(int((height - 1.0) // floor_h)):
        zc = z0 + f * floor_h + 1.0 + win_h / 2
        if f == 0 and shop:
            c = side.point(t0 + front / 2, setback - 0.03)
            b.add(
                Kind.BOX,
                (c[0], c[1], z0 + 1.4),
                (front * 0.8, 0.1, 2.2),
                C["building"],
                WINDOW_GLASS,
                Material.GLASS,
                side.yaw,
            )
            continue
        for col in range(n_cols):
            c = side.point(t0 + offset + col * spacing, setback - 0.03)
            b.add(
                Kind.BOX, (c[0], c[1], zc), (win_w, 0.1, win_h), C["building"], WINDOW_GLASS, Material.GLASS, side.yaw
            )


def _gap(
    b: SceneBuilder, config: SimConfig, rng: np.random.Generator, side: _Side, t: float, gap: float, season: str
) -> None:
    """What stands between two buildings: a wall, a fence, a hedge or a tree."""
    w = config.world
    z0 = w.kerb_height
    c = side.point(t + gap / 2, w.sidewalk_width + 0.3)
    kind = rng.integers(4)
    if kind == 0:
        b.box_on(c[0], c[1], z0, gap - 0.3, 0.3, 2.2, C["wall"], (0.5, 0.47, 0.42), Material.BRICK, side.yaw)
    elif kind == 1:
        b.box_on(c[0], c[1], z0, gap - 0.3, 0.06, 1.6, C["fence"], (0.3, 0.3, 0.32), Material.PLAIN, side.yaw)
    elif kind == 2:
        b.box_on(c[0], c[1], z0, gap - 0.3, 0.9, 1.3, C["hedge"], HEDGE[season], Material.FOLIAGE, side.yaw)
    else:
        tc = side.point(t + gap / 2, w.sidewalk_width + 2.0)
        _tree(b, rng, tc, z0, season, w.tree_scale)


def _park_side(b: SceneBuilder, config: SimConfig, rng: np.random.Generator, side: _Side, season: str) -> None:
    """A park behind a hedge or a fence, with trees and benches."""
    w = config.world
    z0 = w.kerb_height
    margin = w.sidewalk_width + 1.0
    length = side.length - 2 * margin
    c = side.point(side.length / 2, w.sidewalk_width + 0.5)
    if rng.random() < 0.6:
        b.box_on(
            c[0], c[1], z0, length, 0.9, rng.uniform(0.9, 1.5), C["hedge"], HEDGE[season], Material.FOLIAGE, side.yaw
        )
    else:
        b.box_on(c[0], c[1], z0, length, 0.06, 1.4, C["fence"], (0.2, 0.22, 0.2), Material.PLAIN, side.yaw)
    for t in np.arange(margin + 3.0, side.length - margin - 2.0, rng.uniform(7.0, 11.0)):
        tc = side.point(t + rng.uniform(-1, 1), w.sidewalk_width + rng.uniform(3.0, 9.0))
        _tree(b, rng, tc, z0, season, w.tree_scale)
    for t in np.arange(margin + 8.0, side.length - margin - 4.0, 17.0):
        _bench(b, side, t, w.sidewalk_width - 0.6, z0, facing_street=True)


def _tree(b: SceneBuilder, rng: np.random.Generator, c: np.ndarray, z0: float, season: str, size: float) -> None:
    trunk_h = rng.uniform(2.0, 3.2)
    b.add(Kind.CYLINDER, (c[0], c[1], z0 + trunk_h / 2), (0.3, 0.3, trunk_h), C["vegetation"], (0.2, 0.14, 0.08))
    color, scale = FOLIAGE[season]
    r = rng.uniform(1.4, 2.8) * scale * size
    tint = rng.uniform(0.85, 1.15)
    col = tuple(float(v) for v in np.clip(np.array(color) * tint, 0, 1))
    b.add(
        Kind.SPHERE,
        (c[0], c[1], z0 + trunk_h + r * 0.8),
        (2 * r, 2 * r, 1.7 * r),
        C["vegetation"],
        col,
        Material.FOLIAGE,
    )


def _bench(b: SceneBuilder, side: _Side, t: float, depth: float, z0: float, facing_street: bool) -> None:
    c = side.point(t, depth)
    brown = (0.35, 0.22, 0.12)
    b.box_on(c[0], c[1], z0 + 0.4, 1.8, 0.5, 0.08, C["bench"], brown, Material.PLAIN, side.yaw)
    back = side.point(t, depth + (0.25 if facing_street else -0.25))
    b.box_on(back[0], back[1], z0 + 0.45, 1.8, 0.06, 0.5, C["bench"], brown, Material.PLAIN, side.yaw)
    for dx in (-0.75, 0.75):
        leg = side.point(t + dx, depth)
        b.box_on(leg[0], leg[1], z0, 0.08, 0.45, 0.4, C["bench"], (0.15, 0.15, 0.15), Material.PLAIN, side.yaw)


def _furniture(
    b: SceneBuilder, config: SimConfig, rng: np.random.Generator, side: _Side, season: str, lamps: list, lamp_phase: int
) -> None:
    """On the sidewalk along a kerb: lamps, trees, signs near the corners, a traffic light, benches."""
    w = config.world
    z0 = w.kerb_height
    kerb_off = 0.6
    for t in np.arange(8.0 + w.lamp_spacing / 2 * lamp_phase, side.length - 6.0, w.lamp_spacing):
        c = side.point(t, kerb_off)
        b.add(Kind.CYLINDER, (c[0], c[1], z0 + 3.0), (0.2, 0.2, 6.0), C["pole"], (0.3, 0.3, 0.32))
        arm = side.point(t, kerb_off - 0.6)
        b.box_on(arm[0], arm[1], z0 + 5.9, 0.12, 1.3, 0.1, C["pole"], (0.3, 0.3, 0.32), Material.PLAIN, side.yaw)
        head = side.point(t, kerb_off - 1.2)
        b.box_on(head[0], head[1], z0 + 5.7, 0.35, 0.6, 0.2, C["pole"], (0.9, 0.9, 0.85), Material.LAMP, side.yaw)
        lamps.append((head[0], head[1], z0 + 5.6))
    for t in np.arange(14.0, side.length - 10.0, 9.0):
        if rng.random() < w.street_trees:
            _tree(b, rng, side.point(t + rng.uniform(-1.5, 1.5), 1.3), z0, season, w.tree_scale)
        elif rng.random() < 0.08:
            _bench(b, side, t, 1.4, z0, facing_street=False)
    # A sign near the start of the side, a traffic light at the far corner.
    s = side.point(4.0, 0.4)
    b.add(Kind.CYLINDER, (s[0], s[1], z0 + 1.3), (0.1, 0.1, 2.6), C["pole"], (0.5, 0.5, 0.5))
    sign_col = ((0.7, 0.05, 0.05), (0.05, 0.15, 0.6), (0.85, 0.85, 0.85), (0.8, 0.6, 0.0))[rng.integers(4)]
    b.box_on(s[0], s[1], z0 + 2.3, 0.7, 0.05, 0.7, C["traffic_sign"], sign_col, Material.PAINT, side.yaw + math.pi / 2)
    if rng.random() < 0.7:
        tl = side.point(side.length - 3.0, 0.4)
        b.add(Kind.CYLINDER, (tl[0], tl[1], z0 + 1.75), (0.16, 0.16, 3.5), C["pole"], (0.2, 0.2, 0.2))
        b.box_on(
            tl[0], tl[1], z0 + 3.2, 0.35, 0.35, 0.95, C["traffic_light"], (0.08, 0.08, 0.06), Material.PAINT, side.yaw
        )


def _dynamic_objects(b: SceneBuilder, config: SimConfig, traversal: Traversal, route_xy: np.ndarray) -> None:
    """Parked and moving cars and pedestrians: placed anew for every traversal, never on the route
    itself (the vehicle would drive through them)."""
    w = config.world
    rng = np.random.default_rng([config.seed, 2, traversal.index])
    bi, bj = _grid(config)

    def clear(p: np.ndarray) -> bool:
        return bool(((route_xy - p) ** 2).sum(axis=1).min() > CAR_CLEARANCE**2)

    for i in bi:
        for j in bj:
            for side in _sides(config, i, j):
                for t in np.arange(10.0, side.length - 10.0, 6.0):
                    if rng.random() < w.parking_occupancy and clear(p := side.point(t, -1.2)):
                        _car(b, rng, p, side.yaw)
                n_ped = rng.poisson(w.pedestrians_per_100m * side.length / 100.0)
                for _ in range(n_ped):
                    p = side.point(rng.uniform(2.0, side.length - 2.0), rng.uniform(0.9, w.sidewalk_width - 0.4))
                    _pedestrian(b, rng, p, w.kerb_height)
                if rng.random() < 0.3:  # a car driving in the lane next to this side's kerb
                    p = side.point(rng.uniform(12.0, side.length - 12.0), -(w.road_width * 0.5 - w.lane_offset))
                    if clear(p):
                        _car(b, rng, p, side.yaw)


def _car(b: SceneBuilder, rng: np.random.Generator, c: np.ndarray, yaw: float) -> None:
    color = CAR_COLORS[rng.integers(len(CAR_COLORS))]
    yaw += rng.uniform(-0.04, 0.04)
    length = rng.uniform(3.9, 4.8)
    b.box_on(c[0], c[1], 0.0, length - 0.6, 1.6, 0.4, C["car"], (0.03, 0.03, 0.03), Material.PLAIN, yaw)
    b.box_on(c[0], c[1], 0.3, length, 1.8, 0.7, C["car"], color, Material.PAINT, yaw)
    back = -0.2 * length
    cab = (c[0] + back * math.cos(yaw), c[1] + back * math.sin(yaw))
    b.box_on(cab[0], cab[1], 1.0, length * 0.5, 1.6, 0.55, C["car"], WINDOW_GLASS, Material.GLASS, yaw)


def _pedestrian(b: SceneBuilder, rng: np.random.Generator, p: np.ndarray, z0: float) -> None:
    h = rng.uniform(1.55, 1.9)
    col = CLOTHES[rng.integers(len(CLOTHES))]
    b.add(Kind.CYLINDER, (p[0], p[1], z0 + 0.45 * h), (0.42, 0.32, 0.9 * h * 0.95), C["pedestrian"], col)
    b.add(Kind.SPHERE, (p[0], p[1], z0 + h - 0.12), (0.24, 0.24, 0.26), C["pedestrian"], (0.6, 0.45, 0.35))
