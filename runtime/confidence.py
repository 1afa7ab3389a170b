"""How sure a recognition is: a calibrated confidence from geometric support, and streams of frames.

The confidence that the recognised ``place`` is right is the product of two calibrated probabilities:

- **location**: that the query is where the best verified match says (within ``rival_m`` of its estimated
  position), a logistic model of ``FRAME_FEATURES`` of the re-ranked best candidate (``vpr.runtime.verify``):
  ``similarity`` (embedding), ``support`` (inlier weight), ``log_inliers`` (``log(1 + inliers)``),
  ``verified`` (1 if it passed the geometric check) and ``rival``, the ranking key (``support +
  similarity_weight * similarity``) of the best candidate *elsewhere*: one whose estimated query position
  is more than ``rival_m`` from the best one's (or, without poses, one of another place). Two far-apart
  places that both explain the query make it ambiguous, the ratio test of local-feature matching applied
  to places;
- **border**: where the place comes from the pose, that it is the right side of a place border, a
  logistic model of ``margin_sigmas`` without a bias: ``place_margin_m``, the distance from the estimated
  position to the nearest map entry of another place minus that to the nearest entry of the recognised
  place (clipped to ``MARGIN_CLIP_M``), in units of the position's standard error
  (``recognizer.fuse_position``: how much the fused map views disagree, and how well they fit), clipped
  to ``MARGIN_SIGMAS_CLIP``. On a border (margin 0) the label is a coin toss, 0.5 by construction; the
  fit finds how fast it becomes sure. A robot 20 cm from a border is in the right spot either way, but a
  0.3 m pose error decides which label it gets; a position that several views agree on to 5 cm does not
  cross the border. Without a bias the one weight is well determined by the few labels a calibration
  world gets wrong at its borders (a dozen in 2,800 queries). Where the place is the best match's (no
  pose), this factor is 1.

**Streams.** A robot sends consecutive frames. A stream remembers its last ``history`` answers (position,
place, location confidence); an estimate *agrees* with an earlier answer when their world positions are
within ``gate_m + step_m * lag`` (``lag`` frames apart), or, without poses, when they name the same place.
Two uses:

- a *prior* on the ranking: each candidate that agrees with an earlier answer the stream was sure of
  (location confidence above one half) gains ``bonus * confidence`` of that answer, the best such, on its
  ranking key, so that a frame whose best-looking candidate is an aliased place elsewhere keeps to the
  robot's track (a filter over place hypotheses, in its simplest form);
- the stream's location confidence, a logistic model of ``STREAM_FEATURES``: the frame's location
  confidence (as a logit), the number of agreeing earlier answers and the best agreeing one's logit, and
  the summed logits of the earlier *confident* answers it disagrees with (a jump away from a track the
  stream was sure of). It replaces the frame's location factor; the border factor stays.

The weights are fitted on validation data (``vpr-calibrate``) and stored in the model's metadata under
``verification`` (``docs/graph-contract.md``); a model without them reports no confidence (None).

Imports numpy only.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

FRAME_FEATURES = ("bias", "similarity", "support", "log_inliers", "verified", "rival")
STREAM_FEATURES = ("bias", "frame_logit", "agreeing", "agreeing_logit", "disagreeing_logit")
BORDER_FEATURES = ("margin_sigmas",)
MARGIN_CLIP_M = 2.0  # well beyond the pose error of a verified match (median ~0.3 m)
MARGIN_SIGMAS_CLIP = 10.0
RIVAL_M = 5.0  # a candidate whose estimate is further than this from the best one's is "elsewhere"
_LOGIT_CLIP = 12.0


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(-50.0, min(50.0, z))))


def logit(p: float) -> float:
    """``log(p / (1 - p))``, clipped to +-12 so that certainties stay finite features."""
    p = min(max(p, 1e-12), 1.0 - 1e-12)
    return max(-_LOGIT_CLIP, min(_LOGIT_CLIP, math.log(p / (1.0 - p))))


@dataclass(frozen=True)
class ConfidenceModel:
    """Logistic weights over ``FRAME_FEATURES``, ``STREAM_FEATURES`` and ``BORDER_FEATURES`` (module
    docstring)."""

    frame: tuple[float, ...]
    stream: tuple[float, ...] | None = None
    border: tuple[float, ...] | None = None
    rival_m: float = RIVAL_M

    def __post_init__(self) -> None:
        for name, names in (("frame", FRAME_FEATURES), ("stream", STREAM_FEATURES), ("border", BORDER_FEATURES)):
            w = getattr(self, name)
            if w is None:
                continue
            if len(w) != len(names):
                raise ValueError(f"{name} weights must be {len(names)} numbers ({', '.join(names)})")
            if not all(math.isfinite(v) for v in w):
                raise ValueError(f"{name} weights must be finite")

    @staticmethod
    def _p(weights: tuple[float, ...], names: tuple[str, ...], x: dict[str, float]) -> float:
        return _sigmoid(sum(w * x[f] for w, f in zip(weights, names, strict=True)))

    def location(self, x: dict[str, float]) -> float:
        """P(the query is where the best match says) from ``FRAME_FEATURES``."""
        return self._p(self.frame, FRAME_FEATURES, x)

    def stream_location(self, x: dict[str, float]) -> float | None:
        """The same from ``STREAM_FEATURES`` (None without stream weights)."""
        return None if self.stream is None else self._p(self.stream, STREAM_FEATURES, x)

    def border_probability(self, margin_sigmas: float | None) -> float:
        """P(the place label is right | the location is) from ``BORDER_FEATURES``: 1 where the place is not
        from a pose (None)."""
        if margin_sigmas is None or self.border is None:
            return 1.0
        return self._p(self.border, BORDER_FEATURES, {"margin_sigmas": margin_sigmas})

    def to_json(self) -> dict:
        return {
            "frame_features": list(FRAME_FEATURES),
            "frame": list(self.frame),
            "stream_features": list(STREAM_FEATURES),
            "stream": None if self.stream is None else list(self.stream),
            "border_features": list(BORDER_FEATURES),
            "border": None if self.border is None else list(self.border),
            "rival_m": self.rival_m,
        }

    @classmethod
    def from_json(cls, obj: dict) -> ConfidenceModel:
        for key, names in (("frame", FRAME_FEATURES), ("stream", STREAM_FEATURES), ("border", BORDER_FEATURES)):
            if obj.get(key) is not None and list(obj.get(f"{key}_features", [])) != list(names):
                raise ValueError(
                    f"the model's {key} confidence uses features {obj.get(f'{key}_features')}, this runtime "
                    f"{list(names)}: run vpr-calibrate again"
                )

        def weights(key: str) -> tuple[float, ...] | None:
            return None if obj.get(key) is None else tuple(float(w) for w in obj[key])

        return cls(
            frame=weights("frame"), stream=weights("stream"), border=weights("border"), rival_m=float(obj["rival_m"])
        )


class StreamLimitError(ValueError):
    """A new stream was named while ``max_streams`` streams are live (none expired)."""


@dataclass(frozen=True)
class StreamConfig:
    """Bounds and gates of per-stream state (module docstring)."""

    max_streams: int = 256  # live streams at most; a new one beyond this is refused until one expires
    max_name_length: int = 64
    ttl_s: float = 60.0  # a stream not heard from for this long starts afresh
    history: int = 6
    gate_m: float = 3.0
    step_m: float = 2.0  # how far the camera may move per frame
    bonus: float = 2.0  # added to the ranking key of a candidate that agrees with a confident earlier answer

    def __post_init__(self) -> None:
        if self.max_streams < 1 or self.max_name_length < 1 or self.history < 1:
            raise ValueError("max_streams, max_name_length and history must be at least 1")
        if not (self.ttl_s > 0 and self.gate_m >= 0 and self.step_m >= 0):
            raise ValueError("ttl_s must be positive, gate_m and step_m non-negative")


@dataclass
class _Answer:
    frame: int
    position: np.ndarray | None
    place: int
    logit: float


@dataclass
class _Stream:
    seen: float
    frames: int = 0
    answers: deque = field(default_factory=deque)


def _agree(position: np.ndarray | None, place: int, a: _Answer, lag: int, cfg: StreamConfig) -> bool:
    """Whether an estimate agrees with an answer ``lag`` frames earlier (module docstring)."""
    if position is not None and a.position is not None:
        return float(np.linalg.norm(position - a.position)) <= cfg.gate_m + cfg.step_m * lag
    return place == a.place


class Streams:
    """Per-stream memory of recent answers, bounded in number and expiring; thread-safe. Each stream keeps
    ``history`` answers; a stream not heard from for ``ttl_s`` is forgotten; a new stream beyond
    ``max_streams`` live ones raises ``StreamLimitError``.

    Args:
        config: the bounds and gates.
        clock: seconds (``time.monotonic``; a test passes its own).
    """

    def __init__(self, config: StreamConfig | None = None, clock=time.monotonic) -> None:
        self.config = config or StreamConfig()
        self._clock = clock
        self._lock = threading.Lock()
        self._streams: OrderedDict[str, _Stream] = OrderedDict()

    def __len__(self) -> int:
        with self._lock:
            self._expire(self._clock())
            return len(self._streams)

    def check_name(self, name: str) -> str:
        """``name`` if it is a valid stream name that can be observed now, else ValueError saying why
        (``StreamLimitError`` for a new stream beyond ``max_streams``)."""
        self._check_text(name)
        with self._lock:
            self._expire(self._clock())
            if name not in self._streams and len(self._streams) >= self.config.max_streams:
                raise StreamLimitError(self._full())
        return name

    def _check_text(self, name: str) -> None:
        if not isinstance(name, str) or not name:
            raise ValueError("stream must be a non-empty string")
        if len(name) > self.config.max_name_length:
            raise ValueError(f"stream name is {len(name)} characters; at most {self.config.max_name_length}")

    def _full(self) -> str:
        return (
            f"{len(self._streams)} streams are live, the most this recogniser keeps; reuse a stream name or "
            f"wait {self.config.ttl_s:g} s for an idle one to expire"
        )

    def prior(self, name: str, positions: list[np.ndarray | None], places: list[int]) -> np.ndarray:
        """The ranking bonus (module docstring) of candidates at estimated ``positions`` (None where a
        candidate has no estimate) and of ``places``, from stream ``name``'s earlier answers; zeros for a new
        or expired stream."""
        cfg = self.config
        bonus = np.zeros(len(places))
        with self._lock:
            self._expire(self._clock())
            s = self._streams.get(name)
            answers = [] if s is None else [(s.frames - a.frame, a) for a in s.answers if a.logit > 0]
        for lag, a in answers:
            weight = cfg.bonus * _sigmoid(a.logit)
            for i, (p, place) in enumerate(zip(positions, places, strict=True)):
                if _agree(p, place, a, lag, cfg):
                    bonus[i] = max(bonus[i], weight)
        return bonus

    def observe(self, name: str, position: np.ndarray | None, place: int, frame_logit: float) -> dict[str, float]:
        """Record this frame's answer in stream ``name`` and return the stream features comparing it with
        the stream's earlier answers (``STREAM_FEATURES`` but the bias and the frame's place margin)."""
        self._check_text(name)
        cfg = self.config
        with self._lock:
            now = self._clock()
            self._expire(now)
            s = self._streams.get(name)
            if s is None:
                if len(self._streams) >= cfg.max_streams:
                    raise StreamLimitError(self._full())
                s = _Stream(seen=now, answers=deque(maxlen=cfg.history))
                self._streams[name] = s
            else:
                self._streams.move_to_end(name)
            agreeing, against, best = 0, 0.0, -_LOGIT_CLIP
            for a in s.answers:
                if _agree(position, place, a, s.frames - a.frame, cfg):
                    agreeing += 1
                    best = max(best, a.logit)
                elif a.logit > 0:
                    against += a.logit
            s.answers.append(_Answer(s.frames, None if position is None else np.array(position), place, frame_logit))
            s.frames += 1
            s.seen = now
        return {
            "frame_logit": frame_logit,
            "agreeing": float(agreeing),
            "agreeing_logit": best if agreeing else 0.0,
            "disagreeing_logit": against,
        }

    def _expire(self, now: float) -> None:
        while self._streams:
            name, s = next(iter(self._streams.items()))
            if now - s.seen <= self.config.ttl_s:
                break
            del self._streams[name]
