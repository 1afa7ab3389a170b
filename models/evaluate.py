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

from vpr.models.data import SETTINGS, SplitConfig, feature_columns, pad, split
from vpr.models.net import GraphVPRNet, ModelConfig
from vpr.models.train import EMBEDDINGS, predict, retrieval_parts
from vpr.runtime.graph_dataset import GraphDataset
from vpr.runtime.metrics import PRCurve, evaluate_retrieval


def load_checkpoint(path: str | Path) -> tuple[GraphVPRNet, dict]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != "graphvpr-checkpoint":
        raise ValueError(f"{path} is not a graphvpr checkpoint (vpr-train writes them)")
    net = GraphVPRNet(ModelConfig(**ckpt["model_config"]))
    net.load_state_dict(ckpt["state_dict"])
    return net.eval(), ckpt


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
    gd = GraphDataset.load(graphs)
    split_cfg = split_cfg or SplitConfig.from_json(ckpt["split_config"])
    parts = split(gd, split_cfg)
    columns, _ = feature_columns(gd.config, ckpt["train_config"]["features"])
    place_to_class = {p: c for c, p in enumerate(ckpt["class_to_place"])}
    shuffle = np.random.default_rng(shuffle_nodes) if shuffle_nodes is not None else None
    db_idx, q_idx = retrieval_parts(gd, parts, split_cfg.setting)
    db = pad(gd, db_idx, ckpt["kmax"], columns, place_to_class, shuffle)
    q = pad(gd, q_idx, ckpt["kmax"], columns, place_to_class, shuffle)
    db_emb, _ = predict(net, db, embedding=embedding)
    q_emb, q_logp = predict(net, q, embedding=embedding)
    known = q.target >= 0
    acc = float((q_logp.argmax(1)[known] == q.target[known]).mean()) if known.any() else float("nan")
    metrics = {
        "accuracy": acc,
        "queries": len(q),
        "database": len(db),
        "setting": split_cfg.setting,
        "node_order": "shuffled" if shuffle is not None else "documented",
        "embedding": embedding,
    }
    if net.config.pooling == "gsap":
        metrics |= gsap_score_stats(net, q)
    retrieval, curve = evaluate_retrieval(q_emb, q.place, db_emb, db.place)
    return metrics | retrieval, curve


@torch.no_grad()
def gsap_score_stats(net: GraphVPRNet, data, batch_size: int = 256) -> dict[str, float]:
    """How large the GSAP node scores s_i get over a set's real nodes (max and 99th percentile, all
    three units): unbounded scores blow up GRU inputs and hurt int8 quantisation."""
    net.eval()
    scores = []
    for s in range(0, len(data), batch_size):
        x = torch.from_numpy(data.features[s : s + batch_size])
        m = torch.from_numpy(data.mask[s : s + batch_size])
        a = torch.from_numpy(data.adjacency[s : s + batch_size].astype(np.float32))
        for state, pool in zip(net.node_states(x, m, a), net.pools, strict=True):
            scores.append(pool.node_scores(state, a)[m > 0].numpy())
    v = np.concatenate(scores) if scores else np.zeros(1)
    return {"gsap_score_max": float(v.max()), "gsap_score_p99": float(np.percentile(v, 99))}


def plot_pr(curves: dict[str, PRCurve], path: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4))
    for name, c in curves.items():
        ax.plot(c.recall, c.precision, label=f"{name} (AUC {c.auc:.2f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="vpr-eval",
        description="Evaluate a checkpoint on a graph dataset: accuracy, "
        "Recall@K, precision-recall (VPR-Bench) and its area, recall at 100%% precision.",
    )
    p.add_argument("checkpoint", type=Path, help="checkpoint.pt from vpr-train")
    p.add_argument("graphs", type=Path, help="graph dataset (.npz) from vpr-graphs")
    p.add_argument("--out", type=Path, help="folder for pr_curve.png and eval.json (default: next to the checkpoint)")
    p.add_argument("--setting", choices=SETTINGS, help="override the checkpoint's split setting")
    p.add_argument("--test-conditions", help="override: comma-separated query conditions (cross-condition)")
    p.add_argument("--test-cameras", help="override: comma-separated query cameras (cross-view)")
    p.add_argument(
        "--shuffle-nodes",
        type=int,
        metavar="SEED",
        help="list every graph's nodes in a random order (measures order sensitivity)",
    )
    p.add_argument("--embedding", choices=EMBEDDINGS, default="compact", help="compact 256-d head, or the paper's x_gd")
    p.add_argument("--json", action="store_true", help="print one JSON line instead of a table")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        split_cfg = None
        if args.setting or args.test_conditions or args.test_cameras:
            _, ckpt = load_checkpoint(args.checkpoint)
            base = SplitConfig.from_json(ckpt["split_config"])
            changes: dict[str, object] = {}
            if args.setting:
                changes["setting"] = args.setting
            if args.test_conditions:
                changes["test_conditions"] = tuple(args.test_conditions.split(","))
            if args.test_cameras:
                changes["test_cameras"] = tuple(args.test_cameras.split(","))
            split_cfg = replace(base, **changes)
        metrics, curve = evaluate_checkpoint(
            args.checkpoint, args.graphs, split_cfg, args.shuffle_nodes, args.embedding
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
