"""``vpr-sim``: make a synthetic RGB-D dataset of places revisited under changing conditions.

vpr-sim --preset tiny --seed 1 --out data/tiny
vpr-sim --preset paper --out data/paper --conditions dawn,night --cameras forward,left,down
vpr-sim contact data/tiny --place 2 --out sheet.png
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

from vpr.sim.config import CAMERAS, CONDITIONS, PRESETS, SEASONS, SimConfig, Variety, preset
from vpr.sim.engine import ENGINES


def _names(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if not names:
        raise argparse.ArgumentTypeError("expected a comma-separated list of names")
    return names


def _metres(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated metres such as 0,3.0, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected comma-separated metres such as 0,3.0")
    return values


def _generate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vpr-sim",
        description="Render a synthetic street world driven several times under different conditions, "
        "as RGB, depth and label PNGs with poses and place labels (docs/formats.md). "
        "`vpr-sim contact DIR` draws a contact sheet of an existing dataset.",
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="tiny",
        help="size of the dataset: tiny (seconds, for tests), small (~3,200 frames), "
        "revisits (small's 40 places, ~9,600 frames: dawn, day, night, fog, and dawn again from turned cameras "
        "and in the next lane), paper (~10,000 frames, 100 places, like the paper's Table 1), airsim (10,000 "
        "frames: the paper's AirSim setting, a car's forward and a UAV's downward camera, 100 places, day)",
    )
    p.add_argument("--seed", type=int, default=0, help="world and sensor seed; the same seed writes the same bytes")
    p.add_argument("--out", type=Path, required=True, help="output folder (empty, new, or an earlier vpr-sim dataset)")
    p.add_argument(
        "--conditions",
        type=_names,
        default=None,
        help=f"comma-separated conditions, one traversal each (of {', '.join(CONDITIONS)})",
    )
    p.add_argument(
        "--seasons",
        type=_names,
        default=None,
        help=f"comma-separated seasons, cycled over the traversals (of {', '.join(SEASONS)})",
    )
    p.add_argument(
        "--cameras",
        type=_names,
        default=None,
        help=f"comma-separated cameras (of {', '.join(CAMERAS)}, and yawN / yaw-N: the forward camera turned "
        "N degrees left / right, for example yaw30,yaw-30)",
    )
    p.add_argument(
        "--lanes",
        type=_metres,
        default=None,
        help="comma-separated metres to the left of the own lane, cycled over the traversals like --seasons "
        "(for example --conditions dawn,night,dawn --lanes 0,0,3: the last drive in the next lane)",
    )
    p.add_argument(
        "--no-labels",
        action="store_true",
        help="write no label images: an RGB-D-only dataset, as a robot records one (the runtime segments it)",
    )
    p.add_argument(
        "--variety",
        action="store_true",
        help="the seed also draws the world's layout and style (block size, road and sidewalk widths, building "
        "heights and frontages, parks, trees, lamps, parked cars, pedestrians, facades) from sim.config.Variety's "
        "ranges, instead of every seed sharing the preset's",
    )
    p.add_argument("--workers", type=int, default=None, help="rendering processes (default: one per core)")
    p.add_argument(
        "--engine", choices=ENGINES, default="embree", help="ray engine: embree (fast), numpy (slow reference)"
    )
    p.add_argument("--no-contact-sheet", action="store_true", help="do not draw DIR/contact_sheet.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _contact_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vpr-sim contact", description="Draw one place of a dataset under every condition and camera."
    )
    p.add_argument("dataset", type=Path, help="a dataset folder (ours, SYNTHIA or AirSim)")
    p.add_argument("--place", type=int, default=None, help="place id (default: the middle place)")
    p.add_argument("--out", type=Path, default=None, help="PNG to write (default: DATASET/contact_sheet.png)")
    return p


def config_from_args(args: argparse.Namespace) -> SimConfig:
    overrides: dict[str, object] = {"seed": args.seed, "labels": not args.no_labels}
    if args.variety:
        overrides["variety"] = Variety()
    for key in ("conditions", "seasons", "cameras", "lanes"):
        value = getattr(args, key)
        if value is not None:
            overrides[key] = value
    return preset(args.preset, **overrides)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["contact"]:
        return _contact(argv[1:])
    parser = _generate_parser()
    args = parser.parse_args(argv)
    from vpr.sim.contact import contact_sheet
    from vpr.sim.generate import generate_dataset

    try:
        config = config_from_args(args)
        t0 = time.perf_counter()
        out = generate_dataset(config, args.out, workers=args.workers, engine=args.engine, progress=not args.quiet)
        seconds = time.perf_counter() - t0
        sheet = None if args.no_contact_sheet else contact_sheet(out, out / "contact_sheet.png")
    except (ValueError, FileNotFoundError) as exc:
        parser.error(str(exc))
    print(summary(config, out, seconds, sheet))
    return 0


def _contact(argv: list[str]) -> int:
    parser = _contact_parser()
    args = parser.parse_args(argv)
    from vpr.sim.contact import contact_sheet

    try:
        out = contact_sheet(args.dataset, args.out or args.dataset / "contact_sheet.png", args.place)
    except (ValueError, FileNotFoundError) as exc:
        parser.error(str(exc))
    print(out)
    return 0


def summary(config: SimConfig, out: Path, seconds: float, sheet: Path | None) -> str:
    """What was made, read back from the written dataset."""
    from vpr.runtime.readers import SimDataset

    ds = SimDataset(out)
    per_seq = Counter(r.meta.sequence for r in ds.records)
    places = {r.meta.place for r in ds.records}
    lines = [
        f"dataset   {out}",
        f"preset    {config.preset}, seed {config.seed}, {config.camera.width}x{config.camera.height}",
        f"frames    {len(ds)} in {seconds:.1f} s ({len(ds) / max(seconds, 1e-9):.1f} frames/s)",
        f"places    {len(places)} ({config.place_spacing:g} m of route each, {config.route_length:g} m route)",
        f"cameras   {', '.join(ds.cameras)}",
        "sequences " + "; ".join(f"{s} ({n} frames)" for s, n in sorted(per_seq.items())),
    ]
    if sheet is not None:
        lines.append(f"contact   {sheet}")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
