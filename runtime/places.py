"""Place labels from camera positions.

A place is a stretch of ``spacing`` metres along a reference trajectory (the paper bins AirSim every
10 m and SYNTHIA every 20 m). The reference trajectory is binned by its horizontal arc length;
any other frame (another traversal, another camera, the aerial view at another height) takes the place
of the nearest reference position, horizontally. So "same place" means "within the same stretch of
road", whatever the condition, camera or altitude.
"""

from __future__ import annotations

import numpy as np


def horizontal(positions: np.ndarray, vertical_axis: int) -> np.ndarray:
    """Drop the vertical coordinate: (N, 3) -> (N, 2)."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must be (N, 3), got {positions.shape}")
    if vertical_axis not in (0, 1, 2):
        raise ValueError(f"vertical_axis must be 0, 1 or 2, got {vertical_axis}")
    return np.delete(positions, vertical_axis, axis=1)


def bin_by_distance(positions: np.ndarray, spacing: float, vertical_axis: int = 2) -> np.ndarray:
    """Place ids for an ordered trajectory: ``floor(arc_length / spacing)``, arc length measured
    horizontally from the first position. Returns (N,) int64."""
    if not spacing > 0:
        raise ValueError(f"place spacing must be positive metres, got {spacing}")
    xy = horizontal(positions, vertical_axis)
    if len(xy) == 0:
        return np.zeros(0, dtype=np.int64)
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    return np.floor(arc / spacing).astype(np.int64)


def assign_places(
    positions: np.ndarray,
    reference_positions: np.ndarray,
    reference_places: np.ndarray,
    vertical_axis: int = 2,
) -> np.ndarray:
    """Each position takes the place of its horizontally nearest reference position. (N,) int64."""
    q = horizontal(positions, vertical_axis)
    r = horizontal(reference_positions, vertical_axis)
    ref_ids = np.asarray(reference_places, dtype=np.int64)
    if len(r) == 0 or len(r) != len(ref_ids):
        raise ValueError(f"need one place id per reference position, got {len(r)} positions, {len(ref_ids)} ids")
    out = np.empty(len(q), dtype=np.int64)
    for start in range(0, len(q), 1024):  # chunks bound the (chunk, R) distance matrix
        block = q[start : start + 1024]
        d2 = ((block[:, None, :] - r[None, :, :]) ** 2).sum(axis=2)
        out[start : start + 1024] = ref_ids[np.argmin(d2, axis=1)]
    return out
