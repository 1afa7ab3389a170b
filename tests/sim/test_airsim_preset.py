import hashlib
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from vpr.runtime.classes import AIRSIM_TO_OURS, CLASS_IDS
from vpr.sim.cli import _generate_parser, config_from_args
from vpr.sim.config import PRESETS, preset
from vpr.sim.route import frame_arclengths

#: sha256 of each older preset's ``to_json()`` (sorted keys) before ``airsim`` was added: adding a preset
#: must leave them, and so the bytes of their datasets, as they were. Change a digest only on purpose.
OLD_PRESETS = {
    "tiny": "b3ed8c4bf85fda09c4de45e4fb2897a48e1e4e0525374ab2dce2574c52f884b7",
    "small": "371a0e4b8296047b7bea5121c8e463c41db59a0ed37b0f3a07827d99959e40dd",
    "revisits": "79d80c70b42997931e45fa889bafc17e6287256951b71e32edc064f499fdebda",
    "paper": "23a641a50817dd48934e186342cee935713d6a3cb1e2f32eee9a9511effad930",
}
#: Classes the simulator's street has that X-View's AirSim table lacks (the preset's comment names them).
NOT_IN_AIRSIM = {CLASS_IDS[c] for c in ("sidewalk", "lane_marking", "pole", "pedestrian", "traffic_light")}


#: Fields added to the config after those digests, with the values that build the worlds built before
#: them (``vpr-sim --variety`` and the ``WorldConfig`` fields it varies, 2026-12-16): a preset must hold
#: exactly these, and the digest is of the rest.
ADDED_LATER = {"variety": None}
ADDED_LATER_WORLD = {
    "street_trees": 0.45,
    "lamp_spacing": 24.0,
    "brick_fraction": 0.5,
    "facade_tint": [1.0, 1.0, 1.0],
    "tree_scale": 1.0,
}


def _digest(name: str) -> str:
    cfg = json.loads(json.dumps(PRESETS[name].to_json()))
    for fields, values in ((cfg, ADDED_LATER), (cfg["world"], ADDED_LATER_WORLD)):
        for key, value in values.items():
            assert fields.pop(key) == value, f"{name}: {key}"
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()


def test_airsim_is_the_papers_airsim_setting():
    cfg = PRESETS["airsim"]
    assert cfg.num_frames == 10_000
    assert cfg.num_places == 100 and cfg.place_spacing == 10.0
    assert cfg.cameras == ("forward", "down")
    assert [t.name for t in cfg.traversals()] == ["t00-day-summer"]  # one condition, daylight
    assert cfg.frames_per_traversal == 5_000  # per view
    per_place = Counter((frame_arclengths(cfg) // cfg.place_spacing).astype(int).tolist())
    assert sorted(per_place) == list(range(100)) and set(per_place.values()) == {50}


def test_the_uav_flies_clear_of_the_roofs_and_sees_the_street_in_range():
    cfg = PRESETS["airsim"]
    alt, w = cfg.camera.down_altitude, cfg.world
    assert alt == 40.0
    roof = w.kerb_height + w.building_height[1] + 0.4  # the tallest building with its cornice
    noise = cfg.depth.noise_floor + cfg.depth.noise_k * alt**2
    assert roof + 5.0 < alt and alt + 10 * noise < cfg.depth.max_range
    _, fy, _, cy = cfg.camera.intrinsics()
    along = 2 * alt * (cy + 0.5) / fy  # metres of route the downward image spans
    assert along >= 2 * cfg.place_spacing  # the camera's own place stays in view wherever in it it is


def test_the_other_presets_are_unchanged():
    assert list(PRESETS)[: len(OLD_PRESETS)] == list(OLD_PRESETS)
    assert {name: _digest(name) for name in OLD_PRESETS} == OLD_PRESETS
    assert PRESETS["paper"].camera.down_altitude == 40.0  # the default the airsim preset pins


def test_vpr_sim_preset_airsim_is_that_preset():
    args = _generate_parser().parse_args(["--preset", "airsim", "--out", "unused"])
    assert config_from_args(args) == PRESETS["airsim"]


@pytest.fixture(scope="module")
def airsim_small(tmp_path_factory) -> Path:
    pytest.importorskip("embreex")
    from vpr.sim.generate import generate_dataset

    out = tmp_path_factory.mktemp("airsim") / "ds"
    return generate_dataset(preset("airsim", num_places=2), out, workers=1, progress=False)


def test_both_views_share_the_place_of_each_route_position(airsim_small):
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(airsim_small)
    cfg = preset("airsim", num_places=2)
    assert len(ds) == cfg.num_frames == 200
    assert set(ds.cameras) == {"forward", "down"} and set(ds.conditions) == {"day"}
    by_key = {(r.meta.camera, r.meta.index): r for r in ds.records}
    for i in range(cfg.frames_per_traversal):
        fwd, down = by_key[("forward", i)], by_key[("down", i)]
        assert fwd.meta.place == down.meta.place == i // 50
        p_fwd, p_down = fwd.pose_matrix(), down.pose_matrix()
        np.testing.assert_allclose(p_down[:2, 3], p_fwd[:2, 3], atol=1e-5)  # the UAV flies above the car
        assert p_down[2, 3] == pytest.approx(40.0) and p_fwd[2, 3] == pytest.approx(cfg.camera.mount_height)
        np.testing.assert_allclose(p_down[:3, 2], [0.0, 0.0, -1.0], atol=1e-6)  # looking straight down


def test_the_downward_view_sees_street_in_depth_range_and_known_classes(airsim_small):
    from vpr.runtime.readers import open_dataset

    ds = open_dataset(airsim_small).select(cameras={"down"})
    seen: set[int] = set()
    for k in range(0, len(ds), 10):
        frame = ds[k]
        seen |= set(np.unique(frame.labels).tolist())
        valid = np.isfinite(frame.depth)
        assert valid.mean() > 0.7  # the ground fills the view: only the sensor's holes are missing
        assert np.nanmax(frame.depth) <= 50.0
    assert CLASS_IDS["sky"] not in seen
    assert {CLASS_IDS["road"], CLASS_IDS["building"]} <= seen
    assert seen - set(AIRSIM_TO_OURS.values()) <= NOT_IN_AIRSIM
