"""One RGB-D frame to place matches: scene graph -> embedding -> top-k in the place database.

    rec = Recognizer(
        Embedder(default_model_path()), PlaceDB.load(default_db_path()), segmenter=Segmenter(default_segmenter_path())
    )
    result = rec.recognize(frame)          # a ``Frame``, with or without labels
    result.matches[0].place, result.scores[0], result.timings_ms

Labels (``LABEL_SOURCES``): ``"auto"`` takes the frame's own label image when it has one and segments
the RGB (``Segmenter``, ``docs/segmenter.md``) when it has none; ``"frame"`` requires the frame's labels;
``"segmenter"`` always segments, ignoring any labels the frame brings (to measure the segmenter's
effect on a labelled dataset).

``scores`` are calibrated match scores: the estimated probability that the match is the right place,
from a Platt fit of top-1 correctness against similarity that ``vpr-export --graphs`` stores in the
model (``metrics.fit_match_calibration``). A model exported without it gives ``(1 + similarity) / 2``
and ``Recognition.calibrated`` is False.

Imports numpy, OpenCV and onnxruntime only (through the graph builder, the segmenter and the embedder).
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vpr.runtime.embedder import Embedder
from vpr.runtime.frame import Frame
from vpr.runtime.graph import SceneGraph, build_graph
from vpr.runtime.metrics import match_probability
from vpr.runtime.placedb import Match, PlaceDB
from vpr.runtime.segmenter import Segmenter

STAGES = ("segment", "graph", "embed", "query")  # "segment" is 0 for a frame that brings its labels
LABEL_SOURCES = ("auto", "frame", "segmenter")


@dataclass(frozen=True)
class Recognition:
    """What one frame matched, best first."""

    matches: list[Match]
    scores: list[float]  # calibrated match score of each match, in [0, 1]
    calibrated: bool
    timings_ms: dict[str, float]  # per stage (``STAGES``) and ``total``
    num_nodes: int
    dropped: int  # blobs left out to fit kmax
    labels_from: str  # "frame" (its own label image) or "segmenter"
    embedding: np.ndarray = field(repr=False)

    def to_json(self) -> dict:
        """A JSON-ready summary (the service sends this)."""
        return {
            "matches": [
                {
                    "entry_id": m.entry_id,
                    "place": m.place,
                    "similarity": m.similarity,
                    "distance": m.distance,
                    "score": s,
                    "pose": None if m.pose is None else m.pose.tolist(),
                    "metadata": m.metadata,
                }
                for m, s in zip(self.matches, self.scores, strict=True)
            ],
            "calibrated": self.calibrated,
            "timings_ms": self.timings_ms,
            "num_nodes": self.num_nodes,
            "dropped": self.dropped,
            "labels_from": self.labels_from,
        }


class Recognizer:
    """Args:
    embedder: the model.
    db: a place database built with the same model (checked by model id).
    k: matches per query.
    lock: held around every database access, for a server whose other threads change the database;
        the graph and the embedding, the slow part, run outside it.
    segmenter: turns RGB into labels for frames without them (or for all, with ``labels="segmenter"``).
    labels: where labels come from, one of ``LABEL_SOURCES``.
    """

    def __init__(
        self,
        embedder: Embedder,
        db: PlaceDB,
        k: int = 5,
        lock: threading.Lock | threading.RLock | None = None,
        segmenter: Segmenter | None = None,
        labels: str = "auto",
    ) -> None:
        if labels not in LABEL_SOURCES:
            raise ValueError(f"unknown label source {labels!r}; valid: {', '.join(LABEL_SOURCES)}")
        if labels == "segmenter" and segmenter is None:
            raise ValueError('labels="segmenter" needs a segmenter')
        if db.model_id != embedder.model_id:
            raise ValueError(
                f"the place database was built with model {db.model_id}, but the model in use is "
                f"{embedder.model_id}; rebuild it with vpr-db build"
            )
        if db.dim != embedder.dim:
            raise ValueError(f"the place database holds {db.dim}-d embeddings, the model makes {embedder.dim}-d")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.embedder, self.db, self.k = embedder, db, k
        self.segmenter, self.label_source = segmenter, labels
        self._lock = lock if lock is not None else contextlib.nullcontext()
        cal = embedder.info.calibration
        self._calibration = (float(cal["a"]), float(cal["b"])) if cal else None

    def labels(self, frame: Frame) -> tuple[np.ndarray, str]:
        """The frame's label image and where it came from (``"frame"`` or ``"segmenter"``)."""
        if not isinstance(frame, Frame):
            raise ValueError(f"expected a Frame, got {type(frame).__name__}")
        if frame.labels is not None and self.label_source != "segmenter":
            return frame.labels, "frame"
        if self.segmenter is None or self.label_source == "frame":
            why = "and no segmenter is loaded" if self.segmenter is None else "and labels must come with the frame"
            raise ValueError(f"the frame has no semantic labels {why}; send labels with the frame")
        return self.segmenter.segment(frame.rgb, frame.depth), "segmenter"

    def scores(self, similarity: np.ndarray) -> np.ndarray:
        """Calibrated match scores of similarities."""
        s = np.asarray(similarity, np.float64)
        if self._calibration is None:
            return (1.0 + s) / 2.0
        return match_probability(s, *self._calibration)

    def embed(self, frame: Frame) -> tuple[np.ndarray, SceneGraph, dict[str, float], str]:
        """The frame's embedding [D], its graph, the stage timings (ms) and where its labels came from."""
        t0 = time.perf_counter()
        labels, source = self.labels(frame)
        t1 = time.perf_counter()
        g = build_graph(labels, frame.depth, frame.intrinsics, self.embedder.graph_config)
        t2 = time.perf_counter()
        e = self.embedder.embed(g)[0]
        t3 = time.perf_counter()
        timings = {"segment": 1e3 * (t1 - t0), "graph": 1e3 * (t2 - t1), "embed": 1e3 * (t3 - t2)}
        return e, g, timings, source

    def recognize(self, frame: Frame, k: int | None = None) -> Recognition:
        """The frame's ``k`` best matches in the database."""
        t0 = time.perf_counter()
        e, g, timings, source = self.embed(frame)
        t1 = time.perf_counter()
        with self._lock:
            matches = self.db.query(e, k or self.k)
        t2 = time.perf_counter()
        timings = timings | {"query": 1e3 * (t2 - t1), "total": 1e3 * (t2 - t0)}
        scores = self.scores(np.array([m.similarity for m in matches]))
        return Recognition(
            matches=matches,
            scores=[float(s) for s in scores],
            calibrated=self._calibration is not None,
            timings_ms=timings,
            num_nodes=min(g.num_nodes, self.embedder.kmax),
            dropped=g.dropped + max(0, g.num_nodes - self.embedder.kmax),
            labels_from=source,
            embedding=e,
        )

    def enrol(self, frame: Frame, place: int, metadata: dict | None = None) -> int:
        """Add the frame to the database as a view of ``place`` (its pose too, if it has one); returns
        the new entry id. The database is changed in memory only: save it to keep it."""
        e, _, _, _ = self.embed(frame)
        poses = None if frame.pose is None else frame.pose[None]
        with self._lock:
            return int(self.db.add(e[None], [place], poses, [metadata or {}])[0])
