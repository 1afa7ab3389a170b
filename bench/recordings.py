"""Recordings in: a night drive recorded as a ROS 2 bag (and as a TUM RGB-D folder) found against a day
drive's map by poses, and how fast bags of 640x480 colour + depth are read.

    .venv/bin/vpr-sim --preset small --seed 36 --conditions day,night --cameras forward --no-labels --out /tmp/w/rec36
    .venv/bin/python bench/recordings.py /tmp/w/rec36 --out bench/recordings.md

**Recall.** The world's ``day`` and ``night`` traversals of the forward camera are written as recordings
with the library's writers (``write_rosbag2``: RealSense topics, camera info and a ``PoseStamped`` topic,
millimetre depth; ``write_tum``: ``groundtruth.txt`` and 16-bit depth, at TUM's 5000 units a metre, which
hold 13.1 m, so that the street's farther depth is lost, and in millimetres, ``tum-mm``, read back with
``depth_scale=1000``, which hold 65.5 m);
the recordings carry poses and no place ids or labels, as a robot's do. The day recording becomes the map
(``build_db``: places of 5 m of camera path from the poses, RGB-D only, labelled by the shipped segmenter)
and the night recording is evaluated against it (``evaluate_db``, pose truth: a match is right when its
entry is within 5 m of the query), with verification (the default) and with the embedding alone.

**Read speed.** ``--read-frames`` synthetic 640x480 frames (colour: a smooth pattern with noise, depth in
metres) written as a ROS 2 sqlite3 bag, a ROS 2 MCAP bag and a ROS 1 bag (raw ``rgb8`` colour, ``16UC1``
depth); each read back with ``RosbagDataset``: the scan on opening (``open s``), then every frame loaded in
order (``ds[i]``: colour and depth decoded into a ``Frame``), on one core, the best of three passes. The
bags have just been written, so they are read from the page cache: from a cold disk, its speed bounds
the rate (1.5 MB a frame: 200 frames/s is 300 MB/s).

The world's seed must be one no shipped model was trained or calibrated on (``docs/default-model.md``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from vpr.baselines.report import TRAINING_SEEDS, fmt, head, publish
from vpr.runtime import default_model_path, default_segmenter_path
from vpr.runtime.db_cli import build_db, evaluate_db
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.runtime.metrics import PoseTolerance
from vpr.runtime.readers import SimDataset, open_dataset
from vpr.runtime.readers.rosbag import RosbagDataset
from vpr.runtime.readers.rosbag_write import write_rosbag1, write_rosbag2
from vpr.runtime.readers.tum import TumDataset, write_tum
from vpr.runtime.segmenter import Segmenter

KEYS = ("recall@1", "recall@5", "recall@100%precision", "pose_error_m_median", "localised@1m10deg")
READ_FORMATS = ("rosbag2 sqlite3", "rosbag2 mcap", "rosbag1")


RECORDINGS = ("rosbag2", "tum", "tum-mm")
TUM_SCALES = {"tum": 5000.0, "tum-mm": 1000.0}  # depth PNG units per metre


def write_recordings(world: Path, out: Path) -> dict[tuple[str, str], tuple[Path, Intrinsics]]:
    """The world's day and night forward traversals as each of ``RECORDINGS`` under ``out``:
    ``{(format, condition): (path, intrinsics)}``."""
    ds = open_dataset(world)
    out_paths = {}
    for cond in ("day", "night"):
        part = ds.select(conditions={cond}, cameras={"forward"})
        if not len(part):
            raise SystemExit(f"{world} has no {cond}/forward traversal")
        k = part[0].intrinsics
        out_paths[("rosbag2", cond)] = (write_rosbag2(iter(part), out / f"bag-{cond}"), k)
        for name, scale in TUM_SCALES.items():
            out_paths[(name, cond)] = (write_tum(iter(part), out / f"{name}-{cond}", depth_scale=scale), k)
    return out_paths


def recall_rows(paths: dict, work: Path, seg: Segmenter, progress: bool) -> list[dict]:
    """Night against the day map, per format and mode."""
    rows = []
    for form in RECORDINGS:
        (day, k), (night, _) = paths[(form, "day")], paths[(form, "night")]
        opened = {
            c: RosbagDataset(p, progress=False)
            if form == "rosbag2"
            else TumDataset(p, intrinsics=k, depth_scale=TUM_SCALES[form])
            for c, p in (("day", day), ("night", night))
        }
        db = build_db(opened["day"], work / f"map-{form}.npz", segmenter=seg, progress=progress, force=True)
        for verify in (False, True):
            m = evaluate_db(opened["night"], db, segmenter=seg, verify=verify, truth="pose",
                            tolerance=PoseTolerance(5.0), progress=progress)  # fmt: skip
            rows.append({"format": form, "mode": "verified" if verify else "embedding", "queries": len(opened["night"]),
                         "map": len(opened["day"]), **{key: m[key] for key in KEYS}})  # fmt: skip
            print(f"{form:8s} {rows[-1]['mode']:9s} R@1 {m['recall@1']:.3f}", flush=True)
    return rows


def synthetic_frames(n: int, width: int = 640, height: int = 480) -> list[Frame]:
    """``n`` frames of ``width`` x ``height``: smooth colour with noise, depth 1-30 m, a pose each."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    frames = []
    for i in range(n):
        base = np.stack([xx / width, yy / height, np.full_like(xx, (i % 50) / 50)], axis=2) * 200
        rgb = np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8)
        depth = (1.0 + 29.0 * (yy / height) + rng.normal(0, 0.01, xx.shape)).astype(np.float32)
        pose = np.eye(4)
        pose[0, 3] = float(i)
        meta = FrameMeta(source=f"synthetic {i}", sequence="synthetic", camera="forward", index=i)
        frames.append(Frame(rgb, depth, None, Intrinsics(525.0, 525.0, 319.5, 239.5), pose, meta))
    return frames


def read_rows(n: int, work: Path) -> list[dict]:
    """Frames per second reading bags of ``n`` synthetic 640x480 frames (module docstring)."""
    frames = synthetic_frames(n)
    paths = {
        "rosbag2 sqlite3": write_rosbag2(frames, work / "speed-sqlite3"),
        "rosbag2 mcap": write_rosbag2(frames, work / "speed-mcap", storage="mcap"),
        "rosbag1": write_rosbag1(frames, work / "speed.bag"),
    }
    rows = []
    for form in READ_FORMATS:
        path = paths[form]
        size = sum(p.stat().st_size for p in path.rglob("*")) if path.is_dir() else path.stat().st_size
        best_open, best_read = float("inf"), float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            ds = RosbagDataset(path, progress=False)
            t1 = time.perf_counter()
            for i in range(len(ds)):
                f = ds[i]
                assert f.rgb.shape == (480, 640, 3)
            t2 = time.perf_counter()
            ds.close()
            best_open, best_read = min(best_open, t1 - t0), min(best_read, t2 - t1)
        rows.append({"format": form, "frames": len(ds), "mb": size / 1e6, "open_s": best_open,
                     "fps": len(ds) / best_read, "fps_with_open": len(ds) / (best_open + best_read)})  # fmt: skip
        print(f"{form:16s} {rows[-1]['fps']:.0f} frames/s", flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description="Recordings: recall through bags and TUM folders, bag read speed.")
    p.add_argument("world", type=Path, help="a vpr-sim world with day and night forward traversals (unseen seed)")
    p.add_argument("--out", type=Path, default=Path("bench/recordings.md"), help="markdown results")
    p.add_argument("--read-frames", type=int, default=300, help="frames in each read-speed bag")
    p.add_argument("--work", type=Path, default=None, help="folder for the recordings (default: a temporary one)")
    p.add_argument("--progress", action="store_true", help="progress bars")
    args = p.parse_args()

    ds = open_dataset(args.world)
    seed = ds.info.get("seed") if isinstance(ds, SimDataset) else None
    if seed in TRAINING_SEEDS:
        raise SystemExit(f"seed {seed} trained or calibrated a shipped model: use another")
    seg = Segmenter(default_segmenter_path(), threads=1)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        paths = write_recordings(args.world, work)
        recall = recall_rows(paths, work, seg, args.progress)
        speed = read_rows(args.read_frames, work)
    minutes = (time.time() - t0) / 60

    lines = [
        *head(
            "Recordings (`bench/recordings.py`)", f"python bench/recordings.py {args.world} --out {args.out}", minutes
        ),
        f"World: `{args.world.name}` (`vpr-sim`, seed {seed}; no shipped model was trained or calibrated on it). "
        f"Model `{Path(default_model_path()).name}`, segmenter `{seg.info.model_id}`.",
        "",
        "## A night recording against a day recording's map (pose truth, 5 m)",
        "",
        "Map: the day traversal as a recording (places of 5 m of camera path from its poses); queries: the "
        "night traversal. RGB-D only: both labelled by the shipped segmenter. `tum`: depth at TUM's 5000 units a "
        "metre, which hold 13.1 m (the street beyond is no reading); `tum-mm`: the same folder layout with "
        "millimetre depth (`--depth-scale 1000`).",
        "",
        "| recording | mode | map frames | queries | R@1 | R@5 | R@100%P | pose m | loc 1m10° |",
        "|---|---|---|---|---|---|---|---|---|",
        *(
            f"| {r['format']} | {r['mode']} | {r['map']} | {r['queries']} | {fmt(r['recall@1'])} | "
            f"{fmt(r['recall@5'])} | {fmt(r['recall@100%precision'])} | {fmt(r['pose_error_m_median'])} | "
            f"{fmt(r['localised@1m10deg'])} |"
            for r in recall
        ),
        "",
        f"## Reading bags of {args.read_frames} frames of 640x480 colour (rgb8) + depth (16UC1), one core",
        "",
        "From the page cache (the bags were just written); the best of three passes.",
        "",
        "| bag | frames | size MB | open s | frames/s | frames/s with the open |",
        "|---|---|---|---|---|---|",
        *(
            f"| {r['format']} | {r['frames']} | {r['mb']:.0f} | {r['open_s']:.2f} | {r['fps']:.0f} | "
            f"{r['fps_with_open']:.0f} |"
            for r in speed
        ),
        "",
    ]
    publish("\n".join(lines), args.out, {"seed": seed, "recall": recall, "read": speed})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
