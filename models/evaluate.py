"""``vpr-eval``: a checkpoint on a graph dataset: accuracy, Recall@1/5/10, the precision-recall curve
(VPR-Bench's definition, ``vpr.runtime.metrics``), its area and the recall at 100% precision; a PNG of
the curve and a ``--json`` summary.

    vpr-eval runs/gsap/checkpoint.pt graphs.npz --out runs/gsap/eval --json

The split is the checkpoint's own (stored in it) unless ``--setting`` and friends override it: the
training part is the database, the test part the queries.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from vpr.models.checkpoint import load_checkpoint
from vpr.models.data import SETTINGS, GraphSplit, PaddedSet, SplitConfig
from vpr.models.net import GraphVPRNet
from vpr.models.pr_plot import plot_pr
from vpr.models.train import EMBEDDINGS, batches, predict
from vpr.runtime.graph_dataset import GraphDataset
from vpr.runtime.metrics import PRCurve, evaluate_retrieval
from vpr.runtime.readers.cli import comma_values


def evaluate_checkpoint(
    checkpoint: str | Path,
    graphs: str | Path,
    split_cfg: SplitConfig | None = None,
    shuffle_nodes: int | None = None,
    embedding: str = "compact",
) -> tuple[dict[str, float], PRCurve]:
    """Metrics and PR curve of a checkpoint; ``shuffle_nodes`` (a seed) lists every graph's nodes in a
    random order, to measure how much the model depends on node order; ``embedding`` (one of
    ``EMBEDDINGS``) picks what retrieval compares."""
    net, ckpt = load_checkpoint(checkpoint)
    data = GraphSplit.of_checkpoint(GraphDataset.load(graphs), ckpt, split_cfg)
    shuffle = np.random.default_rng(shuffle_nodes) if shuffle_nodes is not None else None
    db, q = (data.pad(idx, shuffle) for idx in data.retrieval_parts())
    db_emb, _ = predict(net, db, embedding=embedding)
    q_emb, q_logp = predict(net, q, embedding=embedding)
    known = q.target >= 0
    acc = float((q_logp.argmax(1)[known] == q.target[known]).mean()) if known.any() else float("nan")
    metrics = {
        "accuracy": acc,
        "queries": len(q),
        "database": len(db),
        "setting": data.setting,
        "node_order": "shuffled" if shuffle is not None else "documented",
        "embedding": embedding,
    }
    if net.config.pooling == "gsap":
        metrics |= gsap_score_stats(net, q)
    retrieval, curve = evaluate_retrieval(q_emb, q.place, db_emb, db.place)
    return metrics | retrieval, curve


@torch.no_grad()
def gsap_score_stats(net: GraphVPRNet, data: PaddedSet, batch_size: int = 256) -> dict[str, float]:
    """How large the GSAP node scores s_i get over a set's real nodes (max and 99th percentile, all
    three units): unbounded scores blow up GRU inputs and hurt int8 quantisation."""
    net.eval()
    scores = []
    for x, m, a, _ in batches(data, batch_size):
        for state, pool in zip(net.node_states(x, m, a), net.pools, strict=True):
            scores.append(pool.node_scores(state, a)[m > 0].numpy())
    v = np.concatenate(scores) if scores else np.zeros(1)
    return {"gsap_score_max": float(v.max()), "gsap_score_p99": float(np.percentile(v, 99))}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vpr-eval",
        description="Evaluate a checkpoint on a graph dataset: accuracy, "
        "Recall@K, precision-recall (VPR-Bench) and its area, recall at 100%% precision.",
    )
    p.add_argument("checkpoint", type=Path, help="checkpoint.pt from vpr-train")
    p.add_argument("graphs", type=Path, help="graph dataset (.npz) from vpr-graphs")
    p.add_argument("--out", type=Path, help="folder for pr_curve.png and eval.json (default: next to the checkpoint)")
    p.add_argument("--setting", choices=SETTINGS, help="override the checkpoint's split setting")
    for flag, what in (
        ("--test-conditions", "query conditions (cross-condition)"),
        ("--test-cameras", "query cameras (cross-view)"),
    ):
        p.add_argument(flag, action="append", metavar="A,B", help=f"override: comma-separated {what}")
    p.add_argument(
        "--shuffle-nodes",
        type=int,
        metavar="SEED",
        help="list every graph's nodes in a random order (measures order sensitivity)",
    )
    p.add_argument("--embedding", choices=EMBEDDINGS, default="compact", help="compact 256-d head, or the paper's x_gd")
    p.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    return p


def split_override(args: argparse.Namespace) -> SplitConfig | None:
    """The checkpoint's split with ``--setting``, ``--test-conditions`` and ``--test-cameras`` applied, or
    None when none is given."""
    changes: dict[str, object] = {"setting": args.setting} if args.setting else {}
    for name in ("test_conditions", "test_cameras"):
        if values := comma_values(getattr(args, name)):
            changes[name] = tuple(values)
    if not changes:
        return None
    _, ckpt = load_checkpoint(args.checkpoint)
    return replace(SplitConfig.from_json(ckpt["split_config"]), **changes)


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        metrics, curve = evaluate_checkpoint(
            args.checkpoint, args.graphs, split_override(args), args.shuffle_nodes, args.embedding
        )
    except (ValueError, FileNotFoundError) as exc:
        p.error(str(exc))
    out = args.out or args.checkpoint.parent / "eval"
    png = plot_pr(
        {args.checkpoint.parent.name: curve}, out / "pr_curve.png", f"{args.graphs.name}: {metrics['setting']}"
    )
    metrics["pr_curve_png"] = str(png)
    (out / "eval.json").write_text(json.dumps(metrics, indent=2) + "\n")
    if args.json:
        print(json.dumps(metrics))
    else:
        for k, v in metrics.items():
            print(f"{k:<24} {v:.4f}" if isinstance(v, float) else f"{k:<24} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
