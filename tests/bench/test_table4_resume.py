"""bench/table4.py --search (the paper's protocol) on the tiny world, and its resumption from the committed
results file: a run recorded in OUT.json with the same configuration and graphs is read, not trained again,
where the run folder is gone (another machine). Which recorded run matches which configuration is tested
on literal runs in tests/baselines/test_table4.py."""

from __future__ import annotations

import json
import shutil

from vpr.baselines.table4 import SEARCH, best_pair


def _call(bench_script, graphs, tmp_path) -> tuple[str, list[dict]]:
    args = [str(graphs), "--search", "--rows", "max", "--seeds", "2", "--epochs", "2", "--search-epochs", "1"]
    res = bench_script("table4", *args, "--workers", "2", "--out", str(tmp_path / "t4"), "--runs", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout, json.loads((tmp_path / "t4.json").read_text())


def test_the_search_chooses_a_pair_trains_its_seeds_and_is_read_again_when_its_checkpoints_are_gone(
    bench_script, tiny_dense_graphs, tmp_path
):
    out, first = _call(bench_script, tiny_dense_graphs, tmp_path)
    searched = [r for r in first if r["budget"] == 1]
    assert sorted((r["lr"], r["hidden"]) for r in searched) == sorted(SEARCH) and {r["seed"] for r in searched} == {0}
    pair = best_pair(first, "max", 1)
    seeds = [r for r in first if r["budget"] == 2]
    assert sorted(r["seed"] for r in seeds) == [0, 1] and all((r["lr"], r["hidden"]) == pair for r in seeds)
    assert f"| max | {pair[0]:g} | {pair[1]} | 2 |" in (tmp_path / "t4.md").read_text()
    assert (tmp_path / "t4-figure8.png").stat().st_size > 0
    assert not any(r["reused"] for r in first)

    shutil.rmtree(tmp_path / "r")  # the checkpoints are gone: only the results file is left
    out, again = _call(bench_script, tiny_dense_graphs, tmp_path)
    assert f"{len(SEARCH)} of {len(SEARCH)} runs read" in out and "2 of 2 runs read" in out
    assert not (tmp_path / "r").exists() and all(r["reused"] for r in again)  # nothing trained
    keep = ("name", "seed", "lr", "hidden", "budget", "accuracy", "train_accuracy", "train_config", "graphs")
    assert sorted(json.dumps({k: r[k] for k in keep}) for r in again) == sorted(
        json.dumps({k: r[k] for k in keep}) for r in first
    )
