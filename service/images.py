"""The png/jpeg frames of a request: their size and kind read from the file's header before anything is
decoded (a PNG's IHDR chunk, a JPEG's SOF segment), then the decoding, checked against that header.

Every problem is a ``ProtocolError`` (``bad_image``) naming the frame (``where``); the caller checks the
size against ``Limits`` between reading the header and decoding.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

from vpr.service.errors import BAD_IMAGE, ProtocolError
from vpr.service.strict_json import clip

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_COLOUR = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale+alpha", 6: "RGBA"}
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
_JPEG_MAX_STEPS = 4096


def image_size(encoding: str, name: str, buf: bytes | memoryview, where: str) -> tuple[int, int]:
    """(height, width) of a png/jpeg frame from its header, whose kind must suit array ``name``."""
    if not len(buf):
        raise ProtocolError(BAD_IMAGE, f"{where}: the {encoding} frame is empty")
    if encoding == "png":
        w, h, bit_depth, colour = png_header(buf, where)
        check_png_kind(where, name, bit_depth, colour)
    else:
        w, h, precision, components = jpeg_header(buf, where)
        check_jpeg_kind(where, precision, components)
    if w < 1 or h < 1:
        raise ProtocolError(BAD_IMAGE, f"{where}: the {encoding} header gives an empty image ({w}x{h})")
    return h, w


def png_header(buf: bytes | memoryview, where: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk (bytes 16..26), CRC checked."""
    if bytes(buf[:8]) != _PNG_SIGNATURE:
        raise ProtocolError(BAD_IMAGE, f"{where}: not a PNG (no PNG signature)")
    if len(buf) < 33:
        raise ProtocolError(BAD_IMAGE, f"{where}: truncated PNG ({len(buf)} bytes, no complete IHDR chunk)")
    length, kind = struct.unpack(">I4s", buf[8:16])
    if kind != b"IHDR" or length != 13:
        raise ProtocolError(BAD_IMAGE, f"{where}: corrupt PNG (the first chunk is not a 13-byte IHDR)")
    (crc,) = struct.unpack(">I", buf[29:33])
    if zlib.crc32(buf[12:29]) != crc:
        raise ProtocolError(BAD_IMAGE, f"{where}: corrupt PNG (IHDR CRC mismatch)")
    w, h, bit_depth, colour = struct.unpack(">IIBB", buf[16:26])
    return w, h, bit_depth, colour


def check_png_kind(where: str, name: str, bit_depth: int, colour: int) -> None:
    found = f"{bit_depth}-bit {_PNG_COLOUR.get(colour, f'colour type {colour}')}"
    if name == "rgb":
        ok = colour == 3 or (colour in (2, 6) and bit_depth == 8)
        need = "an 8-bit RGB (or RGBA, alpha ignored, or palette) PNG"
    elif name == "depth":
        ok = colour == 0 and bit_depth == 16
        need = "a 16-bit grayscale PNG of millimetres"
    else:
        ok = colour == 0 and bit_depth == 8
        need = "an 8-bit grayscale PNG of class ids"
    if not ok:
        raise ProtocolError(BAD_IMAGE, f"{where}: {name} must be {need}; the PNG is {found}")


def check_jpeg_kind(where: str, precision: int, components: int) -> None:
    """Only rgb may be a JPEG: an 8-bit, 3-component one."""
    if precision != 8:
        raise ProtocolError(BAD_IMAGE, f"{where}: a {precision}-bit JPEG; rgb JPEGs must be 8-bit")
    if components != 3:
        kind = "a grayscale" if components == 1 else f"a {components}-component"
        raise ProtocolError(BAD_IMAGE, f"{where}: {kind} JPEG; rgb must be a 3-channel colour image")


def jpeg_header(buf: bytes | memoryview, where: str) -> tuple[int, int, int, int]:
    """(width, height, precision, components) from a JPEG's first SOF segment, walking the segments
    before it (at most ``_JPEG_MAX_STEPS`` markers and fill bytes)."""
    if len(buf) < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        raise ProtocolError(BAD_IMAGE, f"{where}: not a JPEG (no SOI marker)")
    i = 2
    for _ in range(_JPEG_MAX_STEPS):
        marker, i = _jpeg_marker(buf, i, where)
        if marker is None or marker == 0x01 or 0xD0 <= marker <= 0xD7:  # a fill byte; TEM, RSTn: no length
            continue
        length = _jpeg_segment_length(buf, i, marker, where)
        if marker in _JPEG_SOF:
            if length < 8:
                raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (short frame header)")
            h = (buf[i + 3] << 8) | buf[i + 4]
            w = (buf[i + 5] << 8) | buf[i + 6]
            return w, h, buf[i + 2], buf[i + 7]
        i += length
    raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (no frame header in the first {_JPEG_MAX_STEPS} markers)")


def _jpeg_marker(buf: bytes | memoryview, i: int, where: str) -> tuple[int | None, int]:
    """The marker at byte ``i`` (``0xFF``, then its code) and the byte after it; ``None`` for a fill byte
    (``0xFF`` followed by another ``0xFF``: the marker comes later)."""
    n = len(buf)
    if i >= n:
        raise ProtocolError(BAD_IMAGE, f"{where}: truncated JPEG (no frame header)")
    if buf[i] != 0xFF:
        raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (expected a marker at byte {i})")
    i += 1
    if i < n and buf[i] == 0xFF:
        return None, i
    if i >= n:
        raise ProtocolError(BAD_IMAGE, f"{where}: truncated JPEG (no frame header)")
    return buf[i], i + 1


def _jpeg_segment_length(buf: bytes | memoryview, i: int, marker: int, where: str) -> int:
    """The length of the segment of ``marker`` whose length field starts at byte ``i`` (it counts itself)."""
    if marker in (0xDA, 0xD9):
        raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (image data before any frame header)")
    if marker in (0x00, 0xD8):
        raise ProtocolError(BAD_IMAGE, f"{where}: corrupt JPEG (unexpected marker 0x{marker:02X} at byte {i - 1})")
    if i + 2 > len(buf):
        raise ProtocolError(BAD_IMAGE, f"{where}: truncated JPEG (no frame header)")
    length = (buf[i] << 8) | buf[i + 1]
    if length < 2 or i + length > len(buf):
        raise ProtocolError(BAD_IMAGE, f"{where}: corrupt or truncated JPEG (segment at byte {i - 2})")
    return length


def imdecode(where: str, encoding: str, buf: bytes | memoryview, size: tuple[int, int]) -> np.ndarray:
    """Decode a png/jpeg frame whose header said it is ``size`` (height, width); the result must be that size."""
    try:
        image = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:
        raise ProtocolError(BAD_IMAGE, f"{where}: the {encoding} image does not decode: {clip(str(exc))}") from None
    if image is None:
        raise ProtocolError(BAD_IMAGE, f"{where}: the {encoding} image does not decode (corrupt or truncated)")
    if image.shape[:2] != size:
        raise ProtocolError(
            BAD_IMAGE,
            f"{where}: the {encoding} image decodes to {image.shape[1]}x{image.shape[0]}, its header says "
            f"{size[1]}x{size[0]} (width x height)",
        )
    return image


def check_decoded(where: str, encoding: str, image: np.ndarray, dtype: np.dtype, channels: tuple[int, ...]) -> None:
    found = 1 if image.ndim == 2 else image.shape[2]
    if image.dtype != dtype or found not in channels:
        raise ProtocolError(
            BAD_IMAGE,
            f"{where}: the {encoding} image decodes to {found} channel(s) of {image.dtype}, "
            f"expected {' or '.join(map(str, channels))} channel(s) of {dtype}",
        )
