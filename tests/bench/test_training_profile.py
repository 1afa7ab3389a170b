"""bench/training_profile.py as a program, on the dense tiny graphs: each pooling's profiled epoch is
split into its parts, and the parts are the ones that pooling has (a GRU recurrence for GSAP only, the
head's products at the descriptor's width)."""

from __future__ import annotations

import json

import pytest


def test_an_epoch_is_split_into_the_parts_each_pooling_has(bench_script, tiny_dense_graphs, tmp_path):
    pytest.importorskip("torch")
    out = tmp_path / "profile.md"
    argv = [str(tiny_dense_graphs), "--poolings", "gsap,max", "--threads", "1", "--graphs-per-epoch", "64"]
    run = bench_script("training_profile", *argv, "--epochs", "1", "--rounds", "1", "--out", str(out))
    assert run.returncode == 0, run.stderr
    rows = {r["pooling"]: r for r in json.loads(out.with_suffix(".json").read_text())}
    gsap, mx = rows["gsap"], rows["max"]
    assert (gsap["descriptor"], mx["descriptor"]) == (3 * 100 * 32, 3 * 128)  # kmax * GRU size, 3 * hidden
    assert gsap["ms"]["GRU recurrence"] > 0 and mx["ms"]["GRU recurrence"] == 0
    for r in (gsap, mx):
        assert r["ms"]["head on x_gd"] > 0 and r["ms"]["optimiser"] > 0 and r["ms"]["rest"] > 0
        assert r["seconds_per_epoch"] > 0
    md = out.read_text()
    assert "| 1 | 1 | gsap | 9600 |" in md and "| 1 | 1 | max | 384 |" in md


def test_an_unknown_pooling_is_refused_with_the_valid_ones(bench_script, tiny_dense_graphs):
    run = bench_script("training_profile", str(tiny_dense_graphs), "--poolings", "gsap,median")
    assert run.returncode == 2
    assert "unknown poolings ['median']" in run.stderr and "set2set" in run.stderr
