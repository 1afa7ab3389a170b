"""Fair baselines: the image baselines trained on the graph model's training worlds with the segmenter's
appearance augmentation, then measured on unseen worlds beside the graph model, with the generalisation
benchmark's map and rows (issue 14, item 6).

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/baselines_unseen.py \\
        /tmp/g/eval101 /tmp/g/eval102 /tmp/g/eval103 \\
        --train /tmp/g/train201 /tmp/g/train202 /tmp/g/train203 /tmp/g/train204 \\
        --epochs 20 --work runs/baselines-unseen --out bench/baselines_unseen.md --progress

Training. The baselines of ``vpr.baselines`` (``dbow``: DBoW2-style bag of ORB words; ``amosnet`` and
``netvlad``: small CNNs trained from scratch; ``--methods`` picks some) learn from the worlds of
``--train``, the worlds the shipped graph model and segmenter were trained on (``small`` preset, seeds
201-204): one frame in ``--every`` (default 4) of each sequence and camera, staggered so that together
they cover every route position, of all conditions and cameras, with place ids kept apart per world
(``JoinedDataset``: 160 places from four worlds of 40). The CNNs train with ``augment="appearance"``:
the segmenter's appearance augmentation (``vpr.models.seg_augment.photometric`` with the default
``AugmentConfig``, fog placed by each frame's depth) on every training image each time it is drawn,
then a random shift (``vpr.baselines.cnn``'s docstring says why not the generic jitter too). No
validation frames: the CNNs keep their last epoch (``--epochs``, default ``CNNConfig``'s 30). The graph
model is not trained here. Trained baselines are cached in ``--work`` (one folder per set of training
worlds, each file keyed by the config and the exact frames, as ``bench/vpr_compare.py`` caches them)
and reused by a re-run.

Evaluation. Each world given (``vpr-sim --preset revisits``, with label images) must be of a seed that
trained no baseline and no shipped model (``vpr.baselines.generalisation.training_seeds``, and the
training worlds' seeds): any other is refused. As in ``bench/generalisation.py``: the map is the
``dawn``/``forward`` traversal (t00); the rows query it with the other conditions (``night``, ``day``,
``fog``), a second dawn drive with the camera turned 30 degrees left and right (``yaw30``, ``yaw-30``),
a dawn drive in the next lane (``lane``) and the second drive's left camera (``left``). Recall@1 and @5
per world and row (a query is right at K if one of its K nearest map entries shows its place: cosine;
``dbow`` by DBoW2's L1 score); mean and min-max over the worlds. The graph systems (``--system
NAME=MODEL,SEG``, repeatable; default the shipped model and segmenter; ``--no-graph`` for none) are
measured in the same run by ``generalisation.run_world``: RGB-D only (the segmenter's labels, the
product's path) and with the exact labels, embedding only.

Writes ``OUT.md`` (the command at the top, the tables, chance, each baseline's training time, frames
and config, the seeds), ``OUT.json`` (every figure) and ``OUT.png`` (mean Recall@1 per row). ``--quick``
is a smoke run: ``vpr_compare``'s tiny configs (one epoch at 64x48, a small vocabulary). The steps are
``vpr.baselines.unseen``'s.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from vpr.baselines.generalisation import System, parse_system
from vpr.baselines.report import command_line, publish
from vpr.baselines.unseen import EVERY, METHODS, Options, plot, report, run

PROG = "baselines_unseen"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Image baselines vs the graph model on unseen worlds.")
    p.add_argument("worlds", type=Path, nargs="+", help="labelled vpr-sim --preset revisits worlds of unseen seeds")
    p.add_argument("--train", type=Path, nargs="+", required=True, help="training worlds of the baselines")
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of: %(default)s")
    p.add_argument("--every", type=int, default=EVERY, help="train on one frame in N of each sequence and camera")
    p.add_argument("--epochs", type=int, help="CNN training epochs (default: CNNConfig's)")
    p.add_argument(
        "--system",
        type=parse_system,
        action="append",
        help="graph system NAME=MODEL.onnx,SEGMENTER.onnx (repeatable; default: the shipped model and segmenter)",
    )
    p.add_argument("--no-graph", action="store_true", help="no graph system (baselines only)")
    p.add_argument("--seed", type=int, default=0, help="seed of the baselines")
    p.add_argument("--threads", type=int, default=1, help="torch threads while training the CNNs")
    p.add_argument("--work", type=Path, default=Path("runs/baselines-unseen"), help="cache of trained baselines")
    p.add_argument("--out", type=Path, default=Path("bench/baselines_unseen.md"), help="markdown results")
    p.add_argument("--quick", action="store_true", help="smoke run: tiny configs")
    p.add_argument("--progress", action="store_true", help="progress bars")
    return p


def systems_of(args: argparse.Namespace) -> tuple[System, ...]:
    """The graph systems asked for: none with ``--no-graph``, else ``--system``'s or the shipped one."""
    if args.no_graph:
        if args.system:
            raise ValueError("--no-graph and --system exclude each other")
        return ()
    if args.system:
        return tuple(args.system)
    from vpr.runtime import default_model_path, default_segmenter_path

    return (System("shipped", default_model_path(), default_segmenter_path()),)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    command = command_line("bench/baselines_unseen.py", argv)
    try:
        opts = Options(
            worlds=tuple(args.worlds),
            train=tuple(args.train),
            methods=args.methods,
            every=args.every,
            systems=systems_of(args),
            epochs=args.epochs,
            seed=args.seed,
            threads=args.threads,
            work=args.work,
            quick=args.quick,
            progress=args.progress,
        )
        doc = run(opts)
    except (ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    png = plot(doc, args.out.with_suffix(".png"))
    publish("\n".join(report(doc, command, png)), args.out, doc | {"command": command})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
