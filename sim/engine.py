"""Ray engines behind one small interface: closest hit of many rays against a triangle soup.

``EmbreeEngine`` (Intel Embree through ``embreex``) is the one the simulator uses; ``NumpyEngine`` is a
plain Moller-Trumbore reference, far slower, used by tests to check the fast engine and available where
Embree has no wheel. ``make_engine`` picks by name.

Note: ``trimesh.ray`` silently falls back to a slow pure-Python caster when embreex is missing; we call
embreex directly and fail loudly instead.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

ENGINES = ("embree", "numpy")


class RayEngine(Protocol):
    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest hits. ``origins``, ``directions``: (N, 3) float32, directions unit length.

        Returns ``(t, prim)``: (N,) float32 ray distance (``inf`` on a miss) and (N,) int32 triangle
        index (``-1`` on a miss).
        """
        ...


class EmbreeEngine:
    """Embree's BVH; single-threaded per call (parallelise over processes)."""

    def __init__(self, triangles: np.ndarray) -> None:
        try:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
        except ImportError as exc:  # the `sim` extra is not installed
            raise ImportError("the embree engine needs the `embreex` package: pip install 'graphvpr[sim]'") from exc
        tris = _check_triangles(triangles)
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, tris)

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        res = self._scene.run(o, d, output=1)
        prim = res["primID"].astype(np.int32)
        t = res["tfar"].astype(np.float32)
        t[prim < 0] = np.inf
        return t, prim


class NumpyEngine:
    """Reference Moller-Trumbore intersection, vectorised over triangles, chunked over rays."""

    def __init__(self, triangles: np.ndarray) -> None:
        tris = _check_triangles(triangles).astype(np.float64)
        self._v0 = tris[:, 0]
        self._e1 = tris[:, 1] - tris[:, 0]
        self._e2 = tris[:, 2] - tris[:, 0]

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o_all = np.asarray(origins, dtype=np.float64)
        d_all = np.asarray(directions, dtype=np.float64)
        n = len(o_all)
        t_out = np.full(n, np.inf, dtype=np.float32)
        p_out = np.full(n, -1, dtype=np.int32)
        chunk = max(1, 2_000_000 // max(1, len(self._v0)))
        eps = 1e-9
        for s in range(0, n, chunk):
            o = o_all[s : s + chunk, None, :]
            d = d_all[s : s + chunk, None, :]
            pvec = np.cross(d, self._e2[None])
            det = np.einsum("rtk,tk->rt", pvec, self._e1)
            ok = np.abs(det) > eps
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            tvec = o - self._v0[None]
            u = np.einsum("rtk,rtk->rt", tvec, pvec) * inv
            qvec = np.cross(tvec, self._e1[None])
            v = np.einsum("rk,rtk->rt", d[:, 0], qvec) * inv
            t = np.einsum("tk,rtk->rt", self._e2, qvec) * inv
            hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
            t = np.where(hit, t, np.inf)
            best = np.argmin(t, axis=1)
            tb = t[np.arange(len(t)), best]
            found = np.isfinite(tb)
            t_out[s : s + chunk] = np.where(found, tb, np.inf)
            p_out[s : s + chunk] = np.where(found, best, -1)
        return t_out, p_out


def make_engine(name: str, triangles: np.ndarray) -> RayEngine:
    if name == "embree":
        return EmbreeEngine(triangles)
    if name == "numpy":
        return NumpyEngine(triangles)
    raise ValueError(f"unknown ray engine {name!r}; valid: {', '.join(ENGINES)}")


def _check_triangles(triangles: np.ndarray) -> np.ndarray:
    tris = np.ascontiguousarray(triangles, dtype=np.float32)
    if tris.ndim != 3 or tris.shape[1:] != (3, 3) or len(tris) == 0:
        raise ValueError(f"triangles must be a non-empty (F, 3, 3) array, got shape {tris.shape}")
    return tris
