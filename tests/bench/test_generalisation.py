"""bench/generalisation.py's steps (vpr.baselines.generalisation): the rows it queries, its recall and mIoU
on a tiny revisits world, and the seeds it refuses as evaluation worlds."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("embreex")


@pytest.fixture(scope="module")
def revisits(tmp_path_factory) -> Path:
    """The revisits layout (six traversals, turned cameras, the last in the next lane) on tiny's 4 places."""
    from vpr.sim.config import PRESETS, preset
    from vpr.sim.generate import generate_dataset

    r = PRESETS["revisits"]
    cfg = preset("tiny", seed=71, conditions=r.conditions, seasons=r.seasons, lanes=r.lanes, cameras=r.cameras)
    return generate_dataset(cfg, tmp_path_factory.mktemp("rev") / "world", workers=2, progress=False)


def test_every_row_is_measured_for_both_label_sources(revisits, tiny_model, tiny_segmenter):
    from vpr.baselines import generalisation as gen
    from vpr.baselines.report import TRAINING_SEEDS
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(revisits)
    assert gen.traversal(ds, 5).endswith("-lane+3") and gen.traversal(ds, 0).startswith("t00-dawn")
    system = gen.System("tiny", tiny_model, tiny_segmenter)
    rows, mious = gen.run_world(ds, [system], *gen.open_systems([system]), progress=False)
    assert {(r["labels"], r["row"]) for r in rows} == {(lab, row) for lab in gen.LABELS for row in gen.ROWS}
    assert all(0.0 <= r["recall@1"] <= r["recall@5"] <= 1.0 for r in rows)
    assert {m["row"] for m in mious} == {"map", *gen.ROWS} and all(0.0 < m["miou"] <= 1.0 for m in mious)
    summary = gen.summarise(rows, "recall@1")
    assert summary[("tiny", "exact", "night")][1] <= summary[("tiny", "exact", "night")][0]
    with pytest.raises(SystemExit, match="no traversal t07"):
        gen.traversal(ds, 7)
    assert 201 in gen.training_seeds() and 31 in gen.training_seeds()
    assert set(gen.training_seeds()) == TRAINING_SEEDS  # the seeds bench/recordings.py and verification.py refuse


def test_systems_with_turned_views_are_parsed_and_measured(revisits, tiny_model, tiny_segmenter):
    import argparse

    from vpr.baselines import generalisation as gen
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(revisits)
    straight = gen.System("straight", tiny_model, tiny_segmenter)
    turned = gen.parse_system(f"turned={tiny_model},{tiny_segmenter},30,-30")
    assert turned.turns == (30.0, -30.0) and gen.parse_system(f"s={tiny_model},{tiny_segmenter}").turns == ()
    for bad in (f"t={tiny_model},{tiny_segmenter},0", f"t={tiny_model},{tiny_segmenter},95", f"t={tiny_model}"):
        with pytest.raises(argparse.ArgumentTypeError, match="TURN"):
            gen.parse_system(bad)
    systems = [straight, turned]
    rows, _ = gen.run_world(ds, systems, *gen.open_systems(systems), progress=False)
    assert {(r["system"], r["labels"], r["row"]) for r in rows} == {
        (s.name, lab, row) for s in systems for lab in gen.LABELS for row in gen.ROWS
    }
    assert all(0.0 <= r["recall@1"] <= r["recall@5"] <= 1.0 for r in rows)
