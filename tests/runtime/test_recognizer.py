"""Recognizer: frame -> matches, with scores, timings and model checks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vpr.runtime.embedder import Embedder
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.runtime.recognizer import STAGES, Recognizer, fuse_position
from vpr.runtime.verify import Verification


@pytest.fixture(scope="module")
def frames(tiny_world):
    return list(open_dataset(tiny_world))


def test_each_enrolled_frame_finds_itself_first(tiny_model, frames):
    emb = Embedder(tiny_model)
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), k=3, verify=None)  # the embedding's order
    ids = [rec.enroll(f, f.meta.place, {"index": i}) for i, f in enumerate(frames[:10])]
    assert ids == list(range(10)) and len(rec.db) == 10
    for i, f in enumerate(frames[:10]):
        r = rec.recognize(f)
        assert r.matches[0].entry_id == ids[i] and r.matches[0].metadata == {"index": i}
        assert r.matches[0].similarity == pytest.approx(1.0, abs=1e-4)
        sims = [m.similarity for m in r.matches]
        assert sims == sorted(sims, reverse=True) and len(r.matches) == 3
        assert all(0.0 <= s <= 1.0 for s in r.scores) and r.scores == sorted(r.scores, reverse=True)
        assert set(r.timings_ms) == {*STAGES, "total"} and all(v >= 0 for v in r.timings_ms.values())
        assert r.timings_ms["total"] >= r.timings_ms["embed"]
    j = r.to_json()
    assert j["matches"][0]["entry_id"] == ids[9] and "score" in j["matches"][0]


def test_scores_follow_the_models_calibration(tiny_model, frames):
    emb = Embedder(tiny_model)
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id))
    s = rec.scores(np.array([-0.5, 0.2, 0.9]))
    assert (np.diff(s) > 0).all() and ((s >= 0) & (s <= 1)).all()
    assert rec._calibration is None or rec._calibration[0] > 0


def test_a_database_of_another_model_is_refused_by_name(tiny_model):
    emb = Embedder(tiny_model)
    with pytest.raises(ValueError, match="built with model gvpr-other"):
        Recognizer(emb, PlaceDB(emb.dim, "gvpr-other"))
    with pytest.raises(ValueError, match="-d embeddings"):
        Recognizer(emb, PlaceDB(emb.dim + 1, emb.model_id))


def test_frames_without_labels_are_refused(tiny_model, frames):
    emb = Embedder(tiny_model)
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id))
    rec.enroll(frames[0], 0)
    with pytest.raises(ValueError, match="no semantic labels"):
        rec.recognize(replace(frames[0], labels=None))
    with pytest.raises(ValueError, match="expected a Frame"):
        rec.recognize("frame")
    assert len(rec.db) == 1


def test_labels_come_from_the_frame_or_the_segmenter(tiny_model, tiny_segmenter, frames):
    from vpr.runtime.graph import build_graph
    from vpr.runtime.segmenter import Segmenter

    emb, seg = Embedder(tiny_model), Segmenter(tiny_segmenter)
    f = frames[5]
    bare = replace(f, labels=None)
    auto = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), segmenter=seg)
    labels, source = auto.labels(f)
    assert source == "frame" and labels is f.labels
    labels, source = auto.labels(bare)
    assert source == "segmenter" and labels.shape == f.labels.shape and labels.dtype == np.uint8
    np.testing.assert_array_equal(labels, seg.segment(f.rgb, f.depth))
    # the embedding of a frame without labels is that of the graph of the segmenter's labels
    want = emb.embed(build_graph(labels, f.depth, f.intrinsics, emb.graph_config))[0]
    got, _, timings, source = auto.embed(bare)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert source == "segmenter" and timings["segment"] > 0
    # "segmenter" ignores the frame's own labels; "frame" refuses a frame without them
    forced = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), segmenter=seg, labels="segmenter")
    assert forced.labels(f)[1] == "segmenter"
    only = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), segmenter=seg, labels="frame")
    with pytest.raises(ValueError, match="labels must come with the frame"):
        only.labels(bare)
    auto.enroll(bare, bare.meta.place)
    r = auto.recognize(bare)
    assert r.labels_from == "segmenter" and r.to_json()["labels_from"] == "segmenter"
    assert r.matches[0].similarity == pytest.approx(1.0, abs=1e-4)


def test_bad_label_sources_are_named(tiny_model):
    emb = Embedder(tiny_model)
    with pytest.raises(ValueError, match="valid: auto, frame, segmenter"):
        Recognizer(emb, PlaceDB(emb.dim, emb.model_id), labels="gt")
    with pytest.raises(ValueError, match="needs a segmenter"):
        Recognizer(emb, PlaceDB(emb.dim, emb.model_id), labels="segmenter")


# ---------------------------------------------------------------------- verification, pose, streams


def _db_of(rec: Recognizer, frames, structure: bool = True) -> None:
    for f in frames:
        if structure:
            rec.enroll(f, f.meta.place)
        else:
            e, _, _, _ = rec.embed(f)
            rec.db.add(e[None], [f.meta.place], f.pose[None])


def test_an_enrolled_frame_verifies_itself_with_the_identity_pose(tiny_model, frames):
    emb = Embedder(tiny_model)
    day = [f for f in frames if f.meta.condition == "day" and f.meta.camera == "forward"]
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), k=3)
    _db_of(rec, day)
    for f in day:
        r = rec.recognize(f)
        assert r.verified and r.reason is None and r.inliers >= 6
        np.testing.assert_allclose(r.relative_pose, np.eye(4), atol=1e-5)
        np.testing.assert_allclose(r.pose, f.pose, atol=1e-4)
        assert r.place == f.meta.place and r.place_from == "pose"
        assert len(r.verifications) == len(r.matches) == 3 and r.verifications[0].verified
        assert r.confidence is None or 0.0 <= r.confidence <= 1.0
        assert set(r.timings_ms) == {*STAGES, "total"} and r.timings_ms["verify"] > 0
    j = r.to_json()
    assert j["verified"] is True and len(j["relative_pose"]) == 4 and j["place"] == r.place
    assert {"verified", "inliers", "reason"} <= set(j["matches"][0])
    d = r.details_json()
    assert len(d["query"]["boxes"]) == len(d["query"]["labels"]) and d["inlier_pairs"]


def test_other_conditions_get_every_field(tiny_model, frames):
    emb = Embedder(tiny_model)
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), k=5)
    _db_of(rec, [f for f in frames if f.meta.condition == "day"])
    for f in (f for f in frames if f.meta.condition == "night"):
        r = rec.recognize(f)
        assert isinstance(r.verified, bool) and isinstance(r.inliers, int)
        assert (r.reason is None) == r.verified
        assert (r.pose is None) == (not r.verified)  # every entry here has a pose
        assert r.place in {m.place for m in r.matches} or r.place_from == "pose"


def test_entries_without_structure_are_unverifiable(tiny_model, frames):
    emb = Embedder(tiny_model)
    day = [f for f in frames if f.meta.condition == "day"]
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id))
    _db_of(rec, day, structure=False)
    r = rec.recognize(day[0])
    assert not r.verified and r.reason == "unverifiable" and r.pose is None and r.relative_pose is None
    assert r.place == r.matches[0].place and r.place_from == "match"
    assert r.matches[0].similarity == pytest.approx(1.0, abs=1e-4)  # still found by embedding


def test_verification_can_be_turned_off(tiny_model, frames):
    emb = Embedder(tiny_model)
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), k=2, verify=None)
    _db_of(rec, frames[:6])
    r = rec.recognize(frames[0])
    assert r.verifications is None and r.reason == "off" and not r.verified and len(r.matches) == 2
    assert r.place == r.matches[0].place and r.timings_ms["verify"] < 1.0
    with pytest.raises(ValueError, match="verify must be"):
        Recognizer(emb, PlaceDB(emb.dim, emb.model_id), verify="fast")


def test_streams_agree_along_a_traversal_and_bad_names_are_refused_first(tiny_model, frames):
    from vpr.runtime.confidence import FRAME_FEATURES, ConfidenceModel, StreamConfig, StreamLimitError, Streams

    emb = Embedder(tiny_model)
    # the tiny world's frames are 5 m apart: a step of 6 m per frame keeps consecutive answers agreeing
    streams = Streams(StreamConfig(max_streams=1, step_m=6.0))
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), streams=streams)
    # a confidence model that is sure of every verified match, so the stream's prior and agreement act
    rec.confidence_model = ConfidenceModel(
        frame=tuple(5.0 if f == "verified" else 0.0 for f in FRAME_FEATURES), stream=(-1.0, 1.0, 1.0, 0.0, -1.0)
    )
    day = [f for f in frames if f.meta.condition == "day" and f.meta.camera == "forward"]
    _db_of(rec, day)
    agreeing = [rec.recognize(f, stream="robot-1").stream["agreeing"] for f in day]
    assert agreeing[0] == 0 and agreeing[-1] >= 1
    r = rec.recognize(day[0], stream="robot-1")
    assert r.frame_confidence is not None and r.confidence != r.frame_confidence
    with pytest.raises(ValueError, match="at most 64"):
        rec.recognize(day[0], stream="x" * 100)
    with pytest.raises(StreamLimitError):
        rec.recognize(day[0], stream="robot-2")


def test_unsure_answers_look_further_and_long_lists_come_back_unchecked(tiny_model, frames):
    emb = Embedder(tiny_model)
    db = PlaceDB(emb.dim, emb.model_id)
    Recognizer(emb, db).enroll(frames[0], 0)
    rec = Recognizer(emb, db, k=3, verify_k=1, expand_k=2)
    _db_of(rec, [f for f in frames if f.meta.condition == "day"][1:6])
    night = next(f for f in frames if f.meta.condition == "night")
    r = rec.recognize(night, k=5)
    assert len(r.matches) == len(r.verifications) == 5
    reasons = [v.reason for v in r.verifications]
    assert reasons[2:] == ["unchecked"] * 3  # only the first two were looked at (verify_k 1, then 2)
    if not Recognizer(emb, db, verify_k=1, expand_k=1).recognize(night).verified:  # unsure at 1: looked at 2
        assert "unchecked" not in reasons[:2]
    with pytest.raises(ValueError, match="verify_k <= expand_k"):
        Recognizer(emb, db, verify_k=5, expand_k=2)
    with pytest.raises(ValueError, match="probability"):
        Recognizer(emb, db, expand_below=2.0)


def _verification(verified: bool, support: float, rmse_m: float = 0.3, inliers: int = 9) -> Verification:
    empty = np.zeros((0, 2), np.int64)
    return Verification(verified, None, inliers, 20, support, rmse_m, 3.0, np.eye(4), empty, empty)


def test_fuse_position_averages_the_verified_views_near_the_best_one():
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # turned: the orientation stays the best match's
    others = [
        (_verification(True, 2.0), np.array([1.0, 0.0, 0.0])),  # near: fused
        (_verification(True, 9.0), np.array([10.0, 0.0, 0.0])),  # beyond the gate: another spot
        (_verification(False, 9.0), np.array([0.5, 0.0, 0.0])),  # not verified: left out
        (_verification(True, 9.0), None),  # no position (an entry without a pose)
    ]
    best = _verification(True, 6.0, rmse_m=0.3, inliers=9)  # variance 0.01, the near one's 0.03
    others[0] = (_verification(True, 2.0, rmse_m=0.6, inliers=12), others[0][1])
    fused, views, sigma = fuse_position(pose, best, others, 5.0)
    assert views == 2
    np.testing.assert_allclose(fused[:3, 3], [0.25, 0.0, 0.0])  # weights 100 and 33.3
    np.testing.assert_array_equal(fused[:3, :3], pose[:3, :3])
    spread2 = 0.75 * 0.25**2 + 0.25 * 0.75**2
    assert sigma == pytest.approx(np.sqrt(spread2 + 1 / (100 + 100 / 3)))
    assert pose[0, 3] == 0.0  # the input is not changed
    # alone: the position is the best match's, its error the fit's
    alone, views, sigma = fuse_position(pose, _verification(True, 6.0, rmse_m=0.3, inliers=9), [], 5.0)
    assert views == 1 and sigma == pytest.approx(0.1)
    np.testing.assert_array_equal(alone, pose)


def test_a_database_with_turned_views_enrolls_each_frames_turned_embeddings(tiny_model, frames):
    from vpr.runtime.graph import build_graph

    emb = Embedder(tiny_model)
    db = PlaceDB(emb.dim, emb.model_id, turns=(30, -30))
    rec = Recognizer(emb, db, k=2, verify=None)
    for f in frames[:6]:
        rec.enroll(f, f.meta.place)
    assert db.turned.shape == (2, 6, emb.dim)
    for i, f in enumerate(frames[:6]):
        g = build_graph(f.labels, f.depth, f.intrinsics, emb.graph_config)
        views = emb.embed_turned(g, (30, -30), f.intrinsics)
        np.testing.assert_allclose(db.turned[:, i], views / np.linalg.norm(views, axis=1, keepdims=True), atol=1e-5)
        assert not np.allclose(views[0], db.embeddings[i], atol=1e-3)  # a turn changes the embedding
        # what the camera turned 30 degrees left would give scores the entry by its turned view, less the margin
        sims = {m.entry_id: m.similarity for m in db.query(views[0], 6)}
        assert sims[i] == pytest.approx(1 - db.turn_margin, abs=1e-5)
    assert rec.recognize(frames[2]).matches[0].similarity == pytest.approx(1.0, abs=1e-4)  # straight: unchanged


def test_turned_views_are_refused_for_a_model_whose_features_do_not_move(tiny_model, frames):
    from vpr.runtime.graph import build_graph, feature_names

    emb = Embedder(tiny_model)
    g = build_graph(frames[0].labels, frames[0].depth, frames[0].intrinsics, emb.graph_config)
    cfg = replace(emb.graph_config, features="invariant")
    # the same network, described as taking the invariant features: what an invariant model's metadata says
    emb.info = replace(emb.info, feature_names=tuple(feature_names(cfg)), graph_config=cfg)
    with pytest.raises(ValueError, match="do not move when the camera"):
        emb.embed_turned(g, (30,), frames[0].intrinsics)
    with pytest.raises(ValueError, match="rebuild it without turns"):
        Recognizer(emb, PlaceDB(emb.dim, emb.model_id, turns=(30,)))
    Recognizer(emb, PlaceDB(emb.dim, emb.model_id))  # without turns it is fine
