import pytest

from vpr.sim.config import PRESETS, SimConfig, preset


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
    ],
)
def test_bad_configs_are_refused_by_name(field, value, message):
    with pytest.raises(ValueError, match=message):
        preset("tiny", **{field: value})


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid: tiny, small, paper"):
        preset("huge")


def test_config_is_hashable_and_json_ready():
    cfg = SimConfig()
    hash(cfg)
    assert cfg.to_json()["camera"]["width"] == 320
