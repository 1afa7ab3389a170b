"""``open_dataset``: the format is detected from the folder's layout."""

from __future__ import annotations

import numpy as np
import pytest

from vpr.runtime.readers import AirsimDataset, SimDataset, SynthiaDataset, detect_format, open_dataset


def test_ours(sim_dataset) -> None:
    ds = open_dataset(sim_dataset.root)
    assert type(ds) is SimDataset and len(ds) == 3


def test_synthia_collection_and_single_sequence(synthia_collection) -> None:
    ds = open_dataset(synthia_collection)
    assert type(ds) is SynthiaDataset and len(ds.sequences) == 2
    one = open_dataset(str(synthia_collection / "SYNTHIA-SEQS-02-NIGHT"), cameras=["forward"])
    assert type(one) is SynthiaDataset and one.cameras == ("forward",) and len(one) == 3


def test_airsim_with_keyword(airsim_dataset) -> None:
    ds = open_dataset(airsim_dataset.root, place_spacing=20.0)
    assert type(ds) is AirsimDataset
    assert max(r.meta.place for r in ds.records) == 2


def test_empty_folder(tmp_path) -> None:
    with pytest.raises(ValueError, match="not a dataset in a format I know") as err:
        open_dataset(tmp_path)
    message = str(err.value)
    for expected in (
        "graphvpr-sim",
        "dataset.json",
        "manifest.csv",
        "SYNTHIA-SEQS",
        "RGB/Stereo_*/Omni_*",
        "AirSim",
        "rgb_*.png",
        "waypoints",
    ):
        assert expected in message


def test_missing_path(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"not found.*graphvpr-sim.*SYNTHIA.*AirSim"):
        open_dataset(tmp_path / "nowhere")


def test_airsim_without_waypoints_says_so(airsim_dataset) -> None:
    for p in airsim_dataset.root.glob("waypoints*.csv"):
        p.unlink()
    with pytest.raises(ValueError, match="no waypoints"):
        detect_format(airsim_dataset.root)


def test_only_dataset_json_names_the_manifest(sim_dataset) -> None:
    (sim_dataset.root / "manifest.csv").unlink()
    with pytest.raises(FileNotFoundError, match=r"manifest\.csv"):
        open_dataset(sim_dataset.root)


def test_every_samples_a_dataset_evenly(tiny_world):
    ds = open_dataset(tiny_world)
    sub = ds.every(3, offset=1)
    assert [r.meta.index for r in sub.records] == [r.meta.index for r in ds.records[1::3]]
    assert type(sub) is type(ds) and sub[0].meta == ds[1].meta
    with pytest.raises(ValueError, match="step >= 1"):
        ds.every(0)


def test_every_with_stagger_thins_each_unit_and_covers_the_route(tiny_world):
    ds = open_dataset(tiny_world)  # 2 sequences x 2 cameras x 8 positions
    sub = ds.every(4, stagger=True)
    assert len(sub) == 8
    by_unit: dict[tuple[str, str], list[int]] = {}
    for r in sub.records:
        by_unit.setdefault((r.meta.sequence, r.meta.camera), []).append(r.meta.index)
    assert len(by_unit) == 4 and all(len(v) == 2 for v in by_unit.values())
    assert sorted(i for v in by_unit.values() for i in v) == list(range(8))  # every position once


def test_joined_datasets_keep_their_worlds_apart(tiny_world):
    from vpr.runtime.readers import JoinedDataset, open_frames

    one = open_dataset(tiny_world)
    two = open_frames([tiny_world, tiny_world], cameras={"forward"})
    assert isinstance(two, JoinedDataset) and len(two) == len(one) // 2 * 2
    n_places = max(r.meta.place for r in one.records) + 1
    firsts, seconds = two.records[: len(two) // 2], two.records[len(two) // 2 :]
    assert all(r.meta.sequence.startswith("w0/") for r in firsts)
    assert all(r.meta.sequence.startswith("w1/") for r in seconds)
    assert {r.meta.place for r in seconds} == {p + n_places for p in {r.meta.place for r in firsts}}
    f = two[len(two) // 2]
    want = one.select(cameras={"forward"})[0]
    assert f.meta.sequence == "w1/" + want.meta.sequence and f.meta.place == want.meta.place + n_places
    np.testing.assert_array_equal(f.rgb, want.rgb)
    np.testing.assert_array_equal(f.labels, want.labels)
    assert two.select(sequences={f.meta.sequence}).sequences == (f.meta.sequence,)
    with pytest.raises(ValueError, match="no datasets"):
        JoinedDataset([])
