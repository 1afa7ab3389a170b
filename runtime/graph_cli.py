"""``vpr-graphs``: build the graphs of a dataset, draw one over its frame, or summarise a graph file.

vpr-graphs data/tiny --out data/tiny-graphs.npz              # all frames, prints Table 1
vpr-graphs data/tiny --viz 5 --out graph.png                 # frame 5 with its graph drawn on it
vpr-graphs data/tiny-graphs.npz                              # Table 1 of an existing graph file
vpr-graphs data/rgbd --viz 5 --out graph.png                 # an RGB-D-only frame: segmented first

Labels (``--labels``, as ``vpr-db``'s): ``auto`` takes a frame's label image and segments the RGB of a frame
without one (an RGB-D-only dataset, ``vpr-sim --no-labels``) with ``--segmenter`` (default: the shipped
segmenter; ``--class-map`` for one of your own, ``--viz`` only); ``frame`` requires label images;
``segmenter`` segments every frame. Without ``--labels``, giving ``--segmenter`` means ``segmenter`` (graphs
of predicted labels, for training on what the runtime sees). A graph dataset is built from one source
throughout: ``auto`` on a dataset where some frames lack label images segments them all. The ``--viz``
picture says where its labels came from.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from vpr.runtime.frame import LABEL_SOURCES
from vpr.runtime.graph import FEATURE_SETS, GRAPH_PRESETS, NO_DEPTH, GraphConfig
from vpr.runtime.readers.cli import add_filter_arguments, filter_values

if TYPE_CHECKING:
    import numpy as np

    from vpr.runtime.frame import Frame
    from vpr.runtime.readers import Dataset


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
    p.add_argument(
        "--features",
        choices=FEATURE_SETS,
        help="node features: full (the paper's), semantic, geometric, or invariant (heights, ranges, "
        "angular sizes, edge lengths: unmoved when the camera turns)",
    )
    p.add_argument("--no-depth", choices=NO_DEPTH, help="blobs without valid depth: drop, or keep with a flag")
    add_filter_arguments(p)
    p.add_argument(
        "--labels",
        choices=LABEL_SOURCES,
        help="auto: the label images, or the segmenter's labels where a frame has none; frame: label images "
        "only; segmenter: segment every frame (default: auto, or segmenter when --segmenter is given)",
    )
    p.add_argument(
        "--segmenter",
        type=Path,
        help="ONNX segmenter (docs/segmenter.md) for the frames --labels segments (default: the shipped one); "
        "without --labels, build every graph from its labels instead of the label images",
    )
    p.add_argument(
        "--class-map", type=Path, help="class-map JSON for a segmenter of your own (docs/segmenter.md; --viz only)"
    )
    p.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


#: The options that override a field of the ``--preset``'s graph config (of the same name).
CONFIG_OPTIONS = ("min_blob_area", "max_edge_distance", "kmax", "features", "no_depth")


def config_from_args(args: argparse.Namespace) -> GraphConfig:
    """The ``--preset``'s graph config with the options given (``CONFIG_OPTIONS``; ``--kmax 0``: keep all)."""
    changes = {name: getattr(args, name) for name in CONFIG_OPTIONS if getattr(args, name) is not None}
    if "kmax" in changes:
        changes["kmax"] = changes["kmax"] or None
    return replace(GRAPH_PRESETS[args.preset], **changes)


def label_source(args: argparse.Namespace) -> str:
    """``--labels``, or its default: ``segmenter`` when a segmenter is given, else ``auto``."""
    if args.labels is not None:
        return args.labels
    return "segmenter" if args.segmenter is not None or args.class_map is not None else "auto"


def _no_segmenter_for_frame(labels: str, segmenter: Path | None, class_map: Path | None) -> None:
    if labels == "frame" and (segmenter is not None or class_map is not None):
        raise ValueError("a segmenter or class map was given, but --labels frame uses none")


def frame_labels(
    frame: Frame, labels: str, segmenter: Path | None = None, class_map: Path | None = None
) -> tuple[np.ndarray, str]:
    """The labels of one frame (``--labels``, module docstring) and where they came from: ``"frame"`` or
    ``"segmenter <id>"``."""
    _no_segmenter_for_frame(labels, segmenter, class_map)
    if frame.labels is not None and labels != "segmenter":
        return frame.labels, "frame"
    if labels == "frame":
        raise ValueError(
            f"{frame.meta.source} has no label image and --labels frame uses no segmenter; "
            "--labels auto segments its RGB (with --segmenter, or the shipped segmenter)"
        )
    from vpr.runtime import default_segmenter_path
    from vpr.runtime.segmenter import Segmenter

    seg = Segmenter(segmenter or default_segmenter_path(), class_map=class_map)
    return seg.segment(frame.rgb, frame.depth), f"segmenter {seg.model_id}"


def dataset_segmenter(
    ds: Dataset, labels: str, segmenter: Path | None = None, class_map: Path | None = None
) -> Path | None:
    """The segmenter a graph dataset of ``ds`` is built with (every frame), or None for its label images."""
    _no_segmenter_for_frame(labels, segmenter, class_map)
    if labels == "frame" or (labels == "auto" and ds.has_labels):
        missing = sum(r.labels is None for r in ds.records)
        if missing:
            raise ValueError(
                f"{missing} of the {len(ds)} frames of {ds.root} have no label image and --labels frame uses no "
                "segmenter; --labels auto segments them (with --segmenter, or the shipped segmenter)"
            )
        return None
    if class_map is not None:
        raise ValueError(
            "--class-map works with --viz only: graph datasets are built with segmenters that carry their "
            "metadata (vpr-export)"
        )
    from vpr.runtime import default_segmenter_path

    return segmenter or default_segmenter_path()


def save_viz(frame: Frame, labels: np.ndarray, source: str, config: GraphConfig, out: Path):
    """Draw the graph of ``labels`` over ``frame`` (``graph_viz.save_graph_png``), saying in the picture
    where the labels came from; returns the graph."""
    from vpr.runtime.graph import build_graph
    from vpr.runtime.graph_viz import save_graph_png

    graph = build_graph(labels, frame.depth, frame.intrinsics, config)
    text = "labels: " + (
        "the frame's label image"
        if source == "frame"
        else source + (" (the frame has none)" if frame.labels is None else "")
    )
    save_graph_png(replace(frame, labels=labels), graph, out, caption=text)
    return graph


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

        conditions, cameras, sequences = filter_values(args)
        ds = open_dataset(args.dataset).select(conditions=conditions, cameras=cameras, sequences=sequences)
        labels = label_source(args)
        if args.viz is not None:
            if not 0 <= args.viz < len(ds):
                p.error(f"--viz {args.viz}: the dataset has frames 0..{len(ds) - 1}")
            frame = ds[args.viz]
            lab, source = frame_labels(frame, labels, args.segmenter, args.class_map)
            graph = save_viz(frame, lab, source, config, args.out)
            print(
                f"{args.out}: {graph.num_nodes} nodes, {graph.num_edges} edges ({frame.meta.source}; labels: {source})"
            )
            return 0
        seg = dataset_segmenter(ds, labels, args.segmenter, args.class_map)
        out = build_graph_dataset(ds, args.out, config, workers=args.workers, progress=not args.quiet, segmenter=seg)
        print(GraphDataset.load(out).summary())
    except (ValueError, FileNotFoundError, OSError) as exc:
        p.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
