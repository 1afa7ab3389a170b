"""How a ROS bag is read: ``RosbagOptions`` (the reader's options) and ``choose_topics``, which picks the
colour, depth, camera info and pose topics from the bag, by the options or by message type (the rules are
in ``vpr.runtime.readers.rosbag``'s docstring), as a ``TopicChoice``."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from vpr.runtime.frame import Intrinsics
from vpr.runtime.readers.base import check_positive, parse_numbers
from vpr.runtime.readers.rosbag_messages import (
    CAMERA_INFO,
    COLOUR_ENCODINGS,
    COMPRESSED,
    DEPTH_ENCODINGS,
    IMAGE,
    ODOMETRY,
    POSE_STAMPED,
    TF_MESSAGE,
    image_kind,
)

#: ``pose_topic`` value that switches poses off.
NO_POSES = "none"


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
    """How a bag is read (see ``vpr.runtime.readers.rosbag``'s docstring). ``None`` topics and frames are
    chosen from the bag."""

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


@dataclass(frozen=True)
class TopicChoice:
    """The topics a bag is read with and what kind of pose source ``pose`` is (``"pose"``, ``"tf"``, ``""``)."""

    rgb: str
    depth: str
    info: str | None
    pose: str | None
    pose_kind: str
    tf_static: str | None = None


def peek_kind(reader: Any, info: Any) -> tuple[str, str]:
    """``(detail for messages, "colour" | "depth" | "other")`` of an image topic, from its first message."""
    messages = reader.messages(connections=info.connections)
    try:
        item = next(messages, None)
    finally:
        messages.close()
    if item is None:
        return "no messages", "other"
    conn, _, raw = item
    return image_kind(reader.deserialize(raw, conn.msgtype), conn.msgtype)


def _sibling_info(rgb: str) -> str:
    base = rgb.removesuffix("/compressed").removesuffix("/compressedDepth")
    return base.rsplit("/", 1)[0] + "/camera_info"


@dataclass
class _Offer:
    """The topics a bag offers, by name and message type, and what the image topics hold (their first
    message's encoding or format), for choosing among them and for the error messages."""

    topics: dict[str, Any]
    where: str
    details: dict[str, str] = field(default_factory=dict)
    kinds: dict[str, str] = field(default_factory=dict)

    @classmethod
    def of(cls, reader: Any, path: Path, options: RosbagOptions) -> _Offer:
        offer = cls(reader.topics, f"ROS bag {path}")
        given = (options.rgb_topic, options.depth_topic)
        if None in given:  # an image topic to choose: class the images by their first message
            for name in offer.named(IMAGE, COMPRESSED):
                if name not in given:
                    offer.details[name], offer.kinds[name] = peek_kind(reader, offer.topics[name])
        return offer

    def msgtype(self, name: str) -> str | None:
        return self.topics[name].msgtype if name in self.topics else None

    def named(self, *msgtypes: str) -> list[str]:
        """The topics of these message types, in the bag's order."""
        return [name for name, info in self.topics.items() if info.msgtype in msgtypes]

    def of_kind(self, kind: str, other: str | None) -> list[str]:
        return [n for n in self.named(IMAGE, COMPRESSED) if self.kinds.get(n) == kind and n != other]

    def describe(self, names: Sequence[str]) -> str:
        parts = []
        for name in names:
            extra = f", {self.details[name]}" if self.details.get(name) else ""
            parts.append(f"{name} ({self.topics[name].msgtype}{extra})")
        return ", ".join(parts) or "none"

    def pick(self, role: str, option: str, given: str | None, candidates: list[str]) -> str | None:
        """The one candidate (or ``given``, which must be one); ``None`` for no candidate, ``ValueError`` for
        several."""
        if given is not None:
            if given not in candidates:
                kind = "image" if role in ("colour", "depth") else role
                article = "an" if kind[0] in "aeiou" else "a"
                raise ValueError(
                    f"{self.where}: {option}={given!r} is not {article} {kind} topic; {kind} topics: "
                    f"{self.describe(candidates)}"
                )
            return given
        if len(candidates) > 1:
            raise ValueError(
                f"{self.where}: several {role} topics, choose one with {option}=: {self.describe(candidates)}"
            )
        return candidates[0] if candidates else None


def choose_topics(reader: Any, path: Path, options: RosbagOptions) -> TopicChoice:
    """The topics the open bag ``reader`` (at ``path``) is read with; ``ValueError`` listing the candidates
    where a topic is missing or several fit."""
    offer = _Offer.of(reader, path, options)
    rgb, depth = _image_topics(offer, options)
    info = _info_topic(offer, options, rgb)
    return _pose_topics(offer, options, TopicChoice(rgb, depth, info, None, ""))


def _image_topics(offer: _Offer, o: RosbagOptions) -> tuple[str, str]:
    images = offer.named(IMAGE, COMPRESSED)
    all_images = f"; image topics: {offer.describe(images)}"
    rgb_cands = images if o.rgb_topic is not None else offer.of_kind("colour", o.depth_topic)
    rgb = offer.pick("colour", "rgb_topic", o.rgb_topic, rgb_cands)
    if rgb is None:
        raise ValueError(
            f"{offer.where}: no colour topic ({IMAGE} {'/'.join(COLOUR_ENCODINGS)} or {COMPRESSED}){all_images}"
        )
    dep_cands = [n for n in images if n != rgb] if o.depth_topic is not None else offer.of_kind("depth", rgb)
    dep = offer.pick("depth", "depth_topic", o.depth_topic, dep_cands)
    if dep is None:
        raise ValueError(
            f"{offer.where}: no depth topic ({IMAGE} {'/'.join(DEPTH_ENCODINGS)} or {COMPRESSED} compressedDepth)"
            f"{all_images}"
        )
    return rgb, dep


def _info_topic(offer: _Offer, o: RosbagOptions, rgb: str) -> str | None:
    if o.info_topic is None and o.intrinsics is not None:
        return None  # the given intrinsics win: no camera info needed
    infos = offer.named(CAMERA_INFO)
    if o.info_topic is None and len(infos) > 1 and _sibling_info(rgb) in infos:
        return _sibling_info(rgb)
    info = offer.pick("camera info", "info_topic", o.info_topic, infos)
    if info is None and o.intrinsics is None:
        raise ValueError(
            f"{offer.where}: no camera intrinsics: the bag has no {CAMERA_INFO} topic; give intrinsics=(fx, fy, cx, cy)"
        )
    return info


def _pose_topics(offer: _Offer, o: RosbagOptions, images: TopicChoice) -> TopicChoice:
    """``images`` with the pose source: none, a pose topic, or ``/tf`` (with its ``/tf_static``)."""
    if o.pose_topic == NO_POSES:
        return images
    tfs = offer.named(TF_MESSAGE)
    dynamic_tfs = [n for n in tfs if not n.endswith("_static")]
    poses = offer.named(POSE_STAMPED, ODOMETRY)
    cands = poses + (dynamic_tfs or tfs) if o.pose_topic is None else poses + tfs
    try:
        pose = offer.pick("pose", "pose_topic", o.pose_topic, cands)
    except ValueError as e:
        raise ValueError(f"{e} (or pose_topic={NO_POSES!r} for none)") from None
    if pose is None:
        return images
    if offer.msgtype(pose) != TF_MESSAGE:
        return replace(images, pose=pose, pose_kind="pose")
    if pose.endswith("_static"):
        return replace(images, pose_kind="tf", tf_static=pose)
    static = pose + "_static"
    return replace(images, pose=pose, pose_kind="tf", tf_static=static if offer.msgtype(static) == TF_MESSAGE else None)


__all__ = ["NO_POSES", "RosbagOptions", "TopicChoice", "choose_topics", "parse_intrinsics", "peek_kind"]
