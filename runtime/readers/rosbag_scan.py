"""Reading a ROS bag: ``open_reader``, ``scan_bag`` (the one streaming pass at construction, which keeps
only what finds each image message again, the camera info and the pose samples, and refuses a truncated
bag or stamps that do not increase), and ``MessageCursor``, which finds image messages again by
``MessageKey`` when frames are loaded (see ``vpr.runtime.readers.rosbag``'s docstring, "Memory").
"""

from __future__ import annotations

import struct
from array import array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vpr.runtime.readers.rosbag_messages import ODOMETRY, header_of, import_rosbags, stamp_ns, stamp_text
from vpr.runtime.readers.rosbag_poses import PoseTrack, TfTree
from vpr.runtime.readers.rosbag_topics import TopicChoice

#: A forward jump (log time, ns) past which ``ds[i]`` restarts the stream instead of reading through.
REOPEN_GAP_NS = 2_000_000_000

#: (connection index in the reader, log time in ns, header stamp in ns): how a message is found again.
MessageKey = tuple[int, int, int]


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


def check_increasing(where: str, topic: str, stamps: np.ndarray, logs: Sequence[int] | None) -> None:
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


@dataclass
class ImageLog:
    """The messages of one image topic as the scan keeps them: log time, header stamp (ns) and connection
    index each, in log order, compact (no image bytes)."""

    log: array = field(default_factory=lambda: array("q"))
    stamp: array = field(default_factory=lambda: array("q"))
    conn: array = field(default_factory=lambda: array("i"))

    def add(self, log_ns: int, stamp: int, conn: int) -> None:
        self.log.append(log_ns)
        self.stamp.append(stamp)
        self.conn.append(conn)

    def stamps(self) -> np.ndarray:
        return np.frombuffer(self.stamp, dtype=np.int64)

    def key(self, i: int) -> MessageKey:
        return (self.conn[i], self.log[i], self.stamp[i])


@dataclass
class BagScan:
    """What the scan of a bag keeps: the colour and depth messages (and the colour images' frame ids),
    the first camera info message, the pose samples of a pose topic and the ``/tf`` tree."""

    colour: ImageLog = field(default_factory=ImageLog)
    depth: ImageLog = field(default_factory=ImageLog)
    frame_ids: list[str] = field(default_factory=list)
    info: Any = None
    track: PoseTrack = field(default_factory=PoseTrack)
    tree: TfTree = field(default_factory=lambda: TfTree({}, {}))

    def add(self, role: str, k: int, item: tuple[Any, int, bytes], reader: Any, where: str) -> None:
        """Keep what is needed of message ``item`` (``(connection, log time, raw bytes)``, connection index
        ``k``) of a topic read as ``role``."""
        conn, t, raw = item
        if role in ("rgb", "depth"):
            try:
                stamp, frame_id = header_of(raw, bool(reader.is2))
            except (struct.error, IndexError):
                raise ValueError(f"{where}: a truncated message on {conn.topic} at log time {t}") from None
            (self.colour if role == "rgb" else self.depth).add(t, stamp, k)
            if role == "rgb":
                self.frame_ids.append(frame_id)
        elif role == "info":
            if self.info is None:
                self.info = reader.deserialize(raw, conn.msgtype)
        elif role == "pose":
            msg = reader.deserialize(raw, conn.msgtype)
            pose = msg.pose.pose if conn.msgtype == ODOMETRY else msg.pose
            self.track.add(stamp_ns(msg.header), pose.position, pose.orientation)
        else:
            self.tree.add(reader.deserialize(raw, conn.msgtype), is_static=role == "tf_static")


def _roles(reader: Any, ch: TopicChoice) -> dict[int, str]:
    """Connection index -> the role its messages are read in (``rgb``, ``depth``, ``info``, ``pose``,
    ``tf``, ``tf_static``)."""
    index = {id(c): k for k, c in enumerate(reader.connections)}
    pose_role = "tf" if ch.pose_kind == "tf" else "pose"
    role_of: dict[int, str] = {}
    for role, name in (
        ("rgb", ch.rgb),
        ("depth", ch.depth),
        ("info", ch.info),
        (pose_role, ch.pose),
        ("tf_static", ch.tf_static),
    ):
        if name is None:
            continue
        for conn in reader.topics[name].connections:
            role_of.setdefault(index[id(conn)], role)
    return role_of


def scan_bag(reader: Any, path: Path, ch: TopicChoice, progress: bool) -> BagScan:
    """Read the topics of ``ch`` once, in log order, with a progress bar; ``ValueError`` for a bag that
    cannot be read to the end, stamps that do not increase, or no colour or depth message."""
    where = f"ROS bag {path}"
    role_of = _roles(reader, ch)
    scan = BagScan()
    _read_all(reader, path, role_of, scan, progress)
    for name, log in ((ch.rgb, scan.colour), (ch.depth, scan.depth)):
        check_increasing(where, name, log.stamps(), log.log)
    if ch.pose is not None and ch.pose_kind != "tf":
        check_increasing(where, ch.pose, np.frombuffer(scan.track.stamps, dtype=np.int64), None)
    if not scan.colour.log:
        raise ValueError(f"{where}: no messages on the colour topic {ch.rgb}")
    if not scan.depth.log:
        raise ValueError(f"{where}: no messages on the depth topic {ch.depth}")
    return scan


def _read_all(reader: Any, path: Path, role_of: dict[int, str], scan: BagScan, progress: bool) -> None:
    """Stream the connections of ``role_of`` into ``scan``; a reader error part-way, or fewer messages than
    the bag's index lists, is a ``ValueError`` (a truncated recording is refused, not read in part)."""
    where = f"ROS bag {path}"
    index = {id(c): k for k, c in enumerate(reader.connections)}
    conns = [reader.connections[k] for k in sorted(role_of)]
    total = sum(c.msgcount for c in conns)
    bar = tqdm(total=total, desc=f"scanning {path.name}", unit="msg", disable=not progress)
    read, t = 0, None
    try:
        for item in reader.messages(connections=conns):
            read += 1
            bar.update(1)
            t = item[1]
            k = index[id(item[0])]
            scan.add(role_of[k], k, item, reader, where)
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


__all__ = [
    "REOPEN_GAP_NS",
    "BagScan",
    "ImageLog",
    "MessageCursor",
    "MessageKey",
    "check_increasing",
    "open_reader",
    "scan_bag",
]
