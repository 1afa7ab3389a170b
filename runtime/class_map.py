"""Class-map files: how to feed a segmentation model without graphvpr metadata, and what its outputs mean.

``load_class_map`` reads one and checks what does not depend on the model (the outer form and the class
table ``classes``); its ``input`` and ``output`` sections are checked against the model when a
``Segmenter`` loads it (``vpr.runtime.segmenter_info``). ``docs/segmenter.md`` describes the format.

Imports numpy only.
"""

from __future__ import annotations

import difflib
import json
from collections.abc import Mapping
from pathlib import Path

from vpr.runtime.classes import CLASS_IDS, CLASS_NAMES, NUM_CLASSES
from vpr.runtime.json_fields import ANY, STRING, check_format_fields, read_fields, section, show, unknown_fields

CLASS_MAP_FORMAT = "graphvpr-segmenter-map"
CLASS_MAP_FORMAT_VERSION = 1
KNOWN_CLASS_MAP_VERSIONS = (1,)
#: Output indices a class map may list (label outputs are looked up in a table this long at most).
MAX_OUTPUT_INDEX = 65535
DOCS = "docs/segmenter.md"

#: The errors for a document of another format or version (``check_format_fields``).
_FORMAT_ERRORS = (
    "{where}: format is {found}, expected {expected!r}: not a graphvpr class-map file (" + DOCS + ")",
    "{where}: format_version is {found}; this runtime reads {reads}",
)
#: The fields of a class-map document (``input`` and ``output``: ``segmenter_info``'s tables).
MAP_FIELDS = {"format": ANY, "format_version": ANY, "description": STRING, "input": ANY, "output": ANY, "classes": ANY}


def load_class_map(source: str | Path | Mapping) -> tuple[dict, str]:
    """Read a class-map file (or take an already parsed document) and check its outer form.

    Returns the document and a name for messages (the file name). The sections are checked against the
    model when a ``Segmenter`` loads it; ``docs/segmenter.md`` describes the format.
    """
    if isinstance(source, Mapping):
        doc, where = dict(source), "class map"
    else:
        path = Path(source)
        doc, where = _read(path), str(path)
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: a class-map file holds a JSON object, got {show(doc)} ({DOCS})")
    check_format_fields(doc, where, CLASS_MAP_FORMAT, KNOWN_CLASS_MAP_VERSIONS, _FORMAT_ERRORS)
    unknown = unknown_fields(doc, MAP_FIELDS)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)}; valid: {', '.join(sorted(MAP_FIELDS))}")
    read_fields(doc, MAP_FIELDS, where)
    map_classes(doc, where)  # the class table does not depend on the model: fail early
    return doc, where


def _read(path: Path) -> object:
    if not path.is_file():
        raise FileNotFoundError(f"class-map file not found: {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path} is not a valid JSON class-map file: {exc} ({DOCS})") from exc


def map_classes(doc: Mapping, where: str) -> dict[int, int]:
    """A class map's ``classes``: ``{"<output index>": <our class name or id>}``."""
    sec = section(doc, "classes", where)
    if not any(not k.startswith("_") for k in sec):
        raise ValueError(f"{where}: classes is empty; map at least one output index to one of our classes")
    out: dict[int, int] = {}
    for key, value in sec.items():
        if key.startswith("_"):  # a comment
            continue
        if not (key.isdigit() and key.isascii() and int(key) <= MAX_OUTPUT_INDEX):
            raise ValueError(
                f"{where}: classes key {key!r} is not a model output index (a whole number 0..{MAX_OUTPUT_INDEX} "
                'written as a string, e.g. "0")'
            )
        index = int(key)
        if index in out:
            raise ValueError(f"{where}: classes lists output index {index} twice")
        out[index] = our_class(value, where, f"classes[{key!r}]")
    return out


def our_class(v: object, where: str, path: str) -> int:
    """Our class id of a class-map value: a class name or an id."""
    if isinstance(v, str):
        if v in CLASS_IDS:
            return CLASS_IDS[v]
        close = difflib.get_close_matches(v, CLASS_NAMES, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(
            f"{where}: {path} is {v!r}, not one of our class names{hint}; valid: {', '.join(CLASS_NAMES)} "
            "(docs/classes.md)"
        )
    if isinstance(v, int) and not isinstance(v, bool) and 0 <= v < NUM_CLASSES:
        return v
    raise ValueError(
        f"{where}: {path} must be one of our class names or ids 0..{NUM_CLASSES - 1}, got {show(v)}; "
        f"valid names: {', '.join(CLASS_NAMES)}"
    )
