"""The messages of a ROS bag: their type names, the ``rosbags`` import, header stamps read from raw bytes,
and the decoding of colour and depth images (the encodings and the ``compressedDepth`` layout are
described in ``vpr.runtime.readers.rosbag``'s docstring)."""

from __future__ import annotations

import struct
import sys
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from vpr.runtime.readers.base import bgr_to_rgb, depth_to_metres

INSTALL_HINT = "pip install 'graphvpr[recordings]'"

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
#: Depth encodings in millimetres (the others: ``32FC1``, metres).
MILLIMETRE_ENCODINGS = ("16UC1", "mono16")
#: compressedDepth: ``int32`` format + ``float32`` depthQuantA + ``float32`` depthQuantB.
COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")


def import_rosbags() -> tuple[Any, Callable[..., Any], Any]:
    """``(AnyReader, get_typestore, Stores)`` from ``rosbags``; ``ImportError`` with the install command."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as e:
        raise ImportError(f"reading ROS bags needs the rosbags library ({e}); install it: {INSTALL_HINT}") from None
    return AnyReader, get_typestore, Stores


# ------------------------------------------------------------------------------------ stamps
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


def stamp_ns(header: Any) -> int:
    """A deserialized ``std_msgs/Header``'s stamp in ns."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


# ------------------------------------------------------------------------------------ image decoding
def _as_bytes(data: Any) -> np.ndarray:
    """A message's ``data`` field as a uint8 array (rosbags gives an array or bytes)."""
    return data if isinstance(data, np.ndarray) else np.frombuffer(memoryview(data), dtype=np.uint8)


def _pixels(msg: Any, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    """An ``Image`` message's data as ``(H, W, channels)`` of ``dtype`` (native byte order), honouring
    ``step`` and ``is_bigendian``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dtype = np.dtype(dtype)
    row = w * channels * dtype.itemsize
    data = _as_bytes(msg.data)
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
        image = cv2.imdecode(_as_bytes(msg.data), cv2.IMREAD_COLOR)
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
    (see ``vpr.runtime.readers.rosbag``'s docstring for the layout)."""
    encoding = fmt.split(";", maxsplit=1)[0].strip()
    if "rvl" in fmt.lower():
        raise ValueError(f"{where}: compressedDepth RVL ({fmt!r}) is not supported, only the PNG variant")
    buf = _as_bytes(data)
    if buf.size <= COMPRESSED_DEPTH_HEADER.size:
        raise ValueError(f"{where}: compressedDepth message of {buf.size} bytes, shorter than its 12-byte header")
    _, quant_a, quant_b = COMPRESSED_DEPTH_HEADER.unpack(buf[: COMPRESSED_DEPTH_HEADER.size].tobytes())
    image = cv2.imdecode(buf[COMPRESSED_DEPTH_HEADER.size :], cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2 or image.dtype != np.uint16:
        found = "nothing decodable" if image is None else f"{image.dtype} with shape {image.shape}"
        raise ValueError(f"{where}: compressedDepth ({fmt!r}) must hold a 1-channel 16-bit PNG, found {found}")
    if encoding in MILLIMETRE_ENCODINGS:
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
    if enc in MILLIMETRE_ENCODINGS:
        return depth_to_metres(_pixels(msg, np.uint16, 1, where)[:, :, 0], 1e-3)
    if enc == "32FC1":
        return _float_depth(_pixels(msg, np.float32, 1, where)[:, :, 0])
    raise ValueError(f"{where}: depth encoding {enc!r} not supported; valid: {', '.join(DEPTH_ENCODINGS)}")


def image_kind(msg: Any, msgtype: str) -> tuple[str, str]:
    """``(detail for messages, "colour" | "depth" | "other")`` of an image topic's message: a
    ``CompressedImage`` by its ``format``, an ``Image`` by its ``encoding``."""
    if msgtype == COMPRESSED:
        fmt = str(msg.format)
        return f"format {fmt!r}", "depth" if "compresseddepth" in fmt.lower() else "colour"
    enc = str(msg.encoding)
    kind = "colour" if enc in COLOUR_ENCODINGS else "depth" if enc in DEPTH_ENCODINGS else "other"
    return f"encoding {enc}", kind


__all__ = [
    "CAMERA_INFO",
    "COLOUR_ENCODINGS",
    "COMPRESSED",
    "COMPRESSED_DEPTH_HEADER",
    "DEPTH_ENCODINGS",
    "IMAGE",
    "INSTALL_HINT",
    "MILLIMETRE_ENCODINGS",
    "ODOMETRY",
    "POSE_STAMPED",
    "TF_MESSAGE",
    "decode_colour",
    "decode_compressed_depth",
    "decode_depth",
    "header_of",
    "image_kind",
    "import_rosbags",
    "stamp_ns",
    "stamp_text",
]
