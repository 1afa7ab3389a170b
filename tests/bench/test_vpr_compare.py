"""bench/vpr_compare.py as a program: a ``--quick`` run on the tiny world that writes its table, JSON and one
PR-curve PNG per setting, then reuses its trained baselines; bad arguments exit 2 naming the valid values."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_quick_run_writes_tables_json_and_figures_and_reuses_its_baselines(bench_script, tiny_world, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("matplotlib")
    argv = [
        str(tiny_world),
        "--quick",
        "--split",
        "all",
        "--database",
        "day/forward",
        "--queries",
        "night/forward,day/left,night/left",
        "--work",
        str(tmp_path / "work"),
        "--out",
        str(tmp_path / "out" / "compare"),
        "--figures",
        str(tmp_path / "out" / "figures"),
        "--quiet",
    ]
    run = bench_script("vpr_compare", *argv)
    assert run.returncode == 0, run.stderr
    md = (tmp_path / "out" / "compare.md").read_text()
    doc = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert "python bench/vpr_compare.py " in md.splitlines()[3]
    assert "--quick" in doc["command"]
    names = ["dbow", "amosnet", "netvlad", "ours (ground-truth labels)"]
    assert list(doc["methods"]) == names
    assert [s["queries"] for s in doc["settings"]] == ["night/forward", "day/left", "night/left"]
    assert [s["kind"] for s in doc["settings"]] == ["cross-condition", "cross-camera", "both"]
    for s in doc["settings"]:
        assert (tmp_path / "out" / s["figure"]).is_file()
        assert f"{s['queries']} against day/forward" in md
        for n in names:
            r = s["results"][n]
            assert 0 <= r["recall@1"] <= r["recall@5"] <= r["recall@10"] <= 1
            assert 0 <= r["pr_auc"] <= 1 and r["query_ms_median"] > 0 and r["descriptor_bytes"] > 0
            assert len(r["pr_curve"]["recall"]) == len(r["pr_curve"]["precision"])
            assert f"| {n} |" in md
    assert doc["settings"][0]["results"]["ours (ground-truth labels)"]["descriptor_floats"] == 256
    assert sorted(p.name for p in (tmp_path / "out" / "figures").iterdir()) == [
        "day-left.png",
        "night-forward.png",
        "night-left.png",
    ]
    assert not any(m["training"]["reused"] for n, m in doc["methods"].items() if m["training"])

    # a second run reads the trained baselines back from --work and gets the same figures
    again_run = bench_script("vpr_compare", *argv, "--methods", "dbow,amosnet")
    assert again_run.returncode == 0, again_run.stderr
    again = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert all(again["methods"][n]["training"]["reused"] for n in ("dbow", "amosnet"))
    for a, b in zip(doc["settings"], again["settings"], strict=True):
        for n in ("dbow", "amosnet"):
            np.testing.assert_allclose(a["results"][n]["recall@1"], b["results"][n]["recall@1"])
            np.testing.assert_allclose(a["results"][n]["pr_auc"], b["results"][n]["pr_auc"])


def test_bad_arguments_exit_2_naming_the_valid_values(bench_script, tiny_world, tmp_path):
    base = [str(tiny_world), "--quick", "--work", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"]
    run = bench_script("vpr_compare", *base, "--database", "dusk/forward")
    assert run.returncode == 2 and "'day', 'night'" in run.stderr
    run = bench_script("vpr_compare", *base, "--database", "day/forward", "--methods", "dbow,hog")
    assert run.returncode == 2 and "valid: dbow, amosnet, netvlad, ours" in run.stderr
    run = bench_script("vpr_compare", *base, "--database", "day", "--methods", "dbow")
    assert run.returncode == 2 and "CONDITION/CAMERA" in run.stderr
