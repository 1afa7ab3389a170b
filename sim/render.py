"""Rendering one camera frame: RGB under a lighting condition, exact labels, sensor-like depth.

Per pixel one primary ray (Embree) gives the surface, its class and its distance. Shading is linear
RGB: sky light from above, the sun with cast shadows (a second ray towards the sun), street lamps at
night, windows lit from inside at night and reflecting the sky by day, procedural surface textures
(brick courses, asphalt grain, sidewalk tiles, foliage), then fog by distance, exposure, gamma and
sensor noise. Labels are the ground truth of the hit surface (sky where nothing is hit). Depth is
z-depth from the same hit, degraded as ``DepthSensor`` describes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vpr.runtime.classes import CLASS_IDS
from vpr.sim.config import LIGHTING, SimConfig, Traversal
from vpr.sim.engine import RayEngine, make_engine
from vpr.sim.geometry import Material
from vpr.sim.world import Scene

LAMP_COLOR = np.array([1.0, 0.78, 0.45], dtype=np.float32)
WINDOW_LIGHT = np.array([1.3, 1.0, 0.55], dtype=np.float32)
LAMP_RANGE = 45.0  # lamps farther than this from the camera are not evaluated
MAX_LAMPS = 12


@dataclass(frozen=True)
class RenderedFrame:
    rgb: np.ndarray  # (H, W, 3) uint8, RGB order
    depth_mm: np.ndarray  # (H, W) uint16, 0 = no reading
    labels: np.ndarray  # (H, W) uint8


class Renderer:
    """Renders frames of one traversal's scene. Build once per traversal, call ``render`` per frame."""

    def __init__(self, scene: Scene, config: SimConfig, traversal: Traversal, engine: str = "embree") -> None:
        self.scene = scene
        self.config = config
        self.traversal = traversal
        self.light = LIGHTING[traversal.condition]
        self.engine: RayEngine = make_engine(engine, scene.mesh.triangles)
        cam = config.camera
        fx, fy, cx, cy = cam.intrinsics()
        u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))  # pixel centres, OpenCV convention
        d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        self._dirs_cam = (d / norm).astype(np.float32)  # unit rays in camera axes
        self._zfac = (1.0 / norm[:, 0]).astype(np.float32)  # z-depth = t * zfac
        el, az = math.radians(self.light.sun_elevation_deg), math.radians(self.light.sun_azimuth_deg)
        self._sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)], np.float32)
        n_obj = int(scene.mesh.obj.max()) + 1
        lit_rng = np.random.default_rng([config.seed, 3, traversal.index])
        self._lit_obj = lit_rng.random(n_obj) < self.light.lit_windows

    def render(self, pose: np.ndarray, rng: np.random.Generator) -> RenderedFrame:
        """Render the frame seen from camera-to-world ``pose`` (4x4, OpenCV camera axes)."""
        cam = self.config.camera
        h, w = cam.height, cam.width
        rot = pose[:3, :3].astype(np.float32)
        origin = pose[:3, 3].astype(np.float32)
        dirs = self._dirs_cam @ rot.T
        origins = np.broadcast_to(origin, dirs.shape)
        t, prim = self.engine.intersect(origins, dirs)
        hit = prim >= 0
        labels = np.full(h * w, CLASS_IDS["sky"], dtype=np.uint8)
        labels[hit] = self.scene.mesh.label[prim[hit]]
        rgb = self._shade(dirs, origin, t, prim, hit, rng)
        depth = self._depth(t, prim, hit, dirs, rng)
        return RenderedFrame(rgb=rgb.reshape(h, w, 3), depth_mm=depth.reshape(h, w), labels=labels.reshape(h, w))

    # -- shading -----------------------------------------------------------------------------------

    def _shade(
        self,
        dirs: np.ndarray,
        origin: np.ndarray,
        t: np.ndarray,
        prim: np.ndarray,
        hit: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        L = self.light
        mesh = self.scene.mesh
        color = np.empty((len(dirs), 3), dtype=np.float32)
        color[~hit] = self._sky(dirs[~hit])
        idx = np.flatnonzero(hit)
        p_id = prim[idx]
        d = dirs[idx]
        p = origin + d * t[idx, None]
        n = mesh.normals[p_id]
        n = np.where((np.einsum("ij,ij->i", n, d) > 0)[:, None], -n, n)  # face the camera
        mat = mesh.material[p_id]
        albedo = mesh.color[p_id] * _texture(p, n, mat)[:, None]

        light = np.asarray(L.ambient, np.float32)[None] * (0.65 + 0.35 * n[:, 2:3])
        ndl = np.clip(n @ self._sun, 0.0, None)
        if self._sun[2] > 0 and any(L.sun_color):
            if L.shadows:
                lit = ndl > 0
                so = p[lit] + n[lit] * 0.02
                _, sp = self.engine.intersect(so, np.broadcast_to(self._sun, so.shape))
                shadow = np.zeros(len(p), dtype=bool)
                shadow[np.flatnonzero(lit)[sp >= 0]] = True
                ndl = np.where(shadow, 0.0, ndl)
            light = light + np.asarray(L.sun_color, np.float32)[None] * ndl[:, None]
        if L.lamps_on:
            light = light + self._lamp_light(p, n, origin)
        out = albedo * light

        glass = mat == Material.GLASS
        if np.any(glass):  # windows: sky reflection by day, light from inside at night
            refl = np.asarray(L.sky_horizon, np.float32) * 0.35
            out[glass] += refl
            if L.lit_windows > 0:
                on = glass & self._lit_obj[mesh.obj[p_id]]
                out[on] = WINDOW_LIGHT
        if L.lamps_on:
            out[mat == Material.LAMP] = LAMP_COLOR * 3.0
        if math.isfinite(L.fog_distance):
            f = np.exp(-t[idx] / L.fog_distance)[:, None]
            out = out * f + np.asarray(L.fog_color, np.float32)[None] * (1.0 - f)
        color[idx] = out

        img = np.clip(color * L.exposure, 0.0, 1.0) ** (1.0 / 2.2) * 255.0
        img += rng.normal(0.0, L.noise_sigma, size=img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def _sky(self, dirs: np.ndarray) -> np.ndarray:
        L = self.light
        up = np.clip(dirs[:, 2:3] * 2.5, 0.0, 1.0)
        sky = np.asarray(L.sky_horizon, np.float32) * (1 - up) + np.asarray(L.sky_zenith, np.float32) * up
        if self._sun[2] > 0 and any(L.sun_color) and not math.isfinite(L.fog_distance):
            glow = np.clip(dirs @ self._sun, 0.0, 1.0) ** 24
            sky = sky + np.asarray(L.sun_color, np.float32)[None] * 0.6 * glow[:, None]
        return sky

    def _lamp_light(self, p: np.ndarray, n: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """Light of the street lamps nearest the camera (no shadows: one shadow ray per lamp is too dear)."""
        total = np.zeros((len(p), 3), dtype=np.float32)
        lamps = self.scene.lamps
        if len(lamps):
            dist = np.linalg.norm(lamps[:, :2] - origin[:2], axis=1)
            near = np.argsort(dist, kind="stable")[:MAX_LAMPS]
            near = near[dist[near] < LAMP_RANGE]
            for pos in lamps[near].astype(np.float32):
                v = pos - p
                r = np.linalg.norm(v, axis=1)
                ndl = np.clip(np.einsum("ij,ij->i", n, v) / np.maximum(r, 1e-3), 0.0, None)
                total += LAMP_COLOR[None] * (0.8 * ndl / (1.0 + (r / 5.0) ** 2))[:, None]
        return total

    # -- depth -------------------------------------------------------------------------------------

    def _depth(
        self, t: np.ndarray, prim: np.ndarray, hit: np.ndarray, dirs: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        s = self.config.depth
        cam = self.config.camera
        z = np.where(hit, t * self._zfac, 0.0).astype(np.float32)
        z = z + rng.normal(0.0, 1.0, size=z.shape).astype(np.float32) * (s.noise_floor + s.noise_k * z * z)
        valid = hit & (z > 0) & (z <= s.max_range)
        mesh = self.scene.mesh
        p_safe = np.where(hit, prim, 0)
        valid &= mesh.material[p_safe] != Material.GLASS
        cos = np.abs(np.einsum("ij,ij->i", mesh.normals[p_safe], dirs))
        p_drop = s.dropout + s.dropout_far * (z / s.max_range) ** 2 + s.dropout_grazing * (1.0 - cos) ** 8
        b = s.hole_block
        hb, wb = -(-cam.height // b), -(-cam.width // b)
        field = rng.random((hb, wb), dtype=np.float32)
        field = np.repeat(np.repeat(field, b, axis=0), b, axis=1)[: cam.height, : cam.width].reshape(-1)
        valid &= field >= p_drop
        mm = np.where(valid, np.rint(z * 1000.0), 0.0)
        return np.clip(mm, 0, 65535).astype(np.uint16)


def _hash(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Deterministic value noise in [0, 1) from integer lattice coordinates."""
    x = np.sin(a * 12.9898 + b * 78.233 + c * 37.719) * 43758.5453
    return (x - np.floor(x)).astype(np.float32)


def _texture(p: np.ndarray, n: np.ndarray, mat: np.ndarray) -> np.ndarray:
    """Brightness modulation per surface kind, from world coordinates (stable across frames)."""
    tex = np.ones(len(p), dtype=np.float32)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    vertical = np.abs(n[:, 2]) < 0.5
    along = np.where(np.abs(n[:, 0]) > np.abs(n[:, 1]), y, x)  # horizontal coordinate on a wall

    m = (mat == Material.BRICK) & vertical
    if np.any(m):
        row = np.floor(z[m] / 0.25)
        shift = (row % 2) * 0.5
        u = (along[m] / 0.6 + shift) % 1.0
        vv = (z[m] / 0.25) % 1.0
        mortar = (u < 0.06) | (vv < 0.1)
        tex[m] = np.where(mortar, 0.72, 0.9 + 0.2 * _hash(np.floor(along[m] / 0.6 + shift), row, 0.0))
    m = mat == Material.ASPHALT
    if np.any(m):
        tex[m] = 0.8 + 0.4 * _hash(np.floor(x[m] * 8), np.floor(y[m] * 8), 1.0)
    m = mat == Material.CONCRETE
    if np.any(m):
        joint = ((x[m] % 1.2) < 0.05) | ((y[m] % 1.2) < 0.05)
        tex[m] = np.where(joint, 0.7, 0.92 + 0.16 * _hash(np.floor(x[m] / 1.2), np.floor(y[m] / 1.2), 2.0))
    m = mat == Material.GRASS
    if np.any(m):
        tex[m] = 0.75 + 0.5 * _hash(np.floor(x[m] * 2), np.floor(y[m] * 2), 3.0)
    m = mat == Material.FOLIAGE
    if np.any(m):
        tex[m] = 0.6 + 0.8 * _hash(np.floor(x[m] * 3), np.floor(y[m] * 3), np.floor(z[m] * 3))
    m = (mat == Material.PLAIN) & vertical
    if np.any(m):  # plaster: floors show as faint horizontal bands
        tex[m] = np.where((z[m] % 3.2) < 0.15, 0.8, 0.95 + 0.1 * _hash(np.floor(along[m]), np.floor(z[m]), 4.0))
    return tex
