"""Where a training epoch's time goes, by part of the network (issue 18's speed target).

    .venv/bin/python bench/training_profile.py GRAPHS.npz --out bench/training_profile.md

For each pooling, ``models.train.fit`` trains one untimed epoch, then ``--epochs`` timed ones (the
s / epoch column: the fastest of them, no profiler), then one epoch under ``torch.profiler``, whose
operators are summed by what they belong to: the GRU recurrence (``models/stacked_gru.py``, forward and
hand-written backward, with every operator they call), the optimiser's step, the head's linear layers
on the descriptor x_gd (their matrix products: the ones with the descriptor's width), and the rest (GIN,
BatchNorm, GSAP's scores and sort, the loss, making the batches). The profiler adds a fixed cost to every
operator, so the shares of a part made of many small operators (the recurrence) are upper bounds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

#: The parts, in the table's order.
PARTS = ("GRU recurrence", "head on x_gd", "optimiser", "rest")
RECURRENCE = frozenset({"_StackedGRU", "_StackedGRUBackward"})


def part_of(event: object, width: int) -> str:
    """The part a profiler event's own time is counted in (``width``: the descriptor's)."""
    e = event
    while e is not None:
        if e.name in RECURRENCE:
            return "GRU recurrence"
        if e.name.startswith("Optimizer.step"):
            return "optimiser"
        e = e.cpu_parent
    if event.name in ("aten::mm", "aten::addmm") and any(width in shape for shape in event.input_shapes):
        return "head on x_gd"
    return "rest"


def profile_pooling(graphs: Path, pooling: str, threads: int, per_epoch: int, epochs: int) -> dict:
    """One pooling's epoch: seconds unprofiled (the fastest of ``epochs``) and ms per part, profiled."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    from vpr.models.data import GraphSplit, SplitConfig
    from vpr.models.net import GraphVPRNet, ModelConfig
    from vpr.models.train import TrainConfig, fit
    from vpr.runtime.graph_dataset import GraphDataset

    torch.set_num_threads(threads)
    cfg = TrainConfig(pooling=pooling, epochs=1, patience=10**6)
    data = GraphSplit.of(GraphDataset.load(graphs), SplitConfig(seed=cfg.seed), cfg.features, cfg.kmax)
    sets = {"train": data.pad(data.parts["train"][:per_epoch]), "val": data.pad(data.parts["val"][: per_epoch // 3])}
    torch.manual_seed(cfg.seed)
    net = GraphVPRNet(ModelConfig(in_channels=len(data.columns), num_classes=len(data.class_to_place), pooling=pooling))
    width = sum(p.out_channels for p in net.pools)
    fit(net, sets, cfg, data.names, progress=False)  # warm-up
    timed = []
    for _ in range(epochs):
        t0 = time.perf_counter()
        fit(net, sets, cfg, data.names, progress=False)
        timed.append(time.perf_counter() - t0)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fit(net, sets, cfg, data.names, progress=False)
    ms = dict.fromkeys(PARTS, 0.0)
    for event in prof.events():
        ms[part_of(event, width)] += event.self_cpu_time_total / 1000
    return {"pooling": pooling, "threads": threads, "seconds_per_epoch": min(timed), "descriptor": width, "ms": ms}


def main() -> None:
    ap = argparse.ArgumentParser(description="A training epoch's time by part of the network, under the profiler.")
    ap.add_argument("graphs", type=Path, help="a graph file (vpr-graphs, full features)")
    ap.add_argument("--poolings", default="gsap,max", help="comma-separated poolings to profile")
    ap.add_argument("--threads", default="2,1", help="comma-separated torch thread counts")
    ap.add_argument("--graphs-per-epoch", type=int, default=1920, help="training graphs in an epoch")
    ap.add_argument("--epochs", type=int, default=3, help="timed epochs (unprofiled) per pooling")
    ap.add_argument("--rounds", type=int, default=2, help="times every cell is run (the machine is shared)")
    ap.add_argument("--out", type=Path, help="also write the table here (and .json beside)")
    args = ap.parse_args()
    if not args.graphs.is_file():
        ap.error(f"graph file not found: {args.graphs}")
    from vpr.baselines.report import command_line, head, machine, publish
    from vpr.models.pooling import POOLINGS

    poolings = [p for p in args.poolings.split(",") if p]
    if bad := [p for p in poolings if p not in POOLINGS]:
        ap.error(f"unknown poolings {bad}; valid: {', '.join(POOLINGS)}")
    t0 = time.perf_counter()
    threads = [int(t) for t in args.threads.split(",") if t]
    results = [
        profile_pooling(args.graphs, p, t, args.graphs_per_epoch, args.epochs) | {"round": r + 1}
        for r in range(args.rounds)
        for t in threads
        for p in poolings
    ]
    lines = [
        *head(
            "Where a training epoch's time goes",
            command_line("bench/training_profile.py", sys.argv[1:]),
            (time.perf_counter() - t0) / 60,
        ),
        f"Machine: {machine()}. Graphs: `{args.graphs.name}`, the first {args.graphs_per_epoch} training graphs and a "
        "third as many validation graphs per epoch, batch 32, kmax 100. ms per part: one "
        "epoch under the profiler (which slows small operators most); s / epoch: the fastest of "
        f"{args.epochs} epochs without it.",
        "",
        "| round | threads | pooling | x_gd width | s / epoch | " + " | ".join(f"{p}, ms (%)" for p in PARTS) + " |",
        "|---|---|---|---|---|" + "---|" * len(PARTS),
    ]
    for r in results:
        total = sum(r["ms"].values())
        cells = " | ".join(f"{r['ms'][p]:.0f} ({100 * r['ms'][p] / total:.0f}%)" for p in PARTS)
        row = f"| {r['round']} | {r['threads']} | {r['pooling']} | {r['descriptor']} | {r['seconds_per_epoch']:.2f}"
        lines.append(f"{row} | {cells} |")
    publish("\n".join(lines) + "\n", args.out, results)


if __name__ == "__main__":
    main()
