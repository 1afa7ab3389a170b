"""Writing frames as a ROS bag (``write_rosbag2``, ``write_rosbag1``; ``vpr-data convert --to rosbag2`` /
``rosbag1``), and ``RosMessages``, which builds the messages such a bag holds."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vpr.runtime.files import atomic_path
from vpr.runtime.frame import Frame, Intrinsics
from vpr.runtime.readers.base import check_finite, check_rotation, depth_to_units, frame_where, same_camera
from vpr.runtime.readers.rosbag_messages import CAMERA_INFO, IMAGE, POSE_STAMPED, import_rosbags
from vpr.runtime.readers.tum import rotation_to_quaternion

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
STORAGES = ("sqlite3", "mcap")


class RosMessages:
    """Builds ``rosbags`` message objects of ROS 1 (Noetic) or ROS 2 (Humble) and serializes them."""

    def __init__(self, ros: int) -> None:
        assert ros in (1, 2), ros
        _, get_typestore, stores = import_rosbags()
        self.ros = ros
        self.typestore = get_typestore(stores.ROS2_HUMBLE if ros == 2 else stores.ROS1_NOETIC)
        self.types = self.typestore.types

    def serialize(self, msg: Any, msgtype: str) -> bytes:
        if self.ros == 2:
            return self.typestore.serialize_cdr(msg, msgtype)
        return self.typestore.serialize_ros1(msg, msgtype)

    def header(self, ns: int, frame_id: str) -> Any:
        stamp = self.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        seq = {"seq": 0} if self.ros == 1 else {}
        return self.types["std_msgs/msg/Header"](**seq, stamp=stamp, frame_id=frame_id)

    def image(self, ns: int, encoding: str, pixels: np.ndarray, frame_id: str = WRITE_CAMERA_FRAME) -> Any:
        """A ``sensor_msgs/Image`` of ``pixels`` (rows unpadded, little-endian)."""
        data = np.ascontiguousarray(pixels)
        h, w = data.shape[:2]
        return self.types[IMAGE](
            header=self.header(ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=data.nbytes // h,
            data=np.frombuffer(data.tobytes(), dtype=np.uint8),
        )

    def camera_info(
        self, ns: int, intrinsics: Intrinsics, size: tuple[int, int], frame_id: str = WRITE_CAMERA_FRAME
    ) -> Any:
        """A ``sensor_msgs/CameraInfo`` of a pinhole camera at ``size`` (width, height): ``K`` and ``P`` from
        the intrinsics, no distortion."""
        fx, fy, cx, cy = intrinsics.as_tuple()
        names = ("d", "k", "r", "p") if self.ros == 2 else ("D", "K", "R", "P")
        arrays = (
            np.zeros(5),
            np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64),
            np.eye(3).ravel(),
            np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64),
        )
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return self.types[CAMERA_INFO](
            header=self.header(ns, frame_id),
            height=size[1],
            width=size[0],
            distortion_model="plumb_bob",
            **dict(zip(names, arrays, strict=True)),
            binning_x=0,
            binning_y=0,
            roi=roi,
        )

    def pose(self, t: Sequence[float], q: Sequence[float]) -> Any:
        """A ``geometry_msgs/Pose``: position ``t`` (x, y, z), orientation ``q`` (x, y, z, w)."""
        return self.types["geometry_msgs/msg/Pose"](
            position=self.types["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            orientation=self.types["geometry_msgs/msg/Quaternion"](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
            ),
        )

    def pose_stamped(self, ns: int, t: Sequence[float], q: Sequence[float], frame_id: str = WRITE_WORLD_FRAME) -> Any:
        return self.types[POSE_STAMPED](header=self.header(ns, frame_id), pose=self.pose(t, q))

    def frame(self, ns: int, frame: Frame) -> list[tuple[str, str, Any]]:
        """``(role, msgtype, message)`` of one frame stamped ``ns``: camera info, colour (rgb8), depth (16UC1
        millimetres) and, if the frame has one, its pose (the camera-to-world matrix as a ``PoseStamped``)."""
        messages = [
            ("info", CAMERA_INFO, self.camera_info(ns, frame.intrinsics, frame.size)),
            ("rgb", IMAGE, self.image(ns, "rgb8", frame.rgb)),
            ("depth", IMAGE, self.image(ns, "16UC1", depth_to_units(frame.depth, 1000.0))),
        ]
        if frame.pose is not None:
            pose = np.asarray(frame.pose, dtype=np.float64)
            messages.append(
                ("pose", POSE_STAMPED, self.pose_stamped(ns, pose[:3, 3], rotation_to_quaternion(pose[:3, :3])))
            )
        return messages


def _open_writer(bag: Path, ros: int, storage: str) -> Any:
    if ros == 1:
        from rosbags.rosbag1 import Writer

        return Writer(bag)
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    return Writer2(bag, version=9, storage_plugin=plugin)


def _check_options(out: Path, start: float, rate_hz: float, storage: str) -> None:
    for name, value in (("start", start), ("rate_hz", rate_hz)):
        check_finite(name, value)
    if not rate_hz > 0 or not start >= 0:
        raise ValueError(f"rate_hz must be positive and start not negative, got {rate_hz!r} and {start!r}")
    if storage not in STORAGES:
        raise ValueError(f"storage must be 'sqlite3' or 'mcap', got {storage!r}")
    if out.exists():
        raise ValueError(f"{out} exists; a bag is written to a new path")


def _write_frames(writer: Any, msgs: RosMessages, frames: Iterable[Frame], start: float, rate_hz: float) -> int:
    """Write every frame's messages (``RosMessages.frame``), frame ``k`` stamped and logged at ``start + k /
    rate_hz``; the number of frames."""
    start_ns, period_ns = round(start * 1e9), round(1e9 / rate_hz)
    ts = msgs.typestore
    conns = {
        role: writer.add_connection(WRITE_TOPICS[role], t, typestore=ts)
        for role, t in (("info", CAMERA_INFO), ("rgb", IMAGE), ("depth", IMAGE))
    }
    first: Frame | None = None
    k = -1
    for k, frame in enumerate(frames):
        first = same_camera(first, frame, k, "a bag written here holds")
        if frame.pose is not None:
            check_rotation(np.asarray(frame.pose, dtype=np.float64), frame_where(k, frame))
            if "pose" not in conns:  # added with the first pose, before that frame's messages
                conns["pose"] = writer.add_connection(WRITE_TOPICS["pose"], POSE_STAMPED, typestore=ts)
        ns = start_ns + k * period_ns
        for role, msgtype, msg in msgs.frame(ns, frame):
            writer.write(conns[role], ns, msgs.serialize(msg, msgtype))
    return k + 1


def _write_bag(frames: Iterable[Frame], out: Path, ros: int, start: float, rate_hz: float, storage: str) -> Path:
    msgs = RosMessages(ros)
    _check_options(out, start, rate_hz, storage)
    # A ROS 1 bag is one file, written at the temporary path. A ROS 2 bag is a folder whose storage file is
    # named after it (``<name>.db3``): it is written as ``<tmp>/<name>`` and its files moved up into ``<tmp>``.
    with atomic_path(out) as tmp:
        bag = tmp if ros == 1 else tmp / out.name
        with _open_writer(bag, ros, storage) as writer:
            count = _write_frames(writer, msgs, frames, start, rate_hz)
        if not count:
            raise ValueError(f"no frames to write to {out}")
        if ros == 2:
            for part in bag.iterdir():
                part.rename(tmp / part.name)
            bag.rmdir()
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
    "WRITE_CAMERA_FRAME",
    "WRITE_TOPICS",
    "WRITE_WORLD_FRAME",
    "RosMessages",
    "write_rosbag1",
    "write_rosbag2",
]
