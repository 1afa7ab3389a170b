"""The fast path's blob and edge finding (``vpr.runtime.graph.build_graph``), in O(H*W) work: the label
image as horizontal runs of equal labels, its 8-connected components (class, bounding box and external
contour area), their pixel counts, centroids, first pixels and median depths, and the pairs of components
that touch. The definitions are those of ``vpr.runtime.graph``'s module docstring. torch-free.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Runs:
    """Maximal horizontal runs of equal labels, in raster order. A run never crosses a row end, and a
    run of a class that makes blobs lies inside one 8-connected component (``comp``, -1 for ignored
    classes, filled in once the components are known)."""

    start: np.ndarray  # (R,) flat index of the first pixel
    length: np.ndarray  # (R,)
    row: np.ndarray  # (R,)
    col0: np.ndarray  # (R,) first column
    col1: np.ndarray  # (R,) last column
    label: np.ndarray  # (R,) uint8
    width: int
    comp: np.ndarray | None = None

    @classmethod
    def of(cls, labels: np.ndarray) -> Runs:
        h, w = labels.shape
        flat = labels.ravel()
        brk = flat[1:] != flat[:-1]
        brk[w - 1 :: w] = True
        start = np.concatenate(([0], np.flatnonzero(brk) + 1))
        length = np.diff(np.append(start, h * w))
        row, col0 = np.divmod(start, w)
        return cls(start, length, row, col0, col0 + length - 1, flat[start], w)

    def by_class(self) -> dict[int, tuple[tuple[int, int, int, int], np.ndarray]]:
        """For every class present: its bounding box ``(x, y, w, h)`` and the indices of its runs."""
        order = np.argsort(self.label, kind="stable")
        cls, row = self.label[order], self.row[order]
        c0, c1 = self.col0[order], self.col1[order]
        first = np.flatnonzero(np.concatenate(([True], cls[1:] != cls[:-1])))
        x0 = np.minimum.reduceat(c0, first)
        x1 = np.maximum.reduceat(c1, first)
        last = np.append(first[1:], len(cls))
        return {
            int(cls[i]): (
                (int(x0[k]), int(row[i]), int(x1[k] - x0[k] + 1), int(row[last[k] - 1] - row[i] + 1)),
                order[i : last[k]],
            )
            for k, i in enumerate(first)
        }


def extract_components(
    labels: np.ndarray, runs: Runs, ignore_labels: Collection[int], min_blob_area: int
) -> tuple[np.ndarray, ...]:
    """Every 8-connected component of the non-ignored classes (small ones included: ``assemble``
    filters them): its class, bounding box and external-contour area (zeros for the components
    smaller than ``min_blob_area``); sets ``runs.comp``.

    Class by class, each inside the bounding box of its pixels, so the work is about twice the image,
    not once per class.
    """
    ignore = set(ignore_labels)
    runs.comp = np.full(len(runs.start), -1, dtype=np.int32)
    comp_label, boxes, careas = [], [], []
    n_total = 0
    for c, ((x0, y0, bw, bh), rc) in sorted(runs.by_class().items()):
        if c in ignore:
            continue
        sub = labels[y0 : y0 + bh, x0 : x0 + bw]
        mask = (sub == c).view(np.uint8)
        # 16-bit labels when they suffice (they are faster): a box of at most 4 * 65535 pixels holds fewer
        # than 65536 components.
        ltype = cv2.CV_16U if sub.size <= 4 * 65535 else cv2.CV_32S
        n, lab = cv2.connectedComponents(mask, connectivity=8, ltype=ltype)
        # A run lies in one component, the one of its first pixel. Global ids: n_total + local - 1.
        local = lab[runs.row[rc] - y0, runs.col0[rc] - x0].astype(np.int32)
        runs.comp[rc] = local + (n_total - 1)
        big = np.bincount(local, weights=runs.length[rc], minlength=n) >= min_blob_area
        box = np.zeros((n - 1, 4), dtype=np.int32)
        carea = np.zeros(n - 1, dtype=np.float64)
        if big.any():  # boxes and contour areas are needed only for components that become nodes
            # External contours: with RETR_CCOMP a component inside another's hole is top level too,
            # so every top-level contour is the outer boundary of exactly one component. Its bounding
            # rectangle is the component's bounding box.
            contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
            for k, cont in enumerate(contours):
                if hier[0, k, 3] == -1:
                    px, py = cont[0, 0]
                    j = lab[py, px]
                    if big[j]:
                        carea[j - 1] = cv2.contourArea(cont)
                        box[j - 1] = cv2.boundingRect(cont)
        box[:, 0] += x0
        box[:, 1] += y0
        comp_label.append(np.full(n - 1, c, dtype=np.uint8))
        boxes.append(box)
        careas.append(carea)
        n_total += n - 1
    if not comp_label:
        return np.zeros(0, np.uint8), np.zeros((0, 4), np.int32), np.zeros(0)
    return np.concatenate(comp_label), np.concatenate(boxes), np.concatenate(careas)


def component_stats(
    runs: Runs, depth: np.ndarray, n: int, min_area: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel count, centroid, median valid depth (NaN where none) and first pixel (raster order) of each
    of the ``n`` components, from the runs (the depth only for components of at least ``min_area`` pixels;
    NaN for the others, which ``assemble`` drops anyway).

    Sorting the runs (stably, by component) instead of the pixels groups the pixels by component and
    keeps raster order inside each group, so a group's first element is the component's first pixel;
    counts and centroids are sums over runs.
    """
    z = np.full(n, np.nan, dtype=np.float64)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2)), z, np.zeros(0, np.int64)
    assert runs.comp is not None
    ro = np.argsort(runs.comp, kind="stable")
    ro = ro[runs.comp[ro] >= 0]
    s, ln, ids = runs.start[ro], runs.length[ro], runs.comp[ro]
    area = np.bincount(ids, weights=ln, minlength=n).astype(np.int64)
    sum_x = np.bincount(ids, weights=ln * runs.col0[ro] + ln * (ln - 1) / 2.0, minlength=n)
    sum_y = np.bincount(ids, weights=ln * runs.row[ro], minlength=n)
    uv = np.stack([sum_x / area, sum_y / area], axis=1)
    group_start = np.searchsorted(ids, np.arange(n + 1))  # the runs of component i start here
    first = s[group_start[:-1]].astype(np.int64)
    # Pixels in grouped order: the concatenation of arange(s[r], s[r] + ln[r]) over the sorted runs.
    csum = np.cumsum(ln)
    order = np.repeat(s - (csum - ln), ln)
    order += np.arange(int(csum[-1]))
    pix_start = np.concatenate(([0], csum))[group_start]
    # np.take with mode="clip" skips the bounds error path: the fastest gather numpy offers here (faster
    # than fancy indexing). The indices are in range by construction.
    d = np.take(depth.ravel(), order, mode="clip")
    valid = np.isfinite(d) & (d > 0)
    for i in np.flatnonzero(area >= min_area):  # components too small to be nodes need no depth
        a, b = pix_start[i], pix_start[i + 1]
        ok = valid[a:b]
        vals = d[a:b] if np.count_nonzero(ok) == b - a else d[a:b][ok]  # (dense depth: no copy)
        m = len(vals)
        if m:
            half = m // 2
            part = np.partition(vals, half)  # (one kth: a two-kth partition is much slower)
            upper = float(part[half])
            z[i] = upper if m % 2 else (float(part[:half].max()) + upper) / 2
    return area, uv, z, first


def touching_pairs(runs: Runs, n: int) -> np.ndarray:
    """Unique (i, j), i < j, of components that are 8-neighbours somewhere, from the runs: O(runs).

    Two runs touch when they are consecutive in one row, or lie in consecutive rows with column
    ranges that overlap once widened by one pixel (the diagonal neighbours). Each run of a row meets
    a contiguous range of the runs of the row above, found by binary search.
    """
    if n == 0 or runs.comp is None:
        return np.zeros((0, 2), dtype=np.int64)
    comp, row, w = runs.comp, runs.row, runs.width
    same_row = row[1:] == row[:-1]
    a_parts, b_parts = [comp[:-1][same_row]], [comp[1:][same_row]]
    below = int(np.searchsorted(row, 1))  # runs are in raster order: rows 1.. start here
    if below < len(row):
        up = (row[below:] - 1) * w
        end_flat = runs.start + runs.length - 1  # sorted, as the runs tile the image in raster order
        lo = np.searchsorted(end_flat, up + np.maximum(runs.col0[below:] - 1, 0), side="left")
        hi = np.searchsorted(runs.start, up + np.minimum(runs.col1[below:] + 1, w - 1), side="right")
        cnt = hi - lo
        offs = np.repeat(lo - (np.cumsum(cnt) - cnt), cnt) + np.arange(int(cnt.sum()))
        a_parts.append(comp[offs])
        b_parts.append(np.repeat(comp[below:], cnt))
    a = np.concatenate(a_parts).astype(np.int64)
    b = np.concatenate(b_parts).astype(np.int64)
    ok = (a >= 0) & (b >= 0) & (a != b)
    a, b = a[ok], b[ok]
    k = np.minimum(a, b) * n + np.maximum(a, b)
    if n * n <= 1 << 22:  # a dense table of all pairs is cheaper than sorting the keys
        seen = np.zeros(n * n, dtype=bool)
        seen[k] = True
        u = np.flatnonzero(seen)
    else:
        u = np.unique(k)
    return np.stack([u // n, u % n], axis=1)
