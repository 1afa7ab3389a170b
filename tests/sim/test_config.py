from dataclasses import replace

import pytest

from vpr.sim.config import PRESETS, SimConfig, Variety, WorldConfig, camera_key, camera_yaw_deg, preset


def test_presets_have_the_sizes_the_docs_promise():
    assert PRESETS["paper"].num_frames == 10_000
    assert PRESETS["paper"].num_places == 100
    assert 2_000 <= PRESETS["small"].num_frames <= 5_000
    tiny = PRESETS["tiny"]
    assert {"day", "night"} <= set(tiny.conditions)
    assert {"forward", "left"} <= set(tiny.cameras)
    assert tiny.num_frames <= 64


def test_traversals_cycle_seasons_and_name_themselves():
    cfg = preset("tiny", conditions=("day", "night", "fog"), seasons=("spring", "winter"))
    trs = cfg.traversals()
    assert [t.season for t in trs] == ["spring", "winter", "spring"]
    assert [t.name for t in trs] == ["t00-day-spring", "t01-night-winter", "t02-fog-spring"]


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("conditions", ("day", "rain"), "unknown condition 'rain'; valid: day, dawn, night, fog"),
        ("cameras", ("back",), "unknown camera 'back'"),
        ("seasons", ("monsoon",), "unknown season 'monsoon'"),
        ("conditions", (), "at least one condition"),
        ("frame_step", 20.0, "some places would get no frame"),
        ("cameras", ("yaw0",), "unknown camera 'yaw0'"),
        ("cameras", ("yaw180",), "N from 1 to 179"),
        ("cameras", ("yaw+30",), "unknown camera 'yaw\\+30'"),
        ("cameras", ("yaw30", "yaw30"), "cameras repeat"),
        ("lanes", (9.0,), "lane 9.0 m would leave the road"),
        ("lanes", (float("nan"),), "would leave the road"),
        ("lanes", (), "at least one lane"),
    ],
)
def test_bad_configs_are_refused_by_name(field, value, message):
    with pytest.raises(ValueError, match=message):
        preset("tiny", **{field: value})


def test_turned_cameras_and_lanes():
    assert [camera_yaw_deg(c) for c in ("forward", "left", "yaw30", "yaw-30", "yaw90", "down")] == [
        0.0,
        90.0,
        30.0,
        -30.0,
        90.0,
        None,
    ]
    # The old cameras keep their keys (and so their frames' noise); turned cameras get keys of their own.
    keys = [camera_key(c) for c in ("forward", "left", "down", "yaw30", "yaw-30", "yaw90")]
    assert keys[:3] == [0, 1, 2] and len(set(keys)) == len(keys)
    cfg = preset("tiny", conditions=("day", "night", "day"), lanes=(0.0, 0.0, 3.0))
    assert [t.name for t in cfg.traversals()] == ["t00-day-summer", "t01-night-autumn", "t02-day-summer-lane+3"]
    assert [t.lane for t in cfg.traversals()] == [0.0, 0.0, 3.0]
    rev = PRESETS["revisits"]
    assert rev.num_places == PRESETS["small"].num_places
    assert {"yaw30", "yaw-30", "forward", "left"} == set(rev.cameras)
    assert [t.lane for t in rev.traversals()].count(3.0) == 1


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid: tiny, small, revisits, paper"):
        preset("huge")


def test_config_is_hashable_and_json_ready():
    cfg = SimConfig()
    hash(cfg)
    assert cfg.to_json()["camera"]["width"] == 320


def test_variety_draws_a_world_per_seed_within_its_ranges():
    v = Variety()
    worlds = [preset("small", seed=s, variety=v).world for s in range(20)]
    assert preset("small", seed=3, variety=v).world == worlds[3]  # a seed always draws the same world
    assert len({w.block for w in worlds}) == 20
    for w in worlds:
        assert v.block[0] <= w.block <= v.block[1]
        assert v.building_low[0] <= w.building_height[0] <= w.building_height[1] <= v.building_high[1]
        assert w.lane_offset == pytest.approx(w.road_width / 5)
        assert all(v.facade_tint[0] <= t <= v.facade_tint[1] for t in w.facade_tint)
    # Without variety every seed builds the preset's world.
    assert preset("small", seed=5).world == preset("small", seed=6).world == WorldConfig()


def test_variety_redraws_on_replace_and_keeps_the_fields_it_does_not_vary():
    cfg = preset("small", seed=1, variety=Variety(), world=WorldConfig(kerb_height=0.2))
    again = replace(cfg, seed=2)
    assert again.world == preset("small", seed=2, variety=Variety(), world=WorldConfig(kerb_height=0.2)).world
    assert again.world != cfg.world
    assert again.world.kerb_height == 0.2
    # A config rebuilt from its own drawn world and ranges is the same config.
    assert replace(cfg) == cfg


def test_variety_keeps_the_revisits_lanes_on_the_road():
    for seed in range(200):  # the narrowest roads still have room for the next lane, 3 m to the left
        preset("revisits", seed=seed, variety=Variety())
    narrowest = Variety(road_width=(8.5, 8.5))
    assert preset("revisits", seed=0, variety=narrowest).world.road_width == 8.5


def test_bad_variety_ranges_are_refused_by_name():
    with pytest.raises(ValueError, match="variety block must be a \\(low, high\\) range"):
        Variety(block=(80.0, 50.0))
