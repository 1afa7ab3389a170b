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
``rosbag_scan.REOPEN_GAP_NS``, restarts the stream at the wanted time. The dataset is not thread-safe (one reader);
``close()`` releases it (it reopens on the next ``ds[i]``), and pickling drops it.

Metadata (as TUM's): sequence = the bag's name (the file name without ``.bag``/``.db3``/``.mcap``, or the
folder name), condition ``""``, camera ``"forward"``, ``index`` = the colour message's position on its
topic in log order (a skipped unpaired one leaves a gap), ``place = -1``, ``position`` = the pose's
translation or ``None``, ``stamp`` = the colour header stamp in seconds, ``frame_id`` = its
``header.frame_id``, ``extra = {"stamp": "sec.nanosec", "depth_stamp": "sec.nanosec"}``.

Modules, one a job: ``rosbag_topics`` (``RosbagOptions``, choosing the topics), ``rosbag_scan`` (opening a
bag, the scan at construction with its integrity checks, re-reading messages), ``rosbag_messages`` (type
names, header stamps, image decoding), ``rosbag_poses`` (pose tracks and the tf tree), ``rosbag_write``
(``write_rosbag2``/``write_rosbag1``); this one holds ``RosbagDataset``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.frame import Frame, Intrinsics
from vpr.runtime.readers.base import (
    RECORDING_CAMERA,
    Dataset,
    FrameRecord,
    frame_from_parts,
    recording_meta,
    scaled_intrinsics,
)
from vpr.runtime.readers.rosbag_messages import decode_colour, decode_depth, stamp_text
from vpr.runtime.readers.rosbag_scan import BagScan, MessageCursor, MessageKey, open_reader, scan_bag
from vpr.runtime.readers.rosbag_topics import RosbagOptions, choose_topics, parse_intrinsics
from vpr.runtime.readers.tum import associate

FORMAT_NAME = "rosbag"
CAMERA = RECORDING_CAMERA
#: The files a ROS bag can be (a ROS 2 bag is otherwise a folder with ``metadata.yaml``).
BAG_SUFFIXES = (".bag", ".db3", ".mcap")
ROS2_METADATA = "metadata.yaml"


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
            self.topics = choose_topics(reader, path, self.options)
            scan = scan_bag(reader, path, self.topics, progress)
        finally:
            reader.close()
        where = f"ROS bag {path}"
        self._info = self._intrinsics_from(scan.info, where)
        records, self._keys = self._pair(scan, path)
        needed = {k for pair in self._keys.values() for k in pair}
        self._cursor = MessageCursor(path, sorted({key[0] for key in needed}), needed)
        super().__init__(path, records)

    # ---------------------------------------------------------------- construction
    def _pair(self, scan: BagScan, path: Path) -> tuple[list[FrameRecord], dict[int, tuple[MessageKey, MessageKey]]]:
        """The records of the colour images paired with a depth image (every ``every``-th pair), and the
        keys of each record's two messages, by colour message index; sets ``unpaired``."""
        o = self.options
        c_stamp, d_stamp = scan.colour.stamps(), scan.depth.stamps()
        d_order = np.argsort(d_stamp, kind="stable")
        pairs = associate(c_stamp / 1e9, d_stamp[d_order] / 1e9, o.sync_ms / 1000.0)
        self.unpaired = len(c_stamp) - len(pairs)
        pose_at = self._pose_source(scan, f"ROS bag {path}")
        sequence = bag_name(path)
        records: list[FrameRecord] = []
        keys: dict[int, tuple[MessageKey, MessageKey]] = {}
        for i, jj in pairs[:: o.every]:
            ck, dk = scan.colour.key(i), scan.depth.key(int(d_order[jj]))
            keys[i] = (ck, dk)
            pose = pose_at(ck[2]) if pose_at is not None else None
            meta = recording_meta(
                f"{path} {self.topics.rgb} {stamp_text(ck[2])}",
                sequence,
                i,
                pose,
                ck[2] / 1e9,
                stamp_text(ck[2]),
                stamp_text(dk[2]),
                scan.frame_ids[i],
            )
            flat = None if pose is None else tuple(float(v) for v in pose.ravel())
            records.append(FrameRecord(meta=meta, rgb=path, depth=path, pose=flat))
        return records, keys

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

    def _pose_source(self, scan: BagScan, where: str) -> Callable[[int], np.ndarray | None] | None:
        """The pose at a colour stamp (ns), or ``None`` without poses; sets ``camera_frame``/``world_frame``
        for ``/tf``."""
        o, ch = self.options, self.topics
        gap, track, tree = o.max_pose_gap, scan.track, scan.tree
        if ch.pose_kind == "pose":
            if not len(track):
                raise ValueError(f"{where}: no messages on the pose topic {ch.pose}")
            return lambda t: track.at(t, gap, f"{where} {ch.pose}")
        if ch.pose_kind != "tf":
            return None
        camera = (o.camera_frame or scan.frame_ids[0]).lstrip("/")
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


__all__ = [
    "BAG_SUFFIXES",
    "CAMERA",
    "FORMAT_NAME",
    "ROS2_METADATA",
    "RosbagDataset",
    "bag_name",
    "is_rosbag",
]
