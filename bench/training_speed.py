"""Training speed of the graph network, an older checkout against this one, in one run (issue 18).

    git worktree add /tmp/vpr-before <commit>      # the version to compare with
    .venv/bin/python bench/training_speed.py GRAPHS.npz --before /tmp/vpr-before --out bench/training_speed.md
    .venv/bin/python bench/training_speed.py GRAPHS.npz --before /tmp/vpr-before --accuracy-seeds 0,1,2 \\
        --out bench/training_speed.md                 # and trained to early stopping, old against new

Each cell is a fresh process that imports ``vpr`` from one checkout (the older one's packages linked
under ``vpr``, first on ``PYTHONPATH``: ``vpr.baselines.checkout``) and times ``models.train.fit``
(training batches and the validation pass, as ``vpr-train`` runs them) on the first graphs of the file's
training split: one epoch of a fresh network (the process's first, with its start-up: first use of
memory and kernels, the compiled loops' load), then a few epochs of another fresh network of the same
seed, as the epochs of a run of tens of epochs go (``s / epoch``). The cells alternate between the
checkouts in every round, so that a busy moment of a shared machine does not fall on one side only; the
ratio is written per round.
``--accuracy-seeds`` then trains each checkout with early stopping on validation accuracy (at most
``--accuracy-epochs``) on the whole file, once per seed, and compares the test accuracy and Recall@1.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from statistics import mean, stdev

#: The cells of a round: (checkout, pooling, bucket). ``bucket`` is ignored by a checkout without it.
CELLS = (("before", "gsap", 1), ("now", "gsap", 1), ("now", "gsap", 32), ("before", "max", 1), ("now", "max", 32))


def worker(job: dict) -> dict:
    """One cell, in this process: ``fit`` for ``job["epochs"]`` epochs (``speed``) or ``train`` to
    convergence (``accuracy``), with whichever ``vpr`` is first on the path."""
    import dataclasses

    import torch

    from vpr.models.data import GraphSplit, SplitConfig
    from vpr.models.net import GraphVPRNet, ModelConfig
    from vpr.models.train import TrainConfig, fit, train
    from vpr.runtime.graph_dataset import GraphDataset

    torch.set_num_threads(job["threads"])
    have = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in job["config"].items() if k in have})
    if job["kind"] == "accuracy":
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            ckpt = torch.load(train(job["graphs"], tmp, cfg, progress=False), weights_only=True)
            m = ckpt["metrics"]
            return {k: m[k] for k in ("test_accuracy", "recall@1", "best_epoch", "epochs_run")} | {
                "seconds": time.perf_counter() - t0
            }
    gd = GraphDataset.load(job["graphs"])
    data = GraphSplit.of(gd, SplitConfig(seed=cfg.seed), cfg.features, cfg.kmax)
    n = job["graphs_per_epoch"]
    sets = {"train": data.pad(data.parts["train"][:n]), "val": data.pad(data.parts["val"][: n // 3])}

    def timed(epochs: int) -> tuple[float, list[dict]]:
        """Seconds per epoch of a fresh network trained for ``epochs``, and its history."""
        torch.manual_seed(cfg.seed)
        net = GraphVPRNet(
            ModelConfig(in_channels=len(data.columns), num_classes=len(data.class_to_place), pooling=cfg.pooling)
        )
        t0 = time.perf_counter()
        history, _ = fit(net, sets, dataclasses.replace(cfg, epochs=epochs), data.names, progress=False)
        return (time.perf_counter() - t0) / len(history), history

    first, _ = timed(1)  # the process's first epoch: its start-up too (first use of memory, kernels, loads)
    later, history = timed(cfg.epochs)  # then the same training again, as the epochs of a run go
    return {"first_epoch_seconds": first, "seconds_per_epoch": later, "val_accuracy": history[-1]["val_accuracy"]}


def run_cell(checkout: Path | None, job: dict) -> dict:
    """``worker(job)`` in a fresh process importing ``vpr`` from ``checkout`` (this one if None)."""
    from vpr.baselines.checkout import checkout_env  # here: a worker may run an older checkout

    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run(
            [sys.executable, __file__, "--worker", json.dumps(job)],
            env=checkout_env(checkout, Path(tmp)),
            capture_output=True,
            text=True,
            check=False,
        )
    if out.returncode != 0:
        raise RuntimeError(f"cell {job} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def speed_rows(args: argparse.Namespace, trees: dict[str, Path | None]) -> tuple[list[str], list[dict]]:
    results = []
    for rnd in range(args.rounds):
        for threads in args.threads:
            for tree, pooling, bucket in CELLS:
                job = {
                    "kind": "speed",
                    "graphs": str(args.graphs),
                    "threads": threads,
                    "graphs_per_epoch": args.graphs_per_epoch,
                    "config": {"pooling": pooling, "bucket": bucket, "epochs": args.epochs, "patience": 10**6},
                }
                r = run_cell(trees[tree], job)
                results.append({"round": rnd + 1, "threads": threads, "tree": tree, "pooling": pooling} | job | r)
                print(f"round {rnd + 1} {threads} threads {tree} {pooling} bucket {bucket}: {r}", file=sys.stderr)
    lines = [
        "| round | threads | checkout | pooling | bucket | s / epoch | GSAP speed-up against `before` | "
        "first epoch, s | speed-up |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        ref = next(
            x
            for x in results
            if (x["round"], x["threads"], x["tree"], x["pooling"]) == (r["round"], r["threads"], "before", "gsap")
        )

        def ratio(key: str, r: dict = r, ref: dict = ref) -> str:
            return f"{ref[key] / r[key]:.1f}x" if r["pooling"] == "gsap" else "-"

        bucket = r["config"]["bucket"] if r["tree"] == "now" else "-"
        lines.append(
            f"| {r['round']} | {r['threads']} | {r['tree']} | {r['pooling']} | {bucket} | "
            f"{r['seconds_per_epoch']:.2f} | {ratio('seconds_per_epoch')} | {r['first_epoch_seconds']:.2f} | "
            f"{ratio('first_epoch_seconds')} |"
        )
    return lines, results


def accuracy_rows(args: argparse.Namespace, trees: dict[str, Path | None]) -> tuple[list[str], list[dict]]:
    from vpr.baselines.report import fmt

    results = []
    for seed in args.accuracy_seeds:
        for tree, bucket in (("before", 1), ("now", 1), ("now", args.bucket)):
            job = {
                "kind": "accuracy",
                "graphs": str(args.graphs),
                "threads": args.threads[0],
                "config": {
                    "seed": seed,
                    "bucket": bucket,
                    "epochs": args.accuracy_epochs,
                    "patience": args.patience,
                },
            }
            r = run_cell(trees[tree], job)
            results.append({"seed": seed, "tree": tree, "bucket": bucket} | r)
            print(f"seed {seed} {tree} bucket {bucket}: {r}", file=sys.stderr)
    lines = [
        "| checkout | bucket | seeds | test accuracy | Recall@1 | best epoch / epochs run | minutes per run |",
        "|---|---|---|---|---|---|---|",
    ]
    for tree, bucket in (("before", 1), ("now", 1), ("now", args.bucket)):
        rs = [r for r in results if (r["tree"], r["bucket"]) == (tree, bucket)]

        def ms(key: str, rs: list[dict] = rs) -> str:
            v = [r[key] for r in rs]
            return f"{mean(v):.3f} +- {stdev(v):.3f}" if len(v) > 1 else fmt(float(v[0]))

        epochs = [f"{r['best_epoch']}/{r['epochs_run']}" for r in rs]
        lines.append(
            f"| {tree} | {bucket if tree == 'now' else '-'} | {len(rs)} | {ms('test_accuracy')} | {ms('recall@1')} | "
            f"{', '.join(epochs)} | {mean(r['seconds'] for r in rs) / 60:.1f} |"
        )
    return lines, results


def main() -> None:
    ap = argparse.ArgumentParser(description="Training speed (and accuracy) of an older checkout against this one.")
    ap.add_argument("graphs", type=Path, nargs="?", help="a graph file (vpr-graphs, full features)")
    ap.add_argument("--before", type=Path, help="a checkout of the older version")
    ap.add_argument("--graphs-per-epoch", type=int, default=1920, help="training graphs in a timed epoch")
    ap.add_argument("--epochs", type=int, default=3, help="timed epochs per cell")
    ap.add_argument("--rounds", type=int, default=2, help="times every cell is run, alternating the checkouts")
    ap.add_argument("--threads", type=lambda s: [int(v) for v in s.split(",")], default=[2, 1], help="e.g. 2,1")
    ap.add_argument("--accuracy-seeds", type=lambda s: [int(v) for v in s.split(",")], default=[], help="e.g. 0,1,2")
    ap.add_argument("--accuracy-epochs", type=int, default=30, help="at most this many epochs per accuracy run")
    ap.add_argument("--patience", type=int, default=6, help="early stopping of the accuracy runs")
    ap.add_argument("--bucket", type=int, default=32, help="the bucketed accuracy runs' TrainConfig.bucket")
    ap.add_argument("--out", type=Path, help="also write the tables here (and .json beside)")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker is not None:
        print(json.dumps(worker(json.loads(args.worker))))
        return
    if args.graphs is None or not args.graphs.is_file():
        ap.error(f"graph file not found: {args.graphs}")
    if args.before is None or not (args.before / "models" / "train.py").is_file():
        ap.error(f"--before must be a checkout of this project (no models/train.py in {args.before})")
    from vpr.baselines.report import head, machine, publish  # here: a worker may run an older checkout

    trees = {"before": args.before.resolve(), "now": None}
    t0 = time.perf_counter()
    lines, speed = speed_rows(args, trees)
    acc_lines, acc = accuracy_rows(args, trees) if args.accuracy_seeds else ([], [])
    command = "python bench/training_speed.py " + " ".join(sys.argv[1:])
    text = head("Training speed: before and now, in one run", command, (time.perf_counter() - t0) / 60)
    text += [
        f"Machine: {machine()}. Graphs: `{args.graphs.name}`, the first {args.graphs_per_epoch} training graphs "
        f"(and a third as many validation graphs) per epoch, batch 32, kmax 100; s / epoch: the mean of "
        f"{args.epochs} epochs after the process's first epoch (`first epoch`).",
        "",
        *lines,
    ]
    if acc_lines:
        text += [
            "",
            f"Trained on all of `{args.graphs.name}` with early stopping (patience {args.patience}, at most "
            f"{args.accuracy_epochs} epochs; the seed is the split's and the weights'):",
            "",
            *acc_lines,
        ]
    publish("\n".join(text) + "\n", args.out, {"speed": speed, "accuracy": acc})


if __name__ == "__main__":
    main()
