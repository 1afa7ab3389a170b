"""Graph construction: a semantic label image and a depth image become a scene graph (the paper's
Algorithm 1, section 3.2), exactly and in O(H*W) work. torch-free.

Definitions (followed exactly by the fast path here and by the literal reference in ``graph_literal``):

- **Pixels.** Pixel (col, row) has its centre at image coordinates ``(u, v) = (col, row)`` (OpenCV's
  convention; the intrinsics must use it too).
- **Blob.** An 8-connected component of the pixels of one class. Pixels of ``ignore_labels`` (by
  default void and sky) form no blobs. A blob with fewer than ``min_blob_area`` pixels is dropped
  (``area >= min_blob_area`` keeps it); dropped and ignored pixels belong to no blob and connect nothing.
- **Node attributes.** ``(u, v)``: the mean pixel coordinates of the blob. ``Z``: the **median** of the
  blob's valid depth pixels (finite and > 0). *Deviation from the paper*, which reads the depth at
  ``(u, v)``: the centroid of a non-convex blob (a fence, a road seen round a corner) can fall on
  another object or on a hole, so we take a robust depth of the blob itself. ``(X, Y, Z) = Z * K^-1 [u,
  v, 1]`` (eq. 2), metres in the camera frame (x right, y down, z forward). ``x, y, w, h``: the
  bounding rectangle of the blob's external contour, pixels (equal to the blob's bounding box).
  ``a``: the area of that external contour (``cv2.contourArea``: a polygon through the boundary pixel
  centres, holes included; a one-pixel-wide blob has area 0). ``areas`` is the pixel count.
- **Blobs without depth** (no valid depth pixel, e.g. beyond the sensor's range): with
  ``no_depth="drop"`` (default) they are dropped like small blobs. With ``no_depth="keep"`` they stay,
  with ``X = Y = Z = 0``, a ``has_depth = 0`` feature, and edges to them need no distance test.
- **Edges.** The paper tests every pair of blobs: ``bitwise_or`` of their masks and
  ``connectedComponents`` (8-connectivity) giving ``N == 2`` (background included) means they touch.
  Since each blob is 8-connected, that holds exactly when a pixel of one is an 8-neighbour of a pixel
  of the other; the fast path finds all such pairs in one scan of the blob-id image. An edge joins two
  blobs that touch and whose 3-D positions are closer than ``max_edge_distance`` (``dt``, strictly; may
  be ``inf``). Edges are undirected, listed once as ``(i, j)`` with ``i < j``, sorted.
- **Node order** (deterministic): by pixel count, largest first; ties by the blob's first pixel in
  raster order (row-major, top-left first). So the ``kmax`` largest blobs are the first ``kmax``
  nodes, and truncation keeps them (``dropped`` counts the rest).
- **Node features** (eq. 3), ``features`` of ``GraphConfig``:
  ``full``: ``onehot(label), X, Y, Z, x, y, w, h, a``; ``semantic``: ``onehot(label), X, Y, Z``;
  ``geometric``: ``X, Y, Z, x, y, w, h, a``; ``invariant`` (ours, beside the paper's): features that
  do not move when a level camera turns about the vertical axis, ``onehot(label), Y, R, aw, ah, fill,
  elen``: the height ``Y``, the horizontal range ``R = hypot(X, Z)``, the box's angular width and height
  (radians between its outer pixel edges, ``atan((x + w - 1/2 - cx) / fx) - atan((x - 1/2 - cx) / fx)``
  and the same in ``y, h, cy, fy``), ``fill = a / (w h)``, and ``elen``, the mean 3-D length of the
  node's edges (0 without edges or depth; computed before ``kmax`` truncation). Plus ``has_depth`` last
  when ``no_depth="keep"``.
  ``onehot`` spans the whole class table (``NUM_CLASSES`` entries, ignored classes included, so the
  layout does not depend on the ignore list). Normalisation, so one model serves several resolutions:
  ``X, Y, Z, R, elen`` divided by ``xyz_scale`` metres; ``x, w`` by the image width; ``y, h`` by the
  height; ``a`` by width * height. ``feature_names(config)`` lists the columns.

The padded dense form the exported model takes is specified in ``docs/graph-contract.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from vpr.runtime.classes import CLASS_NAMES, DEFAULT_IGNORE, NUM_CLASSES
from vpr.runtime.frame import Intrinsics

FEATURE_SETS = ("full", "semantic", "geometric", "invariant")
NO_DEPTH = ("drop", "keep")
_GEOMETRIC = ("x", "y", "w", "h", "a")
_INVARIANT = ("Y", "R", "aw", "ah", "fill", "elen")


@dataclass(frozen=True)
class GraphConfig:
    """How a frame becomes a graph. Pixel sizes are for the frame's own resolution."""

    min_blob_area: int = 20
    max_edge_distance: float = 20.0  # dt, metres; math.inf disables the distance test
    ignore_labels: tuple[int, ...] = DEFAULT_IGNORE
    kmax: int | None = 100  # at most this many nodes (the largest); None keeps all
    features: str = "full"
    no_depth: str = "drop"
    xyz_scale: float = 10.0  # metres per unit of the X, Y, Z features

    def __post_init__(self) -> None:
        if self.features not in FEATURE_SETS:
            raise ValueError(f"unknown feature set {self.features!r}; valid: {', '.join(FEATURE_SETS)}")
        if self.no_depth not in NO_DEPTH:
            raise ValueError(f"unknown no_depth policy {self.no_depth!r}; valid: {', '.join(NO_DEPTH)}")
        if self.min_blob_area < 1:
            raise ValueError(f"min_blob_area must be at least 1 pixel, got {self.min_blob_area}")
        if not self.max_edge_distance > 0:
            raise ValueError(f"max_edge_distance must be positive metres (or inf), got {self.max_edge_distance}")
        if self.kmax is not None and self.kmax < 1:
            raise ValueError(f"kmax must be a positive number of nodes or None, got {self.kmax}")
        if not (self.xyz_scale > 0 and math.isfinite(self.xyz_scale)):
            raise ValueError(f"xyz_scale must be a positive number of metres, got {self.xyz_scale}")
        bad = [c for c in self.ignore_labels if not 0 <= c < NUM_CLASSES]
        if bad:
            raise ValueError(f"ignore_labels {bad} are not class ids 0..{NUM_CLASSES - 1}")

    @property
    def num_features(self) -> int:
        return len(feature_names(self))

    def to_json(self) -> dict:
        return {
            "min_blob_area": self.min_blob_area,
            "max_edge_distance": None if math.isinf(self.max_edge_distance) else self.max_edge_distance,
            "ignore_labels": list(self.ignore_labels),
            "kmax": self.kmax,
            "features": self.features,
            "no_depth": self.no_depth,
            "xyz_scale": self.xyz_scale,
        }

    @classmethod
    def from_json(cls, obj: dict) -> GraphConfig:
        obj = dict(obj)
        if obj.get("max_edge_distance") is None:
            obj["max_edge_distance"] = math.inf
        obj["ignore_labels"] = tuple(obj.get("ignore_labels", DEFAULT_IGNORE))
        return cls(**obj)


#: Named configurations. ``default`` suits our 320x240 world; ``synthia`` the paper's 1280x760 frames.
GRAPH_PRESETS: dict[str, GraphConfig] = {
    "default": GraphConfig(),
    "synthia": GraphConfig(min_blob_area=50, max_edge_distance=20.0),
}


def feature_names(config: GraphConfig) -> list[str]:
    """Column names of the node features for ``config``."""
    onehot = [f"onehot:{n}" for n in CLASS_NAMES]
    names = {
        "full": [*onehot, "X", "Y", "Z", *_GEOMETRIC],
        "semantic": [*onehot, "X", "Y", "Z"],
        "geometric": ["X", "Y", "Z", *_GEOMETRIC],
        "invariant": [*onehot, *_INVARIANT],
    }[config.features]
    return names + (["has_depth"] if config.no_depth == "keep" else [])


@dataclass(frozen=True)
class PaddedGraph:
    """The model's input for one graph (``docs/graph-contract.md``)."""

    features: np.ndarray  # (kmax, F) float32, rows >= num_nodes are 0
    mask: np.ndarray  # (kmax,) float32, 1 for real nodes, 0 for padding
    adjacency: np.ndarray  # (kmax, kmax) float32, symmetric 0/1, zero diagonal and padding
    num_nodes: int
    dropped: int  # blobs left out to fit kmax


@dataclass(frozen=True, eq=False)
class SceneGraph:
    """A frame's graph. Nodes are in the documented order (largest first)."""

    labels: np.ndarray  # (N,) uint8 class ids
    uv: np.ndarray  # (N, 2) float32 pixel centroid
    xyz: np.ndarray  # (N, 3) float32 metres, camera frame; NaN where the blob has no depth
    boxes: np.ndarray  # (N, 4) int32 x, y, w, h pixels
    areas: np.ndarray  # (N,) int32 pixel counts
    contour_areas: np.ndarray  # (N,) float32 external-contour areas, pixels^2
    edges: np.ndarray  # (E, 2) int32, i < j, sorted
    features: np.ndarray  # (N, F) float32
    image_size: tuple[int, int]  # (width, height)
    config: GraphConfig = field(default_factory=GraphConfig)
    dropped: int = 0  # blobs left out by kmax

    @property
    def num_nodes(self) -> int:
        return len(self.labels)

    @property
    def num_edges(self) -> int:
        return len(self.edges)

    @property
    def has_depth(self) -> np.ndarray:
        return np.isfinite(self.xyz[:, 2])

    def adjacency(self) -> np.ndarray:
        """(N, N) symmetric 0/1 float32 matrix."""
        a = np.zeros((self.num_nodes, self.num_nodes), dtype=np.float32)
        a[self.edges[:, 0], self.edges[:, 1]] = 1.0
        a[self.edges[:, 1], self.edges[:, 0]] = 1.0
        return a

    def truncate(self, k: int) -> SceneGraph:
        """The first (largest) ``k`` nodes and the edges among them."""
        if k < 0:
            raise ValueError(f"cannot keep {k} nodes")
        if self.num_nodes <= k:
            return self
        keep = (self.edges[:, 0] < k) & (self.edges[:, 1] < k)
        return replace(
            self,
            labels=self.labels[:k],
            uv=self.uv[:k],
            xyz=self.xyz[:k],
            boxes=self.boxes[:k],
            areas=self.areas[:k],
            contour_areas=self.contour_areas[:k],
            edges=self.edges[keep],
            features=self.features[:k],
            dropped=self.dropped + self.num_nodes - k,
        )

    def to_padded(self, kmax: int | None = None) -> PaddedGraph:
        """The padded dense form of ``docs/graph-contract.md``, truncating to the ``kmax`` largest
        nodes first (``kmax`` defaults to the config's)."""
        kmax = kmax if kmax is not None else self.config.kmax
        if kmax is None or kmax < 1:
            raise ValueError("to_padded needs a positive kmax (the config has none)")
        g = self.truncate(kmax)
        n, f = g.features.shape
        feats = np.zeros((kmax, f), dtype=np.float32)
        feats[:n] = g.features
        mask = np.zeros(kmax, dtype=np.float32)
        mask[:n] = 1.0
        adj = np.zeros((kmax, kmax), dtype=np.float32)
        adj[:n, :n] = g.adjacency()
        return PaddedGraph(features=feats, mask=mask, adjacency=adj, num_nodes=n, dropped=g.dropped)


def pad_batch(graphs: list[SceneGraph], kmax: int) -> dict[str, np.ndarray]:
    """Stack graphs into the batched model inputs ``features [B, kmax, F]``, ``mask [B, kmax]``,
    ``adjacency [B, kmax, kmax]`` (``docs/graph-contract.md``)."""
    padded = [g.to_padded(kmax) for g in graphs]
    if not padded:
        raise ValueError("pad_batch needs at least one graph")
    return {
        "features": np.stack([p.features for p in padded]),
        "mask": np.stack([p.mask for p in padded]),
        "adjacency": np.stack([p.adjacency for p in padded]),
    }


# -- input checks ------------------------------------------------------------------------------------


def check_inputs(
    labels: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics | tuple[float, float, float, float]
) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
    """Validate and normalise the inputs of ``build_graph`` (shared with the literal reference)."""
    labels = np.asarray(labels)
    depth = np.asarray(depth)
    if labels.ndim != 2:
        raise ValueError(f"labels must be an HxW image of class ids, got shape {labels.shape}")
    if labels.size == 0:
        raise ValueError(f"labels image is empty (shape {labels.shape})")
    if not np.issubdtype(labels.dtype, np.integer) or labels.dtype == np.bool_:
        raise ValueError(f"labels must be integer class ids, got dtype {labels.dtype}")
    lo, hi = int(labels.min()), int(labels.max())
    if lo < 0 or hi >= NUM_CLASSES:
        bad = lo if lo < 0 else hi
        raise ValueError(f"labels hold class id {bad}, outside our class table 0..{NUM_CLASSES - 1}")
    if depth.shape != labels.shape:
        raise ValueError(f"depth {depth.shape} and labels {labels.shape} differ in shape")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(
            f"depth must be float metres (NaN or 0 = no reading), got dtype {depth.dtype}; "
            "convert uint16 millimetres with depth_mm / 1000"
        )
    if not isinstance(intrinsics, Intrinsics):
        vals = tuple(np.asarray(intrinsics, dtype=np.float64).reshape(-1))
        if len(vals) != 4:
            raise ValueError(f"intrinsics must be (fx, fy, cx, cy), got {len(vals)} numbers")
        intrinsics = Intrinsics(*vals)
    return np.ascontiguousarray(labels, dtype=np.uint8), np.asarray(depth, dtype=np.float32), intrinsics


# -- the fast path -----------------------------------------------------------------------------------


@dataclass
class Blobs:
    """Blob table before filtering and ordering: one row per component of the blob-id image."""

    label: np.ndarray  # (n,) uint8
    area: np.ndarray  # (n,) int64 pixel count
    box: np.ndarray  # (n, 4) int32
    uv: np.ndarray  # (n, 2) float64
    contour_area: np.ndarray  # (n,) float64


def build_graph(
    labels: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics | tuple[float, float, float, float],
    config: GraphConfig | None = None,
) -> SceneGraph:
    """The scene graph of one frame (see the module docstring for every definition)."""
    config = config or GraphConfig()
    labels, depth, K = check_inputs(labels, depth, intrinsics)
    runs = Runs.of(labels)
    comp_label, box, carea = extract_components(labels, runs, config)
    blobs, z, first = component_stats(runs, depth, comp_label, box, carea, config.min_blob_area)
    return assemble(blobs, z, first, labels.shape, K, config, pairs=lambda n: touching_pairs(runs, n))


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


def extract_components(labels: np.ndarray, runs: Runs, config: GraphConfig) -> tuple[np.ndarray, ...]:
    """Every 8-connected component of the non-ignored classes (small ones included: ``assemble``
    filters them): its class, bounding box and external-contour area (zeros for the components
    smaller than ``min_blob_area``); sets ``runs.comp``.

    Class by class, each inside the bounding box of its pixels, so the work is about twice the image,
    not once per class.
    """
    ignore = set(config.ignore_labels)
    runs.comp = np.full(len(runs.start), -1, dtype=np.int32)
    comp_label, boxes, careas = [], [], []
    n_total = 0
    for c, ((x0, y0, bw, bh), rc) in sorted(runs.by_class().items()):
        if c in ignore:
            continue
        sub = labels[y0 : y0 + bh, x0 : x0 + bw]
        mask = (sub == c).view(np.uint8)
        # 16-bit labels are faster; a box of at most 4 * 65535 pixels holds fewer than 65536 components.
        ltype = cv2.CV_16U if sub.size <= 4 * 65535 else cv2.CV_32S
        n, lab = cv2.connectedComponents(mask, connectivity=8, ltype=ltype)
        # A run lies in one component, the one of its first pixel. Global ids: n_total + local - 1.
        local = lab[runs.row[rc] - y0, runs.col0[rc] - x0].astype(np.int32)
        runs.comp[rc] = local + (n_total - 1)
        big = np.bincount(local, weights=runs.length[rc], minlength=n) >= config.min_blob_area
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
    runs: Runs,
    depth: np.ndarray,
    comp_label: np.ndarray,
    box: np.ndarray,
    carea: np.ndarray,
    min_area: int = 1,
) -> tuple[Blobs, np.ndarray, np.ndarray]:
    """Pixel count, centroid, first pixel (raster order) and median valid depth (NaN where none) of
    every component, from the runs (the depth only for components of at least ``min_area`` pixels;
    NaN for the others, which ``assemble`` drops anyway).

    Sorting the runs (stably, by component) instead of the pixels groups the pixels by component and
    keeps raster order inside each group, so a group's first element is the component's first pixel;
    counts and centroids are sums over runs.
    """
    n = len(comp_label)
    z = np.full(n, np.nan, dtype=np.float64)
    if n == 0:
        blobs = Blobs(comp_label, np.zeros(0, np.int64), box, np.zeros((0, 2)), carea)
        return blobs, z, np.zeros(0, np.int64)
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
    # np.take with mode="clip" skips the bounds error path: the fastest gather numpy offers here
    # (fancy indexing takes twice as long). The indices are in range by construction.
    d = np.take(depth.ravel(), order, mode="clip")
    valid = np.isfinite(d) & (d > 0)
    for i in np.flatnonzero(area >= min_area):  # components too small to be nodes need no depth
        a, b = pix_start[i], pix_start[i + 1]
        ok = valid[a:b]
        vals = d[a:b] if np.count_nonzero(ok) == b - a else d[a:b][ok]  # (dense depth: no copy)
        m = len(vals)
        if m:
            half = m // 2
            part = np.partition(vals, half)  # (one kth: a two-kth partition is ten times slower)
            upper = float(part[half])
            z[i] = upper if m % 2 else (float(part[:half].max()) + upper) / 2
    return Blobs(comp_label, area, box, uv, carea), z, first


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


def assemble(
    blobs: Blobs,
    z: np.ndarray,
    first: np.ndarray,
    shape: tuple[int, int],
    K: Intrinsics,
    config: GraphConfig,
    pairs: Callable[[int], np.ndarray],
) -> SceneGraph:
    """Order the blobs, apply the depth policy, find edges (``pairs(n)``: the touching pairs of the
    ``n`` components, by component index), make features."""
    h, w = shape
    n = len(blobs.label)
    keep = blobs.area >= config.min_blob_area
    if config.no_depth == "drop":
        keep &= np.isfinite(z)
    # Node order: largest first, ties by first pixel in raster order.
    order = np.lexsort((first, -blobs.area))
    order = order[keep[order]]
    rank = np.full(n, -1, dtype=np.int64)
    rank[order] = np.arange(len(order))
    zz = z[order]
    uv = blobs.uv[order]
    fx, fy, cx, cy = K.as_tuple()
    xyz = np.stack([zz * (uv[:, 0] - cx) / fx, zz * (uv[:, 1] - cy) / fy, zz], axis=1)

    raw = pairs(n) if n else np.zeros((0, 2), np.int64)
    e = rank[raw] if len(raw) else np.zeros((0, 2), np.int64)
    e = e[(e >= 0).all(axis=1)]
    e = np.sort(e, axis=1)
    if len(e) and math.isfinite(config.max_edge_distance):
        d = np.linalg.norm(xyz[e[:, 0]] - xyz[e[:, 1]], axis=1)
        ok = ~np.isfinite(d) | (d < config.max_edge_distance)  # no depth at an end: no distance test
        e = e[ok]
    if len(e):
        e = e[np.lexsort((e[:, 1], e[:, 0]))]

    labels = blobs.label[order]
    boxes = blobs.box[order]
    carea = blobs.contour_area[order]
    feats = _features(labels, xyz, boxes, carea, (w, h), K, e, config)
    g = SceneGraph(
        labels=labels,
        uv=uv.astype(np.float32),
        xyz=xyz.astype(np.float32),
        boxes=boxes.astype(np.int32),
        areas=blobs.area[order].astype(np.int32),
        contour_areas=carea.astype(np.float32),
        edges=e.astype(np.int32).reshape(-1, 2),
        features=feats,
        image_size=(w, h),
        config=config,
    )
    return g.truncate(config.kmax) if config.kmax is not None else g


def _features(
    labels: np.ndarray,
    xyz: np.ndarray,
    boxes: np.ndarray,
    carea: np.ndarray,
    size: tuple[int, int],
    K: Intrinsics,
    edges: np.ndarray,
    config: GraphConfig,
) -> np.ndarray:
    w, h = size
    n = len(labels)
    has = np.isfinite(xyz[:, 2])
    pos = np.where(has[:, None], xyz, 0.0) / config.xyz_scale
    onehot = np.zeros((n, NUM_CLASSES), dtype=np.float64)
    onehot[np.arange(n), labels] = 1.0
    if config.features == "invariant":
        cols = [onehot, _invariant(pos, boxes.astype(np.float64), carea, K, edges, n)]
    else:
        geo = np.stack(
            [boxes[:, 0] / w, boxes[:, 1] / h, boxes[:, 2] / w, boxes[:, 3] / h, carea / (w * h)], axis=1
        ).reshape(n, 5)
        cols = {"full": [onehot, pos, geo], "semantic": [onehot, pos], "geometric": [pos, geo]}[config.features]
    if config.no_depth == "keep":
        cols = [*cols, has[:, None].astype(np.float64)]
    return np.concatenate(cols, axis=1).astype(np.float32)


def _invariant(
    pos: np.ndarray, boxes: np.ndarray, carea: np.ndarray, K: Intrinsics, edges: np.ndarray, n: int
) -> np.ndarray:
    """The ``invariant`` columns ``Y, R, aw, ah, fill, elen`` (module docstring); ``pos`` is already
    scaled, with zeros where a blob has no depth."""
    fx, fy, cx, cy = K.as_tuple()
    x, y, bw, bh = boxes.T
    aw = np.arctan((x + bw - 0.5 - cx) / fx) - np.arctan((x - 0.5 - cx) / fx)
    ah = np.arctan((y + bh - 0.5 - cy) / fy) - np.arctan((y - 0.5 - cy) / fy)
    fill = carea / np.maximum(bw * bh, 1.0)
    total, count = np.zeros(n), np.zeros(n)
    if len(edges):
        d = np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1)
        both = (pos[edges, 2] > 0).all(axis=1)  # a blob without depth has no position to measure to
        for end in (0, 1):
            np.add.at(total, edges[both, end], d[both])
            np.add.at(count, edges[both, end], 1.0)
    elen = np.divide(total, count, out=np.zeros(n), where=count > 0)
    return np.stack([pos[:, 1], np.hypot(pos[:, 0], pos[:, 2]), aw, ah, fill, elen], axis=1).reshape(n, 6)
