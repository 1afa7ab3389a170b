"""Streams (bounded, expiring, agreement and the ranking prior) and the confidence model's contract."""

from __future__ import annotations

import numpy as np
import pytest

from vpr.runtime.confidence import (
    FRAME_FEATURES,
    STREAM_FEATURES,
    ConfidenceModel,
    StreamConfig,
    StreamLimitError,
    Streams,
    logit,
)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_consecutive_answers_on_a_track_agree_and_a_jump_does_not():
    s = Streams(StreamConfig(history=3, gate_m=3.0, step_m=2.0))
    assert s.observe("r1", np.zeros(3), 0, 2.0)["agreeing"] == 0
    x = s.observe("r1", np.array([1.5, 0, 0]), 0, 1.0)
    assert x["agreeing"] == 1 and x["agreeing_logit"] == 2.0
    x = s.observe("r1", np.array([3.0, 0, 0]), 0, 0.5)
    assert x["agreeing"] == 2  # 3 m from the first answer, 2 frames back: within 3 + 2 * 2
    x = s.observe("r1", np.array([80.0, 0, 0]), 7, 3.0)  # an aliased place elsewhere
    assert x["agreeing"] == 0 and x["agreeing_logit"] == 0.0
    assert x["disagreeing_logit"] == 2.0 + 1.0 + 0.5  # away from three confident answers
    # another stream knows nothing of r1
    assert s.observe("r2", np.array([1.5, 0, 0]), 0, 1.0)["agreeing"] == 0
    # without positions, the same place agrees
    s.observe("r3", None, 4, 1.0)
    assert s.observe("r3", None, 4, 1.0)["agreeing"] == 1 and s.observe("r3", None, 5, 1.0)["agreeing"] == 0


def test_history_is_bounded():
    s = Streams(StreamConfig(history=2, gate_m=1e9))
    for i in range(10):
        x = s.observe("r", np.array([float(i), 0, 0]), 0, 1.0)
    assert x["agreeing"] == 2


def test_streams_expire_and_are_limited():
    clock = Clock()
    s = Streams(StreamConfig(max_streams=2, ttl_s=10.0), clock=clock)
    s.observe("a", None, 0, 1.0)
    s.observe("b", None, 0, 1.0)
    assert len(s) == 2
    with pytest.raises(StreamLimitError, match="2 streams are live"):
        s.check_name("c")
    with pytest.raises(StreamLimitError):
        s.observe("c", None, 0, 1.0)
    s.observe("a", None, 0, 1.0)  # a known stream is always served
    clock.t = 5.0
    s.observe("a", None, 0, 1.0)
    clock.t = 12.0  # b was last heard at 0 s: expired; a at 5 s: live
    assert s.check_name("c") == "c" and len(s) == 1
    assert s.observe("c", None, 0, 1.0)["agreeing"] == 0
    clock.t = 100.0
    assert len(s) == 0
    assert s.observe("a", None, 0, 1.0)["agreeing"] == 0  # starts afresh


@pytest.mark.parametrize(("name", "message"), [("", "non-empty"), ("x" * 65, "at most 64"), (7, "string")])
def test_bad_stream_names_are_named(name, message):
    with pytest.raises(ValueError, match=message):
        Streams().check_name(name)
    with pytest.raises(ValueError, match=message):
        Streams().observe(name, None, 0, 0.0)


def test_prior_favours_candidates_on_the_track_of_confident_answers():
    s = Streams(StreamConfig(bonus=2.0, gate_m=3.0, step_m=0.0))
    assert s.prior("r", [np.zeros(3)], [0]).tolist() == [0.0]  # a new stream: no prior
    s.observe("r", np.zeros(3), 0, logit(0.9))
    s.observe("r2", np.zeros(3), 0, logit(0.2))  # an unsure answer gives no prior
    bonus = s.prior("r", [np.array([1.0, 0, 0]), np.array([50.0, 0, 0]), None], [0, 3, 0])
    assert bonus[0] == pytest.approx(2.0 * 0.9) and bonus[1] == 0.0 and bonus[2] == pytest.approx(1.8)
    assert s.prior("r2", [np.zeros(3)], [0]).tolist() == [0.0]


def test_confidence_model_round_trip_and_checks():
    m = ConfidenceModel(frame=tuple(range(len(FRAME_FEATURES))), stream=(0.0, 1.0, 0.5, 0.2, -1.0), border=(1.5,))
    assert ConfidenceModel.from_json(m.to_json()) == m
    x = dict.fromkeys(FRAME_FEATURES, 0.0) | {"bias": 1.0}
    assert m.location(x) == pytest.approx(0.5)
    assert 0.5 < m.stream_location(dict.fromkeys(STREAM_FEATURES, 1.0)) < 1.0
    # the border factor: a coin toss on a border, surer the more standard errors the position is from it,
    # 1 where the place is no pose's
    assert m.border_probability(0.0) == pytest.approx(0.5)
    assert 0.5 < m.border_probability(1.0) < m.border_probability(3.0) < 1.0
    assert m.border_probability(None) == 1.0 and ConfidenceModel(frame=m.frame).border_probability(0.0) == 1.0
    assert ConfidenceModel(frame=m.frame).stream_location(dict.fromkeys(STREAM_FEATURES, 1.0)) is None
    with pytest.raises(ValueError, match="frame weights"):
        ConfidenceModel(frame=(1.0,))
    with pytest.raises(ValueError, match="border weights must be finite"):
        ConfidenceModel(frame=m.frame, border=(float("nan"),))
    with pytest.raises(ValueError, match="vpr-calibrate"):
        ConfidenceModel.from_json({**m.to_json(), "frame_features": ["bias", "other"]})
    assert logit(1.0) == 12.0 and logit(0.0) == -12.0
