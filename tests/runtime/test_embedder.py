"""The ONNX embedder: metadata checks, graph-config checks, batching."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from vpr.runtime.embedder import METADATA_KEY, Embedder
from vpr.runtime.graph import build_graph
from vpr.runtime.readers import open_dataset


@pytest.fixture(scope="module")
def graphs(tiny_world, tiny_model):
    emb = Embedder(tiny_model)
    ds = open_dataset(tiny_world)
    return [build_graph(f.labels, f.depth, f.intrinsics, emb.graph_config) for f in list(ds)[:12]]


def test_embeds_unit_vectors_the_same_one_by_one_or_batched(tiny_model, graphs):
    emb = Embedder(tiny_model)
    batch = emb.embed(graphs, batch_size=5)
    assert batch.shape == (len(graphs), emb.dim) and batch.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(batch, axis=1), 1.0, atol=1e-5)
    for g, row in zip(graphs, batch, strict=True):
        np.testing.assert_allclose(emb.embed(g)[0], row, atol=1e-5)
    assert emb.embed([]).shape == (0, emb.dim)
    assert len({tuple(np.round(r, 4)) for r in batch}) > 1  # not one constant vector


def test_an_empty_graph_gets_a_defined_embedding(tiny_model, graphs):
    emb = Embedder(tiny_model)
    labels = np.full((40, 60), 1, np.uint8)  # all sky: no blob survives
    empty = build_graph(labels, np.full((40, 60), np.nan, np.float32), (50.0, 50.0, 29.5, 19.5), emb.graph_config)
    assert empty.num_nodes == 0
    e = emb.embed([empty, graphs[0]])
    assert np.isfinite(e).all() and np.linalg.norm(e[0]) == pytest.approx(1.0, abs=1e-5)


def test_graphs_beyond_kmax_keep_their_largest_nodes(tiny_model, graphs):
    emb = Embedder(tiny_model)
    g = max(graphs, key=lambda g: g.num_nodes)
    cut = g.truncate(3)
    p = emb.pad([cut])
    assert p["mask"].sum() == 3 and p["adjacency"][0, 3:].sum() == 0
    np.testing.assert_array_equal(p["adjacency"][0], p["adjacency"][0].T)


def test_graphs_built_with_another_config_are_refused(tiny_model, graphs):
    emb = Embedder(tiny_model)
    other = replace(graphs[0], config=replace(graphs[0].config, min_blob_area=graphs[0].config.min_blob_area + 5))
    with pytest.raises(ValueError, match="min_blob_area"):
        emb.embed([other])
    with pytest.raises(ValueError, match="not a SceneGraph"):
        emb.embed(["graph"])


def test_bad_model_files_are_named(tiny_model, tmp_path):
    onnx = pytest.importorskip("onnx")
    with pytest.raises(FileNotFoundError, match="model file not found"):
        Embedder(tmp_path / "none.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(ValueError, match="not a readable ONNX model"):
        Embedder(junk)
    truncated = tmp_path / "cut.onnx"
    truncated.write_bytes(tiny_model.read_bytes()[:5000])
    with pytest.raises(ValueError, match="not a readable ONNX model"):
        Embedder(truncated)
    model = onnx.load(str(tiny_model))
    del model.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(model, str(bare))
    with pytest.raises(ValueError, match="no graphvpr metadata"):
        Embedder(bare)
    for change, message in (({"format": "other"}, "not a graphvpr model"), ({"format_version": 99}, "upgrade")):
        m = onnx.load(str(tiny_model))
        prop = next(p for p in m.metadata_props if p.key == METADATA_KEY)
        prop.value = json.dumps(json.loads(prop.value) | change)
        path = tmp_path / "changed.onnx"
        onnx.save(m, str(path))
        with pytest.raises(ValueError, match=message):
            Embedder(path)
    m = onnx.load(str(tiny_model))
    prop = next(p for p in m.metadata_props if p.key == METADATA_KEY)
    prop.value = json.dumps(json.loads(prop.value) | {"kmax": 64})
    onnx.save(m, str(tmp_path / "kmax.onnx"))
    with pytest.raises(ValueError, match="metadata says"):
        Embedder(tmp_path / "kmax.onnx")
    with pytest.raises(ValueError, match="threads"):
        Embedder(tiny_model, threads=0)


FTZ_PROBE = r"""
import json, sys, threading
import numpy as np
from vpr.runtime.embedder import Embedder

def keeps_denormals():
    return bool((np.array([1e-39], np.float32) * np.float32(1.0))[0] != 0)

seen = {"before": keeps_denormals()}
Embedder(sys.argv[1])
seen["after"] = keeps_denormals()
t = threading.Thread(target=lambda: seen.setdefault("thread_started_after", keeps_denormals()))
t.start()
t.join()
print(json.dumps(seen))
"""


def test_the_creating_thread_and_threads_started_after_flush_denormals(tiny_model):
    """What the Embedder's warning says (onnxruntime's session.set_denormal_as_zero), in a fresh process:
    this one's threads were switched long ago by the Embedders of other tests."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", FTZ_PROBE, str(tiny_model)], capture_output=True, text=True, timeout=120, check=True
    )
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert seen == {"before": True, "after": False, "thread_started_after": False}
