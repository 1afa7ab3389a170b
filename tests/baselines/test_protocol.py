"""vpr.baselines.protocol: the split roles of bench/vpr_compare.py, and its position cut is vpr-train's."""

from __future__ import annotations

import pytest

from vpr.baselines.protocol import PAPER_DATABASE, PAPER_SETTINGS, Traversal, cut_positions, make_split, position_parts


def test_the_position_split_keeps_training_frames_out_of_the_database_and_queries(tiny_world):
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(tiny_world)
    db = Traversal.parse("day/forward").select(ds)
    sp = make_split(ds, db, "positions", seed=0)
    pos = {i: db.records[i].meta.index for i in range(len(db))}
    train = {pos[i] for i in sp.train}
    assert train and sp.val and sp.query_positions
    assert train.isdisjoint(pos[i] for i in sp.database)
    assert train.isdisjoint(sp.query_positions)
    assert sp.query_positions <= {pos[i] for i in sp.database}
    assert len(train) + len({pos[i] for i in sp.database}) == len(db)  # 8 positions: 5 train, 3 enrolled
    queries = Traversal.parse("night/left").select(ds)
    assert {queries.records[i].meta.index for i in sp.queries(queries)} == sp.query_positions
    alt = make_split(ds, db, "alternate", seed=0)
    assert set(alt.train).isdisjoint(alt.database) and len(alt.train) + len(alt.database) == len(db)
    with pytest.raises(ValueError, match="valid: positions, alternate, all"):
        make_split(ds, db, "random", seed=0)


def test_the_position_cut_is_the_one_vpr_train_makes(tiny_world, tmp_path):
    from vpr.models.data import SplitConfig, split
    from vpr.runtime.graph import GraphConfig
    from vpr.runtime.graph_dataset import GraphDataset, build_graph_dataset
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(tiny_world)
    gd = GraphDataset.load(build_graph_dataset(ds, tmp_path / "g.npz", GraphConfig(), workers=1, progress=False))
    for seed in range(4):
        parts = split(gd, SplitConfig(setting="mixed", seed=seed))
        expected = tuple({int(i) for i in gd.frame_index[parts[k]]} for k in ("train", "val", "test"))
        assert cut_positions(gd.frame_index, seed) == expected
        assert position_parts(ds, seed) == expected


def test_traversals_parse_and_name_their_kind_of_change():
    t = Traversal.parse("night/left")
    assert (str(t), t.slug, t.kind(PAPER_DATABASE)) == ("night/left", "night-left", "both")
    assert [t.kind(PAPER_DATABASE) for t in PAPER_SETTINGS.values()] == [
        "cross-condition",
        "cross-condition",
        "cross-condition",
        "cross-camera",
        "both",
    ]
    with pytest.raises(ValueError, match="CONDITION/CAMERA"):
        Traversal.parse("night")
