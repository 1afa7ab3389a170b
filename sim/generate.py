"""Writing a dataset in our format (``docs/formats.md``), in parallel over processes.

``generate_dataset(config, out)`` renders every frame of every traversal and camera and writes the
PNGs, ``manifest.csv`` and ``dataset.json``; it returns the dataset folder. Work is split into chunks
of consecutive frames of one traversal and camera; each worker process builds a traversal's scene once
and renders its chunks. Every frame's pixels depend only on the config and the frame's own
(traversal, camera, index), never on the worker that rendered it, so any number of workers writes the
same bytes.
"""

from __future__ import annotations

import csv
import io
import json
import multiprocessing as mp
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vpr.runtime import THREAD_VARIABLES, code_version
from vpr.runtime.classes import class_table_json
from vpr.runtime.files import atomic_path
from vpr.runtime.readers.sim import COLUMNS, FORMAT_NAME, KNOWN_VERSIONS
from vpr.sim.config import SimConfig, Traversal, camera_key
from vpr.sim.render import Renderer
from vpr.sim.route import VehiclePose, camera_pose, frame_arclengths, vehicle_poses
from vpr.sim.world import build_world

CHUNK = 16  # frames per work unit
PNG = [cv2.IMWRITE_PNG_COMPRESSION, 3]


@dataclass(frozen=True)
class _Job:
    config: SimConfig
    traversal: Traversal
    camera: str
    start: int
    stop: int
    out: str
    engine: str


def generate_dataset(
    config: SimConfig,
    out: Path,
    workers: int | None = None,
    engine: str = "embree",
    progress: bool = True,
) -> Path:
    """Render the dataset ``config`` describes into ``out``; returns ``out``.

    ``out`` must be empty, absent, or a dataset this function wrote before (which is then replaced).
    ``workers`` defaults to the number of cores; 1 renders in this process.
    """
    out = Path(out)
    _prepare_output(out)
    traversals = config.traversals()
    n = config.frames_per_traversal
    jobs = [
        _Job(config, tr, cam, start, min(start + CHUNK, n), str(out), engine)
        for tr in traversals
        for cam in config.cameras
        for start in range(0, n, CHUNK)
    ]
    _write_json(out / "dataset.json", _dataset_json(config, complete=False))
    workers = workers or os.cpu_count() or 1
    rows: list[dict[str, str]] = []
    bar = tqdm(total=config.num_frames, desc="rendering", unit="frame", disable=not progress)
    if workers == 1:
        for job in jobs:
            rows.extend(_render_job(job))
            bar.update(job.stop - job.start)
    else:
        with _one_thread_per_worker(), mp.get_context("spawn").Pool(workers, initializer=_init_worker) as pool:
            for chunk in pool.imap_unordered(_render_job, jobs):
                rows.extend(chunk)
                bar.update(len(chunk))
    bar.close()
    rows.sort(key=lambda r: (r["sequence"], camera_key(r["camera"]), int(r["index"])))
    _write_manifest(out / "manifest.csv", rows)
    _write_json(out / "dataset.json", _dataset_json(config, complete=True))
    return out


@contextmanager
def _one_thread_per_worker() -> Iterator[None]:
    """Workers are started with their math libraries on one thread each: the processes already use
    every core, and BLAS threads on top of them oversubscribe it."""
    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    os.environ.update(dict.fromkeys(THREAD_VARIABLES, "1"))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker() -> None:
    cv2.setNumThreads(1)


def _prepare_output(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        meta = out / "dataset.json"
        try:
            old = json.loads(meta.read_text())
            ours = old.get("format") == FORMAT_NAME
        except (OSError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise ValueError(f"{out} is not empty and holds no {FORMAT_NAME} dataset: refusing to write into it")
        for seq in old.get("sequences", []):
            name = seq.get("name", "") if isinstance(seq, dict) else ""
            if name and "/" not in name and name not in (".", ".."):
                shutil.rmtree(out / name, ignore_errors=True)
        for f in ("manifest.csv", "contact_sheet.png"):
            (out / f).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def _dataset_json(config: SimConfig, complete: bool) -> dict:
    return {
        "format": FORMAT_NAME,
        "format_version": KNOWN_VERSIONS[-1],
        "generator": f"graphvpr {code_version()}",
        "complete": complete,
        "preset": config.preset,
        "seed": config.seed,
        "image_size": [config.camera.width, config.camera.height],
        "place_spacing": config.place_spacing,
        "num_places": config.num_places,
        "frames_per_traversal": config.frames_per_traversal,
        "classes": class_table_json(),
        "sequences": [_sequence_json(t) for t in config.traversals()],
        "cameras": list(config.cameras),
        "config": config.to_json(),
    }


def _sequence_json(t: Traversal) -> dict:
    seq = {"name": t.name, "condition": t.condition, "season": t.season}
    if t.lane:
        seq["lane_m"] = t.lane  # metres to the left of the own lane
    return seq


def _write_json(path: Path, obj: dict) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")


def _write_manifest(path: Path, rows: list[dict[str, str]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())


@lru_cache(maxsize=1)
def _renderer(config: SimConfig, traversal: Traversal, engine: str) -> tuple[Renderer, list[VehiclePose]]:
    """The renderer and vehicle poses of one traversal, kept while a worker renders its chunks."""
    scene = build_world(config, traversal)
    return Renderer(scene, config, traversal, engine), vehicle_poses(scene.route, config, traversal)


def _render_job(job: _Job) -> list[dict[str, str]]:
    config, tr, cam = job.config, job.traversal, job.camera
    renderer, poses = _renderer(config, tr, job.engine)
    s_nom = frame_arclengths(config)
    fx, fy, cx, cy = config.camera.intrinsics()
    base = Path(job.out)
    kinds = ("rgb", "depth", "labels") if config.labels else ("rgb", "depth")
    rel = {kind: f"{tr.name}/{cam}/{kind}" for kind in kinds}
    for r in rel.values():
        (base / r).mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(job.start, job.stop):
        pose = camera_pose(poses[i], cam, config)
        rng = np.random.default_rng([config.seed, 4, tr.index, camera_key(cam), i])
        frame = renderer.render(pose, rng)
        name = f"{i:06d}.png"
        _imwrite(base / rel["rgb"] / name, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        _imwrite(base / rel["depth"] / name, frame.depth_mm)
        if config.labels:
            _imwrite(base / rel["labels"] / name, frame.labels)
        place = int(s_nom[i] // config.place_spacing)
        rows.append(
            {
                "sequence": tr.name,
                "condition": tr.condition,
                "season": tr.season,
                "camera": cam,
                "index": str(i),
                "place": str(place),
                "s": f"{s_nom[i]:.6f}",
                "x": f"{pose[0, 3]:.6f}",
                "y": f"{pose[1, 3]:.6f}",
                "z": f"{pose[2, 3]:.6f}",
                "fx": f"{fx:.6f}",
                "fy": f"{fy:.6f}",
                "cx": f"{cx:.6f}",
                "cy": f"{cy:.6f}",
                "width": str(config.camera.width),
                "height": str(config.camera.height),
                "rgb": f"{rel['rgb']}/{name}",
                "depth": f"{rel['depth']}/{name}",
                "labels": f"{rel['labels']}/{name}" if config.labels else "",
                "pose": " ".join(f"{v:.6f}" for v in pose.reshape(-1)),
            }
        )
    return rows


def _imwrite(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img, PNG):
        raise OSError(f"could not write {path}")
