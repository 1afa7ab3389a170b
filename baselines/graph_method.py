"""The graph model as one of the compared methods: ``GraphMethod``, an ``ImageDescriptor`` over the lean
runtime (``Embedder``), with the labels of the frame (ground truth) or of a segmenter.

Where the labels come from is ``vpr.runtime.recognizer.Recognizer.labels``'s decision (``labels="frame"``
or ``"segmenter"``), on a recognizer of an empty place database: the comparison embeds, it does not
search the runtime's database.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vpr.baselines.base import DenseCosine
from vpr.runtime.embedder import Embedder
from vpr.runtime.frame import Frame
from vpr.runtime.graph import build_graph
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.recognizer import Recognizer


def open_segmenter(segmenter: str | Path | object) -> Any:
    """An ONNX segmenter file opened on one thread (``vpr.runtime.segmenter.Segmenter``), or an object
    with its ``segment(rgb, depth) -> labels`` as it is."""
    if isinstance(segmenter, (str, Path)):
        try:
            from vpr.runtime.segmenter import Segmenter
        except ImportError as exc:
            raise ValueError(f"--segmenter needs vpr.runtime.segmenter, which does not import: {exc}") from exc
        return Segmenter(segmenter, threads=1)
    if not callable(getattr(segmenter, "segment", None)):
        raise ValueError(f"a segmenter needs a segment(rgb, depth) method, got {type(segmenter).__name__}")
    return segmenter


class GraphMethod(DenseCosine):
    """The graph model through the lean runtime, as an ``ImageDescriptor`` (nothing to fit). Labels
    are the frame's own (ground truth) or, with a segmenter, the segmenter's."""

    def __init__(self, model: Path, segmenter: str | Path | object | None = None) -> None:
        """``segmenter``: an ONNX segmenter file (``vpr.runtime.segmenter.Segmenter``, one thread) or an
        object with its ``segment(rgb, depth) -> labels``."""
        self.embedder = Embedder(model, threads=1)
        self.segmenter = None if segmenter is None else open_segmenter(segmenter)
        self.recognizer = Recognizer(
            self.embedder,
            PlaceDB(self.embedder.dim, self.embedder.model_id),
            segmenter=self.segmenter,
            labels="frame" if self.segmenter is None else "segmenter",
            verify=None,
            confidence=None,
        )
        self.name = "ours (predicted labels)" if segmenter is not None else "ours (ground-truth labels)"

    @property
    def dim(self) -> int:
        return self.embedder.dim

    def fit(self, frames: Sequence[Frame], places: Sequence[int]) -> GraphMethod:
        return self

    def labels(self, frame: Frame) -> np.ndarray:
        """The frame's label image (``Recognizer.labels``), or a ``ValueError`` saying how to do without."""
        try:
            return self.recognizer.labels(frame)[0]
        except ValueError as exc:
            raise ValueError(
                f"{frame.meta.source}: {exc} (the ground-truth row needs label images: drop 'ours' from "
                "--methods and give --segmenter for predicted labels)"
            ) from exc

    def describe(self, frames: Sequence[Frame]) -> np.ndarray:
        cfg = self.embedder.graph_config
        graphs = [build_graph(self.labels(f), f.depth, f.intrinsics, cfg) for f in frames]
        return self.embedder.embed(graphs)

    def info(self) -> dict:
        raw = self.embedder.info.raw
        out = {
            "model": str(self.embedder.path),
            "model_id": self.embedder.model_id,
            "model_config": raw.get("model_config"),
            "train_metrics": raw.get("train_metrics"),
        }
        if self.segmenter is not None:
            info = getattr(self.segmenter, "info", None)
            out |= {
                "segmenter": str(getattr(self.segmenter, "path", type(self.segmenter).__name__)),
                "segmenter_id": getattr(info, "model_id", None),
            }
        return out
