"""Reader of SYNTHIA-SEQS (Ros et al., CVPR 2016), one sequence folder or a folder holding several.

Layout of one sequence folder, e.g. ``SYNTHIA-SEQS-05-SPRING/``, per camera ``<stereo>/<omni>`` with
``<stereo>`` in ``Stereo_Left, Stereo_Right`` and ``<omni>`` in ``Omni_F, Omni_B, Omni_L, Omni_R``::

    RGB/<stereo>/<omni>/NNNNNN.png          8-bit, 3 channels
    Depth/<stereo>/<omni>/NNNNNN.png        16-bit, depth in centimetres in every channel (channel 0 is read)
    GT/LABELS/<stereo>/<omni>/NNNNNN.png    16-bit, 3 channels; PNG R (index 2 in OpenCV's BGR) = class id
    CameraParams/<stereo>/<omni>/NNNNNN.txt 16 numbers, the 4x4 camera-to-world matrix, column-major

Names: camera ``Omni_F`` -> ``forward``, ``Omni_L`` -> ``left``, ``Omni_B`` -> ``back``, ``Omni_R`` ->
``right``; a ``Stereo_Right`` camera gets the prefix ``right-`` (``right-forward``). The sequence is the
folder name, the condition its last ``-`` suffix lower-cased (``SYNTHIA-SEQS-05-SPRING`` -> ``spring``,
``...-SOFTRAIN`` -> ``softrain``; ``""`` for a folder not named ``SYNTHIA-SEQS-NN-<CONDITION>``).

Pixels: labels -> our ids via ``lookup_table(SYNTHIA_TO_OURS)`` (an 8-bit label image is an error: the
dataset's labels are 16-bit, and an 8-bit copy has lost them); depth centimetres -> metres, 0 -> NaN.
Depth is required by this project: a missing ``Depth`` folder is reported when the dataset is opened, a
missing depth file when its frame is loaded.

Intrinsics: f = 532.740352, cx = 640, cy = 380 for every camera at 1280x760. For an image of another
size (a resized copy) all four are scaled by the ratio of widths (fx, cx) and heights (fy, cy).

Pose: read from ``CameraParams`` (column-major, translation = numbers 12, 13, 14) and **passed through
as the dataset gives it**: SYNTHIA's camera axes are its own (Unity's, X-View applies a y/z flip to
them), not the OpenCV axes ``Frame`` documents; a consumer that needs OpenCV axes must convert. A pose
file that is not 16 numbers, or whose last row is not ``0 0 0 1``, is an error; a sequence (or frame)
without pose files still loads, with ``pose=None`` and ``place=-1``.

Places (``place_spacing`` metres, 20 as in the paper): positions are the pose translations. The
reference trajectory is the first sequence by name that has poses, its camera ``forward`` (else its
first camera by name that has poses), frames in index order, binned by horizontal arc length with
``bin_by_distance(..., vertical_axis=1)``; every other frame takes the place of the horizontally
nearest reference position (``assign_places(..., vertical_axis=1)``). Assumption: world y is up (Unity's
convention); SYNTHIA does not document its world frame. The reference is chosen among all cameras of the
folder, whatever ``cameras`` selects, so the places do not depend on the selection.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpr.runtime.classes import SYNTHIA_TO_OURS, lookup_table
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.runtime.places import assign_places, bin_by_distance
from vpr.runtime.readers.base import Dataset, FrameRecord, LabelledImages, parse_numbers

FORMAT_NAME = "synthia-seqs"
STEREO_PREFIXES: dict[str, str] = {"Stereo_Left": "", "Stereo_Right": "right-"}
OMNI_NAMES: dict[str, str] = {"Omni_F": "forward", "Omni_L": "left", "Omni_B": "back", "Omni_R": "right"}
BASE_SIZE: tuple[int, int] = (1280, 760)
BASE_INTRINSICS = Intrinsics(532.740352, 532.740352, 640.0, 380.0)
VERTICAL_AXIS = 1  # Unity: y up (an assumption, see the module docstring)
#: Colour 8-bit BGR; labels 16-bit BGR, the class id in R; depth 16-bit centimetres, channel 0 read.
IMAGES = LabelledImages("SYNTHIA", (3,), (16, (3,)), (16, (1, 3, 4)), 0.01, BASE_INTRINSICS, BASE_SIZE)
_SEQUENCE_NAME = re.compile(r"^SYNTHIA-SEQS-\d+-(?P<condition>[A-Za-z0-9_]+)$")


@functools.cache
def _label_table() -> np.ndarray:
    return lookup_table(SYNTHIA_TO_OURS)


def camera_name(stereo: str, omni: str) -> str:
    """``("Stereo_Right", "Omni_F")`` -> ``"right-forward"``; ``ValueError`` for unknown folder names."""
    if stereo not in STEREO_PREFIXES:
        known = ", ".join(STEREO_PREFIXES)
        raise ValueError(f"unknown SYNTHIA stereo folder {stereo!r}; expected one of {known}")
    if omni not in OMNI_NAMES:
        raise ValueError(f"unknown SYNTHIA camera folder {omni!r}; expected one of {', '.join(OMNI_NAMES)}")
    return STEREO_PREFIXES[stereo] + OMNI_NAMES[omni]


def condition_of(sequence: str) -> str:
    """``"SYNTHIA-SEQS-05-SPRING"`` -> ``"spring"``; ``""`` for a name of another form."""
    m = _SEQUENCE_NAME.match(sequence)
    return m.group("condition").lower() if m else ""


def camera_folders(sequence_dir: Path) -> list[tuple[str, str]]:
    """The ``(stereo, omni)`` camera folders under ``RGB/``, sorted."""
    rgb = sequence_dir / "RGB"
    if not rgb.is_dir():
        return []
    return sorted((p.parent.name, p.name) for p in rgb.glob("Stereo_*/Omni_*") if p.is_dir())


def is_sequence(folder: Path) -> bool:
    """True if ``folder`` has the ``RGB/Stereo_*/Omni_*`` folders of a SYNTHIA sequence."""
    return bool(camera_folders(folder))


def find_sequences(root: Path) -> list[Path]:
    """``root`` itself if it is a sequence, else its ``SYNTHIA-SEQS-*`` sub-folders that are, by name."""
    if is_sequence(root):
        return [root]
    found = [p for p in root.glob("SYNTHIA-SEQS-*") if p.is_dir() and is_sequence(p)]
    return sorted(found, key=lambda p: p.name)


def read_pose_file(path: Path) -> np.ndarray:
    """A ``CameraParams`` file: 16 numbers (whitespace- or comma-separated), the camera-to-world matrix in
    column-major order. Returns (4, 4) float64."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"SYNTHIA pose file {path} is not text") from None
    where = f"SYNTHIA pose file {path} (one line of 16 numbers, a column-major 4x4 matrix)"
    numbers = parse_numbers(text.replace(",", " ").split(), 16, where)
    matrix = np.array(numbers, dtype=np.float64).reshape(4, 4, order="F")
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(
            f"{where}: numbers 4, 8, 12, 16 (the last row) must be 0 0 0 1, found {' '.join(map(str, matrix[3]))}"
        )
    return matrix


@dataclass(frozen=True)
class _Camera:
    sequence_dir: Path
    stereo: str
    omni: str
    name: str

    @property
    def sequence(self) -> str:
        return self.sequence_dir.name

    def folder(self, kind: str) -> Path:
        return self.sequence_dir / kind / self.stereo / self.omni

    @functools.cached_property
    def stems(self) -> dict[int, str]:
        """Frame number -> file name stem (``NNNNNN``) of the RGB images, ascending by number."""
        out: dict[int, str] = {}
        for path in sorted(self.folder("RGB").glob("*.png")):
            if not path.stem.isdigit():
                continue
            k = int(path.stem)
            if k in out:
                raise ValueError(f"two RGB images of frame {k} in {path.parent}: {out[k]}.png and {path.name}")
            out[k] = path.stem
        return dict(sorted(out.items()))

    def indices(self) -> list[int]:
        """Frame numbers of the RGB images, ascending."""
        return list(self.stems)

    def pose_path(self, index: int) -> Path:
        return self.folder("CameraParams") / f"{self.stems[index]}.txt"

    def image_path(self, kind: str, index: int) -> Path:
        return self.folder(kind) / f"{self.stems[index]}.png"


class SynthiaDataset(Dataset):
    """Frames of one SYNTHIA-SEQS sequence folder, or of every ``SYNTHIA-SEQS-*`` folder inside ``root``.

    ``cameras`` keeps only those camera names (``forward``, ``right-back``, ...); ``place_spacing`` is the
    length of a place in metres. Records are ordered by sequence, camera, frame index.
    """

    format_name = FORMAT_NAME

    def __init__(
        self,
        root: str | Path,
        cameras: Collection[str] | None = None,
        place_spacing: float = 20.0,
    ) -> None:
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"SYNTHIA folder not found: {root}")
        if not place_spacing > 0:
            raise ValueError(f"place_spacing must be positive metres, got {place_spacing}")
        sequences = find_sequences(root)
        if not sequences:
            raise FileNotFoundError(
                f"no SYNTHIA-SEQS sequence in {root}: looked for RGB/Stereo_*/Omni_* in it and in its "
                "SYNTHIA-SEQS-* sub-folders"
            )
        all_cams = [
            _Camera(seq, stereo, omni, camera_name(stereo, omni))
            for seq in sequences
            for stereo, omni in camera_folders(seq)
        ]
        selected = _select(all_cams, cameras, root)
        self.place_spacing = float(place_spacing)
        poses: dict[Path, np.ndarray | None] = {}

        def pose_of(cam: _Camera, index: int) -> np.ndarray | None:
            path = cam.pose_path(index)
            if path not in poses:
                poses[path] = read_pose_file(path) if path.is_file() else None
            return poses[path]

        frames = [(cam, i) for cam in selected for i in cam.indices()]
        frame_poses = [pose_of(cam, i) for cam, i in frames]
        places = _places(frames, frame_poses, _reference_trajectory(all_cams, pose_of), self.place_spacing)
        records = [
            _record(cam, i, pose, int(place)) for (cam, i), pose, place in zip(frames, frame_poses, places, strict=True)
        ]
        if not records:
            raise ValueError(f"no RGB/<stereo>/<omni>/NNNNNN.png frames in {root}")
        super().__init__(root, records)

    def load(self, record: FrameRecord) -> Frame:
        return IMAGES.load(record, lambda raw: _label_table()[raw[:, :, 2]])


def _select(all_cams: list[_Camera], cameras: Collection[str] | None, root: Path) -> list[_Camera]:
    """The cameras named in ``cameras`` (all for ``None``), each checked to have its depth and labels."""
    selected = all_cams
    if cameras is not None:
        wanted = {cameras} if isinstance(cameras, str) else set(cameras)
        have = sorted({c.name for c in all_cams})
        unknown = sorted(wanted - set(have))
        if unknown:
            raise ValueError(
                f"unknown SYNTHIA camera {', '.join(map(repr, unknown))} in {root}; the cameras it has: "
                f"{', '.join(have)}"
            )
        selected = [c for c in all_cams if c.name in wanted]
    for cam in selected:
        for kind in ("Depth", "GT/LABELS"):
            folder = cam.folder(kind)
            if not folder.is_dir():
                needed = "depth is required by this project" if kind == "Depth" else "labels are required"
                raise FileNotFoundError(f"SYNTHIA {kind} folder not found: {folder} ({needed})")
    return selected


def _places(
    frames: list[tuple[_Camera, int]],
    frame_poses: list[np.ndarray | None],
    reference: tuple[_Camera, list[int], np.ndarray] | None,
    spacing: float,
) -> np.ndarray:
    """The place of each frame: the reference trajectory binned, every other frame with a pose by its
    nearest reference position, -1 without poses."""
    places = np.full(len(frames), -1, dtype=np.int64)
    if reference is None:
        return places
    ref_cam, ref_indices, ref_positions = reference
    ref_places = bin_by_distance(ref_positions, spacing, vertical_axis=VERTICAL_AXIS)
    direct = {(ref_cam, i): p for i, p in zip(ref_indices, ref_places, strict=True)}
    others = [k for k, key in enumerate(frames) if frame_poses[k] is not None and key not in direct]
    for k, key in enumerate(frames):
        if key in direct:
            places[k] = direct[key]
    if others:
        positions = np.array([_translation(frame_poses[k]) for k in others])
        places[others] = assign_places(positions, ref_positions, ref_places, vertical_axis=VERTICAL_AXIS)
    return places


def _record(cam: _Camera, i: int, pose: np.ndarray | None, place: int) -> FrameRecord:
    rgb = cam.image_path("RGB", i)
    meta = FrameMeta(
        source=str(rgb),
        sequence=cam.sequence,
        condition=condition_of(cam.sequence),
        camera=cam.name,
        index=i,
        place=place,
        position=None if pose is None else (float(pose[0, 3]), float(pose[1, 3]), float(pose[2, 3])),
        extra={"stereo": cam.stereo, "omni": cam.omni},
    )
    return FrameRecord(
        meta=meta,
        rgb=rgb,
        depth=cam.image_path("Depth", i),
        labels=cam.image_path("GT/LABELS", i),
        pose=None if pose is None else tuple(float(v) for v in pose.ravel()),
    )


def _reference_trajectory(
    cams: list[_Camera], pose_of: Callable[[_Camera, int], np.ndarray | None]
) -> tuple[_Camera, list[int], np.ndarray] | None:
    """(camera, frame indices, (N, 3) positions) of the reference trajectory, or ``None`` without poses.

    Sequences by name; within one, ``forward`` first, then the other cameras by name; the first with any
    pose file wins.
    """
    by_sequence: dict[str, list[_Camera]] = {}
    for cam in cams:
        by_sequence.setdefault(cam.sequence, []).append(cam)
    for sequence in sorted(by_sequence):
        ordered = sorted(by_sequence[sequence], key=lambda c: (c.name != "forward", c.name))
        for cam in ordered:
            indices: list[int] = []
            positions: list[np.ndarray] = []
            for i in cam.indices():
                pose = pose_of(cam, i)
                if pose is not None:
                    indices.append(i)
                    positions.append(pose[:3, 3])
            if indices:
                return cam, indices, np.array(positions)
    return None


def _translation(pose: np.ndarray | None) -> np.ndarray:
    assert pose is not None
    return pose[:3, 3]


__all__ = [
    "BASE_INTRINSICS",
    "BASE_SIZE",
    "FORMAT_NAME",
    "OMNI_NAMES",
    "STEREO_PREFIXES",
    "SynthiaDataset",
    "camera_name",
    "condition_of",
    "find_sequences",
    "is_sequence",
    "read_pose_file",
]
