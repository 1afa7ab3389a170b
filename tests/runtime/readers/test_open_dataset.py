"""``open_dataset``: the format is detected from the folder's layout."""

from __future__ import annotations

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
