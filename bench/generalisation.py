"""Generalisation: place recognition on worlds no model was trained on, across the revisits robots make.

    .venv/bin/python bench/generalisation.py /tmp/g/eval101 /tmp/g/eval102 /tmp/g/eval103 \
        --system shipped=runtime/data/default.onnx,runtime/data/segmenter.onnx --out bench/generalisation.md

Each world is a ``vpr-sim --preset revisits`` world (with label images, so that both label sources and
the segmenter's mIoU can be measured) of a seed no model or segmenter was trained on (``--train-seeds``
lists those; a world of such a seed is refused). Its map is the ``dawn``/``forward`` traversal (t00,
400 frames, 40 places); the rows query it with:

- ``night``, ``day``, ``fog``: the other conditions' traversals (t02, t01, t03) from the forward camera;
- ``yaw30``, ``yaw-30``: a second ``dawn`` drive (t04) with the forward camera turned 30 degrees left
  and right (two thirds of the 90-degree view still overlap the map's);
- ``lane``: a ``dawn`` drive 3 m to the left, in the next lane (t05), forward camera;
- ``left``: the second ``dawn`` drive's left camera (90 degrees: no view shared with the map; a stretch).

Embedding only (no verification: what the embedding itself generalises), RGB-D only (map and queries
labelled by the system's segmenter, the product's main path) and with exact labels. Recall@1 and @5 per
world; mean and spread (min-max) over the worlds. Also each segmenter's mIoU (void ignored) per world
and row, on the frames it segmented.

A *system* is a graph model and the segmenter whose labels it was trained on: ``--system NAME=MODEL,SEG``
(repeatable). Each frame is read and segmented once per segmenter; each graph built once per graph
config. Writes the markdown (with the command), a JSON of every figure and a PNG of the mean Recall@1.
The steps are ``vpr.baselines.generalisation``'s.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from vpr.baselines.generalisation import (
    System,
    map_part,
    miou_table,
    open_systems,
    parse_system,
    plot,
    recall_table,
    run_world,
    speed,
    training_seeds,
)
from vpr.baselines.report import head, publish
from vpr.runtime import default_model_path, default_segmenter_path
from vpr.runtime.readers import SimDataset, open_dataset


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Recognition on unseen worlds (module docstring).")
    p.add_argument("worlds", type=Path, nargs="+", help="labelled vpr-sim --preset revisits worlds of unseen seeds")
    p.add_argument(
        "--system",
        type=parse_system,
        action="append",
        help="NAME=MODEL.onnx,SEGMENTER.onnx[,TURN,...] (repeatable; TURNs: the map's turned views in degrees, "
        "vpr-db build --turns; default: the shipped model and segmenter)",
    )
    p.add_argument(
        "--train-seeds",
        type=lambda t: tuple(int(v) for v in t.split(",")),
        default=None,
        help="seeds that trained or calibrated a model (comma-separated): refused as evaluation worlds",
    )
    p.add_argument("--out", type=Path, default=Path("bench/generalisation.md"), help="markdown results")
    p.add_argument("--progress", action="store_true", help="progress bars")
    p.add_argument("--repeat", type=int, default=5, help="passes over the 10 frames timed per system")
    return p


def open_worlds(paths: list[Path], train_seeds: tuple[int, ...]) -> list[SimDataset]:
    """The worlds, after checking that each is a vpr-sim world of a seed no model was trained on."""
    opened = [open_dataset(w) for w in paths]
    worlds = [w for w in opened if isinstance(w, SimDataset)]
    if len(worlds) < len(opened):
        not_ours = [str(w.root) for w in opened if not isinstance(w, SimDataset)]
        raise SystemExit(f"not vpr-sim worlds: {', '.join(not_ours)} (make them with vpr-sim --preset revisits)")
    seeds = [w.info["seed"] for w in worlds]
    if set(seeds) & set(train_seeds):
        raise SystemExit(f"worlds of seeds {sorted(set(seeds) & set(train_seeds))} trained a model: use others")
    return worlds


def report(
    args: argparse.Namespace,
    systems: list[System],
    worlds: list[SimDataset],
    ids: dict[str, tuple[str, str]],
    results: tuple[list[dict], list[dict], list[dict]],
    png: Path,
    minutes: float,
) -> list[str]:
    """The markdown: the command, the protocol in brief, the recall tables of both label sources, the
    segmenters' mIoU and the speed; ``results`` is (recall rows, mIoU rows, speed rows)."""
    rows, mious, timing = results
    seeds = [w.info["seed"] for w in worlds]
    map0 = map_part(worlds[0])
    places = {r.meta.place for r in map0.records}
    presets = sorted({w.info["preset"] for w in worlds})
    command = " ".join(
        ["python bench/generalisation.py", *map(str, args.worlds)]
        + [
            f"--system {s.name}={','.join([str(s.model), str(s.segmenter), *(f'{t:g}' for t in s.turns)])}"
            for s in systems
        ]
        + [f"--out {args.out}"]
    )
    return [
        *head("Generalisation to unseen worlds (`bench/generalisation.py`)", command, minutes),
        f"- Worlds: `{'`, `'.join(presets)}` preset, seeds {', '.join(map(str, seeds))}; no model or segmenter "
        f"was trained or calibrated on them (training and calibration seeds: {', '.join(map(str, args.train_seeds))}). "
        f"Map: `dawn`/`forward` (t00, {len(map0)} frames, {len(places)} places); as many queries per row; chance "
        f"{1 / len(places):.3f}.",
        "- Rows: `night`/`day`/`fog` other conditions, forward camera; `yaw30`/`yaw-30` a second dawn drive "
        "with the camera turned 30 degrees left/right; `lane` a dawn drive in the next lane (3 m left); "
        "`left` the second dawn drive's 90-degree left camera (no view shared with the map).",
        "- Embedding only (`--no-verify`): nearest map entry by cosine similarity; Recall@1 is the mean "
        "over the worlds with the min-max over them in brackets.",
        "- Systems: "
        + "; ".join(
            f"`{s.name}`: model `{ids[s.name][0]}`, segmenter `{ids[s.name][1]}`"
            + (f", map with turned views {', '.join(f'{t:g}' for t in s.turns)} degrees" if s.turns else "")
            for s in systems
        )
        + ".",
        "- Turned views (`vpr-db build --turns`): each map frame is also embedded as seen from its camera turned "
        "by those angles; a map entry scores its best view, a turned one lowered by the database's turn margin "
        "(`PlaceDB.DEFAULT_TURN_MARGIN`, chosen on a development world, seed 41).",
        "",
        "## RGB-D only (map and queries labelled by the system's segmenter)",
        "",
        *recall_table(rows, systems, "rgbd"),
        "",
        "## Exact labels",
        "",
        *recall_table(rows, systems, "exact"),
        "",
        "## Segmenter mIoU (void ignored) per world and row",
        "",
        *miou_table(mious),
        "",
        f"Plot: `{png}`.",
        "",
        f"## Speed (median ms over {args.repeat} passes of 10 map frames of {Path(worlds[0].root).name}, in turn, "
        "in this one run)",
        "",
        "| system | segment, 2 threads | embed, batch 1, 1 thread |",
        "|---|---|---|",
        *(f"| {t['system']} | {t['segment_ms']:.2f} | {t['embed_ms']:.2f} |" for t in timing),
        "",
    ]


def main() -> int:
    args = build_parser().parse_args()
    args.train_seeds = args.train_seeds or training_seeds()
    systems = args.system or [System("shipped", default_model_path(), default_segmenter_path())]
    worlds = open_worlds(args.worlds, args.train_seeds)
    t0 = time.time()
    rows: list[dict] = []
    mious: list[dict] = []
    embedders, segmenters = open_systems(systems)
    for ds in worlds:
        r, m = run_world(ds, systems, embedders, segmenters, args.progress)
        rows += r
        mious += m
        for x in r:
            print(f"{x['world']} {x['system']:10s} {x['labels']:5s} {x['row']:7s} R@1 {x['recall@1']:.3f}", flush=True)
    minutes = (time.time() - t0) / 60
    timing = speed(worlds[0], systems, args.repeat)
    chance = 1 / len({r.meta.place for r in map_part(worlds[0]).records})
    png = plot(rows, systems, chance, args.out.with_suffix(".png"))
    ids = {s.name: (embedders[s.name].model_id, segmenters[s.segmenter].info.model_id) for s in systems}
    lines = report(args, systems, worlds, ids, (rows, mious, timing), png, minutes)
    doc = {
        "seeds": [w.info["seed"] for w in worlds],
        "systems": {n: list(v) for n, v in ids.items()},
        "rows": rows,
        "miou": mious,
        "speed": timing,
    }
    publish("\n".join(lines), args.out, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
