"""Benchmark: graph construction, the paper's literal pairwise method against our O(H*W) fast path.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/graph_construction.py
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/graph_construction.py --quick    # skip the slowest row

One core (OpenCV and BLAS on one thread), both methods in the same run, the same frames. Rows: the
real SYNTHIA frame from ../shared (1280x760; classes void and sky ignored; it has no depth image, so a
noisy plane 10 m away stands in and dt is off, as in the trial) with ``min_blob_area`` 50 and with no area
filter; and frames of our ``tiny`` world at 320x240 with the default graph settings (median over the
frames). Every row checks that both methods give identical nodes and edges. Results: bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from vpr.runtime.classes import SYNTHIA_TO_OURS, lookup_table
from vpr.runtime.graph import GraphConfig, SceneGraph, build_graph
from vpr.runtime.graph_literal import build_graph_literal

REPO = Path(__file__).resolve().parents[1]
SYNTHIA_LABELS = "fixtures/synthia/SYNTHIA-SEQS-05-SPRING/GT/LABELS/Stereo_Left/Omni_F/000000.png"
SYNTHIA_K = (532.740352, 532.740352, 640.0, 380.0)


def _same(a: SceneGraph, b: SceneGraph) -> bool:
    return all(
        getattr(a, f).shape == getattr(b, f).shape and np.allclose(getattr(a, f), getattr(b, f), equal_nan=True)
        for f in ("labels", "xyz", "boxes", "areas", "contour_areas", "edges", "features")
    )


def _time(fn, repeats: int) -> tuple[float, object]:
    best, out = math.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3, out


def synthia_rows(quick: bool) -> list[tuple]:
    shared = Path(os.environ.get("VPR_SHARED", REPO / ".." / "shared"))
    path = shared / SYNTHIA_LABELS
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        print(f"(no SYNTHIA frame at {path}: its rows are skipped)")
        return []
    labels = lookup_table(SYNTHIA_TO_OURS)[raw[:, :, 2]]
    # No depth file comes with the frame: a plane 10 m away with 5 cm of sensor noise stands in (dt is
    # off, so the depth changes nothing but the median's work; the literal method ignores it).
    depth = (10.0 + 0.05 * np.random.default_rng(0).standard_normal(labels.shape)).astype(np.float32)
    rows = []
    for area in (50, 1):  # warm-up: first calls pay for page faults and lazy initialisation
        for _ in range(10):
            build_graph(labels, depth, SYNTHIA_K, GraphConfig(min_blob_area=area, max_edge_distance=math.inf))
    for area in (50,) if quick else (50, 1):
        cfg = GraphConfig(min_blob_area=area, max_edge_distance=math.inf, kmax=None)
        fast_ms, fast = _time(lambda c=cfg: build_graph(labels, depth, SYNTHIA_K, c), 30)
        lit_ms, lit = _time(lambda c=cfg: build_graph_literal(labels, depth, SYNTHIA_K, c), 3 if area > 1 else 1)
        rows.append(
            (f"SYNTHIA 1280x760, min area {area}", fast.num_nodes, fast.num_edges, lit_ms, fast_ms, _same(fast, lit))
        )
    return rows


def world_rows(frames: int) -> list[tuple]:
    from vpr.runtime.readers import open_dataset
    from vpr.sim.config import preset
    from vpr.sim.generate import generate_dataset

    with tempfile.TemporaryDirectory() as d:
        ds = open_dataset(generate_dataset(preset("tiny", seed=1), Path(d) / "tiny", workers=1, progress=False))
        cfg = GraphConfig()
        fast_t, lit_t, nodes, edges, same = [], [], [], [], True
        for i in np.linspace(0, len(ds) - 1, min(frames, len(ds))).astype(int):
            f = ds[int(i)]
            ms, g = _time(lambda f=f: build_graph(f.labels, f.depth, f.intrinsics, cfg), 20)
            lms, lg = _time(lambda f=f: build_graph_literal(f.labels, f.depth, f.intrinsics, cfg), 1)
            fast_t.append(ms)
            lit_t.append(lms)
            nodes.append(g.num_nodes)
            edges.append(g.num_edges)
            same &= _same(g, lg)
    return [
        (
            f"tiny world 320x240 (median of {len(fast_t)})",
            int(statistics.median(nodes)),
            int(statistics.median(edges)),
            statistics.median(lit_t),
            statistics.median(fast_t),
            same,
        )
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description="Literal vs fast graph construction, one core.")
    ap.add_argument("--quick", action="store_true", help="skip the SYNTHIA row without area filter (the slowest)")
    ap.add_argument("--frames", type=int, default=16, help="frames of the tiny world to time")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    rows = synthia_rows(args.quick) + world_rows(args.frames)
    print(f"{'frame':<38} {'nodes':>5} {'edges':>5} {'literal ms':>11} {'fast ms':>8} {'ratio':>7} {'identical':>9}")
    for name, n, e, lit, fast, same in rows:
        print(f"{name:<38} {n:>5} {e:>5} {lit:>11.1f} {fast:>8.2f} {lit / fast:>6.0f}x {'yes' if same else 'NO':>9}")


if __name__ == "__main__":
    main()
