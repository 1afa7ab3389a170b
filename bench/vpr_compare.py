"""The paper's comparison (sections 4.4-4.5, Figures 6 and 7) on our world: the graph model against
image-based baselines trained from scratch on the same frames, under condition and camera change.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/vpr_compare.py /tmp/paper \\
        --work runs/vpr-compare --out bench/vpr_compare --figures bench/compare

Methods (``vpr.baselines``; every learnt one trained here, from scratch, on the same training frames):

- ``dbow``: DBoW2-style bag of binary words (Galvez-Lopez & Tardos 2012): ORB, a k=10, L=4 vocabulary
  tree by k-majority clustering, tf-idf, ranked by DBoW2's L1 score (``vpr.baselines.bow``).
- ``amosnet``: a small CNN trained to classify the training places, grid-pooled conv5 features as the
  descriptor (after Chen et al. 2017; ``vpr.baselines.cnn``).
- ``netvlad``: a small CNN with a NetVLAD layer trained with NetVLAD's triplet ranking loss on the place
  ids (after Arandjelovic et al. 2016). No pretrained ImageNet weights can be downloaded here: both
  CNNs start from random weights.
- ``ours``: the graph model (ONNX, ``--model``, default the shipped one) through the lean runtime:
  ``build_graph`` of the frame's ground-truth labels and depth, ``Embedder.embed``. With ``--segmenter``
  a second row, ``ours (predicted labels)``, builds the graphs from the segmenter's labels instead.
  The graph model is not trained by this script (its own training is ``vpr-train``).

Protocol. The database traversal (``--database``, default ``dawn/forward``: condition/camera) is the
one the learnt baselines train on, as the paper trains on its dawn sequence. Each setting
(``--queries``; default ``night``, ``day``, ``fog`` from the forward camera: cross-condition; ``dawn/left``:
cross-camera; ``night/left``: both) queries another traversal against it. ``--split`` says which frames
do what, the same for every method:

- ``positions`` (default): route positions (the frame index, shared by every traversal and camera) cut
  6:2:2 with ``--split-seed`` exactly as ``vpr.models.data.split`` cuts them for ``vpr-train`` (the
  paper's section 4.3). Training: the database traversal's frames at the first part's positions;
  validation (epoch selection of the CNNs): the second part's; database: the second and third parts'
  (no frame any method trained on; the second part's did pick the CNNs' epoch); queries: the query
  traversal's frames at the third part's positions only. Training sees the database *places* (every
  place spans several positions) but never a database or query frame. A graph model trained by
  ``vpr-train`` with the same seed (the shipped default: ``mixed`` setting, seed 0) has not trained at
  any database or query position either (its validation part is the second part, as here), but unlike
  the baselines it has seen the query conditions and cameras at its own training positions
  (docs/default-model.md).
- ``alternate``: training on the database traversal's even frames, database its odd frames, queries
  every frame of the query traversal; no validation (the CNNs keep their last epoch).
- ``all``: training and database both every frame of the database traversal, queries every frame of
  the query traversal (for tiny worlds; the database then holds the training frames).

Figures per setting and method: Recall@1/5/10 (a query is right at K if one of its K nearest database
entries shows its place), the precision-recall curve of VPR-Bench (each query's top-1 score against its
correctness), its area and the recall at 100% precision, all from ``vpr.runtime.metrics``; ranking is
by the cosine, for ``dbow`` by DBoW2's L1 score (fed to the same metric code as a score matrix against
the identity). Descriptor size: floats per descriptor and bytes as the method stores it (``dbow``:
sparse word id + weight pairs, the mean number of non-zero words times 8 bytes). Time per query: the
median over the queries of describing the frame (from the decoded frame: ORB and quantisation, CNN
resize and forward, segmentation + graph + embedding) plus searching the database (scores and the top
10), on one thread: torch, OpenCV and onnxruntime are set to one thread here; numpy's BLAS follows
``OPENBLAS_NUM_THREADS`` / ``OMP_NUM_THREADS``, hence the 1s in the command. Training time: wall time of
``fit`` with ``--threads`` torch threads (read back from the cache on a re-run).

Two precision-recall protocols per setting, from the same descriptors:

- ours (above; ``SLUG.png``): queries against the database map, each query's top-1 score against its
  correctness (``vpr.runtime.metrics.pr_curve``): what a user who matches queries against a map gets.
- the paper's (its section 4.2; ``SLUG-paper.png``, the ``paper PR AUC (all pairs)`` and ``paper AP``
  columns, ``paper_*`` in the JSON): every unordered pair of the setting's queries among themselves
  (no database), ranked by the Euclidean distance of their descriptors (``dbow``: its L1 score of one
  query against the other), a pair of the same place positive (``vpr.runtime.metrics.pairwise_pr``);
  area by trapezoids as ours, and the average precision (step sum). Its chance precision is the share
  of same-place pairs (in each setting's section), so its areas are not on our scale; consecutive frames
  of one place make many easy positive pairs. A setting where no place has two queries has no paper
  figure (its cells are ``-``).

Run on a ``paper``-preset world (the default command at the top), each of Figure 6's settings gets both
forms (``night-forward.png`` and ``night-forward-paper.png``, ...); ``bench/figure7.py`` runs the same
comparison for Figure 7 (trained on the AirSim world's downward view, forward queries).

Outputs: ``OUT.md`` (the command at the top, then the tables), ``OUT.json``, and two PNGs per setting in
``--figures`` with every method's PR curve under each protocol (the JSON keeps each all-pairs curve at
some 400 points along it; the areas are the full curve's). Trained baselines are cached in ``--work``, keyed by the
method's config and the exact training frames, and reused by a re-run. ``--quick`` is a smoke run:
tiny vocabulary, one epoch at 64x48, only the first ``--places`` (default 4) places. ``--places N`` alone
keeps the full configs on a small world: every role's frames of the N lowest place ids.

The steps are ``vpr.baselines.compare``'s (``run``, then ``write_report``); the splits are
``vpr.baselines.protocol``'s, the graph model's row ``vpr.baselines.graph_method``'s.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from vpr.baselines.compare import DATABASE, METHODS, QUERIES, QUICK_PLACES, Options, run, write_report
from vpr.baselines.protocol import SPLITS
from vpr.baselines.report import command_line

PROG = "vpr_compare"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Image baselines (DBoW2, AMOSNet, NetVLAD) vs the graph model under change."
    )
    p.add_argument("dataset", type=Path, help="dataset folder (any format the readers know), e.g. /tmp/paper")
    p.add_argument("--database", default=DATABASE, help=f"database and training traversal (default {DATABASE})")
    p.add_argument(
        "--queries",
        default=",".join(QUERIES),
        help="comma-separated query traversals CONDITION/CAMERA, one setting each (default: %(default)s)",
    )
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of: %(default)s")
    p.add_argument("--split", choices=SPLITS, default="positions", help="which frames train, enroll and query")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the position cut (vpr-train's --seed)")
    p.add_argument("--model", type=Path, help="ONNX graph model (default: the shipped one)")
    p.add_argument("--segmenter", type=Path, help="ONNX segmenter: adds the 'ours (predicted labels)' row")
    p.add_argument("--seed", type=int, default=0, help="seed of the baselines")
    p.add_argument("--threads", type=int, default=2, help="torch threads while training the CNNs")
    p.add_argument("--work", type=Path, default=Path("runs/vpr-compare"), help="cache of trained baselines")
    p.add_argument("--out", type=Path, default=Path("bench/vpr_compare"), help="prefix of the .md and .json")
    p.add_argument("--figures", type=Path, default=Path("bench/compare"), help="folder of the PR-curve PNGs")
    p.add_argument("--places", type=int, help="only the frames of this many places (the lowest place ids)")
    p.add_argument("--quick", action="store_true", help=f"smoke run: tiny configs, --places {QUICK_PLACES}")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    opts = Options(**vars(build_parser().parse_args(argv)))
    command = command_line("bench/vpr_compare.py", argv)
    try:
        result = run(opts, command)
    except (ValueError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    md, js = write_report(result, opts.out)
    if not opts.quiet:
        print(md.read_text())
    print(f"wrote {md}, {js} and {len(result['settings'])} figures in {opts.figures}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
