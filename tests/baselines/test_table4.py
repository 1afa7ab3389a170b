"""bench/table4.py's choice of runs (vpr.baselines.table4): the searched pair of a row, the runs that are
its seeds when the searched runs had a smaller budget, and the table's cells; on literal runs."""

from __future__ import annotations

import re

import pytest

from vpr.baselines.table4 import (
    EXTENSION,
    PAPER,
    SEARCH,
    best_pair,
    capped_seeds,
    chosen_runs,
    fmt,
    full_seed0,
    same_config,
    same_run,
    search_table_row,
)


def run(seed: int, pair: tuple[float, int], budget: int, val: float = 0.5, converged: bool = True, **kw) -> dict:
    return {"name": "gsap", "seed": seed, "setting": "mixed", "lr": pair[0], "hidden": pair[1], "budget": budget,
            "val_accuracy": val, "val_graphs": 2000, "converged": converged, "accuracy": 0.9, **kw}  # fmt: skip


def test_the_best_validation_pair_of_the_searched_budget_is_chosen_and_ties_go_to_the_first_listed():
    a, b, c = SEARCH[0], SEARCH[1], SEARCH[2]
    results = [run(0, a, 30, 0.7), run(0, b, 30, 0.8), run(0, c, 30, 0.8), run(0, a, 100, 0.95)]
    assert best_pair(results, "gsap", 30) == b  # b and c tie: b is listed first; the 100-epoch run is no search
    assert best_pair(results, "gsap", 100) == a
    with pytest.raises(ValueError, match="no searched seed-0 run of 'max'"):
        best_pair(results, "max", 30)


def test_a_smaller_network_within_one_standard_error_of_the_best_is_chosen_and_one_beyond_it_is_not():
    small, big = (1e-3, 128), (1e-4, 512)
    # 2000 validation graphs at 0.96: one standard error is sqrt(0.96 * 0.04 / 2000) = 0.00438
    assert best_pair([run(0, big, 20, 0.96), run(0, small, 20, 0.9557)], "gsap", 20) == small
    assert best_pair([run(0, big, 20, 0.96), run(0, small, 20, 0.9555)], "gsap", 20) == big
    # among the near pairs of one hidden size, the better accuracy; a lone best stays the best
    mid_a, mid_b = (1e-4, 256), (5e-3, 256)
    near = [run(0, big, 20, 0.96), run(0, mid_a, 20, 0.957), run(0, mid_b, 20, 0.958), run(0, small, 20, 0.90)]
    assert best_pair(near, "gsap", 20) == mid_b
    assert best_pair([run(0, big, 20, 1.0), run(0, small, 20, 0.9999)], "gsap", 20) == big  # p = 1: no error


def test_a_searched_run_that_stopped_early_is_the_rows_seed_0_and_one_cut_by_its_budget_is_not():
    a, b = SEARCH[0], SEARCH[1]
    seeds = [run(s, a, 100) for s in (1, 2)]
    stopped = [run(0, a, 30, 0.9, converged=True), run(0, b, 30, 0.8)]
    assert [x["seed"] for x in chosen_runs(stopped + seeds, "gsap", 30, 100)] == [0, 1, 2]
    cut = [run(0, a, 30, 0.9, converged=False), run(0, b, 30, 0.8)]
    assert [x["seed"] for x in chosen_runs(cut + seeds, "gsap", 30, 100)] == [1, 2]
    full0 = run(0, a, 100, accuracy=0.5)
    chosen = chosen_runs(cut + seeds + [full0], "gsap", 30, 100)
    assert [x["seed"] for x in chosen] == [0, 1, 2] and chosen[0]["budget"] == 100
    # one budget for both: the searched seed-0 run of the chosen pair is the seed 0
    same = [run(0, a, 100, 0.9, converged=False), run(0, b, 100, 0.8), *seeds]
    assert [x["seed"] for x in chosen_runs(same, "gsap", 100, 100)] == [0, 1, 2]
    # the rule bench/table4.py skips the seed-0 run by: only a smaller budget's run that stopped early
    assert full_seed0(stopped, "gsap", a, 30, 100) is stopped[0]
    assert full_seed0(cut, "gsap", a, 30, 100) is None and full_seed0(same, "gsap", a, 100, 100) is None


def test_a_construction_row_takes_its_pooling_rows_pair_and_never_its_searched_run_as_seed_0():
    a, b = SEARCH[0], SEARCH[1]
    searched = [run(0, a, 30, 0.9, converged=True), run(0, b, 30, 0.8)]  # gsap's search; a stopped early
    own = [run(s, a, 100, name="gsap semantic", accuracy=0.7) for s in (0, 1)]
    assert best_pair(searched, "gsap semantic", 30) == best_pair(searched, "gsap", 30) == a
    assert best_pair(searched + own, "gsap geometric", 30) == a  # no run of its own yet: gsap's choice
    chosen = chosen_runs(searched + own, "gsap semantic", 30, 100)
    assert [(x["name"], x["seed"], x["budget"]) for x in chosen] == [
        ("gsap semantic", 0, 100),
        ("gsap semantic", 1, 100),
    ]
    assert full_seed0(searched, "gsap semantic", a, 30, 100) is None  # gsap's stopped run is gsap's seed 0
    assert [x["name"] for x in chosen_runs(searched + own, "gsap", 30, 100)] == ["gsap"]
    with pytest.raises(ValueError, match="no searched seed-0 run of 'gsap'"):
        best_pair(own, "gsap semantic", 30)  # a construction row's own runs choose nothing


def test_runs_of_another_budget_are_other_runs_and_cells_read_as_percent():
    a = SEARCH[0]
    assert same_run(run(0, a, 30), run(0, a, 30, val=0.1))
    assert not same_run(run(0, a, 30), run(0, a, 100))
    assert fmt([]) == "-" and fmt([0.9]) == "90.0" and fmt([0.9, 0.8]) == "85.0 +- 7.1"


def test_a_run_saved_before_the_config_gained_a_field_is_the_same_run_and_one_of_other_settings_is_not():
    from dataclasses import asdict, replace

    from vpr.models.data import SplitConfig
    from vpr.models.train import TrainConfig

    cfg = TrainConfig(seed=3, lr=1e-4, hidden=256, epochs=20)
    saved = asdict(cfg)
    older = {k: v for k, v in saved.items() if k != "swa_epochs"}  # saved before swa_epochs existed
    assert same_config(saved, cfg) and same_config(older, cfg)
    assert not same_config(older, replace(cfg, swa_epochs=10))  # the new option on: another run
    assert not same_config(saved, replace(cfg, hidden=128))
    assert not same_config(saved | {"gone": 1}, cfg)  # a field the config no longer has
    assert not same_config(None, cfg)
    assert same_config(asdict(SplitConfig(seed=3)), SplitConfig(seed=3))
    assert not same_config(asdict(SplitConfig(seed=3)), SplitConfig(seed=4))


def test_a_graph_files_digest_is_of_its_arrays_not_of_its_bytes(tmp_path):
    import numpy as np

    from vpr.baselines.table4 import dataset_digest

    rng = np.random.default_rng(0)
    arrays = {"x": rng.normal(size=(5, 3)).astype(np.float32), "label": np.arange(5)}
    np.savez_compressed(tmp_path / "a.npz", **arrays)
    np.savez(tmp_path / "b.npz", **arrays)  # not compressed: other bytes
    assert (tmp_path / "a.npz").read_bytes() != (tmp_path / "b.npz").read_bytes()
    assert dataset_digest(tmp_path / "a.npz") == dataset_digest(tmp_path / "b.npz")
    arrays["x"][2, 1] += 1e-3
    np.savez(tmp_path / "c.npz", **arrays)
    np.savez(tmp_path / "d.npz", **(arrays | {"label": arrays["label"].astype(np.int32)}))
    assert len({dataset_digest(tmp_path / f"{n}.npz") for n in "acd"}) == 3


def test_a_recorded_run_is_found_by_its_configs_and_graphs_as_json_reads_them_back():
    import json
    from dataclasses import asdict, replace

    from vpr.baselines.table4 import recorded_run
    from vpr.models.data import SplitConfig
    from vpr.models.train import TrainConfig

    cfg, split = TrainConfig(seed=2, lr=1e-4, epochs=20), SplitConfig(seed=2)
    rec = run(2, (1e-4, 128), 20, train_config=asdict(cfg), split_config=asdict(split), graphs="abc")
    results = json.loads(json.dumps([run(1, (1e-4, 128), 20), rec]))  # tuples come back as lists
    assert recorded_run(results, cfg, split, "abc") == results[1]
    assert recorded_run(results, cfg, split, "another") is None  # other graphs
    assert recorded_run(results, replace(cfg, hidden=256), split, "abc") is None
    assert recorded_run(results, cfg, replace(split, test_cameras=("down",)), "abc") is None
    assert recorded_run(results[:1], TrainConfig(seed=1, lr=1e-4, epochs=20), SplitConfig(seed=1), "abc") is None


def test_a_row_has_no_pair_and_no_seeds_until_its_whole_search_is_in():
    best, rest = SEARCH[0], SEARCH[1:]
    # the best pair so far, and a seed at it (the pair is chosen by the runs in, so a table drawn
    # mid-search must not show it as chosen)
    part = [run(0, best, 20, 0.9), run(1, best, 100, **{"recall@1": 0.95})]
    line = search_table_row(part, "gsap", 20, 100)
    assert line == f"| gsap | - | - | 0 | 0 | - | 93.575 | - | - | 1 of {len(SEARCH)} |"
    whole = [run(0, best, 20, 0.9, converged=True, **{"recall@1": 0.9})] + [run(0, p, 20, 0.5) for p in rest]
    whole += [run(s, best, 100, accuracy=a, **{"recall@1": 0.95}) for s, a in ((1, 0.92), (2, 0.94))]
    line = search_table_row(whole, "gsap", 20, 100)  # seed 0 is the searched run that stopped early
    assert line == f"| gsap | {best[0]:g} | {best[1]} | 3 | 3 | 92.0 +- 2.0 | 93.575 | 93.3 +- 2.9 | - | 12 of 12 |"
    assert search_table_row(part, "gsap semantic", 20, 100).endswith(f"| 1 of {len(SEARCH)} (as gsap) |")
    # a row not started yet has its line too, with the paper's figure
    line = search_table_row(part, "set2set", 20, 100)
    assert line == f"| set2set | - | - | 0 | 0 | - | 88.57 | - | - | 0 of {len(SEARCH)} |"
    # an order-sensitive row has its accuracy with the test graphs' nodes listed in another order
    paper = [x | {"name": "gsap-paper", "shuffled_accuracy": 0.1 * (x["seed"] + 1)} for x in whole]
    line = search_table_row(paper, "gsap-paper", 20, 100)
    assert line.endswith("| 93.3 +- 2.9 | 20.0 +- 10.0 | 12 of 12 |")


def test_the_papers_figures_are_its_table_4_under_its_own_definitions_of_the_pooling_names(paper_text):
    """The paper names global mean pooling GMP and global max pooling GAP (section 4.4), the reverse of the
    usual reading; each pooling row must carry the figure of the row the paper defines as that pooling."""
    text = paper_text
    defined = dict(re.findall(r"Global (Add|Mean|Max) Pooling \((G[A-Z]P)\)", text))
    assert defined == {"Add": "GDP", "Mean": "GMP", "Max": "GAP"}
    figures = {name: float(value) for name, value in re.findall(r"^(GDP|GMP|GAP|Set2Set) (\d+\.\d+) ±", text, re.M)}
    expected = {row: figures[defined[row.capitalize()]] for row in ("add", "mean", "max")}
    assert {row: PAPER[row] for row in expected} == expected
    assert PAPER["set2set"] == figures["Set2Set"]
    gsap = float(re.search(r"^Our GSAP (\d+\.\d+) ±", text, re.M).group(1))
    assert PAPER["gsap"] == PAPER["gsap-paper"] == gsap


def test_a_seed_cut_by_the_budget_is_run_again_longer_and_that_run_is_the_seeds():
    best, rest = SEARCH[0], SEARCH[1:]
    searched = [run(0, best, 20, 0.9, converged=False)] + [run(0, p, 20, 0.5) for p in rest]
    seeds = [run(s, best, 100, converged=s != 1, accuracy=0.9, **{"recall@1": 0.9}) for s in range(3)]
    assert capped_seeds(searched + seeds, "gsap", 20, 100) == [1]
    longer = run(1, best, EXTENSION * 100, converged=True, accuracy=0.96, **{"recall@1": 0.9})
    runs = chosen_runs(searched + seeds + [longer], "gsap", 20, 100)
    assert [(x["seed"], x["budget"]) for x in runs] == [(0, 100), (1, 200), (2, 100)]
    assert capped_seeds(searched + seeds + [longer], "gsap", 20, 100) == []
    line = search_table_row(searched + seeds + [longer], "gsap", 20, 100)
    assert "| 3 | 3 | 92.0 +- 3.5 |" in line
    # a longer run that reaches its budget too stays not converged, and is not lengthened again
    capped = longer | {"converged": False}
    assert capped_seeds(searched + seeds + [capped], "gsap", 20, 100) == []
    assert "| 3 | 2 |" in search_table_row(searched + seeds + [capped], "gsap", 20, 100)


def test_a_seed_that_diverged_is_not_converged_and_not_run_again_longer():
    best, rest = SEARCH[0], SEARCH[1:]
    searched = [run(0, best, 20, 0.9, converged=False)] + [run(0, p, 20, 0.5) for p in rest]
    seeds = [run(s, best, 100, **{"recall@1": 0.9}) for s in range(2)]
    seeds.append(run(2, best, 100, converged=False, diverged=True, accuracy=0.01, **{"recall@1": 0.01}))
    assert capped_seeds(searched + seeds, "gsap", 20, 100) == []  # the same seeded run would diverge again
    assert "| 3 | 2 |" in search_table_row(searched + seeds, "gsap", 20, 100)  # three seeds, two converged
