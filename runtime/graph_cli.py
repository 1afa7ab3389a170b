"""``vpr-graphs``: build the graphs of a dataset, draw one over its frame, or summarise a graph file.

vpr-graphs data/tiny --out data/tiny-graphs.npz              # all frames, prints Table 1
vpr-graphs data/tiny --viz 5 --out graph.png                 # frame 5 with its graph drawn on it
vpr-graphs data/tiny-graphs.npz                              # Table 1 of an existing graph file
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

from vpr.runtime.graph import FEATURE_SETS, GRAPH_PRESETS, NO_DEPTH, GraphConfig


def _names(text: str) -> set[str]:
    return {t.strip() for t in text.split(",") if t.strip()}


def _distance(text: str) -> float:
    if text.lower() in ("inf", "none", "off"):
        return math.inf
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres or 'inf', got {text!r}") from None


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vpr-graphs",
        description="Turn every frame of a dataset (ours, SYNTHIA, AirSim) into a scene graph (paper "
        "Algorithm 1) and write a graph dataset (.npz, docs/graph-contract.md); or draw one frame's graph.",
    )
    p.add_argument("dataset", type=Path, help="a dataset folder, or a graphs .npz file to summarise")
    p.add_argument("--out", type=Path, help="the graph dataset to write (.npz), or the PNG with --viz")
    p.add_argument("--viz", type=int, metavar="FRAME", help="draw the graph of this frame (index after filters)")
    p.add_argument(
        "--preset",
        choices=sorted(GRAPH_PRESETS),
        default="default",
        help="graph settings: default (our 320x240 world), synthia (1280x760 frames)",
    )
    p.add_argument("--min-blob-area", type=int, help="pixels a blob needs to become a node (>= keeps)")
    p.add_argument(
        "--max-edge-distance",
        type=_distance,
        help="dt: metres between touching blobs' 3-D positions below which they are joined ('inf': no distance test)",
    )
    p.add_argument("--kmax", type=int, help="keep at most this many nodes, the largest (0: keep all)")
    p.add_argument("--features", choices=FEATURE_SETS, help="node features: full, semantic or geometric")
    p.add_argument("--no-depth", choices=NO_DEPTH, help="blobs without valid depth: drop, or keep with a flag")
    p.add_argument("--condition", type=_names, help="only these conditions (comma-separated)")
    p.add_argument("--camera", type=_names, help="only these cameras (comma-separated)")
    p.add_argument("--sequence", type=_names, help="only these sequences (comma-separated)")
    p.add_argument(
        "--segmenter",
        type=Path,
        help="build every graph from this ONNX segmenter's labels instead of the label images (docs/segmenter.md)",
    )
    p.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def config_from_args(args: argparse.Namespace) -> GraphConfig:
    cfg = GRAPH_PRESETS[args.preset]
    changes: dict[str, object] = {}
    if args.min_blob_area is not None:
        changes["min_blob_area"] = args.min_blob_area
    if args.max_edge_distance is not None:
        changes["max_edge_distance"] = args.max_edge_distance
    if args.kmax is not None:
        changes["kmax"] = args.kmax or None
    if args.features is not None:
        changes["features"] = args.features
    if args.no_depth is not None:
        changes["no_depth"] = args.no_depth
    return replace(cfg, **changes)


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    from vpr.runtime.graph_dataset import GraphDataset, build_graph_dataset

    try:
        if args.dataset.suffix == ".npz":
            print(GraphDataset.load(args.dataset).summary())
            return 0
        if args.out is None:
            p.error("--out is required (the .npz to write, or the PNG with --viz)")
        config = config_from_args(args)
        from vpr.runtime.readers import open_dataset

        ds = open_dataset(args.dataset).select(conditions=args.condition, cameras=args.camera, sequences=args.sequence)
        if args.viz is not None:
            from vpr.runtime.graph import build_graph
            from vpr.runtime.graph_viz import save_graph_png

            if not 0 <= args.viz < len(ds):
                p.error(f"--viz {args.viz}: the dataset has frames 0..{len(ds) - 1}")
            frame = ds[args.viz]
            if frame.labels is None:
                p.error(f"{frame.meta.source} has no label image to build a graph from")
            graph = build_graph(frame.labels, frame.depth, frame.intrinsics, config)
            out = save_graph_png(frame, graph, args.out)
            print(f"{out}: {graph.num_nodes} nodes, {graph.num_edges} edges ({frame.meta.source})")
            return 0
        out = build_graph_dataset(
            ds, args.out, config, workers=args.workers, progress=not args.quiet, segmenter=args.segmenter
        )
        print(GraphDataset.load(out).summary())
    except (ValueError, FileNotFoundError) as exc:
        p.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
