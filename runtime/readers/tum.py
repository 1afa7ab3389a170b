"""Reader of TUM RGB-D benchmark folders (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM
Systems", IROS 2012), e.g. ``rgbd_dataset_freiburg1_xyz/``.

Layout (one folder, one recording; https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats)::

    rgb.txt            lines ``timestamp filename``, e.g. ``1305031102.175304 rgb/1305031102.175304.png``
    depth.txt          lines ``timestamp filename``, e.g. ``1305031102.160407 depth/1305031102.160407.png``
    groundtruth.txt    lines ``timestamp tx ty tz qx qy qz qw`` (optional: without it no frame has a pose)
    rgb/*.png          8-bit colour, 640x480 (BGRA also accepted, alpha dropped)
    depth/*.png        16-bit, 1 channel, registered to the colour image; metres = value / 5000; 0 = no reading

(Folders in TUM's layout from other sensors often store millimetres: ``depth_scale=1000``, the reader option
``--depth-scale 1000``; 5000, TUM's, is the default. 16 bits at 5000 per metre hold 13.1 m, at 1000 65.5 m.)

File names are relative to the folder. Timestamps are seconds (Unix time). In all three text files a line
starting with ``#`` is a comment and blank lines are skipped; fields are separated by white space. Every
other line must have exactly 2 fields (``rgb.txt``, ``depth.txt``) or 8 numbers (``groundtruth.txt``), and
the timestamps of a file must increase strictly: otherwise ``ValueError`` naming the file and the line.

Association (as TUM's ``associate.py``): every pair of a colour and a depth frame whose stamps differ by
less than ``max_difference`` seconds (0.02 by default) is a candidate; candidates are accepted greedily by
smallest difference, each colour and each depth frame used at most once. A colour frame left without a
depth partner is skipped; ``TumDataset.unpaired`` counts them. So a colour frame gets its nearest depth
frame unless a closer colour frame took that one first.

Pose: ``groundtruth.txt`` gives the position of the colour camera's optical centre and its orientation, a
unit quaternion ``(qx, qy, qz, qw)`` (Hamilton, w last), both relative to the motion-capture world: the
camera-to-world transform ``p_W = R(q) p_C + t``. The camera frame is taken to be the optical frame with
OpenCV's axes (x right, y down, z forward), which is how TUM's own tools back-project the depth
(``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy``) before applying the ground truth: an assumption, as the
format page does not name the axes. So ``Frame.pose = [[R(q), t], [0, 1]]``, with no change of axes. A
frame's pose is the ground truth interpolated at its colour stamp, between the two samples around it:
linearly for the position, by spherical linear interpolation (slerp) for the orientation. A frame before
the first or after the last sample, or between two samples more than ``max_pose_gap`` seconds apart (0.1
by default; a hole where the motion capture lost the camera), has no pose (``pose=None``,
``meta.position=None``). A sample at exactly the frame's stamp is used as it is.

Intrinsics: ``intrinsics=(fx, fy, cx, cy)`` (or an ``Intrinsics``, or the text ``"fx,fy,cx,cy"``) is used
as given, for the images as they are. ``intrinsics="freiburg1"``, ``"freiburg2"``, ``"freiburg3"`` or
``"default"`` picks TUM's published camera (``FREIBURG_INTRINSICS``), which holds at 640x480 and is scaled
by the ratio of widths (fx, cx) and heights (fy, cy) for images of another size. Without ``intrinsics``
the camera is taken from the folder name when it contains ``freiburg1``, ``freiburg2`` or ``freiburg3``
(as TUM's folders are named); otherwise ``ValueError`` naming both ways to give them. Lens distortion is
**not corrected**: TUM publishes small radial and tangential coefficients for the freiburg1 and freiburg2
colour cameras (freiburg3's images come with none) and the depth images are already registered to the
colour ones; the reader ignores distortion.

Metadata: sequence = the folder name; condition ``""`` (one recording, one condition, as AirSim); camera
``"forward"`` (the recording's one camera, named as the single forward camera of our other sources);
``index`` = the colour frame's position in ``rgb.txt`` (0-based, comments and blank lines not counted,
so a skipped unpaired frame leaves a gap); ``place = -1`` (a recording has no place ids);
``position`` = the pose's translation or ``None``; ``stamp`` = the colour timestamp in seconds (a float;
``TumDataset.stamps`` has them all); ``frame_id = None`` (TUM names no sensor frames);
``extra = {"stamp": ..., "depth_stamp": ...}``, the colour and depth timestamps as written in ``rgb.txt``
and ``depth.txt`` (text, kept for the database's entry metadata). Images are listed at construction and
decoded when a frame is loaded, so a missing PNG is reported then.

Writer: ``write_tum(frames, out)`` writes frames (one traversal of one camera, e.g. of our simulator) as
such a folder, for demos and tests (``vpr-data convert DATASET --to tum OUT``): colour and depth with the
same stamps, ``start + k / rate_hz`` (by default 10 Hz from 1000000000.0 s; ``depth_offset`` shifts the
depth stamps), the poses as ``groundtruth.txt``, and nothing else of the frames' metadata (no labels, no
place ids). TUM has no file for the intrinsics: ``rgb.txt``'s header comment states them, and the folder
is read back with ``intrinsics=``/``--intrinsics``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vpr.runtime.files import atomic_path
from vpr.runtime.frame import Frame, Intrinsics
from vpr.runtime.readers.airsim import quaternion_to_matrix
from vpr.runtime.readers.base import (
    RECORDING_CAMERA,
    Dataset,
    FrameRecord,
    bgr_to_rgb,
    check_finite,
    check_positive,
    check_rotation,
    check_same_shape,
    depth_to_metres,
    depth_to_units,
    frame_from_parts,
    frame_where,
    parse_numbers,
    read_image,
    recording_meta,
    same_camera,
    scaled_intrinsics,
)

FORMAT_NAME = "tum-rgbd"
RGB_LIST = "rgb.txt"
DEPTH_LIST = "depth.txt"
GROUNDTRUTH = "groundtruth.txt"
#: The size TUM's published intrinsics hold at (width, height).
BASE_SIZE: tuple[int, int] = (640, 480)
#: TUM's depth PNGs: a value of 5000 is one metre.
DEPTH_UNITS_PER_METRE = 5000.0
#: TUM's published colour intrinsics (fx, fy, cx, cy) at 640x480, by camera name.
FREIBURG_INTRINSICS: dict[str, Intrinsics] = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6),
    "default": Intrinsics(525.0, 525.0, 319.5, 239.5),
}
CAMERA = RECORDING_CAMERA
_FOLDER_CAMERA = re.compile(r"freiburg([123])(?!\d)")


@dataclass(frozen=True)
class TumOptions:
    """How a TUM folder is read: the association limit and the largest ground-truth gap to interpolate
    across, both in seconds (see the module docstring)."""

    max_difference: float = 0.02
    max_pose_gap: float = 0.1
    depth_scale: float = DEPTH_UNITS_PER_METRE  # depth PNG units per metre

    def __post_init__(self) -> None:
        for name in ("max_difference", "max_pose_gap"):
            check_positive(name, getattr(self, name), "seconds")
        check_positive("depth_scale", self.depth_scale, "depth units per metre")


@dataclass(frozen=True)
class CameraModel:
    """The intrinsics a TUM folder is read with: ``base_size`` is the image size they hold at (they are
    scaled for another size), or ``None`` for intrinsics given as numbers, used as they are.
    ``origin`` says where they came from (``"freiburg1"``, ``"freiburg1 (from the folder name)"``, ``"given"``)."""

    intrinsics: Intrinsics
    base_size: tuple[int, int] | None
    origin: str

    def for_size(self, size: tuple[int, int]) -> Intrinsics:
        """The intrinsics for an image of ``size`` (width, height)."""
        if self.base_size is None:
            return self.intrinsics
        return scaled_intrinsics(self.intrinsics, self.base_size, size)


@dataclass(frozen=True)
class StampedFile:
    """One line of ``rgb.txt`` / ``depth.txt``: the stamp as a number and as written, the file, the line."""

    stamp: float
    text: str
    path: Path
    line: int


def _names() -> str:
    return ", ".join(FREIBURG_INTRINSICS)


def camera_model(intrinsics: str | Sequence[float] | Intrinsics | None, folder: str) -> CameraModel:
    """Resolve the ``intrinsics`` option (see the module docstring) for the folder named ``folder``."""
    if intrinsics is None:
        m = _FOLDER_CAMERA.search(folder)
        if m is None:
            raise ValueError(
                f"no intrinsics for the TUM folder {folder!r}: its name holds none of freiburg1, freiburg2, "
                f"freiburg3; give intrinsics=(fx, fy, cx, cy) or a TUM camera by name "
                f"(one of {_names()}; on the command line --intrinsics fx,fy,cx,cy or --intrinsics NAME)"
            )
        name = f"freiburg{m.group(1)}"
        return CameraModel(FREIBURG_INTRINSICS[name], BASE_SIZE, f"{name} (from the folder name)")
    if isinstance(intrinsics, Intrinsics):
        return CameraModel(intrinsics, None, "given")
    if isinstance(intrinsics, str):
        key = intrinsics.strip().lower()
        if key in FREIBURG_INTRINSICS:
            return CameraModel(FREIBURG_INTRINSICS[key], BASE_SIZE, key)
        if "," not in key:
            raise ValueError(f"unknown TUM camera {intrinsics!r}; valid: {_names()}, or four numbers fx,fy,cx,cy")
        fields: Sequence[object] = [f.strip() for f in key.split(",")]
    else:
        fields = list(intrinsics)
    where = f"intrinsics {intrinsics!r} (fx, fy, cx, cy, or a TUM camera: {_names()})"
    values = parse_numbers([str(f) for f in fields], 4, where)
    try:
        return CameraModel(Intrinsics(*values), None, "given")
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


def _data_lines(path: Path) -> list[tuple[int, list[str]]]:
    """``(line number, fields)`` of the lines of ``path`` that are neither blank nor ``#`` comments."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"TUM list {path} is not text") from None
    out = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        out.append((line_no, stripped.split()))
    return out


def _check_increasing(path: Path, line_no: int, stamp: float, previous: tuple[int, float] | None) -> None:
    if previous is not None and not stamp > previous[1]:
        word = "repeats" if stamp == previous[1] else "is earlier than"
        raise ValueError(
            f"{path}, line {line_no}: timestamp {stamp!r} {word} the one of line {previous[0]} "
            f"({previous[1]!r}); the timestamps of a TUM list must increase"
        )


def read_stamped_list(path: Path, root: Path) -> list[StampedFile]:
    """The lines ``timestamp filename`` of ``rgb.txt`` or ``depth.txt`` (file names relative to ``root``)."""
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: a TUM RGB-D folder has {RGB_LIST} and {DEPTH_LIST} (lines 'timestamp filename')"
        )
    out: list[StampedFile] = []
    previous: tuple[int, float] | None = None
    for line_no, fields in _data_lines(path):
        where = f"{path}, line {line_no}"
        if len(fields) != 2:
            raise ValueError(f"{where}: expected 2 fields 'timestamp filename', found {len(fields)}")
        (stamp,) = parse_numbers(fields[:1], 1, f"{where} (timestamp filename)")
        _check_increasing(path, line_no, stamp, previous)
        previous = (line_no, stamp)
        out.append(StampedFile(stamp, fields[0], root / fields[1], line_no))
    if not out:
        raise ValueError(f"TUM list {path} has no lines 'timestamp filename'")
    return out


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``groundtruth.txt`` -> stamps ``(N,)`` and rows ``(N, 7)`` ``tx ty tz qx qy qz qw`` (float64), the
    quaternions normalised."""
    stamps: list[float] = []
    rows: list[tuple[float, ...]] = []
    previous: tuple[int, float] | None = None
    for line_no, fields in _data_lines(path):
        where = f"{path}, line {line_no}"
        values = parse_numbers(fields, 8, f"{where} (timestamp tx ty tz qx qy qz qw)")
        _check_increasing(path, line_no, values[0], previous)
        previous = (line_no, values[0])
        q = np.array(values[4:])
        norm = float(np.linalg.norm(q))
        if not norm > 1e-9:
            raise ValueError(f"{where}: the quaternion qx qy qz qw {values[4:]} has no direction")
        stamps.append(values[0])
        rows.append((*values[1:4], *(q / norm)))
    if not stamps:
        raise ValueError(f"{path} has no lines 'timestamp tx ty tz qx qy qz qw'")
    return np.array(stamps, dtype=np.float64), np.array(rows, dtype=np.float64)


def associate(first: np.ndarray, second: np.ndarray, max_difference: float) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` of indices into two ascending stamp arrays, as TUM's ``associate.py``: candidates
    differ by less than ``max_difference``, accepted greedily by smallest difference (ties: lower ``i``, then
    lower ``j``), each index used at most once. Returned sorted by ``i``."""
    lo = np.searchsorted(second, first - max_difference, side="left")
    hi = np.searchsorted(second, first + max_difference, side="right")
    candidates = []
    for i, (a, start, stop) in enumerate(zip(first.tolist(), lo.tolist(), hi.tolist(), strict=True)):
        for j in range(start, stop):
            diff = abs(a - float(second[j]))
            if diff < max_difference:
                candidates.append((diff, i, j))
    candidates.sort()
    used_first: set[int] = set()
    used_second: set[int] = set()
    pairs = []
    for _, i, j in candidates:
        if i in used_first or j in used_second:
            continue
        used_first.add(i)
        used_second.add(j)
        pairs.append((i, j))
    return sorted(pairs)


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (any fixed component order) at ``u`` in [0, 1],
    along the shorter arc; a unit quaternion."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:  # q and -q are the same rotation: take the shorter way
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly the same: linear interpolation is exact to rounding
        q = q0 + u * (q1 - q0)
    else:
        theta = math.acos(min(dot, 1.0))
        q = (math.sin((1.0 - u) * theta) * q0 + math.sin(u * theta) * q1) / math.sin(theta)
    return q / np.linalg.norm(q)


def tum_pose(row: Sequence[float]) -> np.ndarray:
    """``(tx, ty, tz, qx, qy, qz, qw)`` -> (4, 4) camera-to-world matrix (OpenCV camera axes, see the module
    docstring)."""
    tx, ty, tz, qx, qy, qz, qw = (float(v) for v in row)
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(qw, qx, qy, qz)
    pose[:3, 3] = (tx, ty, tz)
    return pose


def interpolate_pose(stamps: np.ndarray, rows: np.ndarray, t: float, max_gap: float) -> np.ndarray | None:
    """The ground truth ``(stamps, rows)`` (``read_groundtruth``) at time ``t`` as a (4, 4) camera-to-world
    matrix, or ``None`` outside the samples' span or between two samples more than ``max_gap`` apart."""
    k = int(np.searchsorted(stamps, t, side="right"))  # stamps[k - 1] <= t < stamps[k]
    if k == 0:
        return None
    if stamps[k - 1] == t:
        return tum_pose(rows[k - 1])
    if k == len(stamps):
        return None
    t0, t1 = float(stamps[k - 1]), float(stamps[k])
    if t1 - t0 > max_gap:
        return None
    u = (t - t0) / (t1 - t0)
    a, b = rows[k - 1], rows[k]
    position = a[:3] + u * (b[:3] - a[:3])
    return tum_pose((*position, *slerp(a[3:], b[3:], u)))


class TumDataset(Dataset):
    """Frames of a TUM RGB-D folder: colour frames paired with depth, in ``rgb.txt`` order.

    ``intrinsics`` as in the module docstring; ``max_difference`` (seconds) limits the colour-depth
    association, ``max_pose_gap`` (seconds) the ground-truth gap a pose is interpolated across;
    ``depth_scale`` is the depth PNGs' units per metre (TUM's 5000, or 1000 for millimetres).
    ``unpaired`` is the number of colour frames skipped for want of a depth partner, ``camera_model`` the
    intrinsics used, ``has_groundtruth`` whether the folder has a ``groundtruth.txt``.
    """

    format_name = FORMAT_NAME

    def __init__(
        self,
        root: str | Path,
        intrinsics: str | Sequence[float] | Intrinsics | None = None,
        max_difference: float = 0.02,
        max_pose_gap: float = 0.1,
        depth_scale: float = DEPTH_UNITS_PER_METRE,
    ) -> None:
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"TUM RGB-D folder not found: {root}")
        self.options = TumOptions(max_difference=max_difference, max_pose_gap=max_pose_gap, depth_scale=depth_scale)
        sequence = root.resolve().name
        self.camera_model = camera_model(intrinsics, sequence)
        colour = read_stamped_list(root / RGB_LIST, root)
        depth = read_stamped_list(root / DEPTH_LIST, root)
        gt_path = root / GROUNDTRUTH
        self.has_groundtruth = gt_path.is_file()
        groundtruth = read_groundtruth(gt_path) if self.has_groundtruth else None

        pairs = associate(
            np.array([c.stamp for c in colour]), np.array([d.stamp for d in depth]), self.options.max_difference
        )
        self.unpaired = len(colour) - len(pairs)
        records = []
        for i, j in pairs:
            c, d = colour[i], depth[j]
            pose = None
            if groundtruth is not None:
                pose = interpolate_pose(*groundtruth, c.stamp, self.options.max_pose_gap)
            meta = recording_meta(str(c.path), sequence, i, pose, c.stamp, c.text, d.text)
            records.append(
                FrameRecord(
                    meta=meta,
                    rgb=c.path,
                    depth=d.path,
                    pose=None if pose is None else tuple(float(v) for v in pose.ravel()),
                )
            )
        super().__init__(root, records)

    @property
    def stamps(self) -> tuple[float, ...]:
        """The colour timestamps (seconds) of the frames, in record order (follows ``select``/``every``)."""
        return tuple(float(r.meta.extra["stamp"]) for r in self.records)

    def load(self, record: FrameRecord) -> Frame:
        rgb = read_image(record.rgb, what="TUM rgb", bit_depth=8, channels=(3, 4))
        raw_depth = read_image(record.depth, what="TUM depth", bit_depth=16, channels=(1,))
        check_same_shape(("rgb", record.rgb, rgb), ("depth", record.depth, raw_depth))
        depth = depth_to_metres(raw_depth, 1.0 / self.options.depth_scale)
        intrinsics = self.camera_model.for_size((rgb.shape[1], rgb.shape[0]))
        return frame_from_parts(record, bgr_to_rgb(rgb), depth, None, intrinsics)


# -------------------------------------------------------------------------------------------- writer
#: ``write_tum``'s stamps by default: the first frame's (Unix seconds) and the frame rate.
WRITE_START = 1_000_000_000.0
WRITE_RATE_HZ = 10.0
#: The deepest reading a TUM depth PNG holds (65535 / 5000 = 13.107 m).
MAX_DEPTH_M = 65535 / DEPTH_UNITS_PER_METRE


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """A rotation matrix -> the unit quaternion ``(qx, qy, qz, qw)`` (TUM's order) with ``qw >= 0``; the
    inverse of ``tum_pose``'s rotation (Shepperd's method: the largest of the four components first)."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = float(np.trace(r))
    diag = (float(r[0, 0]), float(r[1, 1]), float(r[2, 2]))
    if trace >= max(diag):
        w = math.sqrt(max(1.0 + trace, 0.0)) / 2.0
        q = (
            (r[2, 1] - r[1, 2]) / (4 * w),
            (r[0, 2] - r[2, 0]) / (4 * w),
            (r[1, 0] - r[0, 1]) / (4 * w),
            w,
        )
    else:
        i = int(np.argmax(diag))
        j, k = (i + 1) % 3, (i + 2) % 3
        v = math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 0.0)) / 2.0
        xyz = [0.0, 0.0, 0.0]
        xyz[i] = v
        xyz[j] = (r[j, i] + r[i, j]) / (4 * v)
        xyz[k] = (r[k, i] + r[i, k]) / (4 * v)
        q = (*xyz, (r[k, j] - r[j, k]) / (4 * v))
    out = np.array(q, dtype=np.float64)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0 else out


def _imwrite(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise ValueError(f"could not write {path}")


@dataclass
class _Lists:
    """The lines of ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt`` as ``write_tum`` collects them, and
    the first frame (whose camera every other frame must share)."""

    rgb: list[str] = field(default_factory=list)
    depth: list[str] = field(default_factory=list)
    poses: list[str] = field(default_factory=list)
    first: Frame | None = None


def write_tum(
    frames: Iterable[Frame],
    out: str | Path,
    *,
    start: float = WRITE_START,
    rate_hz: float = WRITE_RATE_HZ,
    depth_offset: float = 0.0,
    depth_scale: float = DEPTH_UNITS_PER_METRE,
) -> Path:
    """Write ``frames`` (one camera: the same image size and intrinsics throughout) as a TUM RGB-D folder
    ``out`` and return it. Frame ``k`` is stamped ``start + k / rate_hz`` seconds (colour; its depth
    ``depth_offset`` later). ``rgb/<stamp>.png``: 8-bit colour; ``depth/<stamp>.png``: 16-bit, 5000 per
    metre (``depth_scale``: TUM's; 1000 stores millimetres, read them with ``depth_scale=1000``), 0 where
    the depth is NaN, not positive or deeper than ``65535 / depth_scale`` (13.107 m at TUM's scale, the
    most the format holds); ``groundtruth.txt``: each frame's camera-to-world pose at its colour stamp (frames
    without a pose have no line; without any pose there is no file). ``rgb.txt``'s header comment names
    the intrinsics, which TUM has no file for.

    ``out`` must not exist or be an empty folder. The folder is written beside it under a temporary name
    and renamed when complete, so an error (``ValueError`` naming the frame) leaves nothing half-written.
    """
    out = Path(out)
    _check_write_options(out, start, rate_hz, depth_offset, depth_scale)
    with atomic_path(out) as tmp:
        (tmp / "rgb").mkdir(parents=True)
        (tmp / "depth").mkdir()
        lists = _write_images(tmp, frames, start, rate_hz, depth_offset, depth_scale)
        if lists.first is None:
            raise ValueError(f"no frames to write to {out}")
        _write_lists(tmp, lists, rate_hz)
        if out.exists():
            out.rmdir()  # an empty folder, replaced by the new one
    return out


def _check_write_options(out: Path, start: float, rate_hz: float, depth_offset: float, depth_scale: float) -> None:
    check_positive("depth_scale", depth_scale, "depth units per metre")
    for name, value in (("start", start), ("rate_hz", rate_hz), ("depth_offset", depth_offset)):
        check_finite(name, value)
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        raise ValueError(f"{out} exists and is not an empty folder; a TUM folder is written into a new one")


def _write_images(
    folder: Path, frames: Iterable[Frame], start: float, rate_hz: float, depth_offset: float, depth_scale: float
) -> _Lists:
    """Write each frame's colour and depth PNGs into ``folder``; the lines of the lists that name them."""
    lists = _Lists()
    for k, frame in enumerate(frames):
        lists.first = same_camera(lists.first, frame, k, "a TUM folder holds")
        stamp = f"{start + k / rate_hz:.6f}"
        depth_stamp = f"{start + k / rate_hz + depth_offset:.6f}"
        _imwrite(folder / "rgb" / f"{stamp}.png", np.ascontiguousarray(frame.rgb[:, :, ::-1]))
        _imwrite(folder / "depth" / f"{depth_stamp}.png", depth_to_units(frame.depth, depth_scale))
        lists.rgb.append(f"{stamp} rgb/{stamp}.png")
        lists.depth.append(f"{depth_stamp} depth/{depth_stamp}.png")
        if frame.pose is not None:
            pose = np.asarray(frame.pose, dtype=np.float64)
            check_rotation(pose, frame_where(k, frame), "; TUM stores a unit quaternion")
            values = (*pose[:3, 3], *rotation_to_quaternion(pose[:3, :3]))
            lists.poses.append(stamp + "".join(f" {v:.9f}" for v in values))
    return lists


def _write_lists(folder: Path, lists: _Lists, rate_hz: float) -> None:
    """``rgb.txt``, ``depth.txt`` and (with any pose) ``groundtruth.txt``, each under a header comment."""
    assert lists.first is not None
    fx, fy, cx, cy = lists.first.intrinsics.as_tuple()
    width, height = lists.first.size
    head = f"# written by write_tum (graphvpr): {len(lists.rgb)} frames at {rate_hz:g} Hz\n"
    intrinsics = (
        f"# intrinsics fx,fy,cx,cy at {width}x{height}: {fx:g},{fy:g},{cx:g},{cy:g} "
        "(not part of the TUM format: give them with --intrinsics)\n"
    )
    files = [
        (RGB_LIST, f"# color images\n{head}{intrinsics}# timestamp filename\n", lists.rgb),
        (DEPTH_LIST, f"# depth maps\n{head}# timestamp filename\n", lists.depth),
        (GROUNDTRUTH, f"# ground truth trajectory\n{head}# timestamp tx ty tz qx qy qz qw\n", lists.poses),
    ]
    for name, header, lines in files:
        if lines:
            (folder / name).write_text(header + "".join(line + "\n" for line in lines), encoding="utf-8")


__all__ = [
    "BASE_SIZE",
    "CAMERA",
    "DEPTH_UNITS_PER_METRE",
    "FORMAT_NAME",
    "FREIBURG_INTRINSICS",
    "MAX_DEPTH_M",
    "WRITE_RATE_HZ",
    "WRITE_START",
    "CameraModel",
    "StampedFile",
    "TumDataset",
    "TumOptions",
    "associate",
    "camera_model",
    "interpolate_pose",
    "read_groundtruth",
    "read_stamped_list",
    "rotation_to_quaternion",
    "slerp",
    "tum_pose",
    "write_tum",
]
