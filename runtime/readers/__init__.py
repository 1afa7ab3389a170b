"""Dataset readers: our simulator's format, SYNTHIA-SEQS, X-View AirSim and TUM RGB-D, all torch-free.

Each reader lists its frames at construction (no image decoded) and returns ``vpr.runtime.frame.Frame``
records on indexing, so the rest of the project never sees a source's encoding::

    from vpr.runtime.readers import open_dataset

    ds = open_dataset("data/town", place_spacing=20.0)   # keyword arguments go to the reader
    night = ds.select(conditions={"night"}, cameras={"forward"})
    frame = night[0]

``open_dataset`` recognises a folder by its layout (``docs/formats.md``):

- ours (``graphvpr-sim``): ``dataset.json`` and ``manifest.csv`` -> ``SimDataset``;
- SYNTHIA-SEQS: ``RGB/Stereo_*/Omni_*`` in the folder or in its ``SYNTHIA-SEQS-*`` sub-folders
  -> ``SynthiaDataset``;
- X-View AirSim: ``RGB/<cam>/rgb_*.png`` and a ``waypoints*.csv`` -> ``AirsimDataset``;
- TUM RGB-D: ``rgb.txt`` and ``depth.txt`` (``groundtruth.txt`` optional) -> ``TumDataset``;
- ROS bags, a file or a folder: a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml``) or one
  ``.db3``/``.mcap`` file -> ``RosbagDataset`` (needs the optional ``rosbags``: ``graphvpr[recordings]``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vpr.runtime.readers.airsim import AirsimDataset
from vpr.runtime.readers.base import Dataset, FrameRecord, JoinedDataset
from vpr.runtime.readers.rosbag import BAG_SUFFIXES, RosbagDataset, is_rosbag
from vpr.runtime.readers.sim import SimDataset
from vpr.runtime.readers.synthia import SynthiaDataset, find_sequences
from vpr.runtime.readers.tum import TumDataset

_KNOWN = (
    "ours (graphvpr-sim: dataset.json + manifest.csv), "
    "SYNTHIA-SEQS (RGB/Stereo_*/Omni_* in the folder or in SYNTHIA-SEQS-* sub-folders), "
    "X-View AirSim (RGB/<cam>/rgb_*.png + waypoints*.csv), "
    "TUM RGB-D (rgb.txt + depth.txt, groundtruth.txt optional), "
    "ROS bags (a ROS 1 .bag file, a ROS 2 bag folder with metadata.yaml, or a .db3/.mcap file)"
)


def detect_format(path: str | Path) -> type[Dataset]:
    """The reader class for the folder ``path`` (or the file, for a ROS bag); ``FileNotFoundError`` /
    ``ValueError`` if it is none of the known formats (the message lists them and what was looked for)."""
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"dataset folder not found: {root}; readable formats: {_KNOWN}")
    if not root.is_dir():
        if is_rosbag(root):
            return RosbagDataset
        raise ValueError(
            f"{root} is not a folder; a dataset is a folder (or a {'/'.join(BAG_SUFFIXES)} ROS bag file) "
            f"in one of the formats {_KNOWN}"
        )
    if (root / "dataset.json").is_file() or (root / "manifest.csv").is_file():
        return SimDataset  # with only one of the two, SimDataset says which one is missing
    if find_sequences(root):
        return SynthiaDataset
    rgb = root / "RGB"
    has_airsim_rgb = rgb.is_dir() and any(rgb.glob("*/rgb_*.png"))
    has_waypoints = any(root.glob("waypoints*.csv"))
    if has_airsim_rgb and has_waypoints:
        return AirsimDataset
    if (root / "rgb.txt").is_file() or (root / "depth.txt").is_file():
        return TumDataset  # with only one of the two, TumDataset says which one is missing
    if is_rosbag(root):
        return RosbagDataset  # a ROS 2 bag folder (metadata.yaml)
    hint = ""
    if has_airsim_rgb:
        hint = " (found RGB/<cam>/rgb_*.png but no waypoints*.csv: an AirSim folder needs its waypoints)"
    raise ValueError(f"{root} is not a dataset in a format I know{hint}; looked for: {_KNOWN}")


def open_dataset(path: str | Path, **kw: Any) -> Dataset:
    """Open the dataset folder ``path`` with the reader of its format; ``kw`` go to that reader
    (``cameras`` and ``place_spacing`` for SYNTHIA, ``place_spacing`` for AirSim, ``intrinsics``,
    ``max_difference`` and ``max_pose_gap`` for TUM RGB-D; for a ROS bag ``rgb_topic``, ``depth_topic``,
    ``info_topic``, ``pose_topic``, ``world_frame``, ``camera_frame``, ``intrinsics``, ``sync_ms``,
    ``every``, ``max_pose_gap`` and ``progress``, ``RosbagDataset``)."""
    cls = detect_format(path)
    return cls(Path(path), **kw)


def _seconds_from_ms(value: Any) -> float:
    return _positive(value, "--sync-ms", "milliseconds") / 1000.0


def _positive(value: Any, flag: str, unit: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if not 0 < number < math.inf:
        raise ValueError(f"{flag} takes a positive number of {unit}, got {value!r}")
    return number


def _whole(value: Any, flag: str) -> int:
    try:
        number = int(str(value).strip())
    except ValueError:
        number = 0
    if number < 1:
        raise ValueError(f"{flag} takes a whole number >= 1, got {value!r}")
    return number


@dataclass(frozen=True)
class ReaderOption:
    """A reader option of the command lines (``vpr-db build``/``eval``, ``vpr-query``, ``vpr-data info``):
    its flag, the ``metavar`` and ``help`` of its argument (``vpr.runtime.readers.cli.add_reader_arguments``)."""

    flag: str
    metavar: str
    help: str


#: The reader options by name (the key in ``open_frames(options=...)`` and the flag's argparse ``dest``).
READER_OPTIONS: dict[str, ReaderOption] = {
    "intrinsics": ReaderOption(
        "--intrinsics",
        "FX,FY,CX,CY",
        "the camera of a recording: fx,fy,cx,cy in pixels; for TUM RGB-D (which has none) also a TUM camera by "
        "name (freiburg1, freiburg2, freiburg3, default); for a ROS bag it wins over its CameraInfo",
    ),
    "sync_ms": ReaderOption(
        "--sync-ms",
        "MS",
        "pair colour and depth images whose stamps differ by less than MS milliseconds (a recording's; default 20)",
    ),
    "rgb_topic": ReaderOption(
        "--rgb-topic", "TOPIC", "a ROS bag's colour topic (sensor_msgs/Image or CompressedImage; default: by type)"
    ),
    "depth_topic": ReaderOption(
        "--depth-topic", "TOPIC", "a ROS bag's depth topic (sensor_msgs/Image or compressedDepth; default: by type)"
    ),
    "info_topic": ReaderOption(
        "--info-topic", "TOPIC", "a ROS bag's sensor_msgs/CameraInfo topic (default: by type, or the colour's sibling)"
    ),
    "pose_topic": ReaderOption(
        "--pose-topic",
        "TOPIC",
        "a ROS bag's poses: a PoseStamped, Odometry or /tf topic, or 'none' (default: by type)",
    ),
    "world_frame": ReaderOption(
        "--world-frame", "FRAME", "a ROS bag's world frame for poses from /tf (default: the root of the tree)"
    ),
    "camera_frame": ReaderOption(
        "--camera-frame",
        "FRAME",
        "a ROS bag's camera frame for poses from /tf (default: the colour images' frame_id)",
    ),
    "every": ReaderOption("--every", "N", "keep every N-th colour/depth pair of a ROS bag (default 1)"),
    "depth_scale": ReaderOption(
        "--depth-scale",
        "UNITS",
        "a TUM folder's depth PNG units per metre (TUM's 5000 by default; 1000 for millimetres)",
    ),
}

#: Which reader options each format takes, and how: the option's value -> (keyword argument of the
#: reader, its value). A format not listed takes none. A new reader adds its line here.
FORMAT_OPTIONS: dict[type[Dataset], dict[str, Callable[[Any], tuple[str, Any]]]] = {
    TumDataset: {
        "intrinsics": lambda v: ("intrinsics", v),
        "sync_ms": lambda v: ("max_difference", _seconds_from_ms(v)),
        "depth_scale": lambda v: ("depth_scale", _positive(v, "--depth-scale", "depth units per metre")),
    },
    RosbagDataset: {
        "intrinsics": lambda v: ("intrinsics", v),
        "sync_ms": lambda v: ("sync_ms", _positive(v, "--sync-ms", "milliseconds")),
        "rgb_topic": lambda v: ("rgb_topic", v),
        "depth_topic": lambda v: ("depth_topic", v),
        "info_topic": lambda v: ("info_topic", v),
        "pose_topic": lambda v: ("pose_topic", v),
        "world_frame": lambda v: ("world_frame", v),
        "camera_frame": lambda v: ("camera_frame", v),
        "every": lambda v: ("every", _whole(v, "--every")),
    },
}


def _format_label(cls: type[Dataset]) -> str:
    return f"{cls.format_name} ({cls.__name__})" if cls.format_name else cls.__name__


def reader_kwargs(path: str | Path, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """The keyword arguments for the reader of the folder ``path`` from the reader ``options`` (names of
    ``READER_OPTIONS``; a ``None`` value is an option not given): ``{}`` without options (the folder is
    not even looked at), else ``FORMAT_OPTIONS``' translation for the folder's format. ``ValueError`` for
    an option the format does not take, naming the flag, the folder, its format and the formats that
    take the flag; and for a value the format cannot use (``--sync-ms`` not a positive number)."""
    given = {name: value for name, value in (options or {}).items() if value is not None}
    if not given:
        return {}
    unknown = sorted(set(given) - set(READER_OPTIONS))
    if unknown:
        raise ValueError(f"unknown reader options {unknown}; known: {', '.join(READER_OPTIONS)}")
    cls = detect_format(path)
    takes = FORMAT_OPTIONS.get(cls, {})
    refused = [name for name in given if name not in takes]
    if refused:
        flags = " and ".join(READER_OPTIONS[name].flag for name in refused)
        formats = {c.format_name or c.__name__ for c, o in FORMAT_OPTIONS.items() if set(refused) <= set(o)}
        where = f"it applies to {', '.join(sorted(formats))} folders" if formats else "no format takes it"
        own = ", ".join(READER_OPTIONS[name].flag for name in takes) or "no reader options"
        raise ValueError(
            f"{flags} does not apply to {path}, a {_format_label(cls)} folder (which takes {own}); {where}"
        )
    return dict(takes[name](value) for name, value in given.items())


def open_frames(
    dataset: str | Path | Dataset | Sequence[str | Path | Dataset],
    conditions: Collection[str] | None = None,
    cameras: Collection[str] | None = None,
    sequences: Collection[str] | None = None,
    options: Mapping[str, Any] | None = None,
) -> Dataset:
    """``dataset`` (a folder, or a ``Dataset`` already open; several of them are joined as separate worlds,
    ``JoinedDataset``) with the filters applied (``None`` keeps all; ``Dataset.select``); ``ValueError``
    if no frame is left. ``options``: reader options (``READER_OPTIONS``, e.g. ``{"intrinsics": "freiburg1",
    "sync_ms": 10}``) for every folder, checked against its format (``reader_kwargs``); a ``Dataset``
    already open takes none."""

    def opened(d: str | Path | Dataset) -> Dataset:
        if not isinstance(d, Dataset):
            return open_dataset(d, **reader_kwargs(d, options))
        if any(v is not None for v in (options or {}).values()):
            raise ValueError(f"reader options {dict(options or {})} given for {d!r}, which is already open")
        return d

    if isinstance(dataset, list | tuple):
        parts = [opened(d) for d in dataset]
        ds: Dataset = parts[0] if len(parts) == 1 else JoinedDataset(parts)
    else:
        ds = opened(dataset)
    if conditions is not None or cameras is not None or sequences is not None:
        ds = ds.select(conditions=conditions, cameras=cameras, sequences=sequences)
    if len(ds) == 0:
        raise ValueError(f"no frames in {ds.root} match the filters")
    return ds


__all__ = [
    "FORMAT_OPTIONS",
    "READER_OPTIONS",
    "AirsimDataset",
    "Dataset",
    "FrameRecord",
    "JoinedDataset",
    "ReaderOption",
    "RosbagDataset",
    "SimDataset",
    "SynthiaDataset",
    "TumDataset",
    "detect_format",
    "open_dataset",
    "open_frames",
    "reader_kwargs",
]
