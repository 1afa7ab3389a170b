from pathlib import Path

import numpy as np
import pytest

from vpr.runtime.classes import (
    AIRSIM_TO_OURS,
    CLASS_IDS,
    CLASSES,
    SYNTHIA_TO_OURS,
    colorize,
    lookup_table,
)

DOC = Path(__file__).resolve().parents[2] / "docs" / "classes.md"


def test_ids_are_dense_and_names_unique():
    assert [c.id for c in CLASSES] == list(range(len(CLASSES)))
    assert len({c.name for c in CLASSES}) == len(CLASSES)
    assert len({c.color for c in CLASSES}) == len(CLASSES)


def test_the_documented_table_is_the_code_table():
    rows = [line for line in DOC.read_text().splitlines() if line.startswith("| ") and line[2].isdigit()]
    documented = [(int(r.split("|")[1]), r.split("|")[2].strip(), r.split("|")[3].strip()) for r in rows]
    assert documented == [(c.id, c.name, ",".join(map(str, c.color))) for c in CLASSES]


def test_mappings_of_the_two_datasets():
    synthia = lookup_table(SYNTHIA_TO_OURS)
    assert synthia[8] == CLASS_IDS["car"] and synthia[15] == CLASS_IDS["traffic_light"]
    assert synthia[13] == CLASS_IDS["void"] and synthia[999] == CLASS_IDS["void"]
    airsim = lookup_table(AIRSIM_TO_OURS)
    assert airsim[1] == CLASS_IDS["road"] and airsim[7] == CLASS_IDS["vegetation"] and airsim[6] == CLASS_IDS["hedge"]
    with pytest.raises(ValueError, match="not one of our class ids"):
        lookup_table({3: 200})


def test_colorize_uses_the_table_colours():
    labels = np.array([[0, 2], [3, 17]], dtype=np.uint8)
    rgb = colorize(labels)
    assert rgb[0, 1].tolist() == [128, 0, 0] and rgb[1, 1].tolist() == [152, 251, 152]
