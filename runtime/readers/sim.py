"""Reader of our own format (``graphvpr-sim``, version 1), as ``vpr-sim`` writes it.

Layout (``docs/formats.md``)::

    DIR/
      dataset.json                            format, format_version, generator, config, classes, ...
      manifest.csv                            one row per frame
      <sequence>/<camera>/rgb/NNNNNN.png      8-bit, 3 channels
      <sequence>/<camera>/depth/NNNNNN.png    16-bit, 1 channel, millimetres, 0 = no reading
      <sequence>/<camera>/labels/NNNNNN.png   8-bit, 1 channel, our class ids

``manifest.csv`` has a header row naming the columns ``sequence, condition, season, camera, index,
place, s, x, y, z, fx, fy, cx, cy, width, height, rgb, depth, labels, pose``; ``pose`` is 16 numbers
separated by spaces, the camera-to-world matrix in row-major order with OpenCV camera axes. The
manifest is parsed strictly: a missing column, a row of the wrong length, a non-numeric field or a pose
that is not exactly 16 numbers raises ``ValueError`` naming the file, the line and the column. Extra
columns are ignored, so a later version may add some.

Each frame: rgb BGR -> RGB; depth millimetres -> float32 metres with 0 -> NaN; labels as written, or
``None`` where the ``labels`` column is empty (an RGB-D-only dataset, ``vpr-sim --no-labels``);
intrinsics and pose from the manifest; ``meta.extra == {"season": ...}``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from vpr.runtime.classes import NUM_CLASSES
from vpr.runtime.files import check_format
from vpr.runtime.frame import Frame, FrameMeta, Intrinsics
from vpr.runtime.readers.base import (
    Dataset,
    FrameRecord,
    bgr_to_rgb,
    depth_to_metres,
    finite_float,
    frame_from_parts,
    parse_numbers,
    read_image,
)

FORMAT_NAME = "graphvpr-sim"
KNOWN_VERSIONS: tuple[int, ...] = (1,)
COLUMNS: tuple[str, ...] = (
    "sequence",
    "condition",
    "season",
    "camera",
    "index",
    "place",
    "s",
    "x",
    "y",
    "z",
    "fx",
    "fy",
    "cx",
    "cy",
    "width",
    "height",
    "rgb",
    "depth",
    "labels",
    "pose",
)
_INT_COLUMNS = ("index", "place", "width", "height")
_FLOAT_COLUMNS = ("s", "x", "y", "z", "fx", "fy", "cx", "cy")
_TEXT_COLUMNS = ("sequence", "condition", "season", "camera", "rgb", "depth", "labels")


class SimDataset(Dataset):
    """Frames of a ``graphvpr-sim`` dataset folder (``dataset.json`` + ``manifest.csv``).

    ``info`` holds the parsed ``dataset.json``. Rows keep the manifest's order (sorted by sequence,
    camera, index). Missing image files are reported when a frame is loaded.
    """

    format_name = FORMAT_NAME

    def __init__(self, root: str | Path) -> None:
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"dataset folder not found: {root}")
        self.info: dict[str, Any] = read_dataset_json(root / "dataset.json")
        super().__init__(root, read_manifest(root / "manifest.csv", root))

    def load(self, record: FrameRecord) -> Frame:
        size = record.size
        assert size is not None and record.intrinsics is not None
        rgb = read_image(record.rgb, what="rgb", bit_depth=8, channels=(3,), size=size)
        raw_depth = read_image(record.depth, what="depth", bit_depth=16, channels=(1,), size=size)
        labels = None
        if record.labels is not None:
            labels = read_image(record.labels, what="labels", bit_depth=8, channels=(1,), size=size)
        top = int(labels.max()) if labels is not None and labels.size else 0
        if top >= NUM_CLASSES:
            raise ValueError(
                f"labels image {record.labels} holds class id {top}, but our class ids are 0..{NUM_CLASSES - 1}"
            )
        depth = depth_to_metres(raw_depth, 0.001)
        return frame_from_parts(record, bgr_to_rgb(rgb), depth, labels, record.intrinsics)


def _missing(path: Path) -> str:
    return f"{path} not found: a {FORMAT_NAME} dataset has dataset.json and manifest.csv"


def read_dataset_json(path: Path) -> dict[str, Any]:
    """Parse and check ``dataset.json``: a JSON object with ``format == "graphvpr-sim"`` and a known
    ``format_version``."""
    if not path.is_file():
        raise FileNotFoundError(_missing(path))
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(info, dict):
        raise ValueError(f"{path} must hold a JSON object, found {type(info).__name__}")
    check_format(info, path, FORMAT_NAME, KNOWN_VERSIONS)
    if info.get("complete") is False:
        raise ValueError(f"{path}: the dataset is incomplete (its generation did not finish); make it again")
    return info


def read_manifest(path: Path, root: Path) -> list[FrameRecord]:
    """Parse ``manifest.csv`` into records; paths are relative to ``root``."""
    if not path.is_file():
        raise FileNotFoundError(_missing(path))
    records: list[FrameRecord] = []
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{path} is empty: expected a header row with the columns {', '.join(COLUMNS)}")
        header = [h.strip() for h in header]
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise ValueError(
                f"{path}, line 1 (header): missing column{'s' if len(missing) > 1 else ''} "
                f"{', '.join(missing)}; expected the columns {', '.join(COLUMNS)}"
            )
        col = {name: header.index(name) for name in COLUMNS}
        for fields in reader:
            line = reader.line_num
            if not fields or (len(fields) == 1 and not fields[0].strip()):
                continue  # a blank line (e.g. at the end of the file)
            if len(fields) != len(header):
                raise ValueError(f"{path}, line {line}: {len(fields)} fields, but the header has {len(header)}")
            records.append(_parse_row(path, line, root, {name: fields[i] for name, i in col.items()}))
    if not records:
        raise ValueError(f"{path} lists no frames")
    return records


def _parse_row(path: Path, line: int, root: Path, row: dict[str, str]) -> FrameRecord:
    def where(column: str) -> str:
        return f"{path}, line {line}, column {column!r}"

    ints = {name: _parse_int(row[name].strip(), where(name)) for name in _INT_COLUMNS}
    floats = {
        name: finite_float(
            row[name].strip(),
            f"{where(name)}: expected a number, found",
            f"{where(name)}: expected a finite number, found",
        )
        for name in _FLOAT_COLUMNS
    }
    texts = {name: row[name].strip() for name in _TEXT_COLUMNS}
    for name, text in texts.items():
        if not text and name != "labels":  # no labels: an RGB-D-only dataset
            raise ValueError(f"{where(name)}: empty")
    if ints["width"] <= 0 or ints["height"] <= 0:
        size = f"{ints['width']}x{ints['height']}"
        raise ValueError(f"{where('width')}: image size must be positive, found {size}")
    if ints["index"] < 0:
        raise ValueError(f"{where('index')}: frame index must be >= 0, found {ints['index']}")
    pose = parse_numbers(row["pose"].split(), 16, f"{where('pose')} (a row-major 4x4 matrix)")
    try:
        intrinsics = Intrinsics(floats["fx"], floats["fy"], floats["cx"], floats["cy"])
    except ValueError as e:
        raise ValueError(f"{where('fx')}: {e}") from None
    rgb = root / texts["rgb"]
    meta = FrameMeta(
        source=str(rgb),
        sequence=texts["sequence"],
        condition=texts["condition"],
        camera=texts["camera"],
        index=ints["index"],
        place=ints["place"],
        position=(floats["x"], floats["y"], floats["z"]),
        extra={"season": texts["season"]},
    )
    return FrameRecord(
        meta=meta,
        rgb=rgb,
        depth=root / texts["depth"],
        labels=root / texts["labels"] if texts["labels"] else None,
        pose=pose,
        intrinsics=intrinsics,
        size=(ints["width"], ints["height"]),
    )


def _parse_int(text: str, where: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{where}: expected an integer, found {text!r}") from None


__all__ = ["COLUMNS", "FORMAT_NAME", "KNOWN_VERSIONS", "SimDataset", "read_dataset_json", "read_manifest"]
