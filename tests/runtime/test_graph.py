from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vpr.runtime.classes import CLASS_IDS, NUM_CLASSES
from vpr.runtime.graph import GraphConfig, build_graph, feature_names, pad_batch
from vpr.runtime.graph_literal import build_graph_literal

K = (10.0, 10.0, 3.5, 2.5)  # fx, fy, cx, cy for the small literal images
B, R, S, C = CLASS_IDS["building"], CLASS_IDS["road"], CLASS_IDS["sky"], CLASS_IDS["car"]

FIELDS = ("labels", "uv", "xyz", "boxes", "areas", "contour_areas", "edges", "features")


def assert_same_graph(a, b):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6, equal_nan=True, err_msg=f)
    assert a.dropped == b.dropped


def test_a_literal_scene():
    # sky on top, a building on the left, a car on the right touching it, road below both.
    labels = np.array(
        [
            [S, S, S, S, S, S, S, S],
            [B, B, B, S, S, S, S, S],
            [B, B, B, C, C, S, S, S],
            [B, B, B, C, C, S, S, S],
            [R, R, R, R, R, R, R, R],
            [R, R, R, R, R, R, R, R],
        ],
        dtype=np.uint8,
    )
    depth = np.full(labels.shape, 5.0, np.float32)
    depth[labels == C] = 4.0
    g = build_graph(labels, depth, K, GraphConfig(min_blob_area=1, kmax=None, max_edge_distance=math.inf))
    # Order: by area (road 16, building 9, car 4); sky is ignored.
    assert g.labels.tolist() == [R, B, C]
    assert g.areas.tolist() == [16, 9, 4]
    assert g.boxes.tolist() == [[0, 4, 8, 2], [0, 1, 3, 3], [3, 2, 2, 2]]
    np.testing.assert_allclose(g.uv, [[3.5, 4.5], [1.0, 2.0], [3.5, 2.5]])
    # External contour areas: polygons through boundary pixel centres.
    np.testing.assert_allclose(g.contour_areas, [7.0, 4.0, 1.0])
    # Every pair touches (the car touches the road diagonally and below, the building on its side).
    assert g.edges.tolist() == [[0, 1], [0, 2], [1, 2]]
    np.testing.assert_allclose(g.xyz[2], [4.0 * (3.5 - 3.5) / 10, 4.0 * (2.5 - 2.5) / 10, 4.0])
    assert_same_graph(g, build_graph_literal(labels, depth, K, g.config))


def test_xyz_on_a_plane_at_known_depth():
    rng = np.random.default_rng(3)
    h, w = 48, 64
    labels = np.full((h, w), R, np.uint8)
    labels[5:20, 4:30] = B
    labels[25:40, 40:60] = C
    labels[30:45, 10:22] = CLASS_IDS["pole"]
    z0 = 7.25
    depth = np.full((h, w), z0, np.float32)
    depth[rng.random((h, w)) < 0.2] = np.nan  # holes do not move the median of a plane
    fx, fy, cx, cy = 40.0, 42.0, 31.5, 23.5
    g = build_graph(labels, depth, (fx, fy, cx, cy), GraphConfig(min_blob_area=1, kmax=None))
    for i in range(g.num_nodes):
        ys, xs = np.nonzero(labels == g.labels[i])
        u, v = xs.mean(), ys.mean()
        np.testing.assert_allclose(g.xyz[i], [z0 * (u - cx) / fx, z0 * (v - cy) / fy, z0], rtol=1e-5)


def _flood_fill_blobs(labels, ignore):
    """Independent 8-connected components by breadth-first search: sorted (class, pixel count)."""
    h, w = labels.shape
    seen = np.zeros((h, w), bool)
    blobs = []
    for y in range(h):
        for x in range(w):
            if seen[y, x] or labels[y, x] in ignore:
                continue
            c = labels[y, x]
            pix, q = [], deque([(y, x)])
            seen[y, x] = True
            while q:
                a, b = q.popleft()
                pix.append((a, b))
                for da in (-1, 0, 1):
                    for db in (-1, 0, 1):
                        p, r = a + da, b + db
                        if 0 <= p < h and 0 <= r < w and not seen[p, r] and labels[p, r] == c:
                            seen[p, r] = True
                            q.append((p, r))
            blobs.append((int(c), len(pix)))
    return sorted(blobs)


label_maps = st.integers(1, 2**32 - 1).flatmap(
    lambda seed: st.tuples(
        st.just(seed), st.integers(1, 14), st.integers(1, 16), st.sampled_from([(S, B), (B, R, C), (S, B, R, C, 7)])
    )
)


def _random_frame(seed, h, w, classes):
    rng = np.random.default_rng(seed)
    # Blocky maps (upsampled noise) make big blobs and small ones, diagonal contacts, holes.
    small = rng.choice(classes, size=((h + 1) // 2, (w + 1) // 2))
    labels = np.kron(small, np.ones((2, 2), dtype=np.int64))[:h, :w]
    flip = rng.random((h, w)) < 0.15
    labels = np.where(flip, rng.choice(classes, size=(h, w)), labels)
    depth = rng.uniform(1.0, 12.0, size=(h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.2] = np.nan
    depth[rng.random((h, w)) < 0.05] = 0.0
    return labels.astype(np.uint8), depth


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    label_maps,
    st.integers(1, 5),
    st.sampled_from([math.inf, 2.0, 6.0]),
    st.sampled_from(["drop", "keep"]),
    st.sampled_from(["full", "semantic", "geometric", "invariant"]),
    st.sampled_from([None, 3]),
)
def test_fast_equals_literal_on_random_label_maps(frame, min_area, dt, no_depth, features, kmax):
    seed, h, w, classes = frame
    labels, depth = _random_frame(seed, h, w, classes)
    cfg = GraphConfig(min_blob_area=min_area, max_edge_distance=dt, no_depth=no_depth, features=features, kmax=kmax)
    fast = build_graph(labels, depth, K, cfg)
    assert_same_graph(fast, build_graph_literal(labels, depth, K, cfg))
    assert (fast.edges[:, 0] < fast.edges[:, 1]).all()


@settings(max_examples=60, deadline=None)
@given(label_maps)
def test_blobs_are_the_8_connected_components(frame):
    seed, h, w, classes = frame
    labels, depth = _random_frame(seed, h, w, classes)
    cfg = GraphConfig(min_blob_area=1, kmax=None, no_depth="keep")
    g = build_graph(labels, depth, K, cfg)
    got = sorted(zip(g.labels.tolist(), g.areas.tolist(), strict=True))
    assert got == _flood_fill_blobs(labels, set(cfg.ignore_labels))


def test_node_order_ties_break_by_first_pixel_in_raster_order():
    labels = np.full((5, 9), S, np.uint8)
    labels[3, 6:8] = C  # area 2, first pixel (3, 6)
    labels[1, 1:3] = B  # area 2, first pixel (1, 1)
    labels[0, 5:7] = R  # area 2, first pixel (0, 5)
    g = build_graph(labels, np.ones((5, 9), np.float32), K, GraphConfig(min_blob_area=1, kmax=None))
    assert g.labels.tolist() == [R, B, C]


def test_kmax_keeps_the_largest_and_pads():
    labels = np.full((10, 30), S, np.uint8)
    for k in range(6):  # blobs of area 1..6 in separate columns, alternating classes
        labels[0 : k + 1, 4 * k] = B if k % 2 else C
    labels[:, 25:] = R
    depth = np.ones(labels.shape, np.float32)
    g = build_graph(labels, depth, K, GraphConfig(min_blob_area=1, kmax=4))
    assert g.num_nodes == 4 and g.dropped == 3
    assert g.areas.tolist() == [50, 6, 5, 4]
    p = g.to_padded(8)
    assert p.features.shape == (8, g.config.num_features) and p.features.dtype == np.float32
    assert p.mask.tolist() == [1, 1, 1, 1, 0, 0, 0, 0]
    assert not p.features[4:].any() and not p.adjacency[4:].any() and not p.adjacency[:, 4:].any()
    np.testing.assert_array_equal(p.adjacency, p.adjacency.T)
    assert not np.diag(p.adjacency).any()
    assert g.to_padded(2).dropped == 5
    batch = pad_batch([g, g.truncate(1)], 5)
    assert batch["features"].shape == (2, 5, g.config.num_features)
    assert batch["mask"].sum(axis=1).tolist() == [4, 1]


def test_depthless_blobs_drop_or_keep_with_a_flag():
    labels = np.full((4, 6), B, np.uint8)
    labels[:, 3:] = C
    depth = np.full(labels.shape, 5.0, np.float32)
    depth[:, 3:] = np.nan  # the car is beyond the sensor's range
    drop = build_graph(labels, depth, K, GraphConfig(min_blob_area=1, kmax=None))
    assert drop.labels.tolist() == [B] and drop.num_edges == 0
    keep = build_graph(labels, depth, K, GraphConfig(min_blob_area=1, kmax=None, no_depth="keep"))
    assert keep.labels.tolist() == [B, C]
    assert feature_names(keep.config)[-1] == "has_depth"
    assert keep.features[:, -1].tolist() == [1.0, 0.0]
    assert np.isnan(keep.xyz[1]).all() and not np.isnan(keep.features).any()
    assert keep.edges.tolist() == [[0, 1]]  # no distance test against a blob without depth


def test_edges_need_3d_proximity_below_dt():
    labels = np.full((4, 6), B, np.uint8)
    labels[:, 3:] = C
    depth = np.full(labels.shape, 5.0, np.float32)
    depth[:, 3:] = 30.0  # touching in the image, 25 m apart in depth: a false neighbour
    assert build_graph(labels, depth, K, GraphConfig(min_blob_area=1, max_edge_distance=20.0)).num_edges == 0
    assert build_graph(labels, depth, K, GraphConfig(min_blob_area=1, max_edge_distance=math.inf)).num_edges == 1


def test_feature_layouts_and_normalisation():
    labels = np.full((20, 40), R, np.uint8)
    labels[2:8, 10:20] = B
    depth = np.full(labels.shape, 10.0, np.float32)
    for name, n in (
        ("full", NUM_CLASSES + 8),
        ("semantic", NUM_CLASSES + 3),
        ("geometric", 8),
        ("invariant", NUM_CLASSES + 6),
    ):
        cfg = GraphConfig(min_blob_area=1, features=name, xyz_scale=10.0)
        g = build_graph(labels, depth, K, cfg)
        assert g.features.shape == (2, n) == (2, cfg.num_features)
    g = build_graph(labels, depth, K, GraphConfig(min_blob_area=1))
    names = feature_names(g.config)
    row = dict(zip(names, g.features[1], strict=True))  # the building
    assert row["onehot:building"] == 1.0 and sum(v for k, v in row.items() if k.startswith("onehot")) == 1.0
    assert row["Z"] == pytest.approx(1.0)  # 10 m / xyz_scale
    assert row["x"] == pytest.approx(10 / 40) and row["y"] == pytest.approx(2 / 20)
    assert row["w"] == pytest.approx(10 / 40) and row["h"] == pytest.approx(6 / 20)
    assert row["a"] == pytest.approx(9 * 5 / (40 * 20))


def _invariant_reference(g, K, scale):
    """The ``invariant`` columns of every node, one node and one edge at a time (the docstring's words)."""
    fx, fy, cx, cy = K
    rows = []
    for i in range(g.num_nodes):
        X, Y, Z = (0.0, 0.0, 0.0) if not np.isfinite(g.xyz[i, 2]) else map(float, g.xyz[i])
        x, y, w, h = map(float, g.boxes[i])
        lengths = []
        for a, b in g.edges:
            if i in (a, b) and np.isfinite(g.xyz[a, 2]) and np.isfinite(g.xyz[b, 2]):
                lengths.append(float(np.linalg.norm(g.xyz[a].astype(np.float64) - g.xyz[b])) / scale)
        rows.append(
            [
                Y / scale,
                math.hypot(X, Z) / scale,
                math.atan((x + w - 0.5 - cx) / fx) - math.atan((x - 0.5 - cx) / fx),
                math.atan((y + h - 0.5 - cy) / fy) - math.atan((y - 0.5 - cy) / fy),
                float(g.contour_areas[i]) / (w * h),
                sum(lengths) / len(lengths) if lengths else 0.0,
            ]
        )
    return np.array(rows).reshape(-1, 6)


@pytest.mark.parametrize("seed", range(6))
def test_invariant_features_match_a_reference_and_do_not_move_with_the_bearing(seed):
    labels, depth = _random_frame(seed, 30, 40, [R, B, C])
    cfg = GraphConfig(min_blob_area=2, features="invariant", no_depth="keep", max_edge_distance=math.inf, kmax=None)
    g = build_graph(labels, depth, K, cfg)
    names = feature_names(cfg)
    assert names[-7:] == ["Y", "R", "aw", "ah", "fill", "elen", "has_depth"] and len(names) == NUM_CLASSES + 7
    got = g.features[:, NUM_CLASSES:-1]
    np.testing.assert_allclose(got, _invariant_reference(g, K, cfg.xyz_scale), rtol=1e-5, atol=1e-6)
    # A blob of one angular size at two bearings (straight ahead, and off to the side at the same range):
    # the full features move, the invariant ones stay (but for the box's pixel rounding).
    fx = 20.0
    KK = (fx, fx, 49.5, 29.5)
    rows = []
    for bearing in (0.0, math.radians(35)):
        lab = np.zeros((60, 100), np.uint8)
        u0 = 49.5 + fx * math.tan(bearing - 0.1)
        u1 = 49.5 + fx * math.tan(bearing + 0.1)
        lab[20:40, round(u0 + 0.5) : round(u1 + 0.5)] = B
        z = 10.0 * math.cos(bearing)  # 10 m of range: z-depth shrinks off-axis
        g2 = build_graph(lab, np.full(lab.shape, z, np.float32), KK, GraphConfig(min_blob_area=1, features="invariant"))
        full = build_graph(lab, np.full(lab.shape, z, np.float32), KK, GraphConfig(min_blob_area=1))
        rows.append((dict(zip(feature_names(g2.config), g2.features[0], strict=True)), full.features[0]))
    (a, fa), (b, fb) = rows
    assert a["R"] == pytest.approx(b["R"], rel=0.02) and a["Y"] == pytest.approx(b["Y"], abs=0.02)
    assert a["aw"] == pytest.approx(0.2, abs=0.03) and b["aw"] == pytest.approx(0.2, abs=0.03)
    assert np.abs(fa - fb).max() > 0.3  # x, X, Z and w change


@pytest.mark.parametrize(
    ("labels", "depth", "intr", "message"),
    [
        (np.zeros((4, 4), np.uint8), np.zeros((4, 5), np.float32), K, "differ in shape"),
        (np.zeros((4, 4), np.float32), np.zeros((4, 4), np.float32), K, "integer class ids"),
        (np.full((4, 4), 40, np.uint8), np.zeros((4, 4), np.float32), K, "class id 40"),
        (np.zeros((0, 4), np.uint8), np.zeros((0, 4), np.float32), K, "empty"),
        (np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.uint16), K, "float metres"),
        (np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32), K, "HxW"),
        (np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.float32), (1.0, 2.0), r"\(fx, fy, cx, cy\)"),
        (np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.float32), (0.0, 1.0, 0.0, 0.0), "positive"),
    ],
)
def test_bad_input_is_named(labels, depth, intr, message):
    with pytest.raises(ValueError, match=message):
        build_graph(labels, depth, intr)


def test_all_invalid_depth_gives_a_documented_empty_graph():
    labels = np.full((8, 8), B, np.uint8)
    g = build_graph(labels, np.full((8, 8), np.nan, np.float32), K)
    assert g.num_nodes == 0 and g.features.shape == (0, g.config.num_features) and g.edges.shape == (0, 2)
    p = g.to_padded(4)
    assert not p.mask.any() and p.features.shape == (4, g.config.num_features)


def test_bad_configs_name_the_valid_values():
    with pytest.raises(ValueError, match="valid: full, semantic, geometric"):
        GraphConfig(features="all")
    with pytest.raises(ValueError, match="valid: drop, keep"):
        GraphConfig(no_depth="zero")
    with pytest.raises(ValueError, match="kmax"):
        GraphConfig(kmax=0)
    cfg = GraphConfig(max_edge_distance=math.inf)
    assert GraphConfig.from_json(cfg.to_json()) == cfg


def test_fast_equals_literal_on_the_real_synthia_frame(synthia_label_file):
    import cv2

    from vpr.runtime.classes import SYNTHIA_TO_OURS, lookup_table

    raw = cv2.imread(str(synthia_label_file), cv2.IMREAD_UNCHANGED)
    assert raw is not None
    labels = lookup_table(SYNTHIA_TO_OURS)[raw[:, :, 2]]
    depth = np.full(labels.shape, 10.0, np.float32)  # the fixture has no depth: a plane 10 m away
    intr = (532.740352, 532.740352, 640.0, 380.0)
    cfg = GraphConfig(min_blob_area=50, max_edge_distance=math.inf, kmax=None)
    fast = build_graph(labels, depth, intr, cfg)
    assert (fast.num_nodes, fast.num_edges) == (46, 50)  # as the literal trial found
    assert_same_graph(fast, build_graph_literal(labels, depth, intr, cfg))
