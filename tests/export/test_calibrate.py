"""vpr-calibrate: the confidence is fitted on a labelled world and rides in the model's metadata."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from vpr.runtime.confidence import FRAME_FEATURES, STREAM_FEATURES
from vpr.runtime.embedder import Embedder
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.runtime.recognizer import Recognizer

pytest.importorskip("onnx")
from vpr.export.calibrate import calibrate, main


def test_calibration_is_stored_and_used(tiny_model, tiny_world, tmp_path, capsys):
    out = tmp_path / "calibrated.onnx"
    assert main([str(tiny_model), str(tiny_world), "--map-condition", "day", "--out", str(out), "--quiet"]) == 0
    assert "query frames" in capsys.readouterr().out
    before, after = Embedder(tiny_model), Embedder(out)
    assert after.model_id == before.model_id  # the same weights: databases stay valid
    ver = after.info.raw["verification"]
    assert ver["confidence"]["frame_features"] == list(FRAME_FEATURES)
    assert len(ver["confidence"]["frame"]) == len(FRAME_FEATURES)
    assert len(ver["confidence"]["stream"]) == len(STREAM_FEATURES)
    assert ver["fitted_on"]["frames"] == 24  # night/forward, night/left, day/left of the tiny world
    assert set(ver["fitted_on"]["queries"]) == {
        "t00-day-summer/left",
        "t01-night-autumn/forward",
        "t01-night-autumn/left",
    }
    # a recogniser of the calibrated model reports a confidence; the verified self-match is sure of itself
    rec = Recognizer(after, PlaceDB(after.dim, after.model_id))
    assert (
        rec.confidence_model is not None
        and Recognizer(before, PlaceDB(before.dim, before.model_id)).confidence_model is None
    )
    frames = list(open_dataset(tiny_world).select(conditions={"day"}, cameras={"forward"}))
    for f in frames:
        rec.enroll(f, f.meta.place)
    confs = [rec.recognize(f).confidence for f in frames]
    assert all(0.0 <= c <= 1.0 for c in confs)
    # calibrating in place keeps the file a valid model
    copy = tmp_path / "inplace.onnx"
    shutil.copy(tiny_model, copy)
    assert calibrate(copy, tiny_world, map_conditions=["day"], progress=False) == copy
    assert Embedder(copy).info.raw["verification"]["fitted_on"]["frames"] == 24
    assert np.isfinite(Embedder(copy).info.raw["verification"]["confidence"]["frame"]).all()


def test_no_query_frames_is_a_clear_error(tiny_model, tiny_world, tmp_path, capsys):
    argv = [str(tiny_model), str(tiny_world), "--map-condition", "day,night", "--map-camera", "forward,left"]
    assert main([*argv, "--out", str(tmp_path / "m.onnx"), "--quiet"]) == 2
    assert "no query frames outside the map" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()
