"""The paper's Figure 7 on our AirSim-like world: trained on the downward (UAV) view, tested on the forward
(car) view, PR curves of the graph model and the three image baselines, drawn under both protocols.

    .venv/bin/vpr-sim --preset airsim --out /tmp/g/airsim0
    .venv/bin/vpr-graphs /tmp/g/airsim0 --out /tmp/g/airsim0-graphs.npz
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/figure7.py /tmp/g/airsim0 \\
        /tmp/g/airsim0-graphs.npz --work runs/figure7 --out bench/figure7

Protocol (the paper's section 4.3). The route positions (the frame index; both views of a position share
its place) are cut 6:2:2 with ``--seed``, one cut for both views (``vpr.models.data.split`` and
``vpr.baselines.protocol`` cut them the same, which ``run`` checks the graph file allows): the downward
view's first part trains, its second part validates, the forward view's third part is the test set.

- ``ours``: GSAP trained here by ``vpr.models.train`` in the ``cross-view`` setting (train and validate
  on ``down``, test on ``forward``), ``vpr-train``'s defaults but ``--epochs`` (at most), ``--patience``
  (early stopping on validation accuracy) and ``--lr``; exported to ONNX (``vpr.export.exporter``, with
  its parity checks and match-score calibration) and run through the lean runtime on each frame's
  ground-truth labels and depth (``vpr.baselines.graph_method``).
- ``dbow``, ``amosnet``, ``netvlad``: ``bench/vpr_compare.py``'s baselines (its docstring), trained from
  scratch on the same downward frames of the first part (the CNNs pick their epoch on the second part).

Two protocols, one figure each, from the same descriptors:

- ours (``OUT-map.png``): the forward frames of the third part query a map of the downward frames of
  the second and third parts (no frame anything trained on); each query's top-1 score against its
  correctness (VPR-Bench; ``vpr.runtime.metrics.pr_curve``). This is what a user who matches car frames
  against a UAV map gets.
- the paper's (``OUT-paper.png``, its section 4.2): every unordered pair of the forward test frames,
  ranked by the Euclidean distance of their descriptors (dbow: its L1 score), a pair of one place
  positive (``vpr.runtime.metrics.pairwise_pr``). No map and no downward frame: it measures how well a
  model trained on the downward view tells forward-view places apart, and neighbouring frames of one
  place make many easy positives.

Outputs: ``OUT.md`` (the command at the top; Recall@1/5/10, both PR areas, the paper's average
precision, descriptor sizes and time per query), ``OUT.json``, ``OUT-map.png``, ``OUT-paper.png``.
Cached in ``--work``: the trained and exported graph model (``gsap-down-KEY/``, keyed by the graph
file and the configs) and the baselines (``baselines/``, keyed as ``bench/vpr_compare.py`` keys them); a
re-run with the same options trains nothing. ``--quick`` is a smoke run: at most 2 epochs of the graph
model, the baselines' tiny configs, the comparison on the first 4 places. Everything runs on
``--threads`` torch threads (default 1); numpy's BLAS follows ``OMP_NUM_THREADS``.

The steps are ``vpr.baselines.figure7``'s (``run``, then ``write_report``); the comparison is
``vpr.baselines.compare``'s.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from vpr.baselines.figure7 import Figure7Options, run, write_report
from vpr.baselines.report import command_line
from vpr.models.train import TrainConfig

PROG = "figure7"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Figure 7: trained on the downward view, forward queries, both PR protocols."
    )
    p.add_argument("dataset", type=Path, help="an airsim-preset world (vpr-sim --preset airsim), with labels")
    p.add_argument("graphs", type=Path, help="its graph file (vpr-graphs DATASET --out GRAPHS)")
    p.add_argument("--epochs", type=int, default=TrainConfig.epochs, help="graph model: at most this many epochs")
    p.add_argument(
        "--patience",
        type=int,
        default=TrainConfig.patience,
        help="graph model: stop after this many epochs without a better validation accuracy (default %(default)s)",
    )
    p.add_argument("--lr", type=float, default=TrainConfig.lr, help="graph model: learning rate (%(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the 6:2:2 cut, the graph model and the baselines")
    p.add_argument("--threads", type=int, default=1, help="torch threads for all training (default 1)")
    p.add_argument("--work", type=Path, default=Path("runs/figure7"), help="cache of the trained models")
    p.add_argument("--out", type=Path, default=Path("bench/figure7"), help="prefix of the .md, .json and PNGs")
    p.add_argument("--quick", action="store_true", help="smoke run: 2 epochs, tiny baselines, 4 places")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def options(args: argparse.Namespace) -> Figure7Options:
    return Figure7Options(
        dataset=args.dataset,
        graphs=args.graphs,
        epochs=args.epochs,
        patience=args.patience,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        work=args.work,
        out=args.out,
        quick=args.quick,
        quiet=args.quiet,
    )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    command = command_line("bench/figure7.py", argv)
    try:
        opts = options(args)
        result = run(opts, command)
    except (ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    md, js = write_report(result, opts.out)
    if not opts.quiet:
        print(md.read_text())
    (s,) = result["settings"]
    figures = ", ".join(str(opts.out.parent / f) for f in (s["figure"], s["paper_figure"]) if f)
    print(f"wrote {md}, {js}, {figures}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
