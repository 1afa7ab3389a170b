"""The paper's Algorithm 1 taken literally: the reference the fast path in ``graph`` is tested against.

Blob by blob: a full-image mask per blob, its pixel count, centroid, external contour (bounding
rectangle and area) and median depth computed from that mask alone; then, for **every pair** of blobs,
``bitwise_or`` of the two masks, ``connectedComponents`` (8-connectivity), and ``N == 2`` (background
counted) means they touch. O(n^2 * H * W): far slower than the fast path. Same definitions,
node order and output as ``graph.build_graph`` (see its module docstring); only the method differs.
"""

from __future__ import annotations

import cv2
import numpy as np

from vpr.runtime.frame import Intrinsics
from vpr.runtime.graph import Blobs, GraphConfig, SceneGraph, assemble, check_inputs


def build_graph_literal(
    labels: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics | tuple[float, float, float, float],
    config: GraphConfig | None = None,
) -> SceneGraph:
    """``graph.build_graph`` computed the literal way (module docstring): the same graph, slowly."""
    config = config or GraphConfig()
    labels, depth, K = check_inputs(labels, depth, intrinsics)
    masks, blobs = _blob_masks(labels, config)
    z, first = _mask_depths(masks, depth)

    def pairwise(_n: int) -> np.ndarray:
        return _touching_pairs(masks)

    return assemble(blobs, z, first, labels.shape, K, config, pairs=pairwise)


def _blob_masks(labels: np.ndarray, config: GraphConfig) -> tuple[list[np.ndarray], Blobs]:
    """A full-image mask per blob (class by class, 8-connected components of at least
    ``config.min_blob_area`` pixels) and the blob table computed from each mask alone."""
    masks: list[np.ndarray] = []
    rows = []
    for c in range(int(labels.max()) + 1):
        if c in config.ignore_labels:
            continue
        n, lab = cv2.connectedComponents((labels == c).astype(np.uint8), connectivity=8)
        for k in range(1, n):
            m = (lab == k).astype(np.uint8)
            area = int(m.sum())
            if area < config.min_blob_area:
                continue
            contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            assert len(contours) == 1, "an 8-connected blob has one external contour"
            x, y, bw, bh = cv2.boundingRect(contours[0])
            ys, xs = np.nonzero(m)
            rows.append((c, area, (x, y, bw, bh), (xs.mean(), ys.mean()), cv2.contourArea(contours[0])))
            masks.append(m)
    blobs = Blobs(
        label=np.array([r[0] for r in rows], dtype=np.uint8),
        area=np.array([r[1] for r in rows], dtype=np.int64),
        box=np.array([r[2] for r in rows], dtype=np.int32).reshape(-1, 4),
        uv=np.array([r[3] for r in rows], dtype=np.float64).reshape(-1, 2),
        contour_area=np.array([r[4] for r in rows], dtype=np.float64),
    )
    return masks, blobs


def _mask_depths(masks: list[np.ndarray], depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each blob's median valid depth (NaN without one) and its first pixel in raster order."""
    n = len(masks)
    z = np.full(n, np.nan)
    first = np.zeros(n, dtype=np.int64)
    for i, m in enumerate(masks):
        on = m.astype(bool)
        first[i] = int(np.flatnonzero(on.ravel())[0])
        vals = depth[on]
        vals = vals[np.isfinite(vals) & (vals > 0)]
        if len(vals):
            z[i] = np.median(vals)
    return z, first


def _touching_pairs(masks: list[np.ndarray]) -> np.ndarray:
    """``(i, j)``, ``i < j``, of every two blobs whose masks joined make one 8-connected component."""
    out = []
    for i in range(len(masks)):
        for j in range(i + 1, len(masks)):
            count, _ = cv2.connectedComponents(cv2.bitwise_or(masks[i], masks[j]), connectivity=8)
            if count == 2:
                out.append((i, j))
    return np.array(out, dtype=np.int64).reshape(-1, 2)
