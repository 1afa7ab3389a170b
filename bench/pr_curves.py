"""Precision-recall under change, as in the paper's Figures 6 and 7, for our graph model.

    .venv/bin/python bench/pr_curves.py data/paper-graphs.npz --epochs 10 --out bench/pr

Trains GSAP once per setting: cross-condition (on ``dawn``, queries from ``night``, ``day``, ``fog``)
and cross-view (on ``forward``, queries from ``left``). Draws one PNG per setting with a curve per
query condition or camera (VPR-Bench's definition: each query's top-1 score against its correctness),
and prints the figures as JSON lines.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from vpr.models.data import SplitConfig
from vpr.models.evaluate import evaluate_checkpoint
from vpr.models.pr_plot import plot_pr
from vpr.models.train import TrainConfig, train

SETTINGS = {
    "cross-condition": ("test_conditions", ("night", "day", "fog")),
    "cross-view": ("test_cameras", ("left",)),
}


def main() -> None:
    ap = argparse.ArgumentParser(description="PR curves of the graph model across conditions and views.")
    ap.add_argument("graphs", type=Path, help="graph dataset of the paper preset")
    ap.add_argument("--epochs", type=int, default=10, help="at most this many epochs")
    ap.add_argument("--seed", type=int, default=0, help="seed")
    ap.add_argument("--out", type=Path, default=Path("bench/pr"), help="folder for the PNGs and runs")
    args = ap.parse_args()
    cfg = TrainConfig(seed=args.seed, epochs=args.epochs, patience=4)
    for setting, (field, values) in SETTINGS.items():
        base = SplitConfig(setting=setting, seed=args.seed)
        ckpt = train(args.graphs, args.out / f"run-{setting}", cfg, base, progress=False)
        curves = {}
        for v in values:
            metrics, curve = evaluate_checkpoint(ckpt, args.graphs, replace(base, **{field: (v,)}))
            curves[v] = curve
            print(
                json.dumps(
                    {"setting": setting, "queries": v}
                    | {
                        k: metrics[k]
                        for k in ("accuracy", "recall@1", "recall@5", "recall@10", "pr_auc", "recall@100%precision")
                    }
                )
            )
        trained_on = "dawn" if setting == "cross-condition" else "forward"
        plot_pr(curves, args.out / f"pr-{setting}.png", f"GSAP trained on {trained_on}: {setting}")


if __name__ == "__main__":
    main()
