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
  graphs list their nodes in another order (``shuffled``).

Columns: test accuracy mean +- std over the seeds; Recall@1 of test queries against the training set;
open-set Recall@1 (20% of the places held out of training, their other drives searched against their
reference drive; one run, seed 0). Two runs go at a time, one thread each. Writes ``OUT.md`` and
``OUT.json``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import time
from dataclasses import replace
from pathlib import Path

ROWS = {
    "gsap": {"pooling": "gsap"},
    "add": {"pooling": "add"},
    "mean": {"pooling": "mean"},
    "max": {"pooling": "max"},
    "set2set": {"pooling": "set2set"},
    "gsap geometric": {"pooling": "gsap", "features": "geometric"},
    "gsap semantic": {"pooling": "gsap", "features": "semantic"},
    "gsap-paper": {"pooling": "gsap", "gsap_order": "paper", "gsap_scores": "raw"},
}


def _run(job: tuple[str, dict, int, str, str, int, int, str]) -> dict:
    name, overrides, seed, graphs, out, epochs, patience, setting = job
    import torch

    torch.set_num_threads(1)
    from vpr.models.data import SplitConfig
    from vpr.models.evaluate import evaluate_checkpoint
    from vpr.models.train import TrainConfig, train

    cfg = replace(TrainConfig(seed=seed, epochs=epochs, patience=patience), **overrides)
    run_dir = Path(out) / f"{name.replace(' ', '-')}-{setting}-s{seed}"
    t0 = time.perf_counter()
    ckpt = train(graphs, run_dir, cfg, SplitConfig(setting=setting, seed=seed), progress=False)
    m = torch.load(ckpt, weights_only=False)["metrics"]
    row = {
        "name": name,
        "seed": seed,
        "setting": setting,
        "accuracy": m["test_accuracy"],
        "recall@1": m["recall@1"],
        "epochs": m["epochs_run"],
        "seconds": time.perf_counter() - t0,
    }
    if name == "gsap-paper" and setting == "mixed":
        shuffled, _ = evaluate_checkpoint(ckpt, graphs, shuffle_nodes=seed)
        row["shuffled_accuracy"] = shuffled["accuracy"]
    return row


def _fmt(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{100 * values[0]:.1f}"
    return f"{100 * statistics.mean(values):.1f} +- {100 * statistics.stdev(values):.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description="Table 4 of the paper on our world.")
    ap.add_argument("graphs", type=Path, help="graph dataset of the paper preset (vpr-graphs, full features)")
    ap.add_argument("--seeds", type=int, default=10, help="seeds per row (the paper: 10)")
    ap.add_argument("--epochs", type=int, default=60, help="at most this many epochs per run")
    ap.add_argument("--patience", type=int, default=8, help="early-stopping patience")
    ap.add_argument("--rows", default=",".join(ROWS), help="comma-separated rows to run")
    ap.add_argument("--workers", type=int, default=2, help="runs at a time")
    ap.add_argument("--out", type=Path, default=Path("bench/table4"), help="prefix of the .md/.json results")
    args = ap.parse_args()
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    bad = [r for r in rows if r not in ROWS]
    if bad:
        ap.error(f"unknown rows {bad}; valid: {', '.join(ROWS)}")
    runs_dir = args.out.parent / (args.out.name + "-runs")
    jobs = [
        (r, ROWS[r], s, str(args.graphs), str(runs_dir), args.epochs, args.patience, "mixed")
        for s in range(args.seeds)
        for r in rows
    ]
    jobs += [(r, ROWS[r], 0, str(args.graphs), str(runs_dir), args.epochs, args.patience, "open-set") for r in rows]
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(args.workers) as pool:
        results = []
        for i, res in enumerate(pool.imap_unordered(_run, jobs), 1):
            results.append(res)
            print(f"[{i}/{len(jobs)} {time.perf_counter() - t0:.0f}s] {res}", flush=True)
    lines = [
        f"Table 4 on our world ({args.graphs}), {args.seeds} seeds, at most {args.epochs} epochs "
        f"(patience {args.patience}); wall time {(time.perf_counter() - t0) / 60:.0f} min.",
        "",
        "| row | test accuracy % | Recall@1 % | accuracy, nodes shuffled % | open-set Recall@1 % (seed 0) |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        mixed = [x for x in results if x["name"] == r and x["setting"] == "mixed"]
        open_set = [x["recall@1"] for x in results if x["name"] == r and x["setting"] == "open-set"]
        shuffled = [x["shuffled_accuracy"] for x in mixed if "shuffled_accuracy" in x]
        lines.append(
            f"| {r} | {_fmt([x['accuracy'] for x in mixed])} | {_fmt([x['recall@1'] for x in mixed])} | "
            f"{_fmt(shuffled)} | {_fmt(open_set)} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text)
    args.out.with_suffix(".json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
