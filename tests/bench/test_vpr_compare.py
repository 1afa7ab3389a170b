"""bench/vpr_compare.py: the split roles, and a ``--quick`` run on the tiny world that writes its table,
JSON and one PR-curve PNG per setting, then reuses its trained baselines."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_the_position_split_keeps_training_frames_out_of_the_database_and_queries(compare, tiny_world):
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(tiny_world)
    db = compare.Traversal.parse("day/forward").select(ds)
    sp = compare.make_split(ds, db, "positions", seed=0)
    pos = {i: db.records[i].meta.index for i in range(len(db))}
    train = {pos[i] for i in sp.train}
    assert train and sp.val and sp.query_positions
    assert train.isdisjoint(pos[i] for i in sp.database)
    assert train.isdisjoint(sp.query_positions)
    assert sp.query_positions <= {pos[i] for i in sp.database}
    assert len(train) + len({pos[i] for i in sp.database}) == len(db)  # 8 positions: 5 train, 3 enrolled
    queries = compare.Traversal.parse("night/left").select(ds)
    assert {queries.records[i].meta.index for i in sp.queries(queries)} == sp.query_positions
    alt = compare.make_split(ds, db, "alternate", seed=0)
    assert set(alt.train).isdisjoint(alt.database) and len(alt.train) + len(alt.database) == len(db)
    with pytest.raises(ValueError, match="valid: positions, alternate, all"):
        compare.make_split(ds, db, "random", seed=0)


def test_quick_run_writes_tables_json_and_figures_and_reuses_its_baselines(compare, tiny_world, tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("matplotlib")
    argv = [
        str(tiny_world),
        "--quick",
        "--split",
        "all",
        "--database",
        "day/forward",
        "--queries",
        "night/forward,day/left,night/left",
        "--work",
        str(tmp_path / "work"),
        "--out",
        str(tmp_path / "out" / "compare"),
        "--figures",
        str(tmp_path / "out" / "figures"),
        "--quiet",
    ]
    assert compare.main(argv) == 0
    md = (tmp_path / "out" / "compare.md").read_text()
    doc = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert "python bench/vpr_compare.py " in md.splitlines()[3]
    assert "--quick" in doc["command"]
    names = ["dbow", "amosnet", "netvlad", "ours (ground-truth labels)"]
    assert list(doc["methods"]) == names
    assert [s["queries"] for s in doc["settings"]] == ["night/forward", "day/left", "night/left"]
    assert [s["kind"] for s in doc["settings"]] == ["cross-condition", "cross-camera", "both"]
    for s in doc["settings"]:
        assert (tmp_path / "out" / s["figure"]).is_file()
        assert f"{s['queries']} against day/forward" in md
        for n in names:
            r = s["results"][n]
            assert 0 <= r["recall@1"] <= r["recall@5"] <= r["recall@10"] <= 1
            assert 0 <= r["pr_auc"] <= 1 and r["query_ms_median"] > 0 and r["descriptor_bytes"] > 0
            assert len(r["pr_curve"]["recall"]) == len(r["pr_curve"]["precision"])
            assert f"| {n} |" in md
    assert doc["settings"][0]["results"]["ours (ground-truth labels)"]["descriptor_floats"] == 256
    assert sorted(p.name for p in (tmp_path / "out" / "figures").iterdir()) == [
        "day-left.png",
        "night-forward.png",
        "night-left.png",
    ]
    assert not any(m["training"]["reused"] for n, m in doc["methods"].items() if m["training"])

    # a second run reads the trained baselines back from --work and gets the same figures
    assert compare.main([*argv, "--methods", "dbow,amosnet"]) == 0
    again = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert all(again["methods"][n]["training"]["reused"] for n in ("dbow", "amosnet"))
    for a, b in zip(doc["settings"], again["settings"], strict=True):
        for n in ("dbow", "amosnet"):
            np.testing.assert_allclose(a["results"][n]["recall@1"], b["results"][n]["recall@1"])
            np.testing.assert_allclose(a["results"][n]["pr_auc"], b["results"][n]["pr_auc"])


def test_bad_arguments_exit_2_naming_the_valid_values(compare, tiny_world, tmp_path, capsys):
    base = [str(tiny_world), "--quick", "--work", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"]
    assert compare.main([*base, "--database", "dusk/forward"]) == 2
    assert "'day', 'night'" in capsys.readouterr().err
    assert compare.main([*base, "--database", "day/forward", "--methods", "dbow,hog"]) == 2
    assert "valid: dbow, amosnet, netvlad, ours" in capsys.readouterr().err
    assert compare.main([*base, "--database", "day", "--methods", "dbow"]) == 2
    assert "CONDITION/CAMERA" in capsys.readouterr().err


class _LabelsOf:
    """A stand-in segmenter that returns the labels of a frame it was shown (or all road)."""

    def __init__(self, frames):
        self.labels = {f.rgb.tobytes(): f.labels for f in frames}
        self.calls = 0

    def segment(self, rgb, depth=None):
        self.calls += 1
        return self.labels.get(rgb.tobytes(), np.full(rgb.shape[:2], 3, np.uint8))


def test_the_predicted_labels_row_embeds_the_segmenters_labels(compare, tiny_world):
    from vpr.runtime import default_model_path
    from vpr.runtime.readers import open_dataset

    frames = list(open_dataset(tiny_world).select(conditions=["night"], cameras=["forward"]))[:3]
    truth = compare.GraphMethod(default_model_path())
    perfect = compare.GraphMethod(default_model_path(), _LabelsOf(frames))
    assert truth.name == "ours (ground-truth labels)" and perfect.name == "ours (predicted labels)"
    np.testing.assert_allclose(perfect.describe(frames), truth.describe(frames), atol=1e-6)
    assert perfect.segmenter.calls == 3
    road = compare.GraphMethod(default_model_path(), _LabelsOf([]))
    assert not np.allclose(road.describe(frames[:1]), truth.describe(frames[:1]), atol=1e-3)
    with pytest.raises(ValueError, match="segment"):
        compare.GraphMethod(default_model_path(), object())
