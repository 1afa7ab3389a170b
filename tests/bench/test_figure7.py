"""bench/figure7.py as a program: a ``--quick`` run on a tiny airsim-style world (3 places, 10 frames per
place and view) trains the graph model on the downward view, compares it with the image baselines on
forward queries, and writes the report and both figures; a second call reuses the trained model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def airsim_tiny(tmp_path_factory) -> tuple[Path, Path]:
    """A 3-place airsim world (a frame a metre: 30 route positions, 60 frames) and its graphs."""
    pytest.importorskip("embreex")
    from vpr.runtime.graph import GraphConfig
    from vpr.runtime.graph_dataset import build_graph_dataset
    from vpr.sim.config import preset
    from vpr.sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("airsim7")
    ds = generate_dataset(preset("airsim", num_places=3, frame_step=1.0), root / "world", workers=1, progress=False)
    return ds, build_graph_dataset(ds, root / "graphs.npz", GraphConfig(), workers=1, progress=False)


def test_quick_figure7_writes_both_protocols_and_reuses_its_model(bench_script, airsim_tiny, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnxscript")
    pytest.importorskip("matplotlib")
    world, graphs = airsim_tiny
    out = tmp_path / "out" / "figure7"
    argv = [str(world), str(graphs), "--quick", "--epochs", "3", "--work", str(tmp_path / "work")]
    run = bench_script("figure7", *argv, "--out", str(out), "--quiet")
    assert run.returncode == 0, run.stderr
    md = out.with_suffix(".md").read_text()
    doc = json.loads(out.with_suffix(".json").read_text())
    for name in ("figure7-map.png", "figure7-paper.png"):
        assert (out.parent / name).read_bytes()[:8] == PNG and f"]({name})" in md
    assert md.startswith("# Figure 7") and "python bench/figure7.py " in md.splitlines()[3]
    assert doc["database"] == "day/down" and doc["split"]["kind"] == "positions"
    (s,) = doc["settings"]
    assert (s["queries"], s["kind"], s["figure"], s["paper_figure"]) == (
        "day/forward",
        "cross-camera",
        "figure7-map.png",
        "figure7-paper.png",
    )
    names = ["dbow", "amosnet", "netvlad", "ours (ground-truth labels)"]
    assert list(doc["methods"]) == names

    # the graph model: at most 2 epochs (--quick), trained on the downward part 1 and tested on the
    # forward part 3, which are the comparison's training frames and queries (one 6:2:2 cut of 30 positions)
    g = doc["graph_model"]
    assert g["epochs_run"] <= 2 and g["split_config"]["train_cameras"] == ["down"] and not g["reused"]
    assert (g["train_frames"], g["val_frames"], g["test_graphs"]) == (18, 6, 6)
    assert (doc["split"]["train"], s["num_queries"]) == (g["train_frames"], g["test_graphs"])
    assert 0 <= g["test_accuracy"] <= 1 and "ours: GSAP trained here" in doc["notes"][0]
    assert doc["methods"][names[3]]["training"]["train_frames"] == 18

    assert s["pairs"] == 15 and 0 < s["positive_pairs"] < 15
    for n in names:
        r = s["results"][n]
        assert 0 <= r["recall@1"] <= r["recall@5"] <= r["recall@10"] <= 1
        for k in ("pr_auc", "recall@100%precision", "paper_pr_auc", "paper_ap", "paper_recall@100%precision"):
            assert 0 <= r[k] <= 1, (n, k, r[k])
        assert r["paper_pr_curve"]["precision"][-1] == pytest.approx(s["positive_pairs"] / s["pairs"])
        for curve in (r["pr_curve"], r["paper_pr_curve"]):
            assert len(curve["recall"]) == len(curve["precision"]) and np.all(np.diff(curve["recall"]) >= 0)
        assert f"| {n} | {r['pr_auc']:.3f} / {r['paper_pr_auc']:.3f} |" in md

    # the same options again: the graph model is read back from --work, not trained
    from vpr.baselines.figure7 import Figure7Options, graph_model

    opts = Figure7Options(world, graphs, epochs=3, work=tmp_path / "work", out=out, quick=True, quiet=True)
    model, record = graph_model(opts)
    assert record["reused"] and record["model_id"] == g["model_id"] and model.is_file()


def test_bad_arguments_exit_2(bench_script, airsim_tiny, tmp_path):
    world, graphs = airsim_tiny
    run = bench_script("figure7", str(world), str(graphs), "--epochs", "0", "--work", str(tmp_path), "--quiet")
    assert run.returncode == 2 and "--epochs and --patience must be >= 1" in run.stderr
    run = bench_script("figure7", str(world), str(tmp_path / "none.npz"), "--work", str(tmp_path), "--quiet")
    assert run.returncode == 2 and "none.npz" in run.stderr
