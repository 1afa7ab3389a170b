"""Which runs of ``bench/table4.py`` count where (its docstring has the protocol): the paper's figures,
the searched pairs, the chosen pair of a row and the runs that are its seeds, and the table's rows.

A run is the dict ``bench/table4.py`` writes per training run: ``name`` (the row), ``seed``,
``setting``, ``lr``, ``hidden``, ``budget`` (its epoch limit), ``converged`` (stopped by early stopping
before the budget), ``diverged`` (stopped where its training loss went NaN or inf: not converged, and
not trained again on a longer budget; absent in runs recorded before it existed), ``val_accuracy`` (the
best epoch's), ``val_graphs`` (the validation set's size), ``accuracy`` (test) and more;
``train_config``, ``split_config`` (``asdict`` of the run's configs) and ``graphs`` (the graph file's
``dataset_digest``) say which run it is, so that a run in a committed results file is not trained again
on another machine (``recorded_run``).
"""

from __future__ import annotations

import json
import math
import statistics
from dataclasses import asdict
from pathlib import Path

import numpy as np

from vpr.models.train import TABLE2
from vpr.runtime.files import arrays_digest

#: The paper's Table 4 (AirSim test accuracy %, mean of 10 seeds). Its rows GDP, GMP and GAP are global
#: add, **mean** and **max** pooling as its section 4.4 defines them ("Global Mean Pooling (GMP)", "Global
#: Max Pooling (GAP)"; the reverse of the usual reading of the two abbreviations; a test reads the
#: definitions from the paper). "Semantic and geometric based" is GSAP with the full features, the paper's
#: own GSAP form (``gsap-paper``) that it measured.
PAPER = {
    "gsap": 93.575,
    "add": 91.485,
    "mean": 91.315,
    "max": 90.270,
    "set2set": 88.570,
    "gsap semantic": 87.630,
    "gsap geometric": 90.063,
    "gsap-paper": 93.575,
}

#: A seed's run that reaches the epoch budget before early stopping has not converged: it is trained again
#: with this many times the budget, and that run is the seed's. The learning rate is constant and the run
#: seeded, so the longer run's first epochs are the capped run's: it is the same run, let go on.
EXTENSION = 2

#: Table 2's search ranges for the learning rate and the hidden size, every pair.
SEARCH = [(lr, hidden) for lr in TABLE2["lr"] for hidden in TABLE2["hidden"]]

#: The rows that differ from a pooling row only in their node features (the graph construction) and take
#: that row's searched pair instead of a search of their own: the paper searches Table 2's ranges for its
#: model and the models it compares with (section 4.4), and a construction row is that model on other
#: features, so the row compares constructions with the network and its training fixed (a search of its
#: own would cost a GSAP search, 7 h of single-thread training on ``airsim``, per row).
SEARCHED_AS = {"gsap semantic": "gsap", "gsap geometric": "gsap"}


def search_row(row: str) -> str:
    """The row whose searched runs choose ``row``'s pair: itself, or the pooling row of ``SEARCHED_AS``."""
    return SEARCHED_AS.get(row, row)


def fmt(values: list[float]) -> str:
    """A table cell of accuracies in [0, 1]: ``-`` for none, the one value, or mean +- std, in %."""
    if not values:
        return "-"
    if len(values) == 1:
        return f"{100 * values[0]:.1f}"
    return f"{100 * statistics.mean(values):.1f} +- {100 * statistics.stdev(values):.1f}"


def same_config(saved: dict | None, cfg: object) -> bool:
    """Whether a run's saved config (``asdict`` of a dataclass, as a checkpoint keeps it) is ``cfg``. Fields
    the dataclass gained after the run was saved count as their defaults: a new training option is off by
    default, so the run was made without it (a finished run is not trained again because
    ``TrainConfig`` grew a field). A field the dataclass no longer has makes it another run."""
    if saved is None:
        return False
    return _plain(asdict(type(cfg)()) | saved) == _plain(asdict(cfg))


def _plain(doc: dict) -> object:
    """``doc`` as JSON reads it back (tuples as lists): a config from a results file compares equal to the
    same config from a checkpoint."""
    return json.loads(json.dumps(doc))


def dataset_digest(path: Path) -> str:
    """A digest of a graph file's arrays (names, dtypes, shapes and values; ``arrays_digest``): the same
    graphs give the same digest however the file was written (an ``.npz`` holds its write time, so the
    bytes differ)."""
    with np.load(path, allow_pickle=False) as npz:
        return arrays_digest((name, npz[name]) for name in sorted(npz.files))


def recorded_run(results: list[dict], cfg: object, split_cfg: object, graphs: str) -> dict | None:
    """The run in ``results`` (a results file read again) trained with ``cfg`` and ``split_cfg`` on the
    graphs of digest ``graphs``, or None. Runs are seeded, so a recorded one need not be trained again (after a
    change of the code it is the same run up to floating point, not bit for bit); a run recorded without its
    configs (an older file) is never reused."""
    return next((r for r in results if r.get("graphs") == graphs and same_configs(r, cfg, split_cfg)), None)


def same_configs(doc: dict, cfg: object, split_cfg: object) -> bool:
    """Whether a checkpoint or a recorded run (``doc``, with ``train_config`` and ``split_config``) was
    trained with ``cfg`` and ``split_cfg`` (``same_config`` of each)."""
    return same_config(doc.get("train_config"), cfg) and same_config(doc.get("split_config"), split_cfg)


def same_run(a: dict, b: dict) -> bool:
    """Whether two runs are one: the same row, seed, setting, pair and budget."""
    return all(a[k] == b[k] for k in ("name", "seed", "setting", "lr", "hidden", "budget"))


def best_pair(results: list[dict], row: str, budget: int) -> tuple[float, int]:
    """The (lr, hidden) chosen from the searched seed-0 runs (of ``budget`` epochs) of the row's
    ``search_row`` (a construction row takes its pooling row's pair) by the
    one-standard-error rule: among the pairs whose best validation accuracy is within one standard error
    of the best pair's, the smallest hidden size, then the best accuracy; ties go to the pair listed first
    in ``SEARCH`` (the runs finish in any order).

    The standard error is the binomial one of the best accuracy ``p`` on the run's ``val_graphs``
    validation graphs, ``sqrt(p (1 - p) / n)``: pairs closer than that are not told apart by the validation
    set, and a larger network costs 2-4x the training time for every seed (``bench/table4_airsim.md``).
    """
    searched = search_row(row)
    runs = searched_runs(results, searched, budget)
    if not runs:
        raise ValueError(f"no searched seed-0 run of {searched!r} with a budget of {budget} epochs")
    best = max(runs, key=lambda x: x["val_accuracy"])
    p = best["val_accuracy"]
    se = math.sqrt(p * (1.0 - p) / best["val_graphs"])
    near = [x for x in runs if x["val_accuracy"] >= p - se]
    top = min(near, key=lambda x: (x["hidden"], -x["val_accuracy"], SEARCH.index((x["lr"], x["hidden"]))))
    return top["lr"], top["hidden"]


def searched_runs(results: list[dict], row: str, budget: int) -> list[dict]:
    """The runs named ``row`` that are searched pairs of ``budget`` epochs: seed 0, the mixed setting."""
    return [
        x for x in results if x["name"] == row and x["seed"] == 0 and x["setting"] == "mixed" and x["budget"] == budget
    ]


def search_done(results: list[dict], row: str, budget: int) -> bool:
    """Whether every pair of the row's search (its ``search_row``'s) is in: only then is its pair chosen
    (the best so far could still lose to a pair not yet run)."""
    return len(searched_runs(results, search_row(row), budget)) == len(SEARCH)


def searched_run(results: list[dict], row: str, pair: tuple[float, int], budget: int) -> dict | None:
    """The row's searched seed-0 run of ``pair`` on ``budget`` epochs, or None."""
    return next((x for x in searched_runs(results, row, budget) if (x["lr"], x["hidden"]) == pair), None)


def full_seed0(results: list[dict], row: str, pair: tuple[float, int], search_epochs: int, epochs: int) -> dict | None:
    """The row's searched seed-0 run of ``pair`` when it stands for the full run: the searched runs had
    a smaller budget (``search_epochs`` < ``epochs``) and it stopped early (the learning rate is constant,
    so it is then the full run); else None (always for a row of ``SEARCHED_AS``: the searched runs are
    another row's)."""
    run = searched_run(results, row, pair, search_epochs) if search_epochs < epochs else None
    return run if run is not None and run["converged"] else None


def chosen_runs(results: list[dict], row: str, search_epochs: int, epochs: int) -> list[dict]:
    """The runs that are the row's seeds, by seed: its chosen pair's runs of ``epochs`` (of
    ``EXTENSION * epochs`` where a seed has one: it replaces the capped run, ``capped_seeds``), and the
    searched seed-0 run where it stands for the full run (``full_seed0``)."""
    pair = best_pair(results, row, search_epochs)
    by_seed: dict[int, dict] = {}
    for budget in (epochs, EXTENSION * epochs):  # a seed's longer run, where it has one, is its run
        for x in results:
            if x["name"] == row and (x["lr"], x["hidden"]) == pair and x["budget"] == budget:
                by_seed[x["seed"]] = x
    first = full_seed0(results, row, pair, search_epochs, epochs)
    if first is not None and 0 not in by_seed:
        by_seed[0] = first
    return [by_seed[seed] for seed in sorted(by_seed)]


def capped_seeds(results: list[dict], row: str, search_epochs: int, epochs: int) -> list[int]:
    """The row's seeds whose run reached its budget of ``epochs`` before early stopping (not converged, and
    not diverged): each is trained again with ``EXTENSION * epochs``, and that run is the seed's
    (``chosen_runs``)."""
    return [
        x["seed"]
        for x in chosen_runs(results, row, search_epochs, epochs)
        if x["budget"] == epochs and not x["converged"] and not x.get("diverged", False)
    ]


def search_table_row(results: list[dict], row: str, search_epochs: int, epochs: int) -> str:
    """The row's line in the table of the paper's protocol: the chosen pair, its seeds and how many
    converged, test accuracy and Recall@1 (``fmt``), the test accuracy with each test graph's nodes
    listed in another order where it was measured (the order-sensitive rows: ``shuffled_accuracy``),
    the paper's figure and how much of the search is in. Until the search is done (``search_done``)
    the row has no pair and no seeds: ``-``."""
    source, paper = search_row(row), PAPER.get(row, "-")
    search = searched_runs(results, source, search_epochs)
    done = f"{len(search)} of {len(SEARCH)}{f' (as {source})' if source != row else ''}"
    if not search_done(results, row, search_epochs):
        return f"| {row} | - | - | 0 | 0 | - | {paper} | - | - | {done} |"
    lr, hidden = best_pair(results, row, search_epochs)
    runs = chosen_runs(results, row, search_epochs, epochs)
    converged = sum(x["converged"] for x in runs)
    accuracy, recall = fmt([x["accuracy"] for x in runs]), fmt([x["recall@1"] for x in runs])
    shuffled = fmt([x["shuffled_accuracy"] for x in runs if "shuffled_accuracy" in x])
    return (
        f"| {row} | {lr:g} | {hidden} | {len(runs)} | {converged} | {accuracy} | {paper} | {recall} | {shuffled} "
        f"| {done} |"
    )
