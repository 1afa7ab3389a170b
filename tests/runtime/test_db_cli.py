"""vpr-db build / info / eval on the tiny world."""

from __future__ import annotations

import json

import pytest

from vpr.runtime.db_cli import main
from vpr.runtime.placedb import PlaceDB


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
