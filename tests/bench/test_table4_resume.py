"""bench/table4.py resumes from its committed results file: a run recorded in OUT.json with the same
configuration and graphs is read, not trained again, where the run folder is gone (another machine). Which
recorded run matches which configuration is tested on literal runs in tests/baselines/test_table4.py."""

from __future__ import annotations

import json
import shutil


def _call(bench_script, graphs, tmp_path, epochs: int) -> tuple[str, list[dict]]:
    args = [str(graphs), "--rows", "max", "--seeds", "1", "--epochs", str(epochs), "--patience", "5"]
    res = bench_script("table4", *args, "--workers", "1", "--out", str(tmp_path / "t4"), "--runs", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout, json.loads((tmp_path / "t4.json").read_text())


def test_a_run_in_the_results_file_is_read_not_trained_again_when_its_checkpoint_is_gone(
    bench_script, tiny_dense_graphs, tmp_path
):
    out, first = _call(bench_script, tiny_dense_graphs, tmp_path, epochs=2)
    assert "0 of 2 runs read" in out and len(first) == 2 and not any(r["reused"] for r in first)
    shutil.rmtree(tmp_path / "r")  # the checkpoints are gone: only the results file is left
    out, again = _call(bench_script, tiny_dense_graphs, tmp_path, epochs=2)
    assert "2 of 2 runs read" in out and not (tmp_path / "r").exists()  # nothing trained
    assert [r["reused"] for r in again] == [True, True]
    keep = ("name", "seed", "setting", "accuracy", "recall@1", "train_accuracy", "train_config", "graphs")
    assert [{k: r[k] for k in keep} for r in again] == [{k: r[k] for k in keep} for r in first]
