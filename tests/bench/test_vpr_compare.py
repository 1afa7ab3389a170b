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
        "day-left-paper.png",
        "day-left.png",
        "night-forward-paper.png",
        "night-forward.png",
        "night-left-paper.png",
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


def test_both_protocols_per_setting_and_the_papers_is_all_pairs_of_the_queries(tiny_world, tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("matplotlib")
    from vpr.baselines.compare import (
        Options,
        configs,
        describe_timed,
        paper_curve,
        run,
        select_roles,
        train_or_load,
        write_report,
    )
    from vpr.baselines.protocol import Traversal
    from vpr.runtime.metrics import pairwise_pr, pairwise_pr_scores
    from vpr.runtime.readers import open_dataset

    opts = Options(
        tiny_world,
        database="day/forward",
        queries="night/forward,day/left",
        methods="dbow,amosnet",
        split="all",
        threads=1,
        work=tmp_path / "work",
        out=tmp_path / "out" / "c",
        figures=tmp_path / "out" / "fig",
        quick=True,
        quiet=True,
    )
    doc = run(opts, "cmd")
    md = write_report(doc, opts.out)[0].read_text()
    assert "| method | R@1 % | R@5 % | R@10 % | PR AUC | R@100%P % | paper PR AUC (all pairs) | paper AP |" in md
    assert "## PR AUC per setting: ours / the paper's" in md

    # the paper's figures recomputed from the (cached) methods' descriptors of each setting's queries
    ds = open_dataset(tiny_world)
    settings = [Traversal.parse(q) for q in ("night/forward", "day/left")]
    roles = select_roles(ds, Traversal.parse("day/forward"), settings, "all", 0, 4)
    cfgs = configs(True, 0, 1)
    methods = {n: train_or_load(n, cfgs[n], roles.train, roles.val, opts.work, False) for n in ("dbow", "amosnet")}
    assert all(record["reused"] for _, record in methods.values())
    for s, q in zip(doc["settings"], settings, strict=True):
        assert (tmp_path / "out" / s["figure"]).is_file() and (tmp_path / "out" / s["paper_figure"]).is_file()
        assert s["paper_figure"] == f"fig/{q.slug}-paper.png" and f"({s['paper_figure']})" in md
        frames = roles.queries[q]
        qp = frames.places()
        n = len(qp)
        assert s["pairs"] == n * (n - 1) // 2 and 0 < s["positive_pairs"] < s["pairs"]
        desc = describe_timed({k: m for k, (m, _) in methods.items()}, frames, "q", False)
        want = {
            "amosnet": pairwise_pr(desc["amosnet"][0], qp),
            "dbow": pairwise_pr_scores(methods["dbow"][0].index(desc["dbow"][0]).scores(desc["dbow"][0]), qp),
        }
        for name, curve in want.items():
            r = s["results"][name]
            assert curve.positives == s["positive_pairs"]
            assert r["paper_pr_auc"] == pytest.approx(curve.auc) and r["paper_ap"] == pytest.approx(
                curve.average_precision
            )
            assert paper_curve(methods[name][0], desc[name][0], qp).auc == pytest.approx(r["paper_pr_auc"])
            assert 0 <= r["paper_pr_auc"] <= 1 and 0 <= r["paper_ap"] <= 1
            assert 0 <= r["paper_recall@100%precision"] <= 1
            pr = r["paper_pr_curve"]
            assert pr["recall"][0] == 0 and pr["recall"][-1] == 1 and len(pr["recall"]) == len(pr["precision"])
            assert f"| {r['paper_pr_auc']:.3f} | {r['paper_ap']:.3f} |" in md


def test_a_setting_without_two_queries_of_a_place_has_no_paper_figure(tiny_world, tmp_path):
    from vpr.baselines.compare import Options, run, write_report

    # the position split of the tiny world leaves one query position: one query, no pair
    opts = Options(
        tiny_world,
        database="day/forward",
        queries="night/left",
        methods="dbow",
        work=tmp_path / "work",
        out=tmp_path / "c",
        figures=tmp_path / "fig",
        quick=True,
        quiet=True,
    )
    doc = run(opts, "cmd")
    (s,) = doc["settings"]
    assert s["num_queries"] == 1 and s["paper_figure"] is None and s["positive_pairs"] == 0
    assert s["results"]["dbow"]["paper_pr_auc"] is None and 0 <= s["results"]["dbow"]["pr_auc"] <= 1
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == ["night-left.png"]
    md = write_report(doc, opts.out)[0].read_text()
    assert f"| dbow | {s['results']['dbow']['pr_auc']:.3f} / - |" in md
    assert "no place has two queries, so no paper figure" in md


def test_thin_curve_keeps_the_ends_and_the_area():
    from vpr.baselines.compare import thin_curve
    from vpr.runtime.metrics import pairwise_pr

    rng = np.random.default_rng(0)
    places = rng.integers(0, 10, 300)
    x = rng.standard_normal((300, 8)) + 2 * np.eye(8)[places % 8]
    curve = pairwise_pr(x, places)
    thin = thin_curve(curve, 100)
    assert len(curve.recall) > 10_000 and len(thin.recall) <= 101 and len(thin.thresholds) == len(thin.recall)
    assert (thin.recall[0], thin.precision[0]) == (0.0, 1.0) and thin.recall[-1] == curve.recall[-1] == 1.0
    assert thin.precision[-1] == curve.precision[-1] and thin.auc == curve.auc
    assert np.all(np.diff(thin.recall) >= 0)
    assert thin_curve(thin, 1000) is thin
