"""Graph construction: a semantic label image and a depth image become a scene graph (the paper's
Algorithm 1, section 3.2), exactly and in O(H*W) work. torch-free.

Definitions (followed exactly by the fast path here and in ``graph_runs``, and by the literal reference in
``graph_literal``):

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from vpr.runtime.classes import CLASS_NAMES, DEFAULT_IGNORE, NUM_CLASSES
from vpr.runtime.frame import Intrinsics
from vpr.runtime.graph_runs import Runs, component_stats, extract_components, touching_pairs

FEATURE_SETS = ("full", "semantic", "geometric", "invariant")
NO_DEPTH = ("drop", "keep")
_GEOMETRIC = ("x", "y", "w", "h", "a")
_INVARIANT = ("Y", "R", "aw", "ah", "fill", "elen")
#: Camera intrinsics as ``build_graph`` takes them: an ``Intrinsics`` or ``(fx, fy, cx, cy)``.
IntrinsicsLike = Intrinsics | tuple[float, float, float, float]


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
        p = pad_batch([g], kmax)
        return PaddedGraph(p["features"][0], p["mask"][0], p["adjacency"][0], num_nodes=g.num_nodes, dropped=g.dropped)


def pad_batch(
    graphs: Sequence[SceneGraph],
    kmax: int,
    columns: Sequence[int] | None = None,
    adjacency_dtype: type = np.float32,
) -> dict[str, np.ndarray]:
    """Stack graphs into the batched model inputs ``features [B, kmax, F]``, ``mask [B, kmax]``,
    ``adjacency [B, kmax, kmax]`` (``docs/graph-contract.md``): each graph's ``kmax`` largest nodes in
    node order, then zero padding. The one padding of the project: ``to_padded``, the embedder and
    training all pad through it.

    Args:
        graphs: the graphs (at least one unless ``columns`` is given).
        kmax: rows per graph.
        columns: which feature columns, in which order (a model's ``feature_names`` picked from the
            graphs' by name); ``None`` keeps all.
        adjacency_dtype: float32 as the model takes it; training keeps large sets as uint8 (the same 0/1
            values) and converts each batch.
    """
    if kmax < 1:
        raise ValueError(f"pad_batch needs a positive kmax, got {kmax}")
    if columns is None:
        if not graphs:
            raise ValueError("pad_batch needs at least one graph")
        columns = range(graphs[0].features.shape[1])
    cols = np.asarray(columns, dtype=np.intp)
    feats = np.zeros((len(graphs), kmax, len(cols)), dtype=np.float32)
    mask = np.zeros((len(graphs), kmax), dtype=np.float32)
    adj = np.zeros((len(graphs), kmax, kmax), dtype=adjacency_dtype)
    for b, graph in enumerate(graphs):
        g = graph.truncate(kmax)
        n = g.num_nodes
        feats[b, :n] = g.features[:, cols]
        mask[b, :n] = 1.0
        i, j = g.edges[:, 0], g.edges[:, 1]
        adj[b, i, j] = 1
        adj[b, j, i] = 1
    return {"features": feats, "mask": mask, "adjacency": adj}


# -- input checks ------------------------------------------------------------------------------------


def check_inputs(
    labels: np.ndarray, depth: np.ndarray, intrinsics: IntrinsicsLike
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


# -- building a graph: the fast path (its blob finding is in graph_runs) and the assembly both paths share


@dataclass
class Blobs:
    """Blob table before filtering and ordering: one row per component of the blob-id image."""

    label: np.ndarray  # (n,) uint8
    area: np.ndarray  # (n,) int64 pixel count
    box: np.ndarray  # (n, 4) int32
    uv: np.ndarray  # (n, 2) float64
    contour_area: np.ndarray  # (n,) float64


def build_graph(
    labels: np.ndarray, depth: np.ndarray, intrinsics: IntrinsicsLike, config: GraphConfig | None = None
) -> SceneGraph:
    """The scene graph of one frame (see the module docstring for every definition)."""
    config = config or GraphConfig()
    labels, depth, K = check_inputs(labels, depth, intrinsics)
    runs = Runs.of(labels)
    comp_label, box, carea = extract_components(labels, runs, config.ignore_labels, config.min_blob_area)
    area, uv, z, first = component_stats(runs, depth, len(comp_label), config.min_blob_area)
    blobs = Blobs(comp_label, area, box, uv, carea)
    return assemble(blobs, z, first, labels.shape, K, config, pairs=lambda n: touching_pairs(runs, n))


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
