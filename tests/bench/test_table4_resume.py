"""bench/table4.py --search (the paper's protocol) on the tiny world, and its resumption from the committed
results file: a run recorded in OUT.json with the same configuration and graphs is read, not trained again,
where the run folder is gone (another machine). Which recorded run matches which configuration is tested
on literal runs in tests/baselines/test_table4.py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vpr.baselines.table4 import EXTENSION, SEARCH, best_pair

pytestmark = pytest.mark.xdist_group("table4_search")  # one worker makes the search both tests read


def _call(
    bench_script, graphs, out: Path, rows: str = "max", runs: Path | None = None, *extra: str
) -> tuple[str, list[dict]]:
    args = [str(graphs), "--search", "--rows", rows, "--seeds", "2", "--epochs", "2", "--search-epochs", "1"]
    runs = runs or out / "r"
    res = bench_script("table4", *args, "--workers", "2", "--out", str(out / "t4"), "--runs", str(runs), *extra)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout, json.loads((out / "t4.json").read_text())


@pytest.fixture(scope="module")
def searched(bench_script, tiny_dense_graphs, tmp_path_factory) -> tuple[Path, str, list[dict]]:
    """The search of the ``max`` row and its two seeds: the folder they are in, the output, the runs."""
    out = tmp_path_factory.mktemp("table4")
    return out, *_call(bench_script, tiny_dense_graphs, out)


def test_the_search_chooses_a_pair_trains_its_seeds_and_is_read_again_when_its_checkpoints_are_gone(
    bench_script, tiny_dense_graphs, searched, tmp_path
):
    done, _, first = searched
    searched_runs = [r for r in first if r["budget"] == 1]
    assert sorted((r["lr"], r["hidden"]) for r in searched_runs) == sorted(SEARCH)
    assert {r["seed"] for r in searched_runs} == {0}
    pair = best_pair(first, "max", 1)
    seeds = [r for r in first if r["budget"] == 2]
    assert sorted(r["seed"] for r in seeds) == [0, 1] and all((r["lr"], r["hidden"]) == pair for r in seeds)
    assert f"| max | {pair[0]:g} | {pair[1]} | 2 |" in (done / "t4.md").read_text()
    assert (done / "t4-figure8.png").stat().st_size > 0
    assert not any(r["reused"] for r in first)

    shutil.copy(done / "t4.json", tmp_path / "t4.json")  # another machine: only the results file, no checkpoints
    out, again = _call(bench_script, tiny_dense_graphs, tmp_path, "max", None, "--figure8", str(tmp_path / "f8.png"))
    assert (tmp_path / "f8.png").stat().st_size > 0 and not (tmp_path / "t4-figure8.png").exists()
    assert f"{len(SEARCH)} of {len(SEARCH)} runs read" in out and "2 of 2 runs read" in out
    assert not (tmp_path / "r").exists() and all(r["reused"] for r in again)  # nothing trained
    keep = ("name", "seed", "lr", "hidden", "budget", "accuracy", "train_accuracy", "train_config", "graphs")
    assert sorted(json.dumps({k: r[k] for k in keep}) for r in again) == sorted(
        json.dumps({k: r[k] for k in keep}) for r in first
    )


def test_a_construction_row_is_searched_as_gsap_and_trains_only_its_seeds(
    bench_script, tiny_dense_graphs, searched, tmp_path
):
    _, _, first = searched
    # gsap's search, recorded: max's searched runs as gsap ran them (the configs differ only in the pooling)
    gsap = [
        r | {"name": "gsap", "train_config": r["train_config"] | {"pooling": "gsap"}} for r in first if r["budget"] == 1
    ]
    (tmp_path / "t4.json").write_text(json.dumps(gsap + first))
    out, runs = _call(bench_script, tiny_dense_graphs, tmp_path, rows="gsap semantic")
    assert [r for r in runs if r["name"] == "max"] == first  # another row's recorded runs stay in the file
    assert f"{len(SEARCH)} of {len(SEARCH)} runs read" in out and "0 of 2 runs read" in out
    pair = best_pair(gsap, "gsap", 1)
    own = sorted((r for r in runs if r["name"] == "gsap semantic"), key=lambda r: (r["budget"], r["seed"]))
    # two epochs never reach early stopping (patience 8): each seed is trained again on twice the budget
    assert [(r["seed"], r["budget"], r["lr"], r["hidden"], r["reused"], r["converged"]) for r in own] == [
        (0, 2, *pair, False, False),
        (1, 2, *pair, False, False),
        (0, 2 * EXTENSION, *pair, False, False),
        (1, 2 * EXTENSION, *pair, False, False),
    ]
    # the longer run is the capped one let go on: its first epochs are the same
    for short, longer in zip(own[:2], own[2:], strict=True):
        assert longer["train_accuracy"][:2] == pytest.approx(short["train_accuracy"], abs=1e-6)
    assert all(r["train_config"]["features"] == "semantic" for r in own)
    assert sorted({r["name"] for r in runs}) == ["gsap", "gsap semantic", "max"]
    assert len(runs) == len(SEARCH) + 4 + len(first)
    table = (tmp_path / "t4.md").read_text()
    assert f"| gsap semantic | {pair[0]:g} | {pair[1]} | 2 |" in table
    assert f"| {len(SEARCH)} of {len(SEARCH)} (as gsap) |" in table and "complete" in table


def test_a_run_folder_is_read_again_only_for_the_graphs_its_runs_were_trained_on(
    bench_script, tiny_dense_graphs, searched, tmp_path
):
    done, _, first = searched
    runs = tmp_path / "r"
    shutil.copytree(done / "r", runs)
    other = tmp_path / "other.npz"  # the same layout and configuration, other values: another world
    with np.load(tiny_dense_graphs) as npz:
        arrays = {name: npz[name] for name in npz.files}
    arrays["features"][:, -1] += 0.01
    np.savez(other, **arrays)
    out, trained = _call(bench_script, other, tmp_path / "a", runs=runs)
    assert f"0 of {len(SEARCH)} runs read" in out  # nothing recorded in a new results file
    assert not any(r["reused"] for r in trained)  # the folder's checkpoints are of the other graphs
    assert {r["graphs"] for r in trained}.isdisjoint({r["graphs"] for r in first})
    _, again = _call(bench_script, other, tmp_path / "b", runs=runs)  # its own runs, now in the folder
    assert len(again) == len(trained) and all(r["reused"] for r in again)
