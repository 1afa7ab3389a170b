"""The poses of a ROS bag: ``PoseTrack``, the samples of one moving transform (a ``PoseStamped`` or
``Odometry`` topic, or one dynamic ``/tf`` link), and ``TfTree``, the frames of ``/tf`` + ``/tf_static``
and the chain from a camera frame up to the world (see ``vpr.runtime.readers.rosbag``'s docstring)."""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vpr.runtime.readers.rosbag_messages import stamp_ns, stamp_text
from vpr.runtime.readers.tum import interpolate_pose, tum_pose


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
                entry[1].add(stamp_ns(tr.header), t, q)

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


__all__ = ["PoseTrack", "TfTree"]
