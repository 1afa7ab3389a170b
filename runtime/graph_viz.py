"""A graph drawn over its frame, so a person can check it: the RGB image under the label colours,
edges as lines between node centroids, nodes as discs in their class colour (OpenCV only)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vpr.runtime.classes import colorize, palette
from vpr.runtime.frame import Frame
from vpr.runtime.graph import SceneGraph
from vpr.runtime.viz import put_text


def draw_graph(frame: Frame, graph: SceneGraph, scale: int = 2) -> np.ndarray:
    """RGB uint8 image, ``scale`` times the frame's size."""
    rgb = frame.rgb
    if frame.labels is not None:
        rgb = cv2.addWeighted(rgb, 0.55, colorize(frame.labels), 0.45, 0.0)
    h, w = rgb.shape[:2]
    img = cv2.resize(rgb, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    pts = np.rint(graph.uv * scale + (scale - 1) / 2).astype(np.int32)
    for i, j in graph.edges:
        cv2.line(img, tuple(map(int, pts[i])), tuple(map(int, pts[j])), (255, 255, 255), 2, cv2.LINE_AA)
        cv2.line(img, tuple(map(int, pts[i])), tuple(map(int, pts[j])), (20, 20, 20), 1, cv2.LINE_AA)
    pal = palette()
    for k in range(graph.num_nodes):
        r = int(np.clip(np.sqrt(graph.areas[k]) * scale / 6, 3, 12))
        c = tuple(int(v) for v in pal[graph.labels[k]])
        cv2.circle(img, tuple(map(int, pts[k])), r + 1, (0, 0, 0), -1, cv2.LINE_AA)
        cv2.circle(img, tuple(map(int, pts[k])), r, c, -1, cv2.LINE_AA)
    text = f"{graph.num_nodes} nodes, {graph.num_edges} edges" + (f", {graph.dropped} dropped" if graph.dropped else "")
    cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def save_graph_png(frame: Frame, graph: SceneGraph, out: str | Path, caption: str | None = None) -> Path:
    """Write ``draw_graph``'s picture to ``out`` (a PNG), with ``caption`` as a line of text under its
    counts; returns the path."""
    out = Path(out)
    img = draw_graph(frame, graph)
    if caption:
        put_text(img, caption, (8, 42), 0.5)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {out}")
    return out
