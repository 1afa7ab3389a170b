"""vpr-export: metadata, parity torch vs onnxruntime, int8, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxscript")

from vpr.export.exporter import ExportConfig, check_parity, export_model, main, model_id, parity_graphs  # noqa: E402
from vpr.models.evaluate import load_checkpoint  # noqa: E402
from vpr.runtime.embedder import Embedder  # noqa: E402
from vpr.runtime.graph import GraphConfig  # noqa: E402


def test_metadata_carries_what_the_runtime_needs(tiny_model, tiny_checkpoint):
    net, ckpt = load_checkpoint(tiny_checkpoint)
    info = Embedder(tiny_model).info
    assert info.model_id == model_id(net.state_dict())
    assert info.kmax == ckpt["kmax"] == 50
    assert list(info.feature_names) == ckpt["feature_names"]
    want = GraphConfig.from_json(ckpt["graph_config"])
    assert info.graph_config.min_blob_area == want.min_blob_area and info.graph_config.kmax == 50
    assert info.embedding_dim == 32 and info.outputs == ("embedding",)
    assert info.raw["class_to_place"] == ckpt["class_to_place"] and info.raw["classes"] == ckpt["classes"]
    # a calibration is stored only when it makes the score rise with similarity
    assert "calibration" in info.raw and (info.calibration is None or info.calibration["a"] > 0)
    checks = info.raw["export_checks"]
    assert checks["parity_max_abs"] < 1e-4 and checks["parity_real_max_abs"] < 1e-4
    assert checks["parity_near_ties"] == 0 and checks["parity_near_tie_max_abs"] is None


def test_graph_is_opset_17_plus_with_a_native_gru(tiny_model):
    model = onnx.load(str(tiny_model))
    onnx.checker.check_model(model)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    ops = {n.op_type for n in model.graph.node}
    assert "GRU" in ops and not ops & {"Loop", "Scan"}
    batch = model.graph.input[0].type.tensor_type.shape.dim[0]
    assert batch.dim_param  # dynamic batch


def test_onnx_matches_torch_on_graphs_of_every_size(tiny_model, tiny_checkpoint):
    net, _ = load_checkpoint(tiny_checkpoint)
    emb = Embedder(tiny_model)
    g = parity_graphs(50, net.config.in_channels, seed=7)
    # every graph within 1e-4, except one whose difference a near-tie of GSAP scores explains (two nodes'
    # sort keys a few float32 steps apart, rounded the other way by onnxruntime: check_parity swaps them
    # in torch and must then agree; any other difference raises)
    within, ties = check_parity(net, emb.session, g, ExportConfig(parity_max_tie_share=1 / 50))
    assert within < 1e-4 and len(ties) <= 1
    got = emb.embed_padded(**g)
    one = emb.embed_padded(**{k: v[17:18] for k, v in g.items()})  # batch 1 equals its row of the batch
    np.testing.assert_allclose(one[0], got[17], atol=1e-6)
    # shuffling the real nodes of a graph leaves the ONNX embedding unchanged (the default sort)
    rng = np.random.default_rng(0)
    n = 30
    perm = np.concatenate([rng.permutation(n), np.arange(n, 50)])
    shuffled = {
        "features": g["features"][n - 1 : n][:, perm],
        "mask": g["mask"][n - 1 : n][:, perm],
        "adjacency": g["adjacency"][n - 1 : n][:, perm][:, :, perm],
    }
    np.testing.assert_allclose(emb.embed_padded(**shuffled)[0], got[n - 1], atol=1e-5)


@pytest.fixture
def reexport(monkeypatch, tiny_model):
    """The exporter's torch -> ONNX step (``export_onnx``, half a minute of the dynamo exporter) replaced by a
    copy of ``tiny_model``, the same checkpoint exported once for the session: for tests of what the exporter
    does after it (parity, quantisation, refusals). Every check still runs on the copied graph, and a copy
    of another network would fail the parity check."""
    import shutil

    from vpr.export import exporter

    def copy(wrapped, path, kmax, in_ch, cfg):
        assert not cfg.log_probs and wrapped.net.config.kmax == kmax  # tiny_model has no log_probs output
        shutil.copyfile(tiny_model, path)

    monkeypatch.setattr(exporter, "export_onnx", copy)


def test_int8_is_smaller_and_close_or_refused(tiny_checkpoint, tiny_model, tmp_path, reexport):
    report = export_model(tiny_checkpoint, tmp_path / "q.onnx", ExportConfig(int8=True))
    assert report.int8_min_cosine >= 0.99 and report.model_id.endswith("-int8")
    assert report.bytes < tiny_model.stat().st_size
    q, f = Embedder(report.path), Embedder(tiny_model)
    g = parity_graphs(50, len(f.info.feature_names), seed=3)
    a, b = q.embed_padded(**g), f.embed_padded(**g)
    assert (np.sum(a * b, axis=1) >= 0.99).all()
    with pytest.raises(ValueError, match="int8 model refused"):
        export_model(tiny_checkpoint, tmp_path / "r.onnx", ExportConfig(int8=True, min_int8_cosine=1.5))
    assert not (tmp_path / "r.onnx").exists()


def test_failed_parity_writes_nothing(tiny_checkpoint, tmp_path, reexport):
    with pytest.raises(ValueError, match="parity check failed"):
        export_model(tiny_checkpoint, tmp_path / "m.onnx", ExportConfig(parity_tolerance=-1.0))
    assert list(tmp_path.iterdir()) == []


def test_cli_prints_a_json_report_and_names_errors(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "m.onnx"
    assert main([str(tiny_checkpoint), "--out", str(out), "--json", "--log-probs"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["path"] == str(out) and report["parity_max_abs"] < 1e-4 and report["calibration"] is None
    emb = Embedder(out)  # the runtime reads the embedding; the class log-probabilities ride along
    assert [o.name for o in emb.session.get_outputs()] == ["embedding", "log_probs"]
    net, _ = load_checkpoint(tiny_checkpoint)
    g = parity_graphs(50, net.config.in_channels, seed=2)
    with torch.no_grad():
        ref = net(*(torch.from_numpy(g[k]) for k in ("features", "mask", "adjacency")))[1].numpy()
    got = emb.session.run(["log_probs"], g)[0]
    assert np.abs(got - ref).max() < 1e-4
    assert main([str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x.onnx")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert main([str(tiny_checkpoint), "--out", str(tmp_path / "x.txt")]) == 2
    assert "must be an .onnx file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(tiny_checkpoint), "--out", str(out), "--opset", "13"])


def test_vpr_export_takes_a_segmenter_checkpoint_too(tiny_segmenter, tmp_path, capsys):
    from vpr.runtime.segmenter import Segmenter

    ckpt = tiny_segmenter.parent / "run" / "checkpoint.pt"
    out = tmp_path / "seg.onnx"
    assert main([str(ckpt), "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["model_id"].startswith("seg-") and Segmenter(out).info.model_id == report["model_id"]
    with pytest.raises(SystemExit):  # --graphs is the graph model's flag: argparse names it
        main([str(ckpt), "--out", str(tmp_path / "x.onnx"), "--graphs", "g.npz"])
    assert "unrecognized arguments: --graphs" in capsys.readouterr().err


def test_the_runtime_gives_the_model_what_training_gave_it(tiny_model, tiny_checkpoint, tiny_dense_graphs):
    from vpr.models.data import GraphSplit
    from vpr.models.train import batches
    from vpr.runtime.graph_dataset import GraphDataset

    _, ckpt = load_checkpoint(tiny_checkpoint)
    gd = GraphDataset.load(tiny_dense_graphs)
    data = GraphSplit.of_checkpoint(gd, ckpt)
    idx = data.parts["test"]
    x, m, a, _ = next(batches(data.pad(idx), len(idx)))
    runtime = Embedder(tiny_model).pad([gd[int(i)] for i in idx])
    for name, t in (("features", x), ("mask", m), ("adjacency", a)):
        assert runtime[name].dtype == np.float32 and np.array_equal(runtime[name], t.numpy()), name


class _OtherOrder:
    """A stand-in for an onnxruntime session: torch's embeddings, except that graph ``graph`` is
    embedded with the nodes at ``pos`` and ``pos + 1`` of GSAP unit ``unit``'s order swapped (what the
    other backend does when it rounds a near-tie the other way), or shifted by ``shift``."""

    def __init__(self, net, graph: int, unit: int = 0, pos: int = 0, shift: float = 0.0):
        self.net, self.graph, self.unit, self.pos, self.shift = net, graph, unit, pos, shift

    def run(self, names, inputs):
        from vpr.export.exporter import _run_torch, _swapped

        out = _run_torch(self.net, inputs)
        if self.graph < len(out):
            one = {k: v[self.graph : self.graph + 1] for k, v in inputs.items()}
            with _swapped(self.net.pools[self.unit], self.pos):
                out[self.graph] = _run_torch(self.net, one)[0] + self.shift
        return [out]


def _tie_case(tiny_checkpoint):
    """The tiny model, its parity graphs, and the closest pair of graph 29's GSAP orders (unit,
    position), whose swap moves the embedding above the tolerance."""
    from vpr.export.exporter import _run_torch, _swapped, near_ties

    net, _ = load_checkpoint(tiny_checkpoint)
    g = parity_graphs(50, net.config.in_channels, seed=5)
    one = {k: v[29:30] for k, v in g.items()}
    unit, pos = near_ties(net, one, 10.0)[0]  # every adjacent pair counts as tied at 10
    plain = _run_torch(net, one)
    with _swapped(net.pools[unit], pos):
        moved = np.abs(_run_torch(net, one) - plain).max()
    assert moved > 1e-3  # the GRU is order-sensitive: a swap is visible above the tolerance
    return net, g, unit, pos


def test_parity_accepts_a_proven_near_tie_and_nothing_else(tiny_checkpoint):
    from vpr.export.exporter import check_parity, near_ties

    net, g, unit, pos = _tie_case(tiny_checkpoint)
    loose = ExportConfig(parity_tie_gap=10.0, parity_max_tie_share=0.05)
    within, ties = check_parity(net, _OtherOrder(net, 29, unit, pos), g, loose)
    assert within < 1e-6 and len(ties) == 1 and ties[0] > 1e-3
    # the same difference without a near-tie of the scores (the tiny model's keys are far apart)
    one = {k: v[29:30] for k, v in g.items()}
    assert (unit, pos) not in near_ties(net, one, 1e-9)
    with pytest.raises(ValueError, match="no near-tie of GSAP scores explains it"):
        check_parity(net, _OtherOrder(net, 29, unit, pos), g, ExportConfig(parity_tie_gap=1e-9))
    # a difference that no swap explains
    with pytest.raises(ValueError, match="graph 29 of 50"):
        check_parity(net, _OtherOrder(net, 29, unit, pos, shift=1e-2), g, loose)
    # more near-tie graphs than the share allows
    with pytest.raises(ValueError, match="1 of 50 graphs differ by near-ties"):
        check_parity(net, _OtherOrder(net, 29, unit, pos), g, ExportConfig(parity_tie_gap=10.0))
    # a session that agrees: no ties, and the model is left as it was
    within, ties = check_parity(net, _OtherOrder(net, 99), g, loose)
    assert within < 1e-6 and ties == [] and "sort_order" not in vars(net.pools[unit])


def _perturbed(tiny_checkpoint, path, **changes):
    """A copy of the tiny checkpoint with its weights moved by seeded noise (another member), and
    ``changes`` to its other fields."""
    ckpt = torch.load(tiny_checkpoint, map_location="cpu", weights_only=True)
    g = torch.Generator().manual_seed(1)
    ckpt["state_dict"] = {
        k: v + 0.05 * torch.randn(v.shape, generator=g) if v.is_floating_point() else v
        for k, v in ckpt["state_dict"].items()
    }
    torch.save(ckpt | changes, path)
    return path


def test_an_ensemble_exports_as_one_model_of_both_embeddings(tiny_checkpoint, tiny_dense_graphs, tmp_path, capsys):
    other = _perturbed(tiny_checkpoint, tmp_path / "other.pt")
    out = tmp_path / "ens.onnx"
    argv = [str(tiny_checkpoint), "--out", str(out), "--graphs", str(tiny_dense_graphs), "--ensemble", str(other)]
    assert main([*argv, "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["embedding_dim"] == 64 and report["parity_real_max_abs"] < 1e-4
    emb = Embedder(out)
    assert emb.info.embedding_dim == 64
    a, _ = load_checkpoint(tiny_checkpoint)
    b, _ = load_checkpoint(other)
    assert [m["model_id"] for m in emb.info.raw["ensemble"]] == [model_id(a.state_dict()), model_id(b.state_dict())]
    assert emb.model_id not in (model_id(a.state_dict()), model_id(b.state_dict()))
    g = parity_graphs(50, a.config.in_channels, seed=4)
    t = [torch.from_numpy(g[k]) for k in ("features", "mask", "adjacency")]
    with torch.no_grad():
        ea, eb = a(*t)[0].numpy(), b(*t)[0].numpy()
    got = emb.embed_padded(**g)
    np.testing.assert_allclose(got, np.concatenate([ea, eb], 1) / np.sqrt(2), atol=1e-5)
    # the similarity the database ranks by is the members' mean
    np.testing.assert_allclose(got @ got[7], (ea @ ea[7] + eb @ eb[7]) / 2, atol=1e-5)


def test_an_ensemble_refuses_members_of_another_contract(tiny_checkpoint, tmp_path):
    ckpt = torch.load(tiny_checkpoint, map_location="cpu", weights_only=True)
    other = _perturbed(tiny_checkpoint, tmp_path / "other.pt", classes=list(reversed(ckpt["classes"])))
    with pytest.raises(ValueError, match="its classes differs"):
        export_model(tiny_checkpoint, tmp_path / "e.onnx", ensemble=[other])
    assert not (tmp_path / "e.onnx").exists()
