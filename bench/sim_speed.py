"""Benchmark of the simulator: per-condition frame cost, and (with --full) the whole paper preset.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/sim_speed.py          # per-condition table
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/sim_speed.py --full   # and the paper preset end to end
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/sim_speed.py --variety 1,2,3  # and worlds with Variety

(one BLAS thread, so the per-frame figures are one core's, as each generator worker runs)

Prints a table: scene build and BVH time per traversal, median render time per frame (ray casting,
shading, depth sensor) and median PNG writing time, one process; then the paper preset's projected and
(with --full) measured wall time on all cores. ``--variety SEEDS`` times the paper preset's worlds of those
seeds with ``sim.config.Variety`` too (each seed its own layout and style), in the same run, so the two
projections compare. Results are committed in bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from vpr.sim.config import SimConfig, Variety, preset
from vpr.sim.generate import PNG, generate_dataset
from vpr.sim.render import Renderer
from vpr.sim.route import camera_pose, vehicle_poses
from vpr.sim.world import build_world


def per_condition(cfg: SimConfig, frames: int) -> list[dict[str, float | str]]:
    rows = []
    tmp = Path(tempfile.mkdtemp())
    for tr in cfg.traversals():
        t0 = time.perf_counter()
        scene = build_world(cfg, tr)
        t1 = time.perf_counter()
        renderer = Renderer(scene, cfg, tr)
        t2 = time.perf_counter()
        poses = vehicle_poses(scene.route, cfg, tr)
        render_ms, write_ms = [], []
        for k, i in enumerate(np.linspace(0, len(poses) - 1, frames).astype(int)):
            cam = cfg.cameras[k % len(cfg.cameras)]
            rng = np.random.default_rng(k)
            a = time.perf_counter()
            f = renderer.render(camera_pose(poses[i], cam, cfg), rng)
            b = time.perf_counter()
            cv2.imwrite(str(tmp / "rgb.png"), f.rgb[..., ::-1], PNG)
            cv2.imwrite(str(tmp / "depth.png"), f.depth_mm, PNG)
            cv2.imwrite(str(tmp / "labels.png"), f.labels, PNG)
            c = time.perf_counter()
            render_ms.append((b - a) * 1e3)
            write_ms.append((c - b) * 1e3)
        rows.append(
            {
                "traversal": tr.name,
                "triangles": scene.mesh.num_triangles,
                "build_s": t1 - t0,
                "bvh_s": t2 - t1,
                "render_ms": statistics.median(render_ms),
                "write_ms": statistics.median(write_ms),
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description="Simulator speed: per-condition table, optional full paper run.")
    parser.add_argument("--frames", type=int, default=40, help="frames timed per traversal")
    parser.add_argument("--full", action="store_true", help="also render the paper preset end to end")
    parser.add_argument(
        "--variety",
        type=lambda text: [int(t) for t in text.split(",")],
        default=[],
        help="comma-separated seeds whose paper-preset worlds with Variety are timed too (for example 1,2,3)",
    )
    args = parser.parse_args()
    cfg = preset("paper")
    worlds = [("paper preset", cfg)] + [
        (f"paper preset with Variety, seed {s}", preset("paper", seed=s, variety=Variety())) for s in args.variety
    ]
    cores = os.cpu_count() or 1
    for title, world in worlds:
        rows = per_condition(world, args.frames)
        w = world.world
        print(
            f"{title}, {world.camera.width}x{world.camera.height}, one process, median of {args.frames} frames "
            f"(block {w.block:.0f} m, road {w.road_width:.1f} m, buildings {w.building_height[0]:.0f}-"
            f"{w.building_height[1]:.0f} m)"
        )
        print(f"{'traversal':<18} {'triangles':>9} {'build s':>8} {'bvh s':>6} {'render ms':>10} {'png ms':>7}")
        for r in rows:
            print(
                f"{r['traversal']:<18} {r['triangles']:>9} {r['build_s']:>8.2f} {r['bvh_s']:>6.2f} "
                f"{r['render_ms']:>10.1f} {r['write_ms']:>7.1f}"
            )
        per_frame = statistics.mean(r["render_ms"] + r["write_ms"] for r in rows) / 1e3
        projected = world.num_frames * per_frame / cores
        print(f"projected {title} on {cores} cores: {projected / 60:.1f} min (target 15 min)\n")
    if args.full:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            generate_dataset(cfg, Path(d) / "paper", progress=True)
            wall = time.perf_counter() - t0
        print(f"measured paper preset on {cores} cores: {wall / 60:.1f} min ({cfg.num_frames / wall:.1f} frames/s)")


if __name__ == "__main__":
    main()
