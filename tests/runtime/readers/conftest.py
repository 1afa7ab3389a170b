"""Fixtures of the reader tests: small datasets written into ``tmp_path`` in each documented layout.

The writers follow ``docs/formats.md`` directly (they do not use the readers' constants), so a reader that
drifts from the documented format fails here. The real SYNTHIA frame lives outside the repository, in
``<repo>/../shared/fixtures/synthia`` or ``$VPR_SHARED/fixtures/synthia``; tests that need it skip without it.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[3]


def shared_synthia_dir() -> Path:
    """Where the real SYNTHIA frame is: ``$VPR_SHARED/fixtures/synthia`` or ``<repo>/../shared/...``."""
    env = os.environ.get("VPR_SHARED")
    shared = Path(env) if env else REPO / ".." / "shared"
    return shared / "fixtures" / "synthia"


def imwrite(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 1]), path


def rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def rigid(rotation: np.ndarray, translation: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


# ----------------------------------------------------------------------------------------- our format
SIM_COLUMNS = (
    "sequence,condition,season,camera,index,place,s,x,y,z,fx,fy,cx,cy,width,height,rgb,depth,labels,pose"
).split(",")


@dataclass
class SimFrame:
    sequence: str
    condition: str
    season: str
    camera: str
    index: int
    place: int
    s: float
    position: tuple[float, float, float]
    intrinsics: tuple[float, float, float, float]
    pose: np.ndarray
    rgb: np.ndarray  # RGB order, as the reader must return it
    depth_mm: np.ndarray
    labels: np.ndarray

    @property
    def folder(self) -> str:
        return f"{self.sequence}/{self.camera}"

    def rel(self, kind: str) -> str:
        return f"{self.folder}/{kind}/{self.index:06d}.png"


@dataclass
class SimFixture:
    root: Path
    frames: list[SimFrame] = field(default_factory=list)
    width: int = 8
    height: int = 6


def write_sim_dataset(root: Path) -> SimFixture:
    """Three frames: t00-dawn-spring forward + left (frame 0), t01-night-winter forward (frame 0)."""
    rng = np.random.default_rng(7)
    fx = SimFixture(root)
    w, h = fx.width, fx.height
    specs = [
        ("t00-dawn-spring", "dawn", "spring", "forward", 0, rot_z(0.0), (1.0, 2.0, 1.5)),
        ("t00-dawn-spring", "dawn", "spring", "left", 0, rot_z(90.0), (1.0, 2.0, 1.5)),
        ("t01-night-winter", "night", "winter", "forward", 0, rot_z(10.0), (1.25, 2.5, 1.5)),
    ]
    for k, (seq, cond, season, cam, index, rot, pos) in enumerate(specs):
        depth = rng.integers(1, 60000, size=(h, w), dtype=np.uint16)
        depth[0, 0] = 0
        depth[h - 1, w - 1] = 0
        fx.frames.append(
            SimFrame(
                sequence=seq,
                condition=cond,
                season=season,
                camera=cam,
                index=index,
                place=k % 2,
                s=0.5 * k,
                position=pos,
                intrinsics=(4.0 + k, 4.5, 3.5, 2.5),
                pose=rigid(rot, pos),
                rgb=rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
                depth_mm=depth,
                labels=rng.integers(0, 18, size=(h, w), dtype=np.uint8),
            )
        )
    root.mkdir(parents=True, exist_ok=True)
    info = {
        "cameras": ["forward", "left"],
        "classes": [{"color": [0, 0, 0], "id": 0, "name": "void"}],
        "config": {"route": "test"},
        "format": "graphvpr-sim",
        "format_version": 1,
        "generator": "0.1.0",
        "image_size": [w, h],
        "num_places": 2,
        "place_spacing": 20.0,
        "preset": "tiny",
        "seed": 0,
        "sequences": [
            {"condition": "dawn", "name": "t00-dawn-spring", "season": "spring"},
            {"condition": "night", "name": "t01-night-winter", "season": "winter"},
        ],
    }
    (root / "dataset.json").write_text(json.dumps(info, sort_keys=True, indent=2))
    lines = [",".join(SIM_COLUMNS)]
    for f in fx.frames:
        imwrite(root / f.rel("rgb"), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
        imwrite(root / f.rel("depth"), f.depth_mm)
        imwrite(root / f.rel("labels"), f.labels)
        values = [
            f.sequence,
            f.condition,
            f.season,
            f.camera,
            str(f.index),
            str(f.place),
            f"{f.s:.6f}",
            *(f"{v:.6f}" for v in f.position),
            *(f"{v:.6f}" for v in f.intrinsics),
            str(w),
            str(h),
            f.rel("rgb"),
            f.rel("depth"),
            f.rel("labels"),
            " ".join(f"{v:.6f}" for v in f.pose.ravel()),  # row-major
        ]
        lines.append(",".join(values))
    (root / "manifest.csv").write_text("\n".join(lines) + "\n")
    return fx


@pytest.fixture
def sim_dataset(tmp_path: Path) -> SimFixture:
    return write_sim_dataset(tmp_path / "town")


# ----------------------------------------------------------------------------------------- AirSim
@dataclass
class AirsimFixture:
    root: Path
    frames: int
    width: int
    height: int
    depth: dict[str, list[np.ndarray]] = field(default_factory=dict)  # raw 8-bit values
    labels: dict[str, list[np.ndarray]] = field(default_factory=dict)  # AirSim ids
    rgb: dict[str, list[np.ndarray]] = field(default_factory=dict)  # RGB order


#: Pitch down by 90 degrees (rotation about body y): body x (forward) turns to world -z.
DOWNWARD_QUATERNION = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)


def write_airsim_dataset(root: Path, frames: int = 11, width: int = 64, height: int = 36) -> AirsimFixture:
    """Cameras ``forward`` (z = 2) and ``downward`` (z = 32) flying along world x in 4 m steps."""
    rng = np.random.default_rng(3)
    fx = AirsimFixture(root, frames, width, height)
    for cam, z, quat, header in (
        ("forward", 2.0, (1.0, 0.0, 0.0, 0.0), True),
        ("downward", 32.0, DOWNWARD_QUATERNION, False),
    ):
        fx.depth[cam], fx.labels[cam], fx.rgb[cam] = [], [], []
        for n in range(frames):
            rgb = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
            depth = rng.integers(0, 256, size=(height, width), dtype=np.uint8)
            ids = rng.integers(0, 13, size=(height, width), dtype=np.uint8)
            label_bgr = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
            label_bgr[:, :, 2] = ids  # PNG channel R
            imwrite(root / "RGB" / cam / f"rgb_{n}.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            imwrite(root / "Depth" / cam / f"depth_{n}.png", depth)
            imwrite(root / "GT" / "LABELS" / cam / f"segmentation_label_{n}.png", label_bgr)
            fx.rgb[cam].append(rgb)
            fx.depth[cam].append(depth)
            fx.labels[cam].append(ids)
        rows = ["x,y,z,qw,qx,qy,qz"] if header else []
        rows += [f"{4.0 * n},0.0,{z},{','.join(str(q) for q in quat)}" for n in range(frames)]
        (root / f"waypoints_{cam}.csv").write_text("\n".join(rows) + "\n")
    return fx


@pytest.fixture
def airsim_dataset(tmp_path: Path) -> AirsimFixture:
    return write_airsim_dataset(tmp_path / "airsim_flight")


# ------------------------------------------------------------------------------- SYNTHIA (synthetic)
def column_major_line(matrix: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in matrix.ravel(order="F"))


def write_synthia_sequence(
    folder: Path,
    cameras: tuple[tuple[str, str], ...] = (("Stereo_Left", "Omni_F"), ("Stereo_Right", "Omni_B")),
    frames: int = 3,
    size: tuple[int, int] = (16, 10),
    poses: bool = True,
) -> None:
    """A tiny SYNTHIA-SEQS folder: positions (15 k + side offset, 100 k, 0) with y up, so horizontal arc
    length is 15 m per frame (places 0, 0, 1 at 20 m), while y would make it ~101 m."""
    rng = np.random.default_rng(len(folder.name))
    w, h = size
    for stereo, omni in cameras:
        offset = 0.5 if stereo == "Stereo_Right" else 0.0
        for k in range(frames):
            name = f"{k:06d}"
            imwrite(
                folder / "RGB" / stereo / omni / f"{name}.png",
                rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            )
            depth = rng.integers(0, 5000, (h, w), dtype=np.uint16)
            imwrite(folder / "Depth" / stereo / omni / f"{name}.png", np.dstack([depth] * 3))
            labels = np.zeros((h, w, 3), dtype=np.uint16)
            labels[:, :, 2] = rng.integers(0, 16, (h, w))
            imwrite(folder / "GT" / "LABELS" / stereo / omni / f"{name}.png", labels)
            if poses:
                pose = rigid(rot_z(5.0), (15.0 * k + offset, 100.0 * k, 0.0))
                path = folder / "CameraParams" / stereo / omni / f"{name}.txt"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(column_major_line(pose) + "\n")


@pytest.fixture
def synthia_collection(tmp_path: Path) -> Path:
    """A folder with SYNTHIA-SEQS-01-DAWN (with poses) and SYNTHIA-SEQS-02-NIGHT (without poses)."""
    root = tmp_path / "synthia"
    write_synthia_sequence(root / "SYNTHIA-SEQS-01-DAWN")
    write_synthia_sequence(root / "SYNTHIA-SEQS-02-NIGHT", poses=False)
    return root


# ------------------------------------------------------------------------------ SYNTHIA (real frame)
#: A camera-to-world matrix whose transpose differs (rotation about z by 30 degrees, translation).
REAL_POSE = rigid(rot_z(30.0), (12.5, -3.25, 40.0))


@dataclass
class RealSynthia:
    root: Path  # the copied SYNTHIA-SEQS-05-SPRING folder
    rgb: Path
    labels: Path
    depth: Path
    pose_file: Path
    depth_cm: np.ndarray
    pose: np.ndarray


@pytest.fixture
def real_synthia(tmp_path: Path) -> RealSynthia:
    """The real frame copied into ``tmp_path``, plus a written Depth PNG and CameraParams file."""
    src = shared_synthia_dir() / "SYNTHIA-SEQS-05-SPRING"
    rel_rgb = Path("RGB/Stereo_Left/Omni_F/000000.png")
    rel_labels = Path("GT/LABELS/Stereo_Left/Omni_F/000000.png")
    if not ((src / rel_rgb).is_file() and (src / rel_labels).is_file()):
        pytest.skip(f"the real SYNTHIA frame is not available at {src} (set VPR_SHARED to the shared folder)")
    root = tmp_path / "SYNTHIA-SEQS-05-SPRING"
    for rel in (rel_rgb, rel_labels):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / rel, root / rel)  # copyfile: no read-only mode bits carried over
    rng = np.random.default_rng(11)
    depth_cm = rng.integers(1, 65535, size=(760, 1280), dtype=np.uint16)
    depth_cm[:10, :10] = 0
    depth = root / "Depth/Stereo_Left/Omni_F/000000.png"
    imwrite(depth, np.dstack([depth_cm] * 3))
    pose_file = root / "CameraParams/Stereo_Left/Omni_F/000000.txt"
    pose_file.parent.mkdir(parents=True)
    pose_file.write_text(column_major_line(REAL_POSE) + "\n")
    return RealSynthia(root, root / rel_rgb, root / rel_labels, depth, pose_file, depth_cm, REAL_POSE)
