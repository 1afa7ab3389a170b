"""A place match drawn the way a person checks it: the query beside the database entry it matched.

The picture (``draw_match``), top to bottom:

- **A caption band** (white text on a dark band): the title (``title_for`` of the recogniser's reply:
  verified or not and why, the recognised place and its confidence, the inliers, the relative pose), then
  a legend line (what the line colours mean and how many of each there are) and a swatch per class of
  the boxes drawn.
- **The query** (left) and **the matched entry** (right), side by side, the entry scaled to the query's
  height. On each, the blob boxes that verification compared (the scene-graph nodes, thin outlines in
  their class colours, ``vpr.runtime.classes``). Lines join the centres of corresponding boxes: green for
  the inliers (blobs that agree with the one rigid motion found between the two cameras), thin red for
  the other putative correspondences (the same class, but not on that motion; at most ``MAX_OUTLIER_LINES``
  of them, so the picture stays readable). A right match shows many green lines joining the same objects
  (the same pole, the same car) in the two views; a wrong one shows few, or green lines between
  different objects that happen to share a class.
- Without the entry's image (a database built from frames that are not at hand), the right panel is a
  schematic: a dark canvas with the entry's boxes filled in their class colours. Without verification
  details (verification off, or an entry without scene structure) the images are drawn bare, with the
  title.

``find_frame`` finds the dataset frame an entry was enrolled from (``vpr-db build`` writes its sequence,
camera and index into the entry's metadata), so the entry's image can be drawn.

Imports numpy and OpenCV only.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from vpr.runtime.classes import CLASS_NAMES, palette

INLIER_RGB = (0, 255, 0)
OUTLIER_RGB = (255, 40, 40)
BAND_RGB = (24, 24, 24)  # the caption band
CANVAS_RGB = (40, 40, 40)  # the schematic panel, and the gap between the panels
TEXT_RGB = (255, 255, 255)
MAX_OUTLIER_LINES = 25  # the most outlier lines drawn, so the picture stays readable
GAP = 6  # pixels between the two panels
MIN_PANEL_HEIGHT = 360  # smaller frames are enlarged (by a whole factor) so the text and boxes stay legible
MAX_PANEL_HEIGHT = 720  # larger ones are reduced
_FONT = cv2.FONT_HERSHEY_SIMPLEX


# ----------------------------------------------------------------------------------------- the picture


def draw_match(
    out: str | Path,
    query_rgb: np.ndarray,
    details: dict | None,
    match_rgb: np.ndarray | None,
    title: str,
) -> Path:
    """Write the picture of a match (module docstring) to the PNG ``out`` (its folder is created).

    Args:
        query_rgb: the query frame, (H, W, 3) uint8 RGB.
        details: ``Recognition.details_json()``: ``query`` and ``match`` (each ``labels`` and ``boxes``
            ``[x, y, w, h]`` in pixels of its own frame, or ``match`` None), ``inlier_pairs`` and
            ``outlier_pairs`` (``[query node, match node]``). None draws no boxes or lines.
        match_rgb: the matched entry's frame, (H', W', 3) uint8 RGB, or None for the schematic.
        title: the caption (``title_for``); newlines start new lines, long lines are wrapped.

    At most ``MAX_OUTLIER_LINES`` outlier lines are drawn (the first ones: the most distinctive pairs).
    Returns the path written. Raises ValueError for an image that is not HxWx3 uint8.
    """
    out = Path(out)
    img = render_match(query_rgb, details, match_rgb, title)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {out}")
    return out


def render_match(
    query_rgb: np.ndarray,
    details: dict | None,
    match_rgb: np.ndarray | None,
    title: str,
    max_outliers: int | None = None,
) -> np.ndarray:
    """The picture ``draw_match`` writes, as an (H, W, 3) uint8 RGB array."""
    _check_image(query_rgb, "query_rgb")
    if match_rgb is not None:
        _check_image(match_rgb, "match_rgb")
    m_side = _side(details, "match")
    q_side = _side(details, "query") if m_side is not None else None  # nothing to compare: the images alone
    hq, wq = query_rgb.shape[:2]
    s = display_scale(hq)
    ph = max(1, round(hq * s))
    left = _resize(query_rgb, max(1, round(wq * s)), ph)
    right, sm, right_note = _match_panel(match_rgb, m_side, (wq, hq), ph)
    fs = _font_scale(ph)
    inliers = _pairs(details, "inlier_pairs", q_side, m_side)
    outliers = _pairs(details, "outlier_pairs", q_side, m_side)
    shown = outliers[: max(0, MAX_OUTLIER_LINES if max_outliers is None else max_outliers)]
    if q_side is not None:
        _boxes(left, q_side, s, filled=False)
    if m_side is not None:
        _boxes(right, m_side, sm, filled=match_rgb is None)
    _label(left, "QUERY", fs)
    _label(right, right_note, fs)
    panels = np.empty((ph, left.shape[1] + GAP + right.shape[1], 3), np.uint8)
    panels[:] = CANVAS_RGB
    panels[:, : left.shape[1]] = left
    panels[:, left.shape[1] + GAP :] = right
    if q_side is not None and m_side is not None:
        ends = (q_side[1], s, 0), (m_side[1], sm, left.shape[1] + GAP)
        thick = max(1, round(fs * 3))
        _lines(panels, shown, ends, OUTLIER_RGB, max(1, thick - 1))
        _lines(panels, inliers, ends, INLIER_RGB, thick)
    legend = _legend(details, q_side, m_side, len(inliers), len(outliers), len(shown))
    classes = sorted({int(c) for side in (q_side, m_side) if side is not None for c in side[0]})
    band = _caption(panels.shape[1], [*str(title).split("\n"), legend], classes, fs)
    return np.concatenate([band, panels], axis=0)


def _match_panel(
    match_rgb: np.ndarray | None, side: tuple | None, query_size: tuple[int, int], height: int
) -> tuple[np.ndarray, float, str]:
    """The right panel at ``height`` pixels, its scale and its label: the entry's image, or the schematic's
    canvas."""
    if match_rgb is not None:
        hm, wm = match_rgb.shape[:2]
        sm = height / hm
        return _resize(match_rgb, max(1, round(wm * sm)), height), sm, "MATCH"
    mw, mh = _schematic_size(query_size, side)
    sm = height / mh
    canvas = np.empty((height, max(1, round(mw * sm)), 3), np.uint8)
    canvas[:] = CANVAS_RGB
    return canvas, sm, "MATCH (no image: its blobs)" if side is not None else "MATCH (no image)"


def _lines(
    panels: np.ndarray,
    pairs: Sequence[tuple[int, int]],
    ends: tuple[tuple[np.ndarray, float, int], tuple[np.ndarray, float, int]],
    colour: tuple[int, int, int],
    thickness: int,
) -> None:
    """Join the centres of each pair's boxes; ``ends``: per side, its boxes, its scale and its panel's x."""
    (q_boxes, s, _), (m_boxes, sm, x0) = ends
    for a, b in pairs:
        p = _centre(q_boxes[a], s)
        q = _centre(m_boxes[b], sm)
        q = (q[0] + x0, q[1])
        cv2.line(panels, p, q, colour, thickness, cv2.LINE_AA)
        cv2.circle(panels, p, thickness + 1, colour, -1, cv2.LINE_AA)
        cv2.circle(panels, q, thickness + 1, colour, -1, cv2.LINE_AA)


def _legend(details: dict | None, q_side: tuple | None, m_side: tuple | None, n_in: int, n_out: int, shown: int) -> str:
    """The legend line: what the lines mean and how many of each there are, or why there are none."""
    if details is None:
        return "no verification details: no boxes or correspondences drawn"
    if m_side is None:
        return "the entry keeps no scene structure: no boxes or correspondences drawn"
    more = f" (showing {shown})" if shown < n_out else ""
    return (
        f"green: {_count(n_in, 'inlier pair')} | red: {_count(n_out, 'outlier pair')}{more} | "
        f"boxes: blobs of query {len(q_side[0]) if q_side else 0}, match {len(m_side[0])}"
    )


def _count(n: int, what: str) -> str:
    return f"{n} {what}" + ("" if n == 1 else "s")


def display_scale(height: int) -> float:
    """How much a frame of ``height`` pixels is enlarged (a whole factor) or reduced for drawing."""
    if height < MIN_PANEL_HEIGHT:
        return float(min(4, math.ceil(MIN_PANEL_HEIGHT / height)))
    if height > MAX_PANEL_HEIGHT:
        return MAX_PANEL_HEIGHT / height
    return 1.0


def _check_image(a: object, name: str) -> None:
    if not (isinstance(a, np.ndarray) and a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8 and a.size):
        got = f"an array of shape {a.shape} and dtype {a.dtype}" if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"{name} must be an HxWx3 uint8 RGB image, got {got}")


def _resize(img: np.ndarray, w: int, h: int) -> np.ndarray:
    if (w, h) == (img.shape[1], img.shape[0]):
        return img.copy()
    enlarge = h > img.shape[0]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST if enlarge else cv2.INTER_AREA)


def _side(details: dict | None, key: str) -> tuple[np.ndarray, np.ndarray] | None:
    """One side's (labels (N,), boxes (N, 4)) of ``details``, or None where it has none."""
    if not isinstance(details, dict) or not isinstance(details.get(key), dict):
        return None
    d = details[key]
    labels = np.asarray(d.get("labels") or [], np.int64).reshape(-1)
    boxes = np.asarray(d.get("boxes") or [], np.float64).reshape(-1, 4)
    n = min(len(labels), len(boxes))
    return labels[:n], boxes[:n]


def _pairs(details: dict | None, key: str, q: tuple | None, m: tuple | None) -> list[tuple[int, int]]:
    """The correspondences of ``details[key]`` whose nodes both sides have."""
    if q is None or m is None or not isinstance(details, dict):
        return []
    raw = np.asarray(details.get(key) or [], np.int64).reshape(-1, 2)
    ok = (raw[:, 0] >= 0) & (raw[:, 0] < len(q[0])) & (raw[:, 1] >= 0) & (raw[:, 1] < len(m[0]))
    return [(int(a), int(b)) for a, b in raw[ok]]


def _schematic_size(query_size: tuple[int, int], side: tuple | None) -> tuple[int, int]:
    """The (width, height) of the entry's frame as far as its boxes tell: the query's, or larger where
    the boxes reach beyond it."""
    w, h = query_size
    if side is not None and len(side[1]):
        b = side[1]
        w = max(w, math.ceil(float(np.max(b[:, 0] + b[:, 2]))))
        h = max(h, math.ceil(float(np.max(b[:, 1] + b[:, 3]))))
    return w, h


def _colour(label: int) -> tuple[int, int, int]:
    pal = palette()
    return tuple(int(v) for v in pal[label]) if 0 <= label < len(pal) else (255, 255, 255)


def _centre(box: np.ndarray, s: float) -> tuple[int, int]:
    x, y, w, h = box
    return round((x + w / 2) * s), round((y + h / 2) * s)


def _boxes(img: np.ndarray, side: tuple[np.ndarray, np.ndarray], s: float, filled: bool) -> None:
    """Draw one side's boxes on its panel (scaled by ``s``): outlines, or filled for the schematic."""
    labels, boxes = side
    if filled:  # the largest boxes first, so none hides a smaller one
        order = np.argsort(-(boxes[:, 2] * boxes[:, 3]), kind="stable")
        labels, boxes = labels[order], boxes[order]
    for c, (x, y, w, h) in zip(labels, boxes, strict=True):
        p0 = (round(x * s), round(y * s))
        p1 = (max(p0[0], round((x + w) * s) - 1), max(p0[1], round((y + h) * s) - 1))
        colour = _colour(int(c))
        if filled:
            cv2.rectangle(img, p0, p1, colour, -1)
            cv2.rectangle(img, p0, p1, tuple(v // 2 for v in colour), 1)
        else:
            cv2.rectangle(img, p0, p1, colour, 1)


def _font_scale(panel_height: int) -> float:
    return float(np.clip(0.55 * panel_height / 480, 0.45, 0.8))


def put_text(
    img: np.ndarray,
    text: str,
    org: tuple[int, int],
    scale: float,
    colour: tuple[int, int, int] = TEXT_RGB,
    outline: bool = True,
) -> None:
    """``cv2.putText`` (anti-aliased, stroke width from ``scale``), with a one-pixel black outline so the
    text reads on any image. The outline is the same text shifted by a pixel each way, not a thicker
    stroke: a thicker stroke widens the glyphs' advance in some OpenCV versions and the two passes drift
    apart."""
    t = max(1, round(scale * 2))
    if outline:
        x, y = org
        for dx, dy in ((-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)):
            cv2.putText(img, text, (x + dx, y + dy), _FONT, scale, (0, 0, 0), t, cv2.LINE_AA)
    cv2.putText(img, text, org, _FONT, scale, colour, t, cv2.LINE_AA)


def _label(img: np.ndarray, text: str, fs: float) -> None:
    (_, th), _ = cv2.getTextSize(text, _FONT, fs, 1)
    put_text(img, text, (8, 8 + th), fs)


def _wrap(line: str, width: int, fs: float) -> list[str]:
    """``line`` broken into pieces no wider than ``width`` pixels: at `` | `` where it can, else at spaces."""

    def fits(t: str) -> bool:
        return cv2.getTextSize(t, _FONT, fs, max(1, round(fs * 2)))[0][0] <= width

    out: list[str] = []
    cur = ""
    for part in line.split(" | "):
        cand = f"{cur} | {part}" if cur else part
        if fits(cand):
            cur = cand
            continue
        if cur:
            out.append(cur)
        cur = ""
        for word in part.split(" "):
            cand = f"{cur} {word}" if cur else word
            if fits(cand) or not cur:
                cur = cand
            else:
                out.append(cur)
                cur = word
    if cur or not out:
        out.append(cur)
    return out


def _caption(width: int, lines: Sequence[str], classes: Sequence[int], fs: float) -> np.ndarray:
    """The caption band: ``lines`` (wrapped to ``width``), then a swatch and name per class."""
    margin = 10
    (_, th), base = cv2.getTextSize("Ag", _FONT, fs, 1)
    step = th + base + 8
    text = [piece for line in lines for piece in _wrap(line, width - 2 * margin, fs)]
    # the class swatches, laid out in rows
    rows: list[list[tuple[int, int]]] = [[]]
    x = margin
    for c in classes:
        name = CLASS_NAMES[c] if 0 <= c < len(CLASS_NAMES) else str(c)
        w = th + 6 + cv2.getTextSize(name, _FONT, fs * 0.9, 1)[0][0] + 18
        if x + w > width - margin and rows[-1]:
            rows.append([])
            x = margin
        rows[-1].append((c, x))
        x += w
    n_rows = len(text) + (len(rows) if classes else 0)
    band = np.empty((margin + n_rows * step + margin // 2, width, 3), np.uint8)
    band[:] = BAND_RGB
    y = margin + th
    for piece in text:
        put_text(band, piece, (margin, y), fs, outline=False)
        y += step
    if classes:
        for row in rows:
            for c, x in row:
                cv2.rectangle(band, (x, y - th), (x + th, y), _colour(c), -1)
                cv2.rectangle(band, (x, y - th), (x + th, y), (200, 200, 200), 1)
                name = CLASS_NAMES[c] if 0 <= c < len(CLASS_NAMES) else str(c)
                put_text(band, name, (x + th + 6, y), fs * 0.9, outline=False)
            y += step
    return band


# ----------------------------------------------------------------------------------------- the caption


def title_for(reply: dict) -> str:
    """The caption of a recognition: ``Recognition.to_json()``, or the service's query reply (the same
    keys). E.g. ``VERIFIED place 12 (pose) conf 0.97 | 18 inliers | t = (0.31, 0.02, -1.20) m yaw 3.1 deg
    | sim 0.84``, or ``NOT VERIFIED (too_few_inliers) place 7 (match) conf 0.12 | 2 inliers | sim 0.61``.
    Missing keys and None values are left out."""
    r = reply if isinstance(reply, dict) else {}
    matches = r.get("matches") or []
    best = matches[0] if matches and isinstance(matches[0], dict) else {}
    parts = (part(r, best) for part in _TITLE_PARTS)
    return " | ".join(p for p in parts if p)


def _headline(r: dict, best: dict) -> str:
    """``VERIFIED``/``NOT VERIFIED (why)``, the place and the confidence (or the best match's score)."""
    reason = r.get("reason")
    if r.get("verified"):
        head = "VERIFIED"
    elif reason == "off":
        head = "NOT VERIFIED (verification off)"
    else:
        head = f"NOT VERIFIED ({reason})" if reason else "NOT VERIFIED"
    place = r.get("place")
    if (place is None or place < 0) and best.get("place") is not None:
        place = best["place"]
    parts = [head]
    if place is not None:
        parts.append(f"place {place}" + (f" ({r['place_from']})" if r.get("place_from") else ""))
    if _number(r.get("confidence")):
        parts.append(f"conf {r['confidence']:.2f}")
    elif _number(best.get("score")):
        parts.append(f"score {best['score']:.2f}")
    return " ".join(parts)


def _inliers_part(r: dict, best: dict) -> str | None:
    return f"{int(r['inliers'])} inliers" if _number(r.get("inliers")) else None


def _pose_part(r: dict, best: dict) -> str | None:
    pose = _pose(r.get("relative_pose"))
    if pose is None:
        return None
    t = pose[:3, 3]
    yaw = math.degrees(math.atan2(pose[0, 2], pose[2, 2]))  # about the camera's y axis
    return f"t = ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) m yaw {yaw:.1f} deg"


def _similarity_part(r: dict, best: dict) -> str | None:
    return f"sim {best['similarity']:.2f}" if _number(best.get("similarity")) else None


def _stream_part(r: dict, best: dict) -> str | None:
    stream = r.get("stream")
    if not (isinstance(stream, dict) and stream.get("name")):
        return None
    return f"stream {stream['name']} ({stream.get('agreeing', 0)} agreeing)"


def _segmented_part(r: dict, best: dict) -> str | None:
    return "query segmented" if r.get("labels_from") == "segmenter" else None


#: The caption's parts, in order; each gives its text of a reply and its best match, or None.
_TITLE_PARTS = (_headline, _inliers_part, _pose_part, _similarity_part, _stream_part, _segmented_part)


def _number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _pose(v: object) -> np.ndarray | None:
    if v is None:
        return None
    try:
        a = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        return None
    return a if a.shape == (4, 4) and np.all(np.isfinite(a)) else None


# ----------------------------------------------------------------------------------------- the entry's frame

# dataset -> (its records when indexed, {(sequence, camera, index): [records]}); weak, so a dataset that
# is no longer used drops its index
_INDEX: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def find_frame(dataset, metadata: dict | None):
    """The ``Frame`` of ``dataset`` (a ``vpr.runtime.readers.Dataset``) that a database entry was enrolled
    from, by the entry's metadata (``sequence``, ``camera`` and ``index``, as ``vpr-db build`` writes them;
    ``source`` and ``condition`` break ties), or None when the metadata lacks those keys or no frame
    matches. The lookup index is built once per dataset object."""
    if not isinstance(metadata, dict) or not all(k in metadata for k in ("sequence", "camera", "index")):
        return None
    try:
        key = (str(metadata["sequence"]), str(metadata["camera"]), int(metadata["index"]))
    except (TypeError, ValueError):
        return None
    found = _index(dataset).get(key)
    if not found:
        return None
    record = found[0]
    if len(found) > 1:
        for field in ("source", "condition"):
            same = [r for r in found if metadata.get(field) is not None and getattr(r.meta, field) == metadata[field]]
            if same:
                record = same[0]
                break
    return dataset.load(record)


def _index(dataset) -> dict:
    records = dataset.records
    try:
        cached = _INDEX.get(dataset)
    except TypeError:  # not weakly referenceable or not hashable: index it each time
        cached = None
    if cached is not None and cached[0] is records:
        return cached[1]
    index: dict[tuple[str, str, int], list] = {}
    for r in records:
        index.setdefault((r.meta.sequence, r.meta.camera, int(r.meta.index)), []).append(r)
    try:
        _INDEX[dataset] = (records, index)
    except TypeError:
        pass
    return index
