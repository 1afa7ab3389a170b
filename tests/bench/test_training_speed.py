"""bench/training_speed.py as a program, on the dense tiny graphs, with this checkout as ``--before``: every
cell of a round is timed in a process of its own, the ratios are against the round's ``before`` GSAP cell,
and the accuracy runs of the two sides, the same code and seed, give the same figures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]  # this checkout, the --before of the test


def test_the_same_checkout_on_both_sides_times_every_cell_and_trains_to_the_same_accuracy(
    bench_script, tiny_dense_graphs, tmp_path
):
    pytest.importorskip("torch")
    out = tmp_path / "speed.md"
    argv = [str(tiny_dense_graphs), "--before", str(REPO), "--graphs-per-epoch", "64", "--epochs", "1"]
    argv += ["--rounds", "1", "--threads", "1", "--accuracy-seeds", "0", "--accuracy-epochs", "2", "--patience", "1"]
    run = bench_script("training_speed", *argv, "--out", str(out))
    assert run.returncode == 0, run.stderr[-2000:]
    doc = json.loads(out.with_suffix(".json").read_text())
    cells = [(r["tree"], r["pooling"], r["config"]["bucket"]) for r in doc["speed"]]
    assert cells == [
        ("before", "gsap", 1),
        ("now", "gsap", 1),
        ("now", "gsap", 32),
        ("before", "max", 1),
        ("now", "max", 32),
    ]
    assert all(r["seconds_per_epoch"] > 0 and r["first_epoch_seconds"] > 0 for r in doc["speed"])
    md = out.read_text()
    assert "| 1 | 1 | before | gsap | - |" in md and "| 1.0x |" in md  # the reference against itself
    assert md.count("| 1 | 1 | now | gsap |") == 2 and "| 1 | 1 | now | max | 32 |" in md
    before, now, _ = doc["accuracy"]
    assert (before["tree"], now["tree"], before["bucket"], now["bucket"]) == ("before", "now", 1, 1)
    keys = ("test_accuracy", "recall@1", "best_epoch", "epochs_run")
    assert {k: before[k] for k in keys} == {k: now[k] for k in keys}


def test_a_before_that_is_not_a_checkout_is_refused(bench_script, tiny_dense_graphs, tmp_path):
    run = bench_script("training_speed", str(tiny_dense_graphs), "--before", str(tmp_path))
    assert run.returncode == 2 and "--before must be a checkout of this project" in run.stderr
