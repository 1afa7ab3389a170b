"""bench/baselines_unseen.py and its steps (vpr.baselines.unseen): training frames of several worlds whose
places stay apart, evaluation worlds of training seeds refused, and a ``--quick`` run on tiny worlds that
measures every baseline and the shipped graph system on every row, then reuses its cached baselines."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("embreex")
pytest.importorskip("torch")

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "baselines_unseen.py"


@pytest.fixture(scope="module")
def worlds(tmp_path_factory, tiny_world) -> dict[str, Path]:
    """Two tiny training worlds (seeds 1 and 72) and a tiny revisits world (seed 71) to evaluate on, the
    two made here at 160x128 (half the time)."""
    from vpr.sim.config import PRESETS, CameraConfig, preset
    from vpr.sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("unseen")
    r, cam = PRESETS["revisits"], CameraConfig(width=160, height=128)
    rev = preset(
        "tiny", seed=71, conditions=r.conditions, seasons=r.seasons, lanes=r.lanes, cameras=r.cameras, camera=cam
    )
    return {
        "train1": tiny_world,
        "train72": generate_dataset(preset("tiny", seed=72, camera=cam), root / "train72", workers=1, progress=False),
        "eval71": generate_dataset(rev, root / "eval71", workers=2, progress=False),
    }


def test_training_frames_keep_each_worlds_places_apart_and_thin_each_sequence_and_camera(worlds):
    from vpr.baselines import unseen
    from vpr.baselines.cnn import APPEARANCE
    from vpr.runtime.readers import open_dataset

    parts = unseen.open_training([worlds["train1"], worlds["train72"]])
    every = unseen.training_frames(parts, 1)
    assert len(every) == sum(len(p) for p in parts)
    own = [{r.meta.place for r in p.records} for p in parts]
    places = every.places()
    by_world = [set(places[[i for i, (s, _, _) in enumerate(every.ids()) if s.startswith(f"w{w}/")]]) for w in (0, 1)]
    assert not by_world[0] & by_world[1]  # the same place id of two worlds is two places
    assert [len(b) for b in by_world] == [len(o) for o in own] and len(set(places)) == sum(map(len, own))
    half = unseen.training_frames(parts, 2)
    units = {(s, c) for s, c, _ in every.ids()}
    for unit in units:  # each sequence and camera thinned on its own, to half its frames
        n = sum((s, c) == unit for s, c, _ in every.ids())
        assert sum((s, c) == unit for s, c, _ in half.ids()) == n // 2
    with pytest.raises(ValueError, match="--every must be >= 1"):
        unseen.training_frames(parts, 0)
    assert unseen.worlds_key(parts) != unseen.worlds_key(parts[::-1])
    with pytest.raises(ValueError, match="unknown methods hog; valid: dbow, amosnet, netvlad"):
        unseen.checked_methods("dbow,hog")
    assert open_dataset(worlds["eval71"]).info["seed"] == 71
    assert unseen.APPEARANCE == APPEARANCE  # named there without importing torch


def test_evaluation_worlds_of_training_seeds_are_refused(worlds):
    from vpr.baselines import unseen
    from vpr.baselines.generalisation import training_seeds

    train = unseen.open_training([worlds["train1"], worlds["train72"]])
    refused = unseen.refused_seeds(train, training_seeds())
    assert {1, 72, 0, 7, 31, 201, 202, 203, 204} <= refused and 71 not in refused
    with pytest.raises(ValueError, match=r"seeds \[72\] trained a baseline or a shipped model"):
        unseen.open_evaluation([worlds["eval71"], worlds["train72"]], refused)
    with pytest.raises(ValueError, match=r"no traversal t02-.*--preset revisits"):
        unseen.open_evaluation([worlds["train72"]], {1})
    assert [w.info["seed"] for w in unseen.open_evaluation([worlds["eval71"]], refused)] == [71]


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = os.environ | {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, str(SCRIPT), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900, check=False, env=env)


def test_quick_run_measures_every_method_on_every_row_and_reuses_its_baselines(worlds, tmp_path):
    pytest.importorskip("matplotlib")
    from vpr.baselines import unseen
    from vpr.baselines.generalisation import ROWS

    train = [str(worlds["train1"]), str(worlds["train72"])]
    out = tmp_path / "out" / "unseen.md"
    argv = [str(worlds["eval71"]), "--train", *train, "--quick", "--work", str(tmp_path / "work"), "--out", str(out)]
    run = _cli(*argv)
    assert run.returncode == 0, run.stderr
    md, doc = out.read_text(), json.loads(out.with_suffix(".json").read_text())
    assert out.with_suffix(".png").stat().st_size > 0
    assert "python bench/baselines_unseen.py " in md.splitlines()[2] and "--quick" in doc["command"]
    assert list(doc["methods"]) == ["dbow", "amosnet", "netvlad"] and list(doc["systems"]) == ["shipped"]
    cols = {(r["system"], r["labels"]) for r in doc["rows"]}
    assert cols == {("dbow", "rgb"), ("amosnet", "rgb"), ("netvlad", "rgb"), ("shipped", "rgbd"), ("shipped", "exact")}
    assert {(r["system"], r["labels"], r["row"]) for r in doc["rows"]} == {
        (s, lab, row) for s, lab in cols for row in ROWS
    }
    assert len(doc["rows"]) == len(cols) * len(ROWS)  # one world: one row each
    assert all(0.0 <= r["recall@1"] <= r["recall@5"] <= 1.0 for r in doc["rows"])
    assert [w["seed"] for w in doc["train_worlds"]] == [1, 72] and [w["seed"] for w in doc["eval_worlds"]] == [71]
    assert doc["chance"] == pytest.approx(0.25) and doc["train_places"] == 8
    for name in ("amosnet", "netvlad"):
        assert doc["methods"][name]["config"]["augment"] == "appearance"
    assert not any(m["training"]["reused"] for m in doc["methods"].values())
    for title in ("dbow", "amosnet", "netvlad", "shipped (RGB-D)", "shipped (exact labels)"):
        assert (
            f" {title} |" in md.splitlines()[next(i for i, x in enumerate(md.splitlines()) if x == "## Recall@1") + 2]
        )
    assert "| night | " in md and "segmenter's appearance + shift" in md and "seeds 1, 72" in md

    # a second run (in this process) reads the baselines back from --work and gets the same recall
    opts = unseen.Options(
        worlds=(worlds["eval71"],),
        train=tuple(map(Path, train)),
        methods="netvlad,dbow",
        quick=True,
        work=tmp_path / "work",
    )
    again = unseen.run(opts)
    assert list(again["methods"]) == ["netvlad", "dbow"] and again["systems"] == {}
    assert all(m["training"]["reused"] for m in again["methods"].values())
    first = {(r["system"], r["row"]): r["recall@1"] for r in doc["rows"]}
    for r in again["rows"]:
        np.testing.assert_allclose(r["recall@1"], first[(r["system"], r["row"])])
    assert "no graph system in this run" in "\n".join(unseen.report(again, "cmd", tmp_path / "x.png"))


def test_the_script_refuses_a_seen_world_and_bad_methods_with_exit_2(worlds, tmp_path):
    base = ["--train", str(worlds["train72"]), "--work", str(tmp_path), "--out", str(tmp_path / "o.md"), "--no-graph"]
    run = _cli(str(worlds["train72"]), *base)
    assert run.returncode == 2 and "seeds [72] trained a baseline" in run.stderr
    run = _cli(str(worlds["eval71"]), *base, "--methods", "dbow,hog")
    assert run.returncode == 2 and "valid: dbow, amosnet, netvlad" in run.stderr
