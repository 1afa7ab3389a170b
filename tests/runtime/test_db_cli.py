"""vpr-db build / info / eval on the tiny world."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vpr.runtime.db_cli import main
from vpr.runtime.embedder import Embedder
from vpr.runtime.graph import build_graph
from vpr.runtime.placedb import PlaceDB
from vpr.runtime.readers import open_dataset
from vpr.runtime.segmenter import Segmenter


def test_build_info_eval_with_filters(tiny_model, tiny_world, tmp_path, capsys):
    db = tmp_path / "places.npz"
    args = ["--model", str(tiny_model), "--quiet"]
    assert main(["build", str(tiny_world), "--out", str(db), "--condition", "day", "--camera", "forward", *args]) == 0
    assert "entries" in capsys.readouterr().out
    places = PlaceDB.load(db)
    assert len(places) == 8 and {m["condition"] for m in places.metadata} == {"day"}
    assert {m["camera"] for m in places.metadata} == {"forward"}
    assert main(["info", str(db), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["entries"] == 8 and info["places"] == 4
    # the database's own frames find themselves: Recall@1 is 1
    assert (
        main(["eval", str(tiny_world), "--db", str(db), "--condition", "day", "--camera", "forward", "--json", *args])
        == 0
    )
    m = json.loads(capsys.readouterr().out)
    assert m["recall@1"] == 1.0 and m["queries"] == 8 and m["database_places"] == 4
    assert {"graph_ms_median", "embed_ms_median", "query_ms_median", "total_ms_p95"} <= set(m)
    # another condition and camera: a real query set
    assert (
        main(["eval", str(tiny_world), "--db", str(db), "--condition", "night", "--camera", "left", "--json", *args])
        == 0
    )
    m = json.loads(capsys.readouterr().out)
    assert m["queries"] == 8 and 0.0 <= m["recall@1"] <= m["recall@5"] <= 1.0


def test_build_keeps_existing_data_unless_told(tiny_model, tiny_world, tmp_path, capsys):
    db = tmp_path / "places.npz"
    base = ["build", str(tiny_world), "--out", str(db), "--model", str(tiny_model), "--quiet", "--camera", "left"]
    assert main([*base, "--condition", "day"]) == 0
    before = db.read_bytes()
    assert main([*base, "--condition", "night"]) == 2
    assert "--append" in capsys.readouterr().err and db.read_bytes() == before
    assert main([*base, "--condition", "night", "--append"]) == 0
    assert len(PlaceDB.load(db)) == 16
    assert main([*base, "--condition", "night", "--force"]) == 0
    assert len(PlaceDB.load(db)) == 8


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["build", "{world}", "--out", "{tmp}/x.npz", "--condition", "fog"], "unknown condition 'fog'"),
        (["eval", "{world}", "--db", "{tmp}/missing.npz"], "missing.npz"),
        (["info", "{tmp}/cut.npz"], "truncated or corrupt"),
        (["build", "{tmp}/nowhere", "--out", "{tmp}/x.npz"], "nowhere"),
    ],
)
def test_errors_name_the_problem(tiny_model, tiny_world, tmp_path, capsys, argv, message):
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 half a zip")
    argv = [a.format(world=tiny_world, tmp=tmp_path) for a in argv]
    if argv[0] != "info":
        argv += ["--model", str(tiny_model)]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_a_database_of_another_model_is_refused(tiny_model, tiny_world, tmp_path, capsys):
    db = tmp_path / "other.npz"
    other = PlaceDB(32, "gvpr-0000000000000000")
    other.add([[1.0] + [0.0] * 31], [0])
    other.save(db)
    assert main(["eval", str(tiny_world), "--db", str(db), "--model", str(tiny_model), "--quiet"]) == 2
    assert "gvpr-0000000000000000" in capsys.readouterr().err


def test_the_shipped_model_and_demo_database_work_together(tiny_world, capsys):
    from vpr.runtime import default_db_path, default_model_path
    from vpr.runtime.embedder import Embedder

    emb = Embedder(default_model_path())
    db = PlaceDB.load(default_db_path(), model_id=emb.model_id)
    assert emb.kmax == 100 and emb.dim == 256 and emb.info.calibration is not None
    assert len(db) == 8 and {m["condition"] for m in db.metadata} == {"day"}
    # the README's main job: another condition and camera against the demo database, defaults only
    assert main(["eval", str(tiny_world), "--condition", "night", "--camera", "left", "--json", "--quiet"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["queries"] == 8 and m["model_id"] == emb.model_id and 0.0 <= m["recall@1"] <= 1.0


def test_an_rgbd_only_dataset_is_enrolled_and_evaluated_through_the_segmenter(
    tiny_model, tiny_segmenter, tiny_rgbd_world, tmp_path, capsys
):
    db = tmp_path / "places.npz"
    args = ["--model", str(tiny_model), "--segmenter", str(tiny_segmenter), "--quiet"]
    assert main(["build", str(tiny_rgbd_world), "--out", str(db), "--camera", "forward", *args]) == 0
    places = PlaceDB.load(db)
    assert len(places) == 16 and all(m["labels"].startswith("segmenter seg-") for m in places.metadata)
    # each entry is the embedding of the graph of the segmenter's labels for that frame
    emb, seg = Embedder(tiny_model), Segmenter(tiny_segmenter)
    frames = open_dataset(tiny_rgbd_world).select(cameras={"forward"})
    for i in (0, 7, 15):
        f = frames[i]
        graph = build_graph(seg.segment(f.rgb, f.depth), f.depth, f.intrinsics, emb.graph_config)
        np.testing.assert_allclose(places.embeddings[i], emb.embed(graph)[0], atol=1e-5)
    assert main(["eval", str(tiny_rgbd_world), "--db", str(db), "--camera", "forward", "--json", *args]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert m["queries"] == 16 and m["segmenter_id"] == seg.info.model_id and m["segment_ms_median"] > 0
    # label images are required with --labels frame: a clear error, and the database is untouched
    before = db.read_bytes()
    code = main(["eval", str(tiny_rgbd_world), "--db", str(db), "--model", str(tiny_model), "--labels", "frame"])
    assert code == 2 and "no semantic labels" in capsys.readouterr().err and db.read_bytes() == before


def test_labels_segmenter_segments_a_labelled_dataset(tiny_model, tiny_segmenter, tiny_world, tmp_path, capsys):
    db = tmp_path / "places.npz"
    args = ["--model", str(tiny_model), "--quiet", "--condition", "day", "--camera", "left"]
    assert main(["build", str(tiny_world), "--out", str(db), *args]) == 0
    assert {m["labels"] for m in PlaceDB.load(db).metadata} == {"frame"}
    seg = ["--labels", "segmenter", "--segmenter", str(tiny_segmenter)]
    assert main(["eval", str(tiny_world), "--db", str(db), "--json", *args, *seg]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert m["labels"] == "segmenter" and m["queries"] == 8


ISSUE_KEYS = {
    "recall@1",
    "recall@5",
    "recall@10",
    "pr_auc",
    "recall@100%precision",
    "recall@99%precision",
    "pose_error_m_median",
    "pose_error_deg_median",
    "localised@0.5m5deg",
    "localised@1m10deg",
    "localised@5m20deg",
    "verify_ms_median",
}


def test_eval_verifies_by_default_and_reports_poses(tiny_model, tiny_world, tmp_path, capsys):
    db = tmp_path / "places.npz"
    args = ["--model", str(tiny_model), "--quiet"]
    assert main(["build", str(tiny_world), "--out", str(db), "--condition", "day", "--camera", "forward", *args]) == 0
    capsys.readouterr()
    assert PlaceDB.load(db).has_structure.all()
    query = ["eval", str(tiny_world), "--db", str(db), "--condition", "day", "--camera", "forward", "--json", *args]
    assert main(query) == 0
    m = json.loads(capsys.readouterr().out)
    assert ISSUE_KEYS <= set(m) and m["verification"] is True and m["verified"] == 1.0
    # the map's own frames: right, and localised exactly
    assert m["recall@1"] == 1.0 and m["pose_error_m_median"] < 1e-3 and m["localised@0.5m5deg"] == 1.0
    assert m["verify_ms_median"] > 0
    assert main([*query, "--no-verify"]) == 0
    off = json.loads(capsys.readouterr().out)
    assert off["verification"] is False and off["verified"] == 0.0 and off["pose_error_m_median"] is None
    assert off["localised@5m20deg"] == 0.0
    viz = tmp_path / "viz"
    night = ["eval", str(tiny_world), "--db", str(db), "--condition", "night", "--camera", "forward", "--json", *args]
    assert main([*night, "--streams", "--viz", str(viz), "--viz-count", "3"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["streams"] is True and m["queries"] == 8
    assert sorted(p.name for p in viz.iterdir()) == ["query-000.png", "query-001.png", "query-002.png"]


def test_eval_of_an_old_database_reports_it_unverifiable(tiny_model, tiny_world, tmp_path, capsys):
    db = tmp_path / "places.npz"
    args = ["--model", str(tiny_model), "--quiet"]
    assert main(["build", str(tiny_world), "--out", str(db), "--condition", "day", "--camera", "forward", *args]) == 0
    capsys.readouterr()
    with np.load(db) as f:  # the same database as format version 1 wrote it
        arrays = {k: f[k] for k in f.files if not k.startswith("struct_")}
    arrays["format_version"] = np.array(1, dtype=np.int64)
    np.savez(db, **arrays)
    query = ["eval", str(tiny_world), "--db", str(db), "--condition", "day", "--camera", "forward", "--json", *args]
    assert main(query) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["database_with_structure"] == 0 and m["verified"] == 0.0 and m["recall@1"] == 1.0


def test_build_with_turned_views_keeps_them_on_append_and_refuses_others(tiny_model, tiny_world, tmp_path, capsys):
    db = tmp_path / "places.npz"
    base = ["build", str(tiny_world), "--out", str(db), "--model", str(tiny_model), "--quiet", "--camera", "forward"]
    assert main([*base, "--condition", "day", "--turns=-30,30", "--turn-margin", "0.05"]) == 0
    assert "turned views [-30.0, 30.0]" in capsys.readouterr().out
    places = PlaceDB.load(db)
    assert places.turns == (-30.0, 30.0) and places.turn_margin == 0.05 and places.turned.shape[:2] == (2, 8)
    assert main(["info", str(db), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["turns"] == [-30.0, 30.0]
    before = db.read_bytes()
    assert main([*base, "--condition", "night", "--append", "--turns", "30"]) == 2
    assert "cannot change them" in capsys.readouterr().err and db.read_bytes() == before
    assert main([*base, "--condition", "night", "--append"]) == 0  # the file's turns are kept
    capsys.readouterr()
    again = PlaceDB.load(db)
    assert len(again) == 16 and again.turns == (-30.0, 30.0) and again.turned.shape[:2] == (2, 16)
    args = ["--model", str(tiny_model), "--json", "--quiet", "--condition", "day", "--camera", "forward"]
    assert main(["eval", str(tiny_world), "--db", str(db), *args]) == 0
    assert json.loads(capsys.readouterr().out)["recall@1"] == 1.0  # the straight views still find themselves
    for bad, message in (("0", "non-zero"), ("30,30", "distinct"), ("a", "not a list of degrees"), ("95", "between")):
        with pytest.raises(SystemExit):
            main([*base, "--condition", "day", "--force", "--turns", bad])
        assert message in capsys.readouterr().err
