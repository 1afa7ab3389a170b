"""Reader of ROS bags: ROS 1 ``.bag`` files and ROS 2 bags (a folder with ``metadata.yaml``, or one
``.db3`` (sqlite3) or ``.mcap`` file), through the pure-Python ``rosbags`` library (no ROS install; an
optional dependency: ``pip install 'graphvpr[recordings]'``, imported only when a bag is opened).

Topics. ``rgb_topic``, ``depth_topic``, ``info_topic`` and ``pose_topic`` name them; one left out is
chosen by message type when exactly one topic fits, else ``ValueError`` listing the candidates with their
types. Colour and depth are both ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``, so an image
topic is classed by its first message: an ``Image`` by its ``encoding`` (colour: ``rgb8``, ``bgr8``,
``rgba8``, ``bgra8``, ``mono8``; depth: ``16UC1``/``mono16`` millimetres, ``32FC1`` metres), a
``CompressedImage`` by its ``format`` (depth when it contains ``compressedDepth``, else colour: JPEG/PNG).
Where several ``CameraInfo`` topics exist, the colour topic's sibling ``<namespace>/camera_info`` is taken
(as image_transport names them, ``/camera/color/image_raw[/compressed]`` -> ``/camera/color/camera_info``).
Poses come from ``geometry_msgs/PoseStamped``, ``nav_msgs/Odometry`` or a ``tf2_msgs/TFMessage`` topic
(``/tf``, read with its ``/tf_static``); in auto mode the bag must offer exactly one of these (``/tf`` and
``/tf_static`` count as one), none means no poses, ``pose_topic="none"`` switches poses off.

Images. ``Image`` rows honour ``step`` (row padding) and ``is_bigendian``. Depth ``0``, ``NaN``, infinite
or negative is "no reading" (``NaN``). ``compressedDepth`` (image_transport's
``compressed_depth_image_transport``): 12 bytes of header, ``int32`` format + two ``float32``
quantisation parameters ``depthQuantA``, ``depthQuantB`` (little-endian, as the C++ struct is written on
every platform ROS runs on), then a 16-bit PNG. The original encoding is the format's first field
(``"16UC1; compressedDepth png"``): for ``16UC1``/``mono16`` the PNG holds millimetres; for ``32FC1`` it
holds quantised inverse depth, ``depth = depthQuantA / (value - depthQuantB)``, ``0`` = no reading. The
RVL variant (``compressedDepth rvl``) is refused with a ``ValueError``.

Intrinsics: ``intrinsics=(fx, fy, cx, cy)`` (or an ``Intrinsics`` or the text ``"fx,fy,cx,cy"``) wins;
else the first ``sensor_msgs/CameraInfo`` message's ``K``, scaled by the ratio of sizes when the info's
``width``/``height`` differ from the image's. Lens distortion (``D``) is **ignored**: the images are used
as they are (a ``*/image_rect*`` topic is already rectified); neither ``R`` nor ``P`` is applied.
Without either source, ``ValueError`` naming both.

Poses: ``Frame.pose`` is the camera-to-world (4, 4) transform at the colour image's header stamp,
interpolated between the samples around it (linear position, slerp orientation, ``tum.interpolate_pose``);
none before the first or after the last sample or across a gap longer than ``max_pose_gap`` seconds
(0.5 by default). ``PoseStamped``/``Odometry``: the message's pose is taken as the camera's pose in
``header.frame_id`` (the world), as it is (for the pose of a robot's base, use ``/tf``). ``/tf`` +
``/tf_static``: the chain of transforms from ``world_frame`` down to ``camera_frame`` is composed, static
links as they are, each dynamic link interpolated at the stamp on its own (a transform
``parent -> child`` maps child coordinates into the parent's: ``p_parent = R p_child + t``).
``camera_frame`` defaults to the colour images' ``header.frame_id``, ``world_frame`` to the root of the
tree above the camera; a camera frame that is not linked to the world frame is a ``ValueError`` listing the
frames. Camera axes: a ROS optical frame (``*_optical_frame``, REP 103) already has OpenCV's axes (x right,
y down, z forward) and is used as it is. A camera frame that is **not** an optical frame (e.g.
``camera_link``, x forward, y left, z up) is **also used as it is**, with no change of axes: name the
optical frame in ``camera_frame`` to get OpenCV axes (``RosbagDataset.camera_frame`` says which was used).
A child frame seen with two parents keeps the first one.

Pairing: colour and depth by nearest header stamp, within ``sync_ms`` milliseconds (20 by default),
greedily by smallest difference, each message used at most once (``tum.associate``); a colour image
without a depth partner is skipped (``RosbagDataset.unpaired`` counts them). ``every=N`` keeps every N-th
pair. Header stamps must strictly increase, in log order, on the colour, the depth and a pose topic: a
repeated or earlier stamp (a reset clock, two drivers on one topic) is a ``ValueError`` naming the topic
and the message (``/tf`` is not checked: transforms of many frames interleave on it, and are sorted).
A bag that cannot be read to the end (fewer messages than its index lists, or a reader error part-way) is
a ``ValueError`` saying so: a truncated recording is refused, not read in part.

Memory. Construction reads the bag once, streaming, with a progress bar, keeping for each colour and depth
message only its log time, header stamp, connection and frame id (a few dozen bytes, whatever the image
size), the first ``CameraInfo``, and the pose samples (7 float64 each, in ``array`` buffers). No image
bytes are kept. ``ds[i]`` re-reads the two messages by connection and log time (rosbags' ``start``
argument: an index seek in ROS 1 and MCAP, an indexed query in sqlite3) and decodes them. Reading frames in
order streams through the bag with one open reader and a buffer of the few colour/depth messages read
ahead (messages between a frame's colour and depth log times); a jump back, or forward by more than
``REOPEN_GAP_NS``, restarts the stream at the wanted time. The dataset is not thread-safe (one reader);
``close()`` releases it (it reopens on the next ``ds[i]``), and pickling drops it.

Metadata (as TUM's): sequence = the bag's name (the file name without ``.bag``/``.db3``/``.mcap``, or the
folder name), condition ``""``, camera ``"forward"``, ``index`` = the colour message's position on its
topic in log order (a skipped unpaired one leaves a gap), ``place = -1``, ``position`` = the pose's
translation or ``None``, ``stamp`` = the colour header stamp in seconds, ``frame_id`` = its
``header.frame_id``, ``extra = {"stamp": "sec.nanosec", "depth_stamp": "sec.nanosec"}``.
"""

from __future__ import annotations

import math
import numbers
import os
import shutil
import struct
import sys
import tempfile
from array import array
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from vpr.runtime.frame import Frame, Intrinsics
from vpr.runtime.readers.base import (
    RECORDING_CAMERA,
    Dataset,
    FrameRecord,
    bgr_to_rgb,
    check_positive,
    depth_to_metres,
    depth_to_units,
    frame_from_parts,
    parse_numbers,
    recording_meta,
    same_camera,
    scaled_intrinsics,
)
from vpr.runtime.readers.tum import associate, interpolate_pose, tum_pose

FORMAT_NAME = "rosbag"
CAMERA = RECORDING_CAMERA
#: The files a ROS bag can be (a ROS 2 bag is otherwise a folder with ``metadata.yaml``).
BAG_SUFFIXES = (".bag", ".db3", ".mcap")
ROS2_METADATA = "metadata.yaml"
#: ``pose_topic`` value that switches poses off.
NO_POSES = "none"
INSTALL_HINT = "pip install 'graphvpr[recordings]'"

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
#: A forward jump (log time, ns) past which ``ds[i]`` restarts the stream instead of reading through.
REOPEN_GAP_NS = 2_000_000_000
#: compressedDepth: ``int32`` format + ``float32`` depthQuantA + ``float32`` depthQuantB.
COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")

#: (connection index in the reader, log time in ns, header stamp in ns): how a message is found again.
MessageKey = tuple[int, int, int]


def import_rosbags() -> tuple[Any, Callable[..., Any], Any]:
    """``(AnyReader, get_typestore, Stores)`` from ``rosbags``; ``ImportError`` with the install command."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as e:
        raise ImportError(f"reading ROS bags needs the rosbags library ({e}); install it: {INSTALL_HINT}") from None
    return AnyReader, get_typestore, Stores


def is_rosbag(path: str | Path) -> bool:
    """Whether ``path`` looks like a ROS bag: a ``.bag``/``.db3``/``.mcap`` file or a folder with
    ``metadata.yaml`` (no file is opened beyond that check)."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in BAG_SUFFIXES
    return p.is_dir() and (p / ROS2_METADATA).is_file()


def bag_name(path: Path) -> str:
    """The sequence name of a bag: the file name without its suffix, or the folder name."""
    p = path.resolve()
    return p.stem if p.is_file() else p.name


def parse_intrinsics(value: str | Sequence[float] | Intrinsics) -> Intrinsics:
    """``(fx, fy, cx, cy)``, ``"fx,fy,cx,cy"`` or an ``Intrinsics`` -> ``Intrinsics``; ``ValueError`` otherwise."""
    if isinstance(value, Intrinsics):
        return value
    fields = value.split(",") if isinstance(value, str) else list(value)
    where = f"intrinsics {value!r} (four numbers fx, fy, cx, cy)"
    values = parse_numbers([str(f).strip() for f in fields], 4, where)
    try:
        return Intrinsics(*values)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None


@dataclass(frozen=True)
class RosbagOptions:
    """How a bag is read (see the module docstring). ``None`` topics and frames are chosen from the bag."""

    rgb_topic: str | None = None
    depth_topic: str | None = None
    info_topic: str | None = None
    pose_topic: str | None = None
    world_frame: str | None = None
    camera_frame: str | None = None
    intrinsics: Intrinsics | None = None
    sync_ms: float = 20.0
    every: int = 1
    max_pose_gap: float = 0.5

    def __post_init__(self) -> None:
        for name in ("rgb_topic", "depth_topic", "info_topic", "pose_topic", "world_frame", "camera_frame"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, str) and value.strip()):
                raise ValueError(f"{name} must be a non-empty name or None (chosen from the bag), got {value!r}")
        check_positive("sync_ms", self.sync_ms, "milliseconds")
        check_positive("max_pose_gap", self.max_pose_gap, "seconds")
        if isinstance(self.every, bool) or not isinstance(self.every, int) or self.every < 1:
            raise ValueError(f"every must be a whole number >= 1, got {self.every!r}")


# ------------------------------------------------------------------------------------ raw headers
def header_of(raw: bytes | memoryview, ros2: bool) -> tuple[int, str]:
    """``(stamp in ns, frame_id)`` of a serialized message whose first field is a ``std_msgs/Header``
    (every image and info message), read without deserializing the image bytes.

    ROS 1: ``uint32 seq, uint32 sec, uint32 nsec, string frame_id`` (little-endian). ROS 2 (CDR): a 4-byte
    encapsulation header (byte 1 = 1 for little-endian), then ``int32 sec, uint32 nanosec, string
    frame_id`` (the length counts the terminating NUL)."""
    buf = memoryview(raw)
    if ros2:
        order = "<" if buf[1] == 1 else ">"
        sec, nsec, length = struct.unpack_from(order + "iII", buf, 4)
        name = bytes(buf[16 : 16 + max(length - 1, 0)])
    else:
        _, sec, nsec, length = struct.unpack_from("<IIII", buf, 0)
        name = bytes(buf[16 : 16 + length])
    return sec * 1_000_000_000 + nsec, sys.intern(name.decode("utf-8", "replace"))


def stamp_text(ns: int) -> str:
    """A stamp in ns as ``"sec.nanosec"`` (9 digits: exact, and sorts as a number)."""
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def _msg_stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


# ------------------------------------------------------------------------------------ image decoding
def _pixels(msg: Any, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    """An ``Image`` message's data as ``(H, W, channels)`` of ``dtype`` (native byte order), honouring
    ``step`` and ``is_bigendian``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dtype = np.dtype(dtype)
    row = w * channels * dtype.itemsize
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
    if h <= 0 or w <= 0 or step < row or data.size < step * h:
        raise ValueError(
            f"{where}: a {w}x{h} {msg.encoding} image needs {row} bytes a row, the message has step {step} "
            f"and {data.size} bytes"
        )
    rows = np.ascontiguousarray(data[: step * h].reshape(h, step)[:, :row])
    stored = dtype.newbyteorder(">" if msg.is_bigendian else "<") if dtype.itemsize > 1 else dtype
    return rows.view(stored).reshape(h, w, channels).astype(dtype, copy=False)


def decode_colour(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """A colour ``Image`` or ``CompressedImage`` -> ``(H, W, 3)`` uint8 RGB; ``ValueError`` naming ``where``
    for an encoding that is not colour."""
    if msgtype == COMPRESSED:
        buf = np.frombuffer(memoryview(msg.data), dtype=np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
        image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"{where}: could not decode the compressed colour image (format {msg.format!r})")
        return bgr_to_rgb(image)
    enc = str(msg.encoding)
    if enc not in COLOUR_ENCODINGS:
        raise ValueError(f"{where}: colour encoding {enc!r} not supported; valid: {', '.join(COLOUR_ENCODINGS)}")
    if enc == "mono8":
        gray = _pixels(msg, np.uint8, 1, where)
        return np.ascontiguousarray(np.repeat(gray, 3, axis=2))
    image = _pixels(msg, np.uint8, 4 if enc.endswith("a8") else 3, where)
    if enc.startswith("bgr"):
        return bgr_to_rgb(image)
    return np.ascontiguousarray(image[:, :, :3])


def _float_depth(depth: np.ndarray) -> np.ndarray:
    depth = depth.astype(np.float32, copy=True)
    with np.errstate(invalid="ignore"):
        depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return depth


def decode_compressed_depth(data: bytes | memoryview | np.ndarray, fmt: str, where: str) -> np.ndarray:
    """An image_transport ``compressedDepth`` payload -> ``(H, W)`` float32 metres, ``NaN`` = no reading
    (see the module docstring for the layout)."""
    encoding = fmt.split(";", maxsplit=1)[0].strip()
    if "rvl" in fmt.lower():
        raise ValueError(f"{where}: compressedDepth RVL ({fmt!r}) is not supported, only the PNG variant")
    buf = np.frombuffer(memoryview(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else data
    if buf.size <= COMPRESSED_DEPTH_HEADER.size:
        raise ValueError(f"{where}: compressedDepth message of {buf.size} bytes, shorter than its 12-byte header")
    _, quant_a, quant_b = COMPRESSED_DEPTH_HEADER.unpack(buf[: COMPRESSED_DEPTH_HEADER.size].tobytes())
    image = cv2.imdecode(buf[COMPRESSED_DEPTH_HEADER.size :], cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2 or image.dtype != np.uint16:
        found = "nothing decodable" if image is None else f"{image.dtype} with shape {image.shape}"
        raise ValueError(f"{where}: compressedDepth ({fmt!r}) must hold a 1-channel 16-bit PNG, found {found}")
    if encoding in ("16UC1", "mono16"):
        return depth_to_metres(image, 1e-3)
    if encoding == "32FC1":
        depth = np.full(image.shape, np.nan, dtype=np.float32)
        valid = image != 0
        with np.errstate(divide="ignore", invalid="ignore"):
            depth[valid] = np.float32(quant_a) / (image[valid].astype(np.float32) - np.float32(quant_b))
        return _float_depth(depth)
    raise ValueError(f"{where}: compressedDepth of encoding {encoding!r} not supported; valid: 16UC1, mono16, 32FC1")


def decode_depth(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """A depth ``Image`` (16UC1/mono16 mm, 32FC1 m) or ``compressedDepth`` -> ``(H, W)`` float32 metres."""
    if msgtype == COMPRESSED:
        if "compresseddepth" not in str(msg.format).lower():
            raise ValueError(f"{where}: a compressed depth image must be compressedDepth, got format {msg.format!r}")
        return decode_compressed_depth(msg.data, str(msg.format), where)
    enc = str(msg.encoding)
    if enc in ("16UC1", "mono16"):
        return depth_to_metres(_pixels(msg, np.uint16, 1, where)[:, :, 0], 1e-3)
    if enc == "32FC1":
        return _float_depth(_pixels(msg, np.float32, 1, where)[:, :, 0])
    raise ValueError(f"{where}: depth encoding {enc!r} not supported; valid: {', '.join(DEPTH_ENCODINGS)}")


# ------------------------------------------------------------------------------------ poses
def _check_increasing(where: str, topic: str, stamps: np.ndarray, logs: Sequence[int] | None) -> None:
    """ValueError naming the topic and the message unless the header ``stamps`` (ns, in log order) strictly
    increase: a repeated or earlier stamp is a reset clock, two drivers on one topic, or a re-recorded bag,
    and pairing and interpolating by stamp would then give wrong frames."""
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if len(bad):
        i = int(bad[0]) + 1
        word = "repeats" if stamps[i] == stamps[i - 1] else "is earlier than"
        logged = "" if logs is None else f" (logged at {stamp_text(int(logs[i]))})"
        raise ValueError(
            f"{where}: on {topic}, the header stamp {stamp_text(int(stamps[i]))} of message {i + 1}{logged} {word} "
            f"the one before it ({stamp_text(int(stamps[i - 1]))}); a recording's stamps must increase"
        )


class PoseTrack:
    """Samples of one moving transform: header stamps (ns) and rows ``tx ty tz qx qy qz qw``, compact.

    Interpolation runs on seconds since the first sample: Unix seconds as float64 have a resolution of
    only ~0.2 us, which would show as 1e-7 errors in the interpolated pose."""

    def __init__(self) -> None:
        self._stamps = array("q")
        self._rows = array("d")
        self._done: tuple[int, np.ndarray, np.ndarray] | None = None

    def add(self, stamp_ns: int, t: Any, q: Any) -> None:
        self._stamps.append(stamp_ns)
        self._rows.extend((float(t.x), float(t.y), float(t.z), float(q.x), float(q.y), float(q.z), float(q.w)))
        self._done = None

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def stamps(self) -> array:
        """The samples' header stamps (ns) as added."""
        return self._stamps

    def samples(self, where: str) -> tuple[int, np.ndarray, np.ndarray]:
        """``(origin ns, seconds since origin, rows)`` sorted by stamp, quaternions normalised
        (``tum.interpolate_pose``'s input)."""
        if self._done is None:
            stamps = np.frombuffer(self._stamps, dtype=np.int64).copy()
            rows = np.frombuffer(self._rows, dtype=np.float64).reshape(-1, 7).copy()
            order = np.argsort(stamps, kind="stable")
            stamps, rows = stamps[order], rows[order]
            norms = np.linalg.norm(rows[:, 3:], axis=1)
            if np.any(~(norms > 1e-9)):
                k = int(np.argmax(~(norms > 1e-9)))
                raise ValueError(f"{where}: the pose at stamp {stamp_text(int(stamps[k]))} has a zero quaternion")
            rows[:, 3:] /= norms[:, None]
            origin = int(stamps[0])
            self._done = (origin, (stamps - origin) / 1e9, rows)
        return self._done

    def at(self, t_ns: int, max_gap: float, where: str) -> np.ndarray | None:
        origin, seconds, rows = self.samples(where)
        return interpolate_pose(seconds, rows, (t_ns - origin) / 1e9, max_gap)


@dataclass
class TfTree:
    """``/tf`` + ``/tf_static``: per child frame its parent and either a fixed transform or a track."""

    static: dict[str, tuple[str, np.ndarray]]
    dynamic: dict[str, tuple[str, PoseTrack]]

    def add(self, msg: Any, is_static: bool) -> None:
        for tr in msg.transforms:
            child = str(tr.child_frame_id).lstrip("/")
            parent = str(tr.header.frame_id).lstrip("/")
            t, q = tr.transform.translation, tr.transform.rotation
            if is_static:
                if child not in self.static and child not in self.dynamic:
                    row = (t.x, t.y, t.z, q.x, q.y, q.z, q.w)
                    self.static[child] = (parent, tum_pose(row))
                continue
            if child in self.static:
                continue
            entry = self.dynamic.setdefault(child, (parent, PoseTrack()))
            if entry[0] == parent:
                entry[1].add(_msg_stamp_ns(tr.header), t, q)

    def parent(self, child: str) -> str | None:
        if child in self.static:
            return self.static[child][0]
        if child in self.dynamic:
            return self.dynamic[child][0]
        return None

    def frames(self) -> list[str]:
        names = set(self.static) | set(self.dynamic)
        names |= {p for p, _ in self.static.values()} | {p for p, _ in self.dynamic.values()}
        return sorted(names)

    def chain(self, camera: str, world: str | None, where: str) -> tuple[str, list[str]]:
        """``(world frame, [child frames from the camera up to just below the world])``."""
        known = ", ".join(self.frames()) or "none"
        if self.parent(camera) is None and camera != world:
            raise ValueError(
                f"{where}: the camera frame {camera!r} has no parent in /tf or /tf_static; frames there: {known}"
            )
        links, frame, seen = [], camera, {camera}
        while frame != world:
            parent = self.parent(frame)
            if parent is None:
                if world is None:
                    return frame, links
                raise ValueError(
                    f"{where}: the camera frame {camera!r} is not linked to the world frame {world!r} "
                    f"(its chain ends at {frame!r}); frames in /tf and /tf_static: {known}"
                )
            if parent in seen:
                raise ValueError(f"{where}: the transforms above {camera!r} form a loop at {parent!r}")
            links.append(frame)
            seen.add(parent)
            frame = parent
        return frame, links

    def pose(self, links: Sequence[str], t_ns: int, max_gap: float, where: str) -> np.ndarray | None:
        """world <- camera at ``t_ns``: the links' transforms composed, top first; ``None`` where a dynamic
        link has no sample around ``t_ns``."""
        pose = np.eye(4)
        for child in reversed(links):
            if child in self.static:
                link = self.static[child][1]
            else:
                link = self.dynamic[child][1].at(t_ns, max_gap, f"{where} ({child})")
                if link is None:
                    return None
            pose = pose @ link
        return pose


# ------------------------------------------------------------------------------------ re-reading
class MessageCursor:
    """Finds messages again by ``MessageKey``, streaming forward through the bag (module docstring)."""

    def __init__(self, path: Path, connections: Sequence[int], needed: set[MessageKey]) -> None:
        self.path = path
        self.connections = tuple(connections)
        self.needed = needed
        self._reader: Any = None
        self._it: Iterator[tuple[Any, int, bytes]] | None = None
        self._buffer: dict[MessageKey, tuple[str, bytes]] = {}
        self._floor = 0
        self._last = 0

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_reader": None, "_it": None, "_buffer": {}}

    @property
    def reader(self) -> Any:
        if self._reader is None:
            self._reader = open_reader(self.path)
        return self._reader

    def close(self) -> None:
        self._it = None
        self._buffer = {}
        if self._reader is not None:
            reader, self._reader = self._reader, None
            reader.close()

    def _restart(self, start: int) -> None:
        conns = [self.reader.connections[k] for k in self.connections]
        self._it = self.reader.messages(connections=conns, start=start)
        self._buffer = {}
        self._floor = self._last = start

    def get(self, keys: Sequence[MessageKey]) -> list[tuple[str, bytes]]:
        """``(msgtype, raw bytes)`` of each key; ``ValueError`` if one is not in the bag (any more)."""
        lo, hi = min(k[1] for k in keys), max(k[1] for k in keys)
        missing = [k for k in keys if k not in self._buffer]
        if missing and (self._it is None or lo < self._floor or lo > self._last + REOPEN_GAP_NS):
            self._restart(lo)
        self._floor = max(self._floor, lo)
        self._buffer = {k: v for k, v in self._buffer.items() if k[1] >= lo}
        index = {id(c): k for k, c in enumerate(self.reader.connections)}
        ros2 = bool(self.reader.is2)
        while any(k not in self._buffer for k in keys):
            assert self._it is not None
            item = next(self._it, None)
            if item is None or item[1] > hi:
                self._it = None
                gone = [k for k in keys if k not in self._buffer]
                raise ValueError(
                    f"{self.path}: message at log time {stamp_text(gone[0][1])} (stamp {stamp_text(gone[0][2])}) "
                    "not found on re-reading the bag (was it changed or truncated since it was opened?)"
                )
            conn, t, raw = item
            self._last = t
            key = (index[id(conn)], t, header_of(raw, ros2)[0])
            if key in self.needed:
                self._buffer[key] = (conn.msgtype, raw)
        return [self._buffer[k] for k in keys]


def open_reader(path: Path) -> Any:
    """An open ``AnyReader`` on the bag (typestores: the bag's own definitions, else ROS 2 Humble / ROS 1
    Noetic); ``ValueError`` naming the bag if rosbags cannot read it."""
    any_reader, get_typestore, stores = import_rosbags()
    ros1 = path.suffix.lower() == ".bag"
    default = get_typestore(stores.ROS1_NOETIC if ros1 else stores.ROS2_HUMBLE)
    try:
        reader = any_reader([path], default_typestore=default)
        reader.open()
    except FileNotFoundError:
        raise
    except Exception as e:  # rosbags raises its own error types, and KeyError/struct.error on corrupt files
        raise ValueError(f"could not read the ROS bag {path} (is it truncated or damaged?): {e}") from None
    return reader


# ------------------------------------------------------------------------------------ the dataset
@dataclass(frozen=True)
class TopicChoice:
    """The topics a bag is read with and what kind of pose source ``pose`` is (``"pose"``, ``"tf"``, ``""``)."""

    rgb: str
    depth: str
    info: str | None
    pose: str | None
    pose_kind: str
    tf_static: str | None = None


def _describe(topics: dict[str, Any], names: Sequence[str], details: dict[str, str]) -> str:
    parts = []
    for name in names:
        extra = f", {details[name]}" if details.get(name) else ""
        parts.append(f"{name} ({topics[name].msgtype}{extra})")
    return ", ".join(parts) or "none"


def _pick(
    role: str, option: str, given: str | None, candidates: list[str], where: str, describe: Callable[[list[str]], str]
) -> str | None:
    """The one candidate (or ``given``, which must be one); ``None`` for no candidate, ``ValueError`` for several."""
    if given is not None:
        if given not in candidates:
            kind = "image" if role in ("colour", "depth") else role
            have = describe(candidates)
            article = "an" if kind[0] in "aeiou" else "a"
            raise ValueError(f"{where}: {option}={given!r} is not {article} {kind} topic; {kind} topics: {have}")
        return given
    if len(candidates) == 1:
        return candidates[0]
    if len(candidates) > 1:
        raise ValueError(f"{where}: several {role} topics, choose one with {option}=: {describe(candidates)}")
    return None


def _sibling_info(rgb: str) -> str:
    base = rgb.removesuffix("/compressed").removesuffix("/compressedDepth")
    return base.rsplit("/", 1)[0] + "/camera_info"


class RosbagDataset(Dataset):
    """Frames of a ROS 1 or ROS 2 bag: colour images paired with depth, in colour log order (see the
    module docstring for topics, decoding, poses and memory).

    ``topics`` is the ``TopicChoice`` used, ``unpaired`` the number of colour images skipped for want of a
    depth partner, ``camera_frame``/``world_frame`` the tf frames used (``None`` for other pose sources),
    ``intrinsics_origin`` where the intrinsics came from (``"given"`` or the info topic).
    """

    format_name = FORMAT_NAME

    def __init__(
        self,
        root: str | Path,
        rgb_topic: str | None = None,
        depth_topic: str | None = None,
        info_topic: str | None = None,
        pose_topic: str | None = None,
        world_frame: str | None = None,
        camera_frame: str | None = None,
        intrinsics: str | Sequence[float] | Intrinsics | None = None,
        sync_ms: float = 20.0,
        every: int = 1,
        max_pose_gap: float = 0.5,
        progress: bool = True,
    ) -> None:
        path = Path(root)
        if not path.exists():
            raise FileNotFoundError(f"ROS bag not found: {path}")
        if not is_rosbag(path):
            raise ValueError(
                f"{path} is not a ROS bag: expected a {', '.join(BAG_SUFFIXES)} file or a ROS 2 bag folder "
                f"with {ROS2_METADATA}"
            )
        self.options = RosbagOptions(
            rgb_topic=rgb_topic,
            depth_topic=depth_topic,
            info_topic=info_topic,
            pose_topic=pose_topic,
            world_frame=world_frame,
            camera_frame=camera_frame,
            intrinsics=None if intrinsics is None else parse_intrinsics(intrinsics),
            sync_ms=sync_ms,
            every=every,
            max_pose_gap=max_pose_gap,
        )
        self.camera_frame: str | None = None
        self.world_frame: str | None = None
        reader = open_reader(path)
        try:
            self.topics = self._choose_topics(reader, path)
            records, keys, conns = self._scan(reader, path, progress)
        finally:
            reader.close()
        self._keys = keys
        needed = {k for pair in keys.values() for k in pair}
        self._cursor = MessageCursor(path, conns, needed)
        super().__init__(path, records)

    # ---------------------------------------------------------------- topics
    def _choose_topics(self, reader: Any, path: Path) -> TopicChoice:
        o = self.options
        topics: dict[str, Any] = reader.topics
        where = f"ROS bag {path}"
        of_type = {name: info.msgtype for name, info in topics.items()}
        images = [n for n, t in of_type.items() if t in (IMAGE, COMPRESSED)]
        details: dict[str, str] = {}
        kinds: dict[str, str] = {}
        if o.rgb_topic is None or o.depth_topic is None:
            for name in images:
                if name not in (o.rgb_topic, o.depth_topic):
                    details[name], kinds[name] = self._peek_kind(reader, topics[name])

        def describe(names: list[str]) -> str:
            return _describe(topics, names, details)

        def of_kind(kind: str, other: str | None) -> list[str]:
            return [n for n in images if kinds.get(n) == kind and n != other]

        all_images = f"; image topics: {describe(images)}"
        rgb_cands = images if o.rgb_topic is not None else of_kind("colour", o.depth_topic)
        rgb = _pick("colour", "rgb_topic", o.rgb_topic, rgb_cands, where, describe)
        if rgb is None:
            raise ValueError(
                f"{where}: no colour topic ({IMAGE} {'/'.join(COLOUR_ENCODINGS)} or {COMPRESSED}){all_images}"
            )
        dep_cands = [n for n in images if n != rgb] if o.depth_topic is not None else of_kind("depth", rgb)
        dep = _pick("depth", "depth_topic", o.depth_topic, dep_cands, where, describe)
        if dep is None:
            raise ValueError(
                f"{where}: no depth topic ({IMAGE} {'/'.join(DEPTH_ENCODINGS)} or {COMPRESSED} compressedDepth)"
                f"{all_images}"
            )

        infos = [n for n, t in of_type.items() if t == CAMERA_INFO]
        info: str | None
        if o.info_topic is None and o.intrinsics is not None:
            info = None  # the given intrinsics win: no camera info needed
        elif o.info_topic is None and len(infos) > 1 and _sibling_info(rgb) in infos:
            info = _sibling_info(rgb)
        else:
            info = _pick("camera info", "info_topic", o.info_topic, infos, where, describe)
        if info is None and o.intrinsics is None:
            raise ValueError(
                f"{where}: no camera intrinsics: the bag has no {CAMERA_INFO} topic; give intrinsics=(fx, fy, cx, cy)"
            )

        if o.pose_topic == NO_POSES:
            return TopicChoice(rgb, dep, info, None, "")
        tfs = [n for n, t in of_type.items() if t == TF_MESSAGE]
        dynamic_tfs = [n for n in tfs if not n.endswith("_static")]
        poses = [n for n, t in of_type.items() if t in (POSE_STAMPED, ODOMETRY)]
        cands = poses + (dynamic_tfs or tfs) if o.pose_topic is None else poses + tfs
        try:
            pose = _pick("pose", "pose_topic", o.pose_topic, cands, where, describe)
        except ValueError as e:
            raise ValueError(f"{e} (or pose_topic={NO_POSES!r} for none)") from None
        if pose is None:
            return TopicChoice(rgb, dep, info, None, "")
        if of_type[pose] != TF_MESSAGE:
            return TopicChoice(rgb, dep, info, pose, "pose")
        if pose.endswith("_static"):
            return TopicChoice(rgb, dep, info, None, "tf", tf_static=pose)
        static = pose + "_static"
        tf_static = static if of_type.get(static) == TF_MESSAGE else None
        return TopicChoice(rgb, dep, info, pose, "tf", tf_static=tf_static)

    @staticmethod
    def _peek_kind(reader: Any, info: Any) -> tuple[str, str]:
        """``(detail for messages, "colour" | "depth" | "other")`` of an image topic, from its first message."""
        messages = reader.messages(connections=info.connections)
        try:
            item = next(messages, None)
        finally:
            messages.close()
        if item is None:
            return "no messages", "other"
        conn, _, raw = item
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.msgtype == COMPRESSED:
            fmt = str(msg.format)
            return f"format {fmt!r}", "depth" if "compresseddepth" in fmt.lower() else "colour"
        enc = str(msg.encoding)
        kind = "colour" if enc in COLOUR_ENCODINGS else "depth" if enc in DEPTH_ENCODINGS else "other"
        return f"encoding {enc}", kind

    # ---------------------------------------------------------------- the scan
    def _scan(
        self, reader: Any, path: Path, progress: bool
    ) -> tuple[list[FrameRecord], dict[int, tuple[MessageKey, MessageKey]], list[int]]:
        o, ch = self.options, self.topics
        topics = reader.topics
        where = f"ROS bag {path}"
        index = {id(c): k for k, c in enumerate(reader.connections)}
        role_of: dict[int, str] = {}
        for role, name in (
            ("rgb", ch.rgb),
            ("depth", ch.depth),
            ("info", ch.info),
            ("pose", ch.pose),
            ("tf_static", ch.tf_static),
        ):
            if name is None:
                continue
            for conn in topics[name].connections:
                role_of.setdefault(index[id(conn)], "tf" if role == "pose" and ch.pose_kind == "tf" else role)
        conns = [reader.connections[k] for k in sorted(role_of)]
        ros2 = bool(reader.is2)
        colour: dict[str, array] = {"log": array("q"), "stamp": array("q"), "conn": array("i")}
        depth: dict[str, array] = {"log": array("q"), "stamp": array("q"), "conn": array("i")}
        frame_ids: list[str] = []
        info_msg: Any = None
        track = PoseTrack()
        tree = TfTree({}, {})
        total = sum(c.msgcount for c in conns)
        bar = tqdm(total=total, desc=f"scanning {path.name}", unit="msg", disable=not progress)
        read, t = 0, None
        try:
            for conn, t, raw in reader.messages(connections=conns):
                read += 1
                bar.update(1)
                k = index[id(conn)]
                role = role_of[k]
                if role in ("rgb", "depth"):
                    try:
                        stamp, frame_id = header_of(raw, ros2)
                    except (struct.error, IndexError):
                        raise ValueError(f"{where}: a truncated message on {conn.topic} at log time {t}") from None
                    lists = colour if role == "rgb" else depth
                    lists["log"].append(t)
                    lists["stamp"].append(stamp)
                    lists["conn"].append(k)
                    if role == "rgb":
                        frame_ids.append(frame_id)
                elif role == "info":
                    if info_msg is None:
                        info_msg = reader.deserialize(raw, conn.msgtype)
                elif role == "pose":
                    msg = reader.deserialize(raw, conn.msgtype)
                    pose = msg.pose.pose if conn.msgtype == ODOMETRY else msg.pose
                    track.add(_msg_stamp_ns(msg.header), pose.position, pose.orientation)
                else:
                    tree.add(reader.deserialize(raw, conn.msgtype), is_static=role == "tf_static")
        except ValueError:
            raise
        except Exception as e:  # rosbags' and sqlite3's own errors, struct.error on a cut-off chunk
            after = "at the start" if t is None else f"after log time {stamp_text(t)}"
            raise ValueError(
                f"{where}: could not read on {after} ({type(e).__name__}: {e}); is the bag truncated or damaged?"
            ) from None
        finally:
            bar.close()
        if read < total:
            raise ValueError(
                f"{where}: its index lists {total} messages on the topics read, but only {read} could be read "
                "(a truncated bag?)"
            )
        for name, lists in ((ch.rgb, colour), (ch.depth, depth)):
            _check_increasing(where, name, np.frombuffer(lists["stamp"], dtype=np.int64), lists["log"])
        if ch.pose is not None and ch.pose_kind != "tf":
            _check_increasing(where, ch.pose, np.frombuffer(track.stamps, dtype=np.int64), None)

        if not colour["log"]:
            raise ValueError(f"{where}: no messages on the colour topic {ch.rgb}")
        if not depth["log"]:
            raise ValueError(f"{where}: no messages on the depth topic {ch.depth}")
        self._info = self._intrinsics_from(info_msg, where)
        c_stamp = np.frombuffer(colour["stamp"], dtype=np.int64)
        d_stamp = np.frombuffer(depth["stamp"], dtype=np.int64)
        d_order = np.argsort(d_stamp, kind="stable")
        pairs = associate(c_stamp / 1e9, d_stamp[d_order] / 1e9, o.sync_ms / 1000.0)
        self.unpaired = len(c_stamp) - len(pairs)
        pairs = pairs[:: o.every]

        pose_at = self._pose_source(track, tree, frame_ids[0], where)
        sequence = bag_name(path)
        records: list[FrameRecord] = []
        keys: dict[int, tuple[MessageKey, MessageKey]] = {}
        for i, jj in pairs:
            j = int(d_order[jj])
            ck = (colour["conn"][i], colour["log"][i], colour["stamp"][i])
            dk = (depth["conn"][j], depth["log"][j], depth["stamp"][j])
            keys[i] = (ck, dk)
            pose = pose_at(ck[2]) if pose_at is not None else None
            meta = recording_meta(
                f"{path} {ch.rgb} {stamp_text(ck[2])}",
                sequence,
                i,
                pose,
                ck[2] / 1e9,
                stamp_text(ck[2]),
                stamp_text(dk[2]),
                frame_ids[i],
            )
            records.append(
                FrameRecord(
                    meta=meta,
                    rgb=path,
                    depth=path,
                    pose=None if pose is None else tuple(float(v) for v in pose.ravel()),
                )
            )
        used = sorted({key[0] for pair in keys.values() for key in pair})
        return records, keys, used

    def _intrinsics_from(self, info: Any, where: str) -> tuple[Intrinsics, tuple[int, int] | None]:
        """``(intrinsics, size they hold at or None)``; sets ``intrinsics_origin``."""
        if self.options.intrinsics is not None:
            self.intrinsics_origin = "given"
            return self.options.intrinsics, None
        if info is None:
            raise ValueError(f"{where}: no message on the camera info topic {self.topics.info}; give intrinsics=")
        k = np.asarray(info.k if hasattr(info, "k") else info.K, dtype=np.float64).ravel()
        try:
            intr = Intrinsics(float(k[0]), float(k[4]), float(k[2]), float(k[5]))
        except (ValueError, IndexError) as e:
            raise ValueError(
                f"{where}: the camera info on {self.topics.info} has no usable K {k.tolist()} ({e}); "
                "give intrinsics=(fx, fy, cx, cy)"
            ) from None
        self.intrinsics_origin = str(self.topics.info)
        size = (int(info.width), int(info.height))
        return intr, size if size[0] > 0 and size[1] > 0 else None

    def _pose_source(
        self, track: PoseTrack, tree: TfTree, image_frame: str, where: str
    ) -> Callable[[int], np.ndarray | None] | None:
        o, ch = self.options, self.topics
        gap = o.max_pose_gap
        if ch.pose_kind == "pose":
            if not len(track):
                raise ValueError(f"{where}: no messages on the pose topic {ch.pose}")
            return lambda t: track.at(t, gap, f"{where} {ch.pose}")
        if ch.pose_kind != "tf":
            return None
        camera = (o.camera_frame or image_frame).lstrip("/")
        if not camera:
            raise ValueError(f"{where}: the colour images have no header.frame_id; give camera_frame=")
        world_name = o.world_frame.lstrip("/") if o.world_frame else None
        world, links = tree.chain(camera, world_name, where)
        self.camera_frame, self.world_frame = camera, world
        return lambda t: tree.pose(links, t, gap, where)

    # ---------------------------------------------------------------- frames
    @property
    def stamps(self) -> tuple[float, ...]:
        """The colour header stamps (seconds) of the frames, in record order (follows ``select``/``every``)."""
        return tuple(float(r.meta.stamp) for r in self.records)

    def close(self) -> None:
        """Close the bag (it reopens on the next ``ds[i]``)."""
        self._cursor.close()

    def load(self, record: FrameRecord) -> Frame:
        ck, dk = self._keys[record.meta.index]
        (ctype, craw), (dtype, draw) = self._cursor.get([ck, dk])
        reader = self._cursor.reader
        ch = self.topics
        c_where = f"{self.root} {ch.rgb} at {stamp_text(ck[2])}"
        d_where = f"{self.root} {ch.depth} at {stamp_text(dk[2])}"
        try:
            cmsg = reader.deserialize(craw, ctype)
            dmsg = reader.deserialize(draw, dtype)
        except Exception as e:  # rosbags' own error type
            raise ValueError(f"{c_where}: could not deserialize the colour or depth message: {e}") from None
        rgb = decode_colour(cmsg, ctype, c_where)
        depth = decode_depth(dmsg, dtype, d_where)
        if rgb.shape[:2] != depth.shape:
            raise ValueError(
                f"colour and depth of different sizes: {c_where} is {rgb.shape[1]}x{rgb.shape[0]}, "
                f"{d_where} is {depth.shape[1]}x{depth.shape[0]} (width x height)"
            )
        intr, base = self._info
        size = (rgb.shape[1], rgb.shape[0])
        intrinsics = intr if base is None else scaled_intrinsics(intr, base, size)
        return frame_from_parts(record, rgb, depth, None, intrinsics)


# ------------------------------------------------------------------------------------ writers
#: The topics ``write_rosbag2`` / ``write_rosbag1`` write: realsense2_camera's names (aligned depth), and
#: the pose as a ``PoseStamped`` topic of our own (a RealSense has none).
WRITE_TOPICS = {
    "rgb": "/camera/color/image_raw",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "info": "/camera/color/camera_info",
    "pose": "/camera/pose",
}
#: The images' ``header.frame_id`` (realsense2_camera's colour optical frame) and the poses' world frame.
WRITE_CAMERA_FRAME = "camera_color_optical_frame"
WRITE_WORLD_FRAME = "map"


def _write_bag(frames: Iterable[Frame], out: Path, ros: int, start: float, rate_hz: float, storage: str) -> Path:
    from vpr.runtime.readers.tum import rotation_to_quaternion

    _, get_typestore, stores = import_rosbags()
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    for name, value in (("start", start), ("rate_hz", rate_hz)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not rate_hz > 0 or not start >= 0:
        raise ValueError(f"rate_hz must be positive and start not negative, got {rate_hz!r} and {start!r}")
    if storage not in ("sqlite3", "mcap"):
        raise ValueError(f"storage must be 'sqlite3' or 'mcap', got {storage!r}")
    if out.exists():
        raise ValueError(f"{out} exists; a bag is written to a new path")
    ts = get_typestore(stores.ROS2_HUMBLE if ros == 2 else stores.ROS1_NOETIC)
    types = ts.types
    serialize = ts.serialize_cdr if ros == 2 else ts.serialize_ros1
    start_ns, period_ns = round(start * 1e9), round(1e9 / rate_hz)

    def header(ns: int, frame_id: str) -> Any:
        stamp = types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return types["std_msgs/msg/Header"](**({"seq": 0} if ros == 1 else {}), stamp=stamp, frame_id=frame_id)

    def image(ns: int, encoding: str, pixels: np.ndarray) -> Any:
        data = np.ascontiguousarray(pixels)
        h, w = data.shape[:2]
        return types[IMAGE](
            header=header(ns, WRITE_CAMERA_FRAME),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=data.nbytes // h,
            data=np.frombuffer(data.tobytes(), dtype=np.uint8),
        )

    def camera_info(ns: int, frame: Frame) -> Any:
        fx, fy, cx, cy = frame.intrinsics.as_tuple()
        w, h = frame.size
        names = ("d", "k", "r", "p") if ros == 2 else ("D", "K", "R", "P")
        arrays = (
            np.zeros(5),
            np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64),
            np.eye(3).ravel(),
            np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64),
        )
        roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return types[CAMERA_INFO](
            header=header(ns, WRITE_CAMERA_FRAME),
            height=h,
            width=w,
            distortion_model="plumb_bob",
            **dict(zip(names, arrays, strict=True)),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )

    def pose_stamped(ns: int, pose: np.ndarray) -> Any:
        q = rotation_to_quaternion(pose[:3, :3])
        t = pose[:3, 3]
        return types[POSE_STAMPED](
            header=header(ns, WRITE_WORLD_FRAME),
            pose=types["geometry_msgs/msg/Pose"](
                position=types["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
                orientation=types["geometry_msgs/msg/Quaternion"](
                    x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                ),
            ),
        )

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        bag = tmp / out.name  # the bag's own name inside (a ROS 2 bag names its .db3 after its folder)
        if ros == 2:
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            writer: Any = Writer2(bag, version=9, storage_plugin=plugin)
        else:
            writer = Writer1(bag)
        first: Frame | None = None
        with writer:
            conns = {
                "info": writer.add_connection(WRITE_TOPICS["info"], CAMERA_INFO, typestore=ts),
                "rgb": writer.add_connection(WRITE_TOPICS["rgb"], IMAGE, typestore=ts),
                "depth": writer.add_connection(WRITE_TOPICS["depth"], IMAGE, typestore=ts),
            }
            for k, frame in enumerate(frames):
                where = f"frame {k}" + (f" ({frame.meta.source})" if frame.meta.source else "")
                first = same_camera(first, frame, k, "a bag written here holds")
                ns = start_ns + k * period_ns
                messages: list[tuple[str, str, Any]] = [
                    ("info", CAMERA_INFO, camera_info(ns, frame)),
                    ("rgb", IMAGE, image(ns, "rgb8", frame.rgb)),
                    ("depth", IMAGE, image(ns, "16UC1", depth_to_units(frame.depth, 1000.0))),
                ]
                if frame.pose is not None:
                    pose = np.asarray(frame.pose, dtype=np.float64)
                    r = pose[:3, :3]
                    if not (np.allclose(r.T @ r, np.eye(3), atol=1e-5) and np.linalg.det(r) > 0):
                        raise ValueError(f"{where}: the pose's rotation is not a rotation matrix")
                    if "pose" not in conns:
                        conns["pose"] = writer.add_connection(WRITE_TOPICS["pose"], POSE_STAMPED, typestore=ts)
                    messages.append(("pose", POSE_STAMPED, pose_stamped(ns, pose)))
                for role, msgtype, msg in messages:
                    writer.write(conns[role], ns, serialize(msg, msgtype))
        if first is None:
            raise ValueError(f"no frames to write to {out}")
        os.replace(bag, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def write_rosbag2(
    frames: Iterable[Frame],
    out: str | Path,
    *,
    start: float = 1_000_000_000.0,
    rate_hz: float = 10.0,
    storage: str = "sqlite3",
) -> Path:
    """Write ``frames`` (one camera: the same image size and intrinsics throughout) as a ROS 2 bag, the
    folder ``out`` (``metadata.yaml`` + one ``.db3``, or ``.mcap`` with ``storage="mcap"``), and return it.

    Topics as realsense2_camera names them (``WRITE_TOPICS``): ``/camera/color/image_raw``
    (``sensor_msgs/Image`` rgb8), ``/camera/aligned_depth_to_color/image_raw`` (16UC1 millimetres, 0 where
    the depth is NaN, not positive or deeper than 65.535 m), ``/camera/color/camera_info`` (``K`` and ``P``
    from the intrinsics, no distortion) with every frame, and ``/camera/pose`` (``geometry_msgs/PoseStamped``
    in frame ``map``: the camera-to-world pose; frames without a pose have none, no frame with one: no
    topic). Images have ``header.frame_id`` ``camera_color_optical_frame``. Frame ``k`` is stamped
    ``start + k / rate_hz`` seconds (10 Hz from 1000000000.0 s, as ``write_tum``), colour, depth, info and
    pose alike, and logged at its stamp. No labels or place ids.

    ``out`` must not exist. The bag is written beside it under a temporary name and renamed when complete,
    so an error (``ValueError`` naming the frame) leaves nothing half-written."""
    return _write_bag(frames, Path(out), 2, start, rate_hz, storage)


def write_rosbag1(
    frames: Iterable[Frame], out: str | Path, *, start: float = 1_000_000_000.0, rate_hz: float = 10.0
) -> Path:
    """``write_rosbag2``'s bag as a ROS 1 bag, the file ``out`` (``.bag``; same topics and messages, ROS 1
    serialization)."""
    if Path(out).suffix.lower() != ".bag":
        raise ValueError(f"{out}: a ROS 1 bag is a .bag file; name it <name>.bag")
    return _write_bag(frames, Path(out), 1, start, rate_hz, "sqlite3")


__all__ = [
    "BAG_SUFFIXES",
    "CAMERA",
    "FORMAT_NAME",
    "NO_POSES",
    "WRITE_TOPICS",
    "MessageCursor",
    "PoseTrack",
    "RosbagDataset",
    "RosbagOptions",
    "TfTree",
    "TopicChoice",
    "bag_name",
    "decode_colour",
    "decode_compressed_depth",
    "decode_depth",
    "header_of",
    "import_rosbags",
    "is_rosbag",
    "parse_intrinsics",
    "stamp_text",
    "write_rosbag1",
    "write_rosbag2",
]
