"""The project's semantic class table, and mappings to it from SYNTHIA and X-View AirSim.

Ids 0-12 are SYNTHIA's own ids (so a SYNTHIA label image maps almost by identity); ids 13-17 add the
classes of the X-View AirSim table that SYNTHIA lacks, and SYNTHIA's traffic light. Colours are
SYNTHIA's where SYNTHIA has the class. The table is also written, in full, to ``docs/classes.md``
and into every dataset this project generates.

=====  ==============  ===============  =====================  =========================
 id     name            colour (R,G,B)   SYNTHIA id             X-View AirSim id
=====  ==============  ===============  =====================  =========================
 0      void            0,0,0            0 void, 13, 14 rsvd    0 misc, 10 powerline, 12 pool
 1      sky             128,128,128      1                      -
 2      building        128,0,0          2                      2 building
 3      road            128,64,128       3                      1 street
 4      sidewalk        0,0,192          4                      -
 5      fence           64,64,128        5                      5 fence
 6      vegetation      128,128,0        6                      7 tree
 7      pole            192,192,128      7                      -
 8      car             64,0,128         8                      3 car
 9      traffic_sign    192,128,128      9                      4 sign
 10     pedestrian      64,64,0          10                     -
 11     bicycle         0,128,192        11                     -
 12     lane_marking    0,172,0          12                     -
 13     hedge           0,96,32          -                      6 hedge
 14     wall            102,102,156      -                      8 wall
 15     bench           220,220,0        -                      9 bench
 16     traffic_light   0,128,128        15                     -
 17     terrain         152,251,152      -                      11 rock
=====  ==============  ===============  =====================  =========================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SemanticClass:
    id: int
    name: str
    color: tuple[int, int, int]


CLASSES: tuple[SemanticClass, ...] = (
    SemanticClass(0, "void", (0, 0, 0)),
    SemanticClass(1, "sky", (128, 128, 128)),
    SemanticClass(2, "building", (128, 0, 0)),
    SemanticClass(3, "road", (128, 64, 128)),
    SemanticClass(4, "sidewalk", (0, 0, 192)),
    SemanticClass(5, "fence", (64, 64, 128)),
    SemanticClass(6, "vegetation", (128, 128, 0)),
    SemanticClass(7, "pole", (192, 192, 128)),
    SemanticClass(8, "car", (64, 0, 128)),
    SemanticClass(9, "traffic_sign", (192, 128, 128)),
    SemanticClass(10, "pedestrian", (64, 64, 0)),
    SemanticClass(11, "bicycle", (0, 128, 192)),
    SemanticClass(12, "lane_marking", (0, 172, 0)),
    SemanticClass(13, "hedge", (0, 96, 32)),
    SemanticClass(14, "wall", (102, 102, 156)),
    SemanticClass(15, "bench", (220, 220, 0)),
    SemanticClass(16, "traffic_light", (0, 128, 128)),
    SemanticClass(17, "terrain", (152, 251, 152)),
)

NUM_CLASSES = len(CLASSES)
CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES)
CLASS_IDS: dict[str, int] = {c.name: c.id for c in CLASSES}

#: Classes a graph usually leaves out (no place structure): void and sky.
DEFAULT_IGNORE: tuple[int, ...] = (CLASS_IDS["void"], CLASS_IDS["sky"])

#: SYNTHIA id -> our id (SYNTHIA ids 13 and 14 are reserved; unknown ids map to void).
SYNTHIA_TO_OURS: dict[int, int] = {i: i for i in range(13)} | {13: 0, 14: 0, 15: CLASS_IDS["traffic_light"]}

#: X-View AirSim id -> our id (the table of x-view's ``airsim_dataset.cc``).
AIRSIM_TO_OURS: dict[int, int] = {
    0: CLASS_IDS["void"],  # misc
    1: CLASS_IDS["road"],  # street
    2: CLASS_IDS["building"],
    3: CLASS_IDS["car"],
    4: CLASS_IDS["traffic_sign"],  # sign
    5: CLASS_IDS["fence"],
    6: CLASS_IDS["hedge"],
    7: CLASS_IDS["vegetation"],  # tree
    8: CLASS_IDS["wall"],
    9: CLASS_IDS["bench"],
    10: CLASS_IDS["void"],  # powerline: thin wires, X-View leaves them out of its graphs too
    11: CLASS_IDS["terrain"],  # rock
    12: CLASS_IDS["void"],  # pool: no water class here
}


def lookup_table(mapping: dict[int, int], default: int = 0) -> np.ndarray:
    """A 65536-entry uint8 table so ``table[source_labels]`` maps a whole label image at once.

    Source ids absent from ``mapping`` map to ``default`` (void).
    """
    table = np.full(65536, default, dtype=np.uint8)
    for src, dst in mapping.items():
        if not 0 <= dst < NUM_CLASSES:
            raise ValueError(f"class mapping {src} -> {dst}: {dst} is not one of our class ids 0..{NUM_CLASSES - 1}")
        table[src] = dst
    return table


def palette() -> np.ndarray:
    """(NUM_CLASSES, 3) uint8 RGB colours, indexed by class id."""
    return np.array([c.color for c in CLASSES], dtype=np.uint8)


def colorize(labels: np.ndarray) -> np.ndarray:
    """HxW class ids -> HxWx3 uint8 RGB image in the table's colours (ids past the table are black)."""
    pal = np.zeros((256, 3), dtype=np.uint8)
    pal[:NUM_CLASSES] = palette()
    return pal[labels]


def class_table_json() -> list[dict[str, object]]:
    """The class table as JSON-ready records (written into datasets and, later, model metadata)."""
    return [{"id": c.id, "name": c.name, "color": list(c.color)} for c in CLASSES]
