"""The reader base: ``FrameRecord`` (one frame's metadata and file paths) and ``Dataset``.

A ``Dataset`` lists its frames once, at construction, from a manifest or a folder listing, without
decoding any image: ``len(ds)``, ``ds.records`` and ``ds.select(...)`` are cheap. ``ds[i]`` reads that
frame's images and returns a ``vpr.runtime.frame.Frame``.

The helpers at the bottom are shared by every reader: ``read_image`` (``cv2.imread`` with
``IMREAD_UNCHANGED`` plus checks of bit depth, channels and size, each error naming the file),
``check_same_shape``, ``LabelledImages`` (how SYNTHIA and AirSim store a frame), ``depth_to_metres``,
``bgr_to_rgb``, ``scaled_intrinsics``, ``parse_numbers`` and ``finite_float``; and by the writers (TUM, ROS
bags): ``depth_to_units``, ``same_camera``, ``frame_where``, ``check_rotation`` and ``check_finite``.
"""

from __future__ import annotations

import abc
import copy
import math
import numbers
import operator
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np

from vpr.runtime.frame import Frame, FrameMeta, Intrinsics


@dataclass(frozen=True)
class FrameRecord:
    """One frame, as listed by a dataset: its metadata and where its files are; no pixels.

    ``pose`` is the camera-to-world matrix as 16 numbers in row-major order (a tuple, so records stay
    immutable), or ``None`` where the source has no pose for this frame. ``intrinsics`` and ``size``
    (width, height) are set where the source states them per frame (our manifest); ``None`` means the
    reader derives the intrinsics from the size of the image it reads.
    """

    meta: FrameMeta
    rgb: Path
    depth: Path
    labels: Path | None = None
    pose: tuple[float, ...] | None = None
    intrinsics: Intrinsics | None = None
    size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.pose is not None and len(self.pose) != 16:
            raise ValueError(f"a pose is 16 numbers (a row-major 4x4 matrix), got {len(self.pose)} for {self.rgb}")

    def pose_matrix(self) -> np.ndarray | None:
        """The pose as a (4, 4) float64 camera-to-world matrix, or ``None``."""
        if self.pose is None:
            return None
        return np.array(self.pose, dtype=np.float64).reshape(4, 4)


class Dataset(abc.ABC):
    """A sequence of frames read from disk. Subclasses list the records and implement ``load``.

    ``ds[i]`` returns a ``Frame`` (negative indices count from the end), iterating yields every frame
    in record order, and ``select`` narrows the dataset down by condition, camera and sequence.
    """

    #: Short name of the on-disk format, printed by ``vpr-data info``.
    format_name: ClassVar[str] = ""

    def __init__(self, root: str | Path, records: Iterable[FrameRecord]) -> None:
        self.root = Path(root)
        self._records: tuple[FrameRecord, ...] = tuple(records)

    # ---------------------------------------------------------------- listing
    @property
    def records(self) -> tuple[FrameRecord, ...]:
        """Every frame's record, in dataset order."""
        return self._records

    @property
    def sequences(self) -> tuple[str, ...]:
        """The sequence names present, sorted."""
        return _distinct(r.meta.sequence for r in self._records)

    @property
    def conditions(self) -> tuple[str, ...]:
        """The conditions present, sorted (``""`` for a source without conditions)."""
        return _distinct(r.meta.condition for r in self._records)

    @property
    def cameras(self) -> tuple[str, ...]:
        """The camera names present, sorted."""
        return _distinct(r.meta.camera for r in self._records)

    @property
    def has_labels(self) -> bool:
        """Whether every frame comes with a label image (else the runtime must segment them)."""
        return all(r.labels is not None for r in self._records)

    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, i: int) -> Frame:
        try:
            k = operator.index(i)
        except TypeError:
            name = type(self).__name__
            raise TypeError(f"{name} indices must be integers, got {type(i).__name__}") from None
        n = len(self._records)
        if not -n <= k < n:
            raise IndexError(f"frame index {k} out of range for a dataset of {n} frames")
        return self.load(self._records[k])

    def __iter__(self) -> Iterator[Frame]:
        for record in self._records:
            yield self.load(record)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r}, {len(self)} frames)"

    @abc.abstractmethod
    def load(self, record: FrameRecord) -> Frame:
        """Read one record's images and return the ``Frame``."""

    # ---------------------------------------------------------------- selection
    def select(
        self,
        conditions: Collection[str] | None = None,
        cameras: Collection[str] | None = None,
        sequences: Collection[str] | None = None,
    ) -> Dataset:
        """A dataset of the same kind holding only the frames whose condition, camera and sequence are
        in the given collections (``None`` keeps all; a single string counts as one value).

        Raises ``ValueError`` for a value this dataset does not have, listing the values it has.
        """
        wanted = {
            "condition": _as_set(conditions),
            "camera": _as_set(cameras),
            "sequence": _as_set(sequences),
        }
        existing = {"condition": self.conditions, "camera": self.cameras, "sequence": self.sequences}
        for key, values in wanted.items():
            if values is None:
                continue
            unknown = sorted(values - set(existing[key]))
            if unknown:
                have = ", ".join(repr(v) for v in existing[key]) or "none"
                raise ValueError(
                    f"unknown {key}{'s' if len(unknown) > 1 else ''} {', '.join(repr(u) for u in unknown)} "
                    f"in {self.root}; the {key}s it has: {have}"
                )
        keep = [
            r
            for r in self._records
            if all(values is None or getattr(r.meta, key) in values for key, values in wanted.items())
        ]
        out = copy.copy(self)
        out._records = tuple(keep)
        return out

    def every(self, step: int, offset: int = 0, stagger: bool = False) -> Dataset:
        """A dataset of the same kind holding every ``step``-th frame from ``offset`` (to sample a long
        traversal evenly). With ``stagger``, every sequence and camera is thinned on its own, each one
        starting a frame later than the one before it (so that together they cover every position of
        a route that all of them drive)."""
        if step < 1 or not 0 <= offset < step:
            raise ValueError(f"need step >= 1 and 0 <= offset < step, got step {step}, offset {offset}")
        out = copy.copy(self)
        if not stagger:
            out._records = self._records[offset::step]
            return out
        counts: dict[tuple[str, str], list[int]] = {}
        keep = []
        for r in self._records:
            unit = counts.setdefault((r.meta.sequence, r.meta.camera), [len(counts), 0])
            if (unit[1] - unit[0] - offset) % step == 0:
                keep.append(r)
            unit[1] += 1
        out._records = tuple(keep)
        return out


def world_prefix(world: int) -> str:
    """What a world's sequence names start with when several worlds are joined as one: ``"w1/"``."""
    return f"w{world}/"


def world_offsets(largest: Sequence[int]) -> list[int]:
    """Where each joined world's ids (places, route positions) start: past the largest id of every
    world before it (``largest[k]``; -1 for a world with none), so that no two worlds share an id."""
    starts = [0]
    for m in largest[:-1]:
        starts.append(starts[-1] + m + 1)
    return starts


class JoinedDataset(Dataset):
    """Several datasets read as one, each a world of its own (to train on many cities): sequence names
    get the part's number (``w1/t00-dawn-spring``), place ids are shifted past the previous parts' so
    that no two worlds share a place, and ``meta.extra["world"]`` says which part a frame came from."""

    format_name = "joined"

    def __init__(self, parts: Iterable[Dataset]) -> None:
        self.parts = tuple(parts)
        if not self.parts:
            raise ValueError("no datasets to join")
        self._offsets = world_offsets([max((r.meta.place for r in ds.records), default=-1) for ds in self.parts])
        records = []
        for w, (ds, offset) in enumerate(zip(self.parts, self._offsets, strict=True)):
            for r in ds.records:
                place = r.meta.place + offset if r.meta.place >= 0 else -1
                meta = replace(
                    r.meta,
                    sequence=world_prefix(w) + r.meta.sequence,
                    place=place,
                    extra={**r.meta.extra, "world": str(w)},
                )
                records.append(replace(r, meta=meta))
        super().__init__(self.parts[0].root, records)

    def load(self, record: FrameRecord) -> Frame:
        w = int(record.meta.extra["world"])
        m = record.meta
        extra = {k: v for k, v in m.extra.items() if k != "world"}
        own = replace(
            m,
            sequence=m.sequence.removeprefix(world_prefix(w)),
            place=m.place - self._offsets[w] if m.place >= 0 else -1,
            extra=extra,
        )
        return replace(self.parts[w].load(replace(record, meta=own)), meta=m)


def _distinct(values: Iterable[str]) -> tuple[str, ...]:
    return tuple(sorted(set(values)))


def _as_set(values: Collection[str] | None) -> set[str] | None:
    if values is None:
        return None
    if isinstance(values, str):
        return {values}
    out = set(values)
    bad = [v for v in out if not isinstance(v, str)]
    if bad:
        raise TypeError(f"selection values must be strings, got {bad!r}")
    return out


# -------------------------------------------------------------------- image helpers
_BIT_DEPTHS = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}


def _bit_depth_name(dtype: np.dtype) -> str:
    bits = _BIT_DEPTHS.get(np.dtype(dtype))
    return f"{bits}-bit" if bits is not None else f"dtype {dtype}"


def _channels(image: np.ndarray) -> int:
    return 1 if image.ndim == 2 else int(image.shape[2])


def _size_text(image: np.ndarray) -> str:
    return f"{image.shape[1]}x{image.shape[0]}"


def read_image(
    path: str | Path,
    *,
    what: str,
    bit_depth: int,
    channels: Collection[int],
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Read an image with ``cv2.IMREAD_UNCHANGED`` (so 16-bit PNGs stay 16-bit; colour is BGR) and check it.

    ``what`` names the image in messages ("depth", "labels", ...); ``bit_depth`` is 8 or 16;
    ``channels`` the accepted channel counts (1 means a 2-D array); ``size`` an expected
    ``(width, height)``. Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the
    file for an undecodable one, the wrong bit depth, the wrong channel count or the wrong size.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} image not found: {path}")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"could not decode {what} image {path} (not an image file, or corrupt)")
    expected_dtype = {8: np.dtype(np.uint8), 16: np.dtype(np.uint16)}[bit_depth]
    if image.dtype != expected_dtype:
        raise ValueError(
            f"wrong bit depth for {what} image {path}: expected {bit_depth}-bit, found {_bit_depth_name(image.dtype)}"
        )
    found = _channels(image)
    if found not in channels:
        accepted = " or ".join(str(c) for c in sorted(channels))
        raise ValueError(f"wrong number of channels in {what} image {path}: expected {accepted}, found {found}")
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        raise ValueError(
            f"wrong size of {what} image {path}: expected {size[0]}x{size[1]} (width x height), "
            f"found {_size_text(image)}"
        )
    return image


def check_same_shape(first: tuple[str, Path, np.ndarray], second: tuple[str, Path, np.ndarray]) -> None:
    """Raise ``ValueError`` naming both files when two images of one frame differ in width or height.

    Each argument is ``(what, path, image)``, e.g. ``("depth", path, array)``.
    """
    (a_name, a_path, a), (b_name, b_path, b) = first, second
    if a.shape[:2] != b.shape[:2]:
        raise ValueError(
            f"{a_name} and {b_name} of different shapes: {a_path} is {_size_text(a)}, "
            f"{b_path} is {_size_text(b)} (width x height)"
        )


@dataclass(frozen=True)
class LabelledImages:
    """How a labelled source (SYNTHIA, AirSim) stores a frame: an 8-bit colour image of ``rgb_channels``,
    a label image and a depth image of ``(bit depth, channel counts)`` each, depth in ``metres_per_unit``
    (0 = no reading), and its camera, ``intrinsics`` at ``size`` (width, height), scaled for another size.
    ``source`` names the images in messages (``"<source> rgb"``, ...)."""

    source: str
    rgb_channels: tuple[int, ...]
    labels: tuple[int, tuple[int, ...]]
    depth: tuple[int, tuple[int, ...]]
    metres_per_unit: float
    intrinsics: Intrinsics
    size: tuple[int, int]

    def load(self, record: FrameRecord, label_ids: Callable[[np.ndarray], np.ndarray]) -> Frame:
        """The record's frame; ``label_ids`` maps the label image as stored to our class ids. The three
        images must be of one size (``ValueError`` naming the files otherwise)."""
        assert record.labels is not None
        name = self.source
        rgb = read_image(record.rgb, what=f"{name} rgb", bit_depth=8, channels=self.rgb_channels)
        raw_labels = read_image(record.labels, what=f"{name} labels", bit_depth=self.labels[0], channels=self.labels[1])
        check_same_shape(("rgb", record.rgb, rgb), ("labels", record.labels, raw_labels))
        raw_depth = read_image(record.depth, what=f"{name} depth", bit_depth=self.depth[0], channels=self.depth[1])
        check_same_shape(("depth", record.depth, raw_depth), ("labels", record.labels, raw_labels))
        depth = depth_to_metres(raw_depth, self.metres_per_unit)
        intrinsics = scaled_intrinsics(self.intrinsics, self.size, (rgb.shape[1], rgb.shape[0]))
        return frame_from_parts(record, bgr_to_rgb(rgb), depth, label_ids(raw_labels), intrinsics)


def bgr_to_rgb(image: np.ndarray) -> np.ndarray:
    """OpenCV's BGR (or BGRA, alpha dropped) -> a contiguous RGB array."""
    assert image.ndim == 3 and image.shape[2] in (3, 4), image.shape
    return np.ascontiguousarray(image[:, :, 2::-1])


def depth_to_metres(raw: np.ndarray, metres_per_unit: float) -> np.ndarray:
    """Integer depth -> float32 metres, with 0 (no reading) as NaN. A multi-channel image uses channel 0."""
    if raw.ndim == 3:
        raw = raw[:, :, 0]
    depth = raw.astype(np.float32) * np.float32(metres_per_unit)
    depth[raw == 0] = np.nan
    return depth


def depth_to_units(depth: np.ndarray, units_per_metre: float) -> np.ndarray:
    """Float metres -> uint16 depth of ``units_per_metre`` a metre (``depth_to_metres``' inverse): 0 (no
    reading) where the depth is not finite, not positive or deeper than 65535 units."""
    with np.errstate(invalid="ignore"):
        units = np.rint(np.asarray(depth, dtype=np.float64) * units_per_metre)
        units[~np.isfinite(units) | (units <= 0) | (units > 65535)] = 0
    return units.astype(np.uint16)


def scaled_intrinsics(base: Intrinsics, base_size: tuple[int, int], size: tuple[int, int]) -> Intrinsics:
    """``base`` holds at ``base_size`` (width, height); scale it to an image of ``size``.

    Every parameter is multiplied by the ratio of the sizes (``cx' = cx * w' / w``), as
    ``Intrinsics.scaled`` does, which is what resizing the whole image does to a pinhole camera.
    """
    if tuple(size) == tuple(base_size):
        return base
    return base.scaled(size[0] / base_size[0], size[1] / base_size[1])


#: The camera name of a recording's frames (its one camera, named as the forward camera of our other sources).
RECORDING_CAMERA = "forward"


def recording_meta(
    source: str,
    sequence: str,
    index: int,
    pose: np.ndarray | None,
    stamp: float,
    stamp_text: str,
    depth_stamp_text: str,
    frame_id: str | None = None,
) -> FrameMeta:
    """The metadata of a recording's frame (TUM folders, ROS bags): one condition (``""``), the camera
    ``RECORDING_CAMERA``, no place id (-1), the position from the camera-to-world ``pose`` if any, the colour
    ``stamp`` in seconds, and the colour and depth stamps as the source wrote them in ``extra``."""
    return FrameMeta(
        source=source,
        sequence=sequence,
        condition="",
        camera=RECORDING_CAMERA,
        index=index,
        place=-1,
        position=None if pose is None else (float(pose[0, 3]), float(pose[1, 3]), float(pose[2, 3])),
        extra={"stamp": stamp_text, "depth_stamp": depth_stamp_text},
        stamp=stamp,
        frame_id=frame_id,
    )


def same_camera(first: Frame | None, frame: Frame, k: int, holds: str) -> Frame:
    """The first frame of a writer's stream (``frame`` itself if ``first`` is None); ``ValueError`` if frame
    ``k`` has another size or other intrinsics than it (``holds``: what the output holds, for the message)."""
    if first is None:
        return frame
    if frame.size != first.size or frame.intrinsics != first.intrinsics:
        size, base = f"{frame.size[0]}x{frame.size[1]}", f"{first.size[0]}x{first.size[1]}"
        raise ValueError(
            f"{frame_where(k, frame)}: {size} with intrinsics {frame.intrinsics.as_tuple()} differs from "
            f"frame 0's {base} with {first.intrinsics.as_tuple()}; {holds} one camera"
        )
    return first


def frame_where(k: int, frame: Frame) -> str:
    """Frame ``k`` of a writer's stream, for messages: ``"frame 3 (its source)"``."""
    return f"frame {k}" + (f" ({frame.meta.source})" if frame.meta.source else "")


def check_rotation(pose: np.ndarray, where: str, note: str = "") -> None:
    """``ValueError`` unless the (4, 4) ``pose``'s rotation is a rotation matrix (orthonormal, det > 0); the
    message starts with ``where`` and ends with ``note``."""
    r = pose[:3, :3]
    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-5) and np.linalg.det(r) > 0):
        raise ValueError(f"{where}: the pose's rotation is not a rotation matrix{note}")


def check_finite(name: str, value: object) -> None:
    """``ValueError`` unless ``value`` is a finite real number (not a bool): a writer's option."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


def check_positive(name: str, value: object, unit: str) -> None:
    """``ValueError`` unless ``value`` is a finite real number above 0 (not a bool): an option in ``unit``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number of {unit}, got {value!r}")


def parse_numbers(fields: Sequence[str], count: int, where: str) -> tuple[float, ...]:
    """Parse exactly ``count`` finite numbers; ``ValueError`` mentioning ``where`` otherwise."""
    if len(fields) != count:
        raise ValueError(f"{where}: expected {count} numbers, found {len(fields)}")
    out = []
    for k, text in enumerate(fields):
        number = f"{where}: number {k + 1} of {count}"
        out.append(finite_float(text, f"{number} is not a number:", f"{number} is not finite:"))
    return tuple(out)


def finite_float(text: str, not_a_number: str, not_finite: str) -> float:
    """``float(text)``; ``ValueError`` ``"<not_a_number> 'text'"`` if it is no number, ``"<not_finite>
    'text'"`` if it is infinite or NaN."""
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{not_a_number} {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{not_finite} {text!r}")
    return value


def frame_from_parts(
    record: FrameRecord,
    rgb: np.ndarray,
    depth: np.ndarray,
    labels: np.ndarray | None,
    intrinsics: Intrinsics,
) -> Frame:
    """Assemble the ``Frame`` of a record from decoded images."""
    return Frame(
        rgb=rgb,
        depth=depth,
        labels=labels,
        intrinsics=intrinsics,
        pose=record.pose_matrix(),
        meta=record.meta,
    )
