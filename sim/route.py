"""The route the vehicle drives, and camera poses along it.

The route is a serpentine through the street grid (east along one street, a block north, west along
the next, ...), corners rounded with circular arcs, driven in the right-hand lane. A position on the
route is its arc length ``s``; places are ``floor(s / place_spacing)``, identical for every traversal.
Traversals differ by small, smooth deviations (lane position, heading) and a per-frame jitter along the
route, as repeated drives do.

Camera axes are OpenCV's (x right, y down, z forward); the world's z is up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vpr.sim.config import SimConfig, Traversal, WorldConfig, camera_yaw_deg

ROW_BLOCKS = 3  # blocks per serpentine row


def grid_rows(length: float, world: WorldConfig) -> int:
    """Serpentine rows needed for a route of ``length`` metres (with room to spare at the end)."""
    per_row = (ROW_BLOCKS + 1) * world.block
    return max(1, math.ceil((length + world.block) / per_row))


def corner_points(length: float, world: WorldConfig) -> np.ndarray:
    """The serpentine's intersections, (K, 2): street centre lines at multiples of ``block``."""
    rows = grid_rows(length, world)
    b, w = world.block, ROW_BLOCKS * world.block
    pts = [(0.0, 0.0)]
    for r in range(rows):
        x_end = w if r % 2 == 0 else 0.0
        pts.append((x_end, r * b))
        pts.append((x_end, (r + 1) * b))
    return np.array(pts, dtype=np.float64)


@dataclass(frozen=True)
class Route:
    """A densely sampled lane path: positions (N, 2), unit headings (N, 2), arc lengths (N,)."""

    xy: np.ndarray
    heading: np.ndarray
    s: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and unit heading at arc length(s) ``s`` (linear interpolation)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        hx = np.interp(s, self.s, self.heading[:, 0])
        hy = np.interp(s, self.s, self.heading[:, 1])
        h = np.stack([hx, hy], axis=-1)
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        return np.stack([x, y], axis=-1), h


def build_route(length: float, world: WorldConfig, step: float = 0.1) -> Route:
    """The lane path of a route at least ``length`` metres long."""
    corners = corner_points(length, world)
    centre = _round_corners(corners, world.corner_radius, step)
    d = np.gradient(centre, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    right = np.stack([d[:, 1], -d[:, 0]], axis=1)
    lane = centre + right * world.lane_offset
    seg = np.linalg.norm(np.diff(lane, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < length:
        raise AssertionError(f"route of {s[-1]:.1f} m is shorter than the {length:.1f} m asked for")
    return Route(xy=lane, heading=d, s=s)


def _round_corners(corners: np.ndarray, radius: float, step: float) -> np.ndarray:
    """A polyline through ``corners`` with each interior corner replaced by a tangent arc."""
    out = [corners[0]]
    for i in range(1, len(corners) - 1):
        p0, p1, p2 = corners[i - 1], corners[i], corners[i + 1]
        a = (p0 - p1) / np.linalg.norm(p0 - p1)
        b = (p2 - p1) / np.linalg.norm(p2 - p1)
        t_start, t_end = p1 + a * radius, p1 + b * radius
        out.extend(_line(out[-1], t_start, step)[1:])
        centre = p1 + (a + b) * radius  # right-angle corners: the arc centre is off both legs
        a0 = math.atan2(*(t_start - centre)[::-1])
        a1 = math.atan2(*(t_end - centre)[::-1])
        da = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
        n = max(2, math.ceil(abs(da) * radius / step))
        ang = a0 + da * np.linspace(0.0, 1.0, n + 1)[1:]
        out.extend(centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1))
    out.extend(_line(out[-1], corners[-1], step)[1:])
    return np.array(out)


def _line(p: np.ndarray, q: np.ndarray, step: float) -> np.ndarray:
    n = max(1, math.ceil(np.linalg.norm(q - p) / step))
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return p[None] * (1 - t) + q[None] * t


def frame_arclengths(config: SimConfig) -> np.ndarray:
    """Nominal route position of every frame of a traversal: the middle of each frame step."""
    return (np.arange(config.frames_per_traversal) + 0.5) * config.frame_step


@dataclass(frozen=True)
class VehiclePose:
    xy: np.ndarray  # (2,)
    yaw: float  # radians, 0 = world +x


def vehicle_poses(route: Route, config: SimConfig, traversal: Traversal) -> list[VehiclePose]:
    """Where the vehicle is at each frame of ``traversal``: on the nominal route, shifted ``traversal.lane``
    metres to the left, plus deviations."""
    s_nom = frame_arclengths(config)
    rng = np.random.default_rng([config.seed, 11, traversal.index])
    if traversal.index == 0:  # the first traversal drives the nominal path: the reference drive
        lat_amp, yaw_amp, jitter = 0.0, 0.0, 0.0
    else:
        lat_amp, yaw_amp, jitter = 0.35, math.radians(2.5), 0.3
    ph1, ph2 = rng.uniform(0, 2 * math.pi, size=2)
    s = s_nom + rng.uniform(-jitter, jitter, size=len(s_nom))
    xy, h = route.at(s)
    right = np.stack([h[:, 1], -h[:, 0]], axis=1)
    lateral = lat_amp * np.sin(2 * math.pi * s / 37.0 + ph1) - traversal.lane
    xy = xy + right * lateral[:, None]
    yaw = np.arctan2(h[:, 1], h[:, 0]) + yaw_amp * np.sin(2 * math.pi * s / 23.0 + ph2)
    return [VehiclePose(xy=xy[i], yaw=float(yaw[i])) for i in range(len(s))]


def camera_pose(vehicle: VehiclePose, camera: str, config: SimConfig) -> np.ndarray:
    """4x4 camera-to-world matrix (OpenCV camera axes) of ``camera`` on the vehicle.

    ``left`` looks 90 degrees left (its forward is the vehicle's left), ``yawN`` N degrees left of the
    driving direction (``yaw90`` has ``left``'s pose); ``down`` looks straight down from
    ``down_altitude``, the image's top towards the driving direction.
    """
    turn = camera_yaw_deg(camera)  # raises on unknown names
    c, s = math.cos(vehicle.yaw), math.sin(vehicle.yaw)
    fwd = np.array([c, s, 0.0])
    right = np.array([s, -c, 0.0])
    down = np.array([0.0, 0.0, -1.0])
    x, y = vehicle.xy
    if turn is None:
        axes = (right, -fwd, down)
        z = config.camera.down_altitude
    else:
        a = vehicle.yaw + math.radians(turn)
        look = np.array([math.cos(a), math.sin(a), 0.0])
        axes = (np.array([look[1], -look[0], 0.0]), down, look)
        z = config.camera.mount_height
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = axes
    pose[:3, 3] = (x, y, z)
    return pose
