from pathlib import Path

import numpy as np
import pytest

from vpr.runtime.graph import GraphConfig, build_graph
from vpr.runtime.graph_dataset import GraphDataset, build_graph_dataset, graph_files
from vpr.runtime.readers import open_dataset


def test_graph_file_round_trips_every_graph(tiny_world, tmp_path):
    cfg = GraphConfig(kmax=20)
    out = build_graph_dataset(tiny_world, tmp_path / "g.npz", cfg, workers=2, progress=False)
    gd = GraphDataset.load(out)
    ds = open_dataset(tiny_world)
    assert len(gd) == len(ds) == 32
    assert gd.config == cfg
    for i in (0, 7, 31):
        f = ds[i]
        want = build_graph(f.labels, f.depth, f.intrinsics, cfg)
        got = gd[i]
        for name in ("labels", "xyz", "boxes", "areas", "edges", "features"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        assert got.dropped == want.dropped
        assert gd.place[i] == f.meta.place and gd.camera[i] == f.meta.camera
        assert gd.condition[i] == f.meta.condition and gd.frame_index[i] == f.meta.index
    t = gd.table1()
    assert t["graphs"] == 32 and t["classes"] == 4 and t["class_imbalance"] is False
    assert 5 < t["mean_nodes"] <= 20 and t["mean_edges"] > t["mean_nodes"] / 2
    assert "number of classes (places)  4" in gd.summary()


def test_one_worker_writes_the_same_graphs(tiny_world, tmp_path):
    cfg = GraphConfig()
    a = GraphDataset.load(build_graph_dataset(tiny_world, tmp_path / "a.npz", cfg, workers=1, progress=False))
    b = GraphDataset.load(build_graph_dataset(tiny_world, tmp_path / "b.npz", cfg, workers=2, progress=False))
    for i in range(len(a)):
        np.testing.assert_array_equal(a[i].features, b[i].features)
        np.testing.assert_array_equal(a[i].edges, b[i].edges)


def test_bad_files_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError):
        GraphDataset.load(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable"):
        GraphDataset.load(junk)
    other = tmp_path / "other.npz"
    np.savez(other, format=np.array("something"))
    with pytest.raises(ValueError, match="expected 'graphvpr-graphs'"):
        GraphDataset.load(other)


def test_graphs_of_an_rgbd_only_dataset_come_from_the_segmenter(tiny_rgbd_world, tiny_segmenter, tmp_path):
    from vpr.runtime.segmenter import Segmenter

    cfg = GraphConfig(kmax=20)
    with pytest.raises(ValueError, match="no label image; graphs need labels"):
        build_graph_dataset(tiny_rgbd_world, tmp_path / "x.npz", cfg, workers=1, progress=False)
    out = build_graph_dataset(
        tiny_rgbd_world, tmp_path / "g.npz", cfg, workers=2, progress=False, segmenter=tiny_segmenter
    )
    gd, ds, seg = GraphDataset.load(out), open_dataset(tiny_rgbd_world), Segmenter(tiny_segmenter)
    assert len(gd) == 32 and gd.labels == f"segmenter {seg.info.model_id}"
    for i in (0, 13):
        f = ds[i]
        want = build_graph(seg.segment(f.rgb, f.depth), f.depth, f.intrinsics, cfg)
        np.testing.assert_array_equal(gd[i].features, want.features)
        np.testing.assert_array_equal(gd[i].edges, want.edges)


def test_several_files_join_as_separate_worlds(tiny_world, tmp_path):
    a_path = build_graph_dataset(tiny_world, tmp_path / "a.npz", GraphConfig(kmax=20), workers=1, progress=False)
    a = GraphDataset.load(a_path)
    both = GraphDataset.load_many([a_path, a_path])
    assert len(both) == 2 * len(a)
    # The second copy is another world: its places and route positions follow the first's.
    np.testing.assert_array_equal(both.place[: len(a)], a.place)
    np.testing.assert_array_equal(both.place[len(a) :], a.place + a.place.max() + 1)
    assert not set(both.frame_index[: len(a)]) & set(both.frame_index[len(a) :])
    assert both.world.tolist() == [0] * len(a) + [1] * len(a)
    assert str(both.sequence[0]).startswith("w0/") and str(both.sequence[-1]).startswith("w1/")
    for i in (0, 5, len(a) - 1):
        for name in ("labels", "xyz", "boxes", "edges", "features"):
            np.testing.assert_array_equal(getattr(both[len(a) + i], name), getattr(a[i], name), err_msg=name)
    assert GraphDataset.load_many([a_path]).path == a_path
    other = build_graph_dataset(tiny_world, tmp_path / "b.npz", GraphConfig(kmax=10), workers=1, progress=False)
    with pytest.raises(ValueError, match="other graph settings"):
        GraphDataset.load_many([a_path, other])


def test_a_union_is_one_world_of_two_label_sources(tiny_world, tiny_segmenter, tmp_path):
    cfg = GraphConfig(kmax=20)
    exact_path = build_graph_dataset(tiny_world, tmp_path / "exact.npz", cfg, workers=1, progress=False)
    seg_path = build_graph_dataset(
        tiny_world, tmp_path / "seg.npz", cfg, workers=1, progress=False, segmenter=tiny_segmenter
    )
    exact, seg = GraphDataset.load(exact_path), GraphDataset.load(seg_path)
    assert seg.labels != exact.labels
    both = GraphDataset.union([exact, seg])
    n = len(exact)
    assert len(both) == 2 * n and both.labels == f"{exact.labels} + {seg.labels}"
    # The same places and route positions: the two versions of a frame are one place, in one split.
    for name in ("place", "frame_index", "camera", "condition"):
        np.testing.assert_array_equal(getattr(both, name), np.concatenate([getattr(exact, name)] * 2), err_msg=name)
    assert str(both.sequence[0]).startswith("l0/") and str(both.sequence[n]).startswith("l1/")
    for i in (0, n - 1):
        for name in ("labels", "features", "edges"):
            np.testing.assert_array_equal(getattr(both[i], name), getattr(exact[i], name), err_msg=name)
            np.testing.assert_array_equal(getattr(both[n + i], name), getattr(seg[i], name), err_msg=name)
    # Worlds of unions: each union is one world of the concat, its places shifted as a file's would be.
    two = GraphDataset.load_many([(exact_path, seg_path), [exact_path, seg_path]])
    assert len(two) == 4 * n and two.labels == both.labels
    assert two.world.tolist() == [0] * (2 * n) + [1] * (2 * n)
    np.testing.assert_array_equal(two.place[2 * n :], both.place + both.place.max() + 1)
    with pytest.raises(ValueError, match="labels from different sources"):
        GraphDataset.union([exact, GraphDataset.load(exact_path)])
    other = build_graph_dataset(tiny_world, tmp_path / "k10.npz", GraphConfig(kmax=10), workers=1, progress=False)
    with pytest.raises(ValueError, match="other graph settings"):
        GraphDataset.load_many([(exact_path, other)])


def test_a_union_refuses_graphs_of_other_frames(tiny_world, tmp_path):
    exact_path = build_graph_dataset(
        tiny_world, tmp_path / "exact.npz", GraphConfig(kmax=20), workers=1, progress=False
    )
    arrays = dict(np.load(exact_path, allow_pickle=False))
    arrays["labels"], arrays["frame_index"] = np.array("segmenter x"), arrays["frame_index"][::-1].copy()
    np.savez(tmp_path / "shuffled.npz", **arrays)
    with pytest.raises(ValueError, match="not graphs of the same frames \\(their frame_index differ\\)"):
        GraphDataset.load_many([(exact_path, tmp_path / "shuffled.npz")])


def test_the_command_line_joins_label_sources_with_a_plus(tmp_path):
    assert graph_files("a.npz+b.npz") == (Path("a.npz"), Path("b.npz"))
    assert graph_files("a.npz") == Path("a.npz")
    odd = tmp_path / "x+y.npz"
    odd.write_bytes(b"")
    assert graph_files(str(odd)) == odd
