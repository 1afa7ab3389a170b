"""Recognizer: frame -> matches, with scores, timings and model checks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vpr.runtime.embedder import Embedder
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.runtime.recognizer import STAGES, Recognizer


@pytest.fixture(scope="module")
def frames(tiny_world):
    return list(open_dataset(tiny_world))


def test_each_enrolled_frame_finds_itself_first(tiny_model, frames):
    emb = Embedder(tiny_model)
    rec = Recognizer(emb, PlaceDB(emb.dim, emb.model_id), k=3)
    ids = [rec.enrol(f, f.meta.place, {"index": i}) for i, f in enumerate(frames[:10])]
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
    rec.enrol(frames[0], 0)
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
    auto.enrol(bare, bare.meta.place)
    r = auto.recognize(bare)
    assert r.labels_from == "segmenter" and r.to_json()["labels_from"] == "segmenter"
    assert r.matches[0].similarity == pytest.approx(1.0, abs=1e-4)


def test_bad_label_sources_are_named(tiny_model):
    emb = Embedder(tiny_model)
    with pytest.raises(ValueError, match="valid: auto, frame, segmenter"):
        Recognizer(emb, PlaceDB(emb.dim, emb.model_id), labels="gt")
    with pytest.raises(ValueError, match="needs a segmenter"):
        Recognizer(emb, PlaceDB(emb.dim, emb.model_id), labels="segmenter")
