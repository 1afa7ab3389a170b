"""Reader of the X-View AirSim dataset (Gawel et al., "X-View", RA-L 2018).

Layout (one folder, one flight; every camera is a sub-folder of ``RGB/``)::

    RGB/<cam>/rgb_N.png                          8-bit colour, 1024x576 (BGRA also accepted, alpha dropped)
    Depth/<cam>/depth_N.png                      8-bit, 1 channel; metres = value * 100 / 256; 0 = no reading
    GT/LABELS/<cam>/segmentation_label_N.png     8-bit, 3 (or 4) channels with the class id in PNG channel R
                                                 (index 2 in OpenCV's BGR), or 1 channel holding the id
    waypoints_<cam>.csv | waypoints*.csv         rows ``x,y,z,qw,qx,qy,qz``, row N (from 0) is frame N

Frames are ordered by N numerically (``rgb_10`` after ``rgb_9``). Classes map to ours by
``AIRSIM_TO_OURS``. The sequence is the folder name; the condition is ``""`` (the dataset has one).

Waypoints: camera ``<cam>`` uses ``waypoints_<cam>.csv`` if it exists; otherwise the one
``waypoints*.csv`` of the folder that is not another camera's ``waypoints_<other>.csv`` (several
candidates are an error listing them, none is a ``FileNotFoundError``). A first line that is not all
numbers is a header and skipped; blank lines are skipped; every other line must be exactly 7 numbers
(``ValueError`` with the file and line number otherwise). A file may have more rows than frames, not
fewer.

Pose. A waypoint is the camera *body* frame B in the world W: position ``t = (x, y, z)`` and the unit
quaternion ``q = (qw, qx, qy, qz)`` (Hamilton, body-to-world: ``p_W = R(q) p_B + t``), body axes x
forward, y left, z up, world z up. X-View's ``camera_to_image_rotation``
``C = [[0,-1,0],[0,0,-1],[1,0,0]]`` maps body coordinates to image (optical) coordinates,
``p_O = C p_B``, for the optical frame O of OpenCV (x right, y down, z forward). So the optical axes in
body coordinates are the columns of ``R_BO = C^T = [[0,0,1],[-1,0,0],[0,-1,0]]``: optical x (right) =
body -y, optical y (down) = body -z, optical z (forward) = body +x. The camera-to-world pose of the
optical frame, which ``Frame.pose`` holds, is::

    T_WO = [[R(q) @ R_BO, t],
            [0 0 0,       1]]

With the identity quaternion the optical axis (third column) is world +x and the image x axis (first
column) world -y.

Intrinsics: fx = fy = 512, cx = 512, cy = 288 at 1024x576; for another image size each is scaled by the
ratio of widths (fx, cx) or heights (fy, cy).

Places (``place_spacing`` metres, 10 as in the paper): the reference trajectory is camera ``forward``
if present, else the first camera by name; its waypoint positions in frame order are binned with
``bin_by_distance(..., vertical_axis=2)``, and every other camera's frames take the place of the
horizontally nearest reference position (``assign_places(..., vertical_axis=2)``). The downward camera
flying 30 m higher therefore gets the labels of the forward camera below it, ignoring the offset in z,
as the paper does.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpr.runtime.classes import AIRSIM_TO_OURS, lookup_table
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.runtime.places import assign_places, bin_by_distance
from vpr.runtime.readers.base import Dataset, FrameRecord, LabelledImages, parse_numbers

FORMAT_NAME = "xview-airsim"
BASE_SIZE: tuple[int, int] = (1024, 576)
BASE_INTRINSICS = Intrinsics(512.0, 512.0, 512.0, 288.0)
DEPTH_METRES_PER_UNIT = 100.0 / 256.0
VERTICAL_AXIS = 2
#: X-View's camera_to_image_rotation: body (x forward, y left, z up) -> optical (x right, y down, z forward).
CAMERA_TO_IMAGE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
#: The optical axes in body coordinates (columns): R_BO = C^T.
OPTICAL_IN_BODY = CAMERA_TO_IMAGE.T
_RGB_NAME = re.compile(r"^rgb_(\d+)\.png$")
#: Colour 8-bit BGR(A); labels 8-bit, 1, 3 or 4 channels; depth 8-bit, 1 channel.
IMAGES = LabelledImages("AirSim", (3, 4), (8, (1, 3, 4)), (8, (1,)), DEPTH_METRES_PER_UNIT, BASE_INTRINSICS, BASE_SIZE)


@functools.cache
def _label_table() -> np.ndarray:
    return lookup_table(AIRSIM_TO_OURS)


def quaternion_to_matrix(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """(3, 3) rotation of a Hamilton quaternion (normalised first). ``ValueError`` for a zero quaternion."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not norm > 1e-9:
        raise ValueError(f"quaternion {tuple(q)} has no direction (norm {norm})")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def waypoint_pose(waypoint: tuple[float, ...]) -> np.ndarray:
    """``(x, y, z, qw, qx, qy, qz)`` of the body frame -> (4, 4) camera-to-world of the optical frame."""
    assert len(waypoint) == 7, waypoint
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(*waypoint[3:]) @ OPTICAL_IN_BODY
    pose[:3, 3] = waypoint[:3]
    return pose


def read_waypoints(path: Path) -> list[tuple[float, ...]]:
    """Rows ``x,y,z,qw,qx,qy,qz`` of a waypoints file (optional header line, blank lines skipped)."""
    rows: list[tuple[float, ...]] = []
    first = True
    for line_no, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        fields = [f.strip() for f in line.split(",")]
        if first:
            first = False
            if not all(_is_number(f) for f in fields):
                continue  # a header line
        rows.append(parse_numbers(fields, 7, f"waypoints file {path}, line {line_no} (x,y,z,qw,qx,qy,qz)"))
    if not rows:
        raise ValueError(f"waypoints file {path} has no rows x,y,z,qw,qx,qy,qz")
    return rows


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def waypoints_file(root: Path, camera: str, cameras: list[str]) -> Path:
    """The waypoints file of ``camera`` (see the module docstring for the rule)."""
    own = root / f"waypoints_{camera}.csv"
    if own.is_file():
        return own
    others = {f"waypoints_{c}.csv" for c in cameras if c != camera}
    candidates = sorted(p for p in root.glob("waypoints*.csv") if p.is_file() and p.name not in others)
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        raise FileNotFoundError(
            f"no waypoints for AirSim camera {camera!r}: looked for {own.name} or a single waypoints*.csv in {root}"
        )
    raise ValueError(
        f"several waypoints files in {root} and none named {own.name} for camera {camera!r}: "
        f"{', '.join(p.name for p in candidates)}; rename the right one to {own.name}"
    )


@dataclass(frozen=True)
class _CameraFrames:
    name: str
    indices: list[int]
    stems: list[str]  # the N of the file names as written (``rgb_007.png`` -> ``"007"``)
    waypoints: list[tuple[float, ...]]


class AirsimDataset(Dataset):
    """Frames of an X-View AirSim folder; records ordered by camera, then frame number."""

    format_name = FORMAT_NAME

    def __init__(self, root: str | Path, place_spacing: float = 10.0) -> None:
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"AirSim folder not found: {root}")
        if not place_spacing > 0:
            raise ValueError(f"place_spacing must be positive metres, got {place_spacing}")
        self.place_spacing = float(place_spacing)
        rgb_root = root / "RGB"
        cameras = sorted(p.name for p in rgb_root.iterdir() if p.is_dir()) if rgb_root.is_dir() else []
        if not cameras:
            raise FileNotFoundError(f"no AirSim cameras in {root}: looked for folders RGB/<cam>/ holding rgb_N.png")
        parsed: dict[Path, list[tuple[float, ...]]] = {}
        per_camera = [_camera_frames(root, cam, cameras, parsed) for cam in cameras]
        records = []
        for cam, places in zip(per_camera, _places(per_camera, self.place_spacing), strict=True):
            records.extend(_records(root, cam, places))
        super().__init__(root, records)

    def load(self, record: FrameRecord) -> Frame:
        return IMAGES.load(record, _label_ids)


def _label_ids(raw: np.ndarray) -> np.ndarray:
    """Our class ids of an AirSim label image: the id in PNG channel R (index 2 in BGR), or the one channel."""
    return _label_table()[raw if raw.ndim == 2 else raw[:, :, 2]]


def _camera_frames(
    root: Path, cam: str, cameras: list[str], parsed: dict[Path, list[tuple[float, ...]]]
) -> _CameraFrames:
    """Camera ``cam``'s frame numbers and waypoints; ``parsed`` caches the waypoint files read."""
    rgb_root = root / "RGB"
    for folder in (root / "Depth" / cam, root / "GT" / "LABELS" / cam):
        if not folder.is_dir():
            raise FileNotFoundError(
                f"AirSim folder not found: {folder} (every camera of RGB/ needs its depth and labels)"
            )
    found = sorted((int(m.group(1)), m.group(1)) for p in (rgb_root / cam).iterdir() if (m := _RGB_NAME.match(p.name)))
    indices = [n for n, _ in found]
    if len(set(indices)) != len(indices):
        raise ValueError(f"AirSim camera folder {rgb_root / cam} has two rgb_N.png of the same N")
    if not indices:
        raise ValueError(f"AirSim camera folder {rgb_root / cam} holds no rgb_N.png images")
    path = waypoints_file(root, cam, cameras)
    if path not in parsed:
        parsed[path] = read_waypoints(path)
    rows = parsed[path]
    if indices[-1] >= len(rows):
        raise ValueError(
            f"waypoints file {path} has {len(rows)} rows, but camera {cam!r} has frame "
            f"rgb_{found[-1][1]}.png (row N belongs to frame N, counting from 0)"
        )
    return _CameraFrames(cam, indices, [t for _, t in found], [rows[i] for i in indices])


def _places(per_camera: list[_CameraFrames], spacing: float) -> list[np.ndarray]:
    """Each camera's place ids: the reference camera's positions binned, the others' nearest reference place
    (see the module docstring)."""
    reference = next((c for c in per_camera if c.name == "forward"), per_camera[0])
    ref_positions = np.array([w[:3] for w in reference.waypoints])
    ref_places = bin_by_distance(ref_positions, spacing, vertical_axis=VERTICAL_AXIS)
    places = []
    for cam in per_camera:
        if cam is reference:
            places.append(ref_places)
        else:
            positions = np.array([w[:3] for w in cam.waypoints])
            places.append(assign_places(positions, ref_positions, ref_places, vertical_axis=VERTICAL_AXIS))
    return places


def _records(root: Path, cam: _CameraFrames, places: np.ndarray) -> list[FrameRecord]:
    records = []
    for i, n, waypoint, place in zip(cam.indices, cam.stems, cam.waypoints, places, strict=True):
        rgb = root / "RGB" / cam.name / f"rgb_{n}.png"
        try:
            pose = waypoint_pose(waypoint)
        except ValueError as e:
            raise ValueError(f"waypoint of frame {rgb}: {e}") from None
        meta = FrameMeta(
            source=str(rgb),
            sequence=root.resolve().name,
            condition="",
            camera=cam.name,
            index=i,
            place=int(place),
            position=(waypoint[0], waypoint[1], waypoint[2]),
        )
        records.append(
            FrameRecord(
                meta=meta,
                rgb=rgb,
                depth=root / "Depth" / cam.name / f"depth_{n}.png",
                labels=root / "GT" / "LABELS" / cam.name / f"segmentation_label_{n}.png",
                pose=tuple(float(v) for v in pose.ravel()),
            )
        )
    return records


__all__ = [
    "BASE_INTRINSICS",
    "BASE_SIZE",
    "CAMERA_TO_IMAGE",
    "FORMAT_NAME",
    "OPTICAL_IN_BODY",
    "AirsimDataset",
    "quaternion_to_matrix",
    "read_waypoints",
    "waypoint_pose",
    "waypoints_file",
]
