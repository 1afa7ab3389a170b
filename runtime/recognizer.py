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

**Verification** (on by default; ``verify=None`` turns it off): the ``verify_k`` (10) nearest entries are
checked against the query's 3-D blob structure (``vpr.runtime.verify``) and re-ranked by ``support +
similarity_weight * similarity`` (``VerifyConfig.rank_key``); where the answer is unsure, the next ones
down to the ``expand_k``-th (20) are checked too. The result says whether the best one is ``verified`` (or why not), its
inliers, the query camera's pose in the matched entry's camera frame (``relative_pose``) and, where the
entry has a world pose, in the world (``pose``). With a pose and a map with poses, the recognised
``place`` is that of the map entry nearest to the query's estimated position (``place_from="pose"``):
a query near a place border is then named by where it is, not by which neighbour it resembles most;
otherwise it is the best match's (``"match"``). ``confidence`` is the calibrated probability that
``place`` is right (``vpr.runtime.confidence``; None for a model without the calibration), stream-aware
when the frame names a ``stream``.

Imports numpy, OpenCV and onnxruntime only (through the graph builder, the segmenter and the embedder).
"""

from __future__ import annotations

import contextlib
import copy
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from vpr.runtime.confidence import MARGIN_CLIP_M, MARGIN_SIGMAS_CLIP, RIVAL_M, ConfidenceModel, Streams, logit
from vpr.runtime.embedder import Embedder
from vpr.runtime.frame import LABEL_SOURCES, Frame
from vpr.runtime.graph import SceneGraph, build_graph
from vpr.runtime.metrics import match_probability
from vpr.runtime.placedb import Match, PlaceDB
from vpr.runtime.segmenter import Segmenter
from vpr.runtime.turn import TurnColumns
from vpr.runtime.verify import Structure, Verification, VerifyConfig, unchecked, verify

# "segment" is 0 for a frame that brings its labels, "verify" 0 with verification off
STAGES = ("segment", "graph", "embed", "query", "verify")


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
    # Verification (module docstring); with verification off: verified False, reason "off".
    verifications: list[Verification] | None = None  # one per match, or None when off
    verified: bool = False
    reason: str | None = None  # why the best match is not verified (``verify.REASONS`` or "off")
    inliers: int = 0
    relative_pose: np.ndarray | None = None  # (4, 4) query camera in the best match's camera frame
    pose: np.ndarray | None = None  # (4, 4) query camera-to-world, where the best match has a pose
    place: int = -1  # the recognised place
    place_from: str = "match"  # "pose" or "match"
    pose_views: int = 0  # verified map views whose estimates of the position were fused into ``pose``
    pose_sigma_m: float | None = None  # the standard error of ``pose``'s position (``fuse_position``)
    confidence: float | None = None  # P(place is right): the stream's where a stream was named
    frame_confidence: float | None = None  # the same from this frame alone
    stream: dict | None = None  # {"name", "agreeing"} where a stream was named
    # ``confidence.FRAME_FEATURES``, ``place_margin_m`` and ``margin_sigmas`` (None where the place is not
    # from a pose)
    confidence_features: dict | None = field(default=None, repr=False)
    stream_features: dict | None = field(default=None, repr=False)  # ``confidence.STREAM_FEATURES``
    query_structure: Structure | None = field(default=None, repr=False)  # the query's blobs
    match_structure: Structure | None = field(default=None, repr=False)  # the best match's blobs

    def details_json(self) -> dict | None:
        """The blobs behind the best match's verification, for drawing it (``vpr.runtime.viz``): both
        sides' class ids and boxes, and the inlier and outlier correspondences as (query node, match
        node) pairs. None without verification."""
        if self.query_structure is None or not self.verifications:
            return None
        v, m = self.verifications[0], self.match_structure
        return {
            "query": {"labels": self.query_structure.labels.tolist(), "boxes": self.query_structure.boxes.tolist()},
            "match": None if m is None else {"labels": m.labels.tolist(), "boxes": m.boxes.tolist()},
            "inlier_pairs": v.pairs.tolist(),
            "outlier_pairs": v.outlier_pairs.tolist(),
        }

    def to_json(self) -> dict:
        """A JSON-ready summary (the service sends this)."""
        vs = self.verifications or [None] * len(self.matches)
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
                    "verified": None if v is None else v.verified,
                    "inliers": None if v is None else v.inliers,
                    "reason": None if v is None else v.reason,
                }
                for m, s, v in zip(self.matches, self.scores, vs, strict=True)
            ],
            "calibrated": self.calibrated,
            "timings_ms": self.timings_ms,
            "num_nodes": self.num_nodes,
            "dropped": self.dropped,
            "labels_from": self.labels_from,
            "verified": self.verified,
            "reason": self.reason,
            "inliers": self.inliers,
            "relative_pose": None if self.relative_pose is None else self.relative_pose.tolist(),
            "pose": None if self.pose is None else self.pose.tolist(),
            "place": self.place,
            "place_from": self.place_from,
            "pose_views": self.pose_views,
            "pose_sigma_m": self.pose_sigma_m,
            "confidence": self.confidence,
            "frame_confidence": self.frame_confidence,
            "stream": self.stream,
        }


def fuse_position(
    pose: np.ndarray, best: Verification, others: list[tuple[Verification, np.ndarray | None]], gate_m: float
) -> tuple[np.ndarray, int, float]:
    """The best match's world ``pose`` of the query, its position replaced by the mean of the positions
    estimated by the verified candidates within ``gate_m`` of it (``others``: each candidate's verification
    and estimated position, None without one; the best one's counts too), each weighted by the inverse of
    its variance ``rmse^2 / inliers``: several map views of one spot, each fitted on its own blobs, locate
    the query better than one, and a close fit counts for more than a loose one.

    Returns that pose (the orientation stays the best match's), the number of views fused and the
    position's standard error in metres: the views' weighted spread about the mean and the fused variance
    ``1 / sum(inliers / rmse^2)``, in quadrature (one view: its ``rmse / sqrt(inliers)``)."""
    position = pose[:3, 3]
    near = [(v, e) for v, e in others if v.verified and e is not None and float(np.linalg.norm(e - position)) <= gate_m]
    views = [(best, position), *near]
    e = np.array([p for _, p in views])
    var = np.array([(v.rmse_m**2 if np.isfinite(v.rmse_m) else 0.0) / max(v.inliers, 1) for v, _ in views]) + 1e-12
    w = 1.0 / var
    wn = w / w.sum()
    mean = wn @ e
    spread2 = float(wn @ ((e - mean) ** 2).sum(axis=1))
    fused = pose.copy()
    fused[:3, 3] = mean
    return fused, len(views), float(np.sqrt(spread2 + 1.0 / w.sum()))


def _check_sources(labels: str, segmenter: Segmenter | None) -> None:
    if labels not in LABEL_SOURCES:
        raise ValueError(f"unknown label source {labels!r}; valid: {', '.join(LABEL_SOURCES)}")
    if labels == "segmenter" and segmenter is None:
        raise ValueError('labels="segmenter" needs a segmenter')


def _check_db(db: PlaceDB, embedder: Embedder) -> None:
    """The database must hold the embeddings of the model in use."""
    if db.model_id != embedder.model_id:
        raise ValueError(
            f"the place database was built with model {db.model_id}, but the model in use is "
            f"{embedder.model_id}; rebuild it with vpr-db build"
        )
    if db.dim != embedder.dim:
        raise ValueError(f"the place database holds {db.dim}-d embeddings, the model makes {embedder.dim}-d")
    if db.turns and not TurnColumns.of(embedder.info.feature_names).moves:
        raise ValueError(
            f"the place database keeps turned views, but the model's features ({embedder.graph_config.features}) "
            "do not move when the camera turns; rebuild it without turns"
        )


def _from_model(value: object, name: str, kind: str, stored: Callable[[], Any]) -> Any:
    """A ``Recognizer`` argument that may be ``"model"``: then ``stored()``, what the model's metadata keeps."""
    if not isinstance(value, str):
        return value
    if value != "model":
        raise ValueError(f'{name} must be {kind}, "model" or None, got {value!r}')
    return stored()


class Recognizer:
    """Args:
    embedder: the model.
    db: a place database built with the same model (checked by model id).
    k: matches per query.
    lock: held around every database access, for a server whose other threads change the database;
        the graph and the embedding, the slow part, run outside it.
    segmenter: turns RGB into labels for frames without them (or for all, with ``labels="segmenter"``).
    labels: where labels come from, one of ``LABEL_SOURCES``.
    verify: how candidates are verified; ``"model"`` (default) takes the configuration stored with the
        model's calibration (``VerifyConfig()`` if it has none), None turns verification off.
    verify_k: how many nearest entries are verified and re-ranked first.
    expand_k, expand_below: where the answer from the first ``verify_k`` is unsure (its location
        confidence below ``expand_below``; without a calibrated model: not verified), the entries down to
        the ``expand_k``-th are verified too and all are ranked again (``expand_k = verify_k``: never).
        Matches beyond those (``k > expand_k``) come back unverified (reason ``"unchecked"``).
    streams: the per-stream memory (``Streams()`` by default).
    confidence: the confidence model; ``"model"`` (default) takes the one stored with the model's
        calibration (None if it has none), None reports no confidence.
    """

    def __init__(
        self,
        embedder: Embedder,
        db: PlaceDB,
        k: int = 5,
        lock: threading.Lock | threading.RLock | None = None,
        segmenter: Segmenter | None = None,
        labels: str = "auto",
        verify: VerifyConfig | str | None = "model",
        verify_k: int = 10,
        expand_k: int = 20,
        expand_below: float = 0.5,
        streams: Streams | None = None,
        confidence: ConfidenceModel | str | None = "model",
    ) -> None:
        _check_sources(labels, segmenter)
        _check_db(db, embedder)
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.embedder, self.db, self.k = embedder, db, k
        self.segmenter, self.label_source = segmenter, labels
        self._lock = lock if lock is not None else contextlib.nullcontext()
        cal = embedder.info.calibration
        self._calibration = (float(cal["a"]), float(cal["b"])) if cal else None
        if not 1 <= verify_k <= expand_k:
            raise ValueError(f"need 1 <= verify_k <= expand_k, got {verify_k} and {expand_k}")
        if not 0.0 <= expand_below <= 1.0:
            raise ValueError(f"expand_below is a probability, got {expand_below}")
        stored = embedder.info.raw.get("verification") or {}
        self.verify_config: VerifyConfig | None = _from_model(
            verify,
            "verify",
            "a VerifyConfig",
            lambda: VerifyConfig.from_json(stored["config"]) if stored.get("config") else VerifyConfig(),
        )
        self.verify_k, self.expand_k, self.expand_below = verify_k, expand_k, expand_below
        self.confidence_model: ConfidenceModel | None = _from_model(
            confidence,
            "confidence",
            "a ConfidenceModel",
            lambda: ConfidenceModel.from_json(stored["confidence"]) if stored.get("confidence") else None,
        )
        self.streams = streams if streams is not None else Streams()  # (an empty Streams is falsy)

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

    def recognize(self, frame: Frame, k: int | None = None, stream: str | None = None) -> Recognition:
        """The frame's ``k`` best matches in the database, verified and re-ranked (module docstring);
        ``stream`` names the robot's stream of frames for temporal consistency."""
        if stream is not None:
            self.streams.check_name(stream)
        k = k or self.k
        t0 = time.perf_counter()
        e, g, timings, source = self.embed(frame)
        t1 = time.perf_counter()
        cfg = self.verify_config
        with self._lock:
            rows, sims = self.db.query_batch(e[None], max(k, self.expand_k) if cfg is not None else k)
            rows, sims = rows[0], sims[0].astype(np.float64)
            structures = self.db.structures(rows) if cfg is not None else None
            # with verification, the candidates' metadata is copied only for the k matches handed out (below)
            matches = self.db.matches(rows, sims, copy_metadata=cfg is None)
        t2 = time.perf_counter()
        verifications = None
        if cfg is not None:
            qs = Structure.of_graph(g)
            n = min(self.verify_k, len(matches))
            verifications = verify(qs, structures[:n], cfg)
            order, out = self._assess(matches[:n], verifications, sims[:n], stream)
            wider = min(self.expand_k, len(matches))
            if n < wider and self._unsure(out):  # look further down the list
                verifications += verify(qs, structures[n:wider], cfg)
                n = wider
                order, out = self._assess(matches[:n], verifications, sims[:n], stream)
            out = self._decide(out, stream) | {"query_structure": qs, "match_structure": structures[order[0]]}
            # the verified candidates as ranked, then any further ones (k > expand_k) unchecked, by similarity
            order = [*order.tolist(), *range(n, len(matches))]
            verifications += [unchecked()] * (len(matches) - n)
            matches = [replace(matches[i], metadata=copy.deepcopy(matches[i].metadata)) for i in order[:k]]
            verifications = [verifications[i] for i in order][:k]
        else:
            matches = matches[:k]
            out = {"reason": "off", "place": matches[0].place if matches else -1}
        t3 = time.perf_counter()
        timings = timings | {"query": 1e3 * (t2 - t1), "verify": 1e3 * (t3 - t2), "total": 1e3 * (t3 - t0)}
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
            verifications=verifications,
            **out,
        )

    def _unsure(self, out: dict) -> bool:
        """Whether an answer from the first ``verify_k`` candidates should look down to ``expand_k``: its
        location factor is below ``expand_below`` (without a calibrated model: it is not verified)."""
        loc = out["_location"]
        return (not out["verified"]) if loc is None else loc < self.expand_below

    def _assess(
        self, matches: list[Match], verifications: list[Verification], sims: np.ndarray, stream: str | None
    ) -> tuple[np.ndarray, dict]:
        """The ranking of the candidates (``order`` into them) and the best one's pose, place and confidence
        factors (module docstring), with no side effect on the stream."""
        key = self.verify_config.rank_key(np.array([v.support for v in verifications]), sims)
        # where each candidate says the query is (None without a fit or an entry pose)
        est = [
            None if m.pose is None or v.relative_pose is None else (m.pose @ v.relative_pose)[:3, 3]
            for m, v in zip(matches, verifications, strict=True)
        ]
        if stream is not None:
            key = key + self.streams.prior(stream, est, [m.place for m in matches])
        order = np.argsort(-key, kind="stable")
        best, v = matches[order[0]], verifications[order[0]]
        rel = v.relative_pose if v.verified else None
        pose = best.pose @ rel if rel is not None and best.pose is not None else None
        cm = self.confidence_model
        rival_m = cm.rival_m if cm is not None else RIVAL_M
        views, sigma = 0, None
        place, place_from, margin, margin_sigmas = best.place, "match", None, None
        if pose is not None:
            pose, views, sigma = fuse_position(pose, v, [(verifications[i], est[i]) for i in order[1:]], rival_m)
            with self._lock:
                at = self.db.place_at(pose[:3, 3])
            if at is not None:
                place, place_from, margin = at[1], "pose", min(at[2], MARGIN_CLIP_M)
                margin_sigmas = min(margin / max(sigma, 1e-3), MARGIN_SIGMAS_CLIP)
        rival = 0.0
        for i in order[1:]:
            if pose is not None and est[i] is not None:
                elsewhere = np.linalg.norm(est[i] - pose[:3, 3]) > rival_m
            else:
                elsewhere = matches[i].place != place
            if elsewhere:  # in ranking order: the first one elsewhere is the best rival
                rival = float(key[i])
                break
        x = {
            "bias": 1.0,
            "similarity": best.similarity,
            "support": v.support,
            "log_inliers": float(np.log1p(v.inliers)),
            "verified": float(v.verified),
            "rival": rival,
        }
        out = {
            "verified": v.verified,
            "reason": v.reason,
            "inliers": v.inliers,
            "relative_pose": rel,
            "pose": pose,
            "place": place,
            "place_from": place_from,
            "pose_views": views,
            "pose_sigma_m": sigma,
            "confidence_features": x | {"place_margin_m": margin, "margin_sigmas": margin_sigmas},
            "_location": cm.location(x) if cm is not None else None,
            "_border": cm.border_probability(margin_sigmas) if cm is not None else 1.0,
        }
        return order, out

    def _decide(self, out: dict, stream: str | None) -> dict:
        """The confidence of an assessed answer, and the stream's memory of it."""
        out = dict(out)
        location, border = out.pop("_location"), out.pop("_border")
        out["frame_confidence"] = out["confidence"] = None if location is None else location * border
        if stream is not None:
            cm = self.confidence_model
            pose = out["pose"]
            frame_logit = logit(location) if location is not None else 0.0
            sx = self.streams.observe(stream, None if pose is None else pose[:3, 3], out["place"], frame_logit)
            out["stream_features"] = sx = {"bias": 1.0, **sx}
            stream_location = cm.stream_location(sx) if cm is not None else None
            if stream_location is not None:
                out["confidence"] = stream_location * border
            out["stream"] = {"name": stream, "agreeing": int(sx["agreeing"])}
        return out

    def turned_views(self, graph: SceneGraph, frame: Frame) -> np.ndarray | None:
        """The turned embeddings [T, D] of a frame's ``graph`` that an entry of this database keeps
        (``PlaceDB``'s ``turns``), None for a database without turned views."""
        turns = self.db.turns
        return self.embedder.embed_turned(graph, turns, frame.intrinsics) if turns else None

    def enroll(self, frame: Frame, place: int, metadata: dict | None = None) -> int:
        """Add the frame to the database as a view of ``place`` (its pose too, if it has one, and its
        scene structure for verification, and its turned views if the database keeps them: ``PlaceDB``'s
        ``turns``); returns the new entry id. The database is changed in memory only: save it to keep it."""
        e, g, _, _ = self.embed(frame)
        turned = self.turned_views(g, frame)
        turned = None if turned is None else turned[None]
        poses = None if frame.pose is None else frame.pose[None]
        structure = Structure.of_graph(g)
        with self._lock:
            return int(self.db.add(e[None], [place], poses, [metadata or {}], [structure], turned)[0])
