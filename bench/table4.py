"""The paper's Table 4 on our world: poolings and graph constructions, mean +- std test accuracy over
seeds, plus the order-invariant / bounded GSAP rows and an open-set retrieval column.

    .venv/bin/vpr-sim --preset paper --out data/paper
    .venv/bin/vpr-graphs data/paper --out data/paper-graphs.npz
    .venv/bin/python bench/table4.py data/paper-graphs.npz --seeds 10 --out bench/table4

Rows (all trained in the ``mixed`` setting of section 5, Table 2 defaults lr 1e-3, hidden 128, weight
decay 1e-4, kmax 100):

- ``gsap`` (ours: nodes sorted by score, bounded scores), ``add``, ``mean``, ``max``, ``set2set``,
  all with the full features;
- ``gsap`` with the ``geometric`` and the ``semantic`` features;
- ``gsap-paper``: the paper's GSAP (nodes as listed, raw scores), and its accuracy when the test
  graphs list their nodes in another order (``shuffled``);
- ``gsap raw scores``: our order with the paper's unbounded scores (what bounding the scores does);
- ``gsap nll only``: our GSAP trained on the NLL loss alone, without the normalised-softmax (proxy)
  term on the embedding (what the metric-learning term does for places never seen in training).

Columns: test accuracy mean +- std over the seeds; Recall@1 of test queries against the training set;
the largest GSAP node score s_i on the test graphs (seed 0); open-set Recall@1 (20% of the places
held out of training, their other drives searched against their reference drive; one run, seed 0)
with the compact 256-d embedding and with the paper's full descriptor x_gd. Two runs go at a time, one
thread each. A run already in ``OUT-runs/`` (``--runs``) with the same configuration and graphs (the graph
file's arrays' digest) is read, not trained again, and so is a run recorded in ``OUT.json`` with the same
configuration and graphs: the committed results file resumes the table on a machine without the run folder
(delete it to train every run again). A run stopped half-way (the table killed) goes on from its last
finished epoch on the next call, from the training state in its run folder (``vpr.models.train``).
Writes ``OUT.md`` and ``OUT.json`` after every run (the recorded runs of rows not asked for stay in it).

The paper's own protocol (its section 5.1, AirSim: forward car camera and downward UAV camera, one
condition, the mixed set cut 6:2:2, 10 seeds) with ``--search``: every row first trains seed 0 with
each learning rate and hidden size of Table 2's ranges and keeps a pair by the one-standard-error rule
(the smallest hidden size among the pairs within one binomial standard error of the best validation
accuracy, ``vpr.baselines.table4.best_pair``), then trains its seeds with that pair; runs go on until
early stopping (``--patience`` epochs without a better validation accuracy). A seed's run that reaches
``--epochs`` first has not converged: once every row's seeds are in, it is trained again with twice the
budget (``vpr.baselines.table4.EXTENSION``; the same run let go on: the learning rate is constant), and
that run is the seed's; one that reaches that budget too is counted as not converged.
``--search-epochs N`` gives the searched runs a smaller budget of at most N epochs (same patience); the
learning rate is constant, so such a run is the first N epochs of the full run of its pair and seed, and
one that stopped early is that run, counted as the row's seed 0. The rows ``gsap semantic`` and ``gsap
geometric`` differ from ``gsap`` only in their features: they take ``gsap``'s pair
(``vpr.baselines.table4.SEARCHED_AS``, which says why), and ``gsap`` is searched for them where it is not
listed. The table then has the chosen pair, the converged runs and the paper's figure per row (and for
the order-sensitive ``gsap-paper`` the test accuracy with every test graph's nodes listed in another
order), and ``--figure8`` (default ``OUT-figure8.png``) draws the training accuracy per epoch of every pooling
(seed 0), as the paper's Figure 8:

    .venv/bin/vpr-sim --preset airsim --out data/airsim
    .venv/bin/vpr-graphs data/airsim --out data/airsim-graphs.npz
    .venv/bin/python bench/table4.py data/airsim-graphs.npz --search --epochs 100 --patience 15 \
        --rows gsap,add,mean,max,set2set,"gsap semantic","gsap geometric",gsap-paper --out bench/table4_airsim \
        --figure8 bench/figure8.png
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import NamedTuple

from vpr.baselines.report import plot_per_epoch
from vpr.baselines.table4 import (
    EXTENSION,
    SEARCH,
    best_pair,
    capped_seeds,
    chosen_runs,
    dataset_digest,
    fmt,
    full_seed0,
    recorded_run,
    same_configs,
    same_run,
    search_done,
    search_row,
    search_table_row,
)
from vpr.runtime.readers.cli import comma_values

ROWS = {
    "gsap": {"pooling": "gsap"},
    "add": {"pooling": "add"},
    "mean": {"pooling": "mean"},
    "max": {"pooling": "max"},
    "set2set": {"pooling": "set2set"},
    "gsap geometric": {"pooling": "gsap", "features": "geometric"},
    "gsap semantic": {"pooling": "gsap", "features": "semantic"},
    "gsap-paper": {"pooling": "gsap", "gsap_order": "paper", "gsap_scores": "raw"},
    "gsap raw scores": {"pooling": "gsap", "gsap_scores": "raw"},
    "gsap nll only": {"pooling": "gsap", "metric_weight": 0.0},
}


#: Beside a run's checkpoint: the digest of the graphs it was trained on (a checkpoint has their
#: configuration, not their values)
RUN_GRAPHS = "graphs.json"


def _reusable(run_dir: Path, cfg: object, split_cfg: object, digest: str) -> dict | None:
    """The checkpoint of a run already in ``run_dir`` with the same training and split configuration,
    trained on the graphs of ``digest`` (runs are seeded and reproducible, so it need not be trained
    again; ``same_configs``), or None: a run of other graphs (another world in the same run folder)
    is trained again, as is one without its graphs' digest."""
    ckpt, graphs = run_dir / "checkpoint.pt", run_dir / RUN_GRAPHS
    if not ckpt.is_file() or not graphs.is_file() or json.loads(graphs.read_text()).get("graphs") != digest:
        return None
    import torch

    saved = torch.load(ckpt, map_location="cpu", weights_only=False)
    return saved if same_configs(saved, cfg, split_cfg) else None


class Job(NamedTuple):
    """One training run to make: a row of the table with its overrides of ``TrainConfig``, a seed and a split
    setting, on the graph file ``graphs`` (of digest ``digest``), saved under ``out``; ``search`` marks a
    searched run on a smaller budget than the seeds'."""

    row: str
    overrides: dict
    seed: int
    graphs: str
    out: str
    epochs: int
    patience: int
    setting: str
    search: bool
    digest: str
    longer: bool = False  # a capped seed trained again on EXTENSION times the budget (capped_seeds)

    def configs(self) -> tuple[object, object]:
        """The run's training and split configuration."""
        from vpr.models.data import SplitConfig
        from vpr.models.train import TrainConfig

        cfg = replace(TrainConfig(seed=self.seed, epochs=self.epochs, patience=self.patience), **self.overrides)
        return cfg, SplitConfig(setting=self.setting, seed=self.seed)


def _run(job: Job) -> dict:
    import torch

    torch.set_num_threads(1)
    from vpr.models.evaluate import evaluate_checkpoint
    from vpr.models.train import train

    cfg, split_cfg = job.configs()
    tag = "".join(f"-{k}{job.overrides[k]:g}" for k in ("lr", "hidden") if k in job.overrides)  # a searched pair
    tag += f"-search{job.epochs}" if job.search else ""  # a searched run on a smaller budget than the seeds'
    tag += f"-epochs{job.epochs}" if job.longer else ""  # beside the capped run it goes on from
    run_dir = Path(job.out) / f"{job.row.replace(' ', '-')}-{job.setting}{tag}-s{job.seed}"
    t0 = time.perf_counter()
    ckpt = run_dir / "checkpoint.pt"
    saved = _reusable(run_dir, cfg, split_cfg, job.digest)
    reused = saved is not None
    if saved is None:
        ckpt = train(job.graphs, run_dir, cfg, split_cfg, progress=False)
        (run_dir / RUN_GRAPHS).write_text(json.dumps({"graphs": job.digest, "file": job.graphs}) + "\n")
        saved = torch.load(ckpt, weights_only=False)
    m = saved["metrics"]
    history = json.loads((Path(ckpt).parent / "metrics.json").read_text())["history"]
    diverged = m.get("diverged", False)  # absent in runs trained before it was recorded
    row = {
        "name": job.row,
        "lr": cfg.lr,
        "hidden": cfg.hidden,
        "val_accuracy": max(h["val_accuracy"] for h in history),
        "val_graphs": m["sizes"]["val"],
        # stopped by early stopping before the budget (a diverged run stops early too, but has not converged)
        "converged": m["epochs_run"] < job.epochs and not diverged,
        "diverged": diverged,
        "budget": job.epochs,
        "train_accuracy": [h.get("train_accuracy") for h in history],
        "seed": job.seed,
        "setting": job.setting,
        "accuracy": m["test_accuracy"],
        "recall@1": m["recall@1"],
        "epochs": m["epochs_run"],
        "best_epoch": m["best_epoch"],
        "seconds": m["seconds"],
        "code_version": saved["code_version"],
        "reused": reused,
        "train_config": asdict(cfg),
        "split_config": asdict(split_cfg),
        "graphs": job.digest,
    }
    if job.setting == "mixed" and cfg.gsap_order == "paper":
        shuffled, _ = evaluate_checkpoint(ckpt, job.graphs, shuffle_nodes=job.seed)
        row["shuffled_accuracy"] = shuffled["accuracy"]
    if job.setting == "mixed" and cfg.pooling == "gsap" and job.seed == 0:
        plain, _ = evaluate_checkpoint(ckpt, job.graphs)
        row["gsap_score_max"] = plain["gsap_score_max"]
    if job.setting == "open-set":
        x_gd, _ = evaluate_checkpoint(ckpt, job.graphs, embedding="x_gd")
        row["recall@1 x_gd"] = x_gd["recall@1"]
    row["wall_seconds"] = time.perf_counter() - t0
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description="Table 4 of the paper on our world.")
    ap.add_argument("graphs", type=Path, help="graph dataset of the paper preset (vpr-graphs, full features)")
    ap.add_argument("--seeds", type=int, default=10, help="seeds per row (the paper: 10)")
    ap.add_argument("--epochs", type=int, default=60, help="at most this many epochs per run")
    ap.add_argument("--patience", type=int, default=8, help="early-stopping patience")
    ap.add_argument("--rows", default=",".join(ROWS), help="comma-separated rows to run")
    ap.add_argument(
        "--search", action="store_true", help="choose each row's lr and hidden size on validation (Table 2's ranges)"
    )
    ap.add_argument("--search-epochs", type=int, help="at most this many epochs per searched run (default: --epochs)")
    ap.add_argument("--workers", type=int, default=2, help="runs at a time")
    ap.add_argument("--out", type=Path, default=Path("bench/table4"), help="prefix of the .md/.json results")
    ap.add_argument(
        "--runs", type=Path, help="folder of the runs' checkpoints, read again on the next call (default: OUT-runs)"
    )
    ap.add_argument(
        "--figure8", type=Path, help="PNG of the paper's Figure 8, drawn with --search (default: OUT-figure8.png)"
    )
    args = ap.parse_args()
    args.figure8 = args.figure8 or args.out.parent / f"{args.out.name}-figure8.png"
    rows = comma_values([args.rows]) or []
    bad = [r for r in rows if r not in ROWS]
    if bad:
        ap.error(f"unknown rows {bad}; valid: {', '.join(ROWS)}")
    runs_dir = args.runs or args.out.parent / (args.out.name + "-runs")

    args.search_epochs = args.search_epochs or args.epochs
    if not 1 <= args.search_epochs <= args.epochs:
        ap.error(f"--search-epochs must be between 1 and --epochs ({args.epochs}), got {args.search_epochs}")

    def job(
        row: str,
        seed: int,
        setting: str,
        pair: tuple[float, int] | None = None,
        search: bool = False,
        longer: bool = False,
    ) -> Job:
        overrides = ROWS[row] | ({"lr": pair[0], "hidden": pair[1]} if pair else {})
        small = search and args.search_epochs < args.epochs
        epochs = args.search_epochs if small else EXTENSION * args.epochs if longer else args.epochs
        return Job(
            row, overrides, seed, str(args.graphs), str(runs_dir), epochs, args.patience, setting, small, digest, longer
        )

    digest = dataset_digest(args.graphs)
    recorded = args.out.with_suffix(".json")
    args.recorded = json.loads(recorded.read_text()) if recorded.is_file() else []
    results: list[dict] = []
    # SIGTERM (kill, a job scheduler) exits through the pool's context manager, which terminates the
    # workers; the default action would end this process alone and leave them training as orphans
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    with mp.get_context("spawn").Pool(args.workers) as pool:
        if args.search:
            _search(pool, job, rows, results, args)
        else:
            # seed 0 and the open-set runs first, so that a table cut short still has every column
            jobs = [job(r, 0, "mixed") for r in rows] + [job(r, 0, "open-set") for r in rows]
            jobs += [job(r, s, "mixed") for s in range(1, args.seeds) for r in rows]
            _run_all(pool, jobs, results, rows, args, len(jobs))
    print(args.out.with_suffix(".md").read_text())


def _search(pool: object, job: Callable[..., Job], rows: list[str], results: list[dict], args) -> None:
    """The paper's protocol: each row's (or its ``search_row``'s) searched pairs, then its seeds at the chosen
    pair; ``job(row, seed, setting, pair, search)`` makes a run's ``Job``."""
    # a construction row takes its pooling row's pair: that row is searched whether listed or not
    search_rows = list(dict.fromkeys(search_row(r) for r in rows))
    same_budget = args.search_epochs == args.epochs  # a searched run of the chosen pair is a seed 0
    planned = len(search_rows) * len(SEARCH) + sum(args.seeds - (same_budget and r in search_rows) for r in rows)
    searched = [job(r, 0, "mixed", pair, search=True) for r in search_rows for pair in SEARCH]

    def seed_jobs(chosen: list[str]) -> list[Job]:
        best = {r: best_pair(results, r, args.search_epochs) for r in chosen}
        seeds = [job(r, s, "mixed", best[r]) for s in range(args.seeds) for r in chosen]
        # a chosen pair's searched run that stopped early is its full run: it is the row's seed 0
        full0 = {r: full_seed0(results, r, best[r], args.search_epochs, args.epochs) for r in chosen}
        return [j for j in seeds if not (j.seed == 0 and full0[j.row] is not None)]

    # the rows whose search is recorded whole have their seeds read (or trained) before the other
    # rows are searched, so that the table has them while the rest runs
    done = {j.row for j in searched} - {
        j.row for j in searched if recorded_run(args.recorded, *j.configs(), j.digest) is None
    }
    _run_all(pool, [j for j in searched if j.row in done], results, rows, args, planned)
    ready = [r for r in rows if search_row(r) in done]
    first = seed_jobs(ready) + [j for j in searched if j.row not in done]
    _run_all(pool, first, results, rows, args, planned)
    rest = seed_jobs([r for r in rows if r not in ready])
    planned = len(results) + len(rest)
    _run_all(pool, rest, results, rows, args, planned)
    # the seeds that reached the budget before early stopping, again on EXTENSION times the budget
    capped = [(r, s) for r in rows for s in capped_seeds(results, r, args.search_epochs, args.epochs)]
    longer = [job(r, s, "mixed", best_pair(results, r, args.search_epochs), longer=True) for r, s in capped]
    _run_all(pool, longer, results, rows, args, len(results) + len(longer))


def _exit_on_sigterm(signum: int, frame: object) -> None:
    """The SIGTERM handler: exit (SystemExit), so that ``with Pool`` terminates the workers."""
    sys.exit(128 + signum)


def _run_all(pool: object, jobs: list[Job], results: list[dict], rows: list[str], args, planned: int) -> None:
    """Run ``jobs`` on the pool, adding each result to ``results`` (a run already there, the searched
    seed 0 of a chosen pair, is not added twice) and rewriting the table after each. A job recorded in
    the results file the call started from (``args.recorded``, with its configs and graphs) is read from
    it, not trained again."""
    t0 = time.perf_counter()
    to_train = []
    for j in jobs:
        res = recorded_run(args.recorded, *j.configs(), j.digest)
        if res is None:
            to_train.append(j)
        elif not any(same_run(res, r) for r in results):
            results.append(res | {"reused": True})
    print(f"{len(jobs) - len(to_train)} of {len(jobs)} runs read from {args.out.with_suffix('.json')}", flush=True)
    if results:  # the table says what is in and what is planned (the longer runs too) while these train
        _write(results, rows, args, planned)
    for i, res in enumerate(pool.imap_unordered(_run, to_train), 1):
        if not any(same_run(res, r) for r in results):
            results.append(res)
        print(f"[{i}/{len(to_train)} {time.perf_counter() - t0:.0f}s] {res}", flush=True)
        _write(results, rows, args, planned)


def _write(results: list[dict], rows: list[str], args: argparse.Namespace, planned: int) -> None:
    """The table so far (rewritten after every run, so that a long run can be read while it goes)."""
    train_hours = sum(x["seconds"] for x in results) / 3600
    status = "complete" if len(results) == planned else f"partial: {len(results)} of {planned} runs"
    if args.search:
        _write_search(results, rows, args, f"{status}; {train_hours:.1f} h of single-thread training")
        return
    lines = [
        f"Table 4 on our world ({args.graphs.name}), up to {args.seeds} seeds, at most {args.epochs} epochs "
        f"(patience {args.patience}); {status}; {train_hours:.1f} h of single-thread training.",
        "",
        "| row | seeds | test accuracy % | Recall@1 % | accuracy, nodes shuffled % | max s_i (seed 0) "
        "| open-set Recall@1 %, compact (seed 0) | open-set Recall@1 %, x_gd (seed 0) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        mixed = sorted((x for x in results if x["name"] == r and x["setting"] == "mixed"), key=lambda x: x["seed"])
        open_set = [x for x in results if x["name"] == r and x["setting"] == "open-set"]
        shuffled = [x["shuffled_accuracy"] for x in mixed if "shuffled_accuracy" in x]
        smax = [x["gsap_score_max"] for x in mixed if "gsap_score_max" in x]
        lines.append(
            f"| {r} | {len(mixed)} | {fmt([x['accuracy'] for x in mixed])} | {fmt([x['recall@1'] for x in mixed])} "
            f"| {fmt(shuffled)} | {f'{smax[0]:.3g}' if smax else '-'} "
            f"| {fmt([x['recall@1'] for x in open_set])} | {fmt([x['recall@1 x_gd'] for x in open_set])} |"
        )
    _save(args, lines, results)


def _write_search(results: list[dict], rows: list[str], args: argparse.Namespace, status: str) -> None:
    """The paper's protocol: each row with its chosen pair, its seeds, converged runs and the paper's
    figure; and Figure 8."""
    budget = f" (searched runs: at most {args.search_epochs} epochs)" if args.search_epochs < args.epochs else ""
    lines = [
        f"Table 4 on the paper's protocol ({args.graphs.name}, mixed set 6:2:2): lr and hidden size chosen on "
        f"validation from Table 2's ranges (seed 0; the smallest hidden size within one standard error of the best "
        f"validation accuracy){budget}, then up to {args.seeds} seeds; at most {args.epochs} "
        f"epochs, converged = stopped by early stopping (patience {args.patience}) before that (a seed that is not is "
        f"trained again on {EXTENSION * args.epochs} epochs, and that run is the seed's); {status}.",
        "",
        "| row | lr | hidden | seeds | converged | test accuracy % | paper % | Recall@1 % "
        "| test accuracy, nodes shuffled % | searched pairs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    curves = {}
    for r in rows:  # every row, those not started too (a partial table says what is still to come)
        lines.append(search_table_row(results, r, args.search_epochs, args.epochs))
        if search_done(results, r, args.search_epochs):  # the pair is chosen: Figure 8 draws its seed 0
            runs = chosen_runs(results, r, args.search_epochs, args.epochs)
            curves[r] = runs[0]["train_accuracy"] if runs and runs[0]["seed"] == 0 else None
    _save(args, lines, results)
    figure8 = {r: [100 * a for a in c] for r, c in curves.items() if r in POOLING_ROWS and c and c[0] is not None}
    # the paper's Figure 8: the whole curves, and beside them the epochs after the steep start enlarged
    colors = {r: f"C{i}" for i, r in enumerate(POOLING_ROWS)}  # a pooling's colour in every partial figure too
    plot_per_epoch(figure8, args.figure8, "training accuracy %", 10, colors)


def _save(args: argparse.Namespace, lines: list[str], results: list[dict]) -> None:
    """The table as ``OUT.md`` and every run as ``OUT.json``: this call's runs and the recorded runs it did
    not make again (other rows, other graphs), so that a call on some rows keeps the others' runs."""
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    kept = [r for r in args.recorded if not any(same_run(r, x) for x in results)]
    args.out.with_suffix(".json").write_text(json.dumps(results + kept, indent=2) + "\n")


#: The rows that differ only in their pooling (the paper's Figure 8).
POOLING_ROWS = ("gsap", "add", "mean", "max", "set2set")


if __name__ == "__main__":
    main()
