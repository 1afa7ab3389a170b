"""``vpr-data``: look at a dataset folder in any of the formats the readers know.

    vpr-data info PATH [--condition night,fog] [--camera forward] [--sequence NAME]

prints the format, the number of frames, the sequences, conditions and cameras, the number of places,
the image size (of the first frame, which is loaded and so checked) and a table of frames per camera
and condition. A bad path or a malformed dataset prints ``vpr-data: error: <message>`` and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Sequence
from typing import TextIO

from vpr.runtime.readers import Dataset, open_dataset

PROG = "vpr-data"


def _values(option: list[str] | None) -> list[str] | None:
    """``--camera a,b --camera c`` -> ``["a", "b", "c"]``; ``None`` when the option is absent."""
    if option is None:
        return None
    return [v.strip() for item in option for v in item.split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Inspect RGB-D place-recognition datasets: our simulator's format (graphvpr-sim), "
        "SYNTHIA-SEQS and X-View AirSim.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    info = sub.add_parser(
        "info",
        help="print a summary of a dataset folder",
        description="Open a dataset folder (the format is detected from its layout) and print its format, "
        "frames, sequences, conditions, cameras, places, image size and frames per camera and condition.",
    )
    info.add_argument("path", metavar="PATH", help="the dataset folder")
    for flag, what in (("--condition", "conditions"), ("--camera", "cameras"), ("--sequence", "sequences")):
        info.add_argument(
            flag,
            action="append",
            metavar="A,B",
            help=f"only these {what} (comma-separated, may be repeated); an unknown value is an error "
            f"listing the {what} the dataset has",
        )
    return parser


def summarize(ds: Dataset, out: TextIO) -> None:
    """Write the summary of ``ds`` to ``out``."""
    records = ds.records
    places = {r.meta.place for r in records if r.meta.place >= 0}
    unknown = sum(1 for r in records if r.meta.place < 0)
    if records:
        first = ds[0]
        size = f"{first.size[0]}x{first.size[1]} (first frame)"
    else:
        size = "-"

    def names(values: Sequence[str]) -> str:
        return ", ".join(v if v else '""' for v in values) or "-"

    lines = [
        f"format:      {ds.format_name} ({type(ds).__name__})",
        f"path:        {ds.root}",
        f"frames:      {len(records)}",
        f"sequences:   {len(ds.sequences)} ({names(ds.sequences)})",
        f"conditions:  {names(ds.conditions)}",
        f"cameras:     {names(ds.cameras)}",
        f"places:      {len(places)}" + (f" ({unknown} frames without a place)" if unknown else ""),
        f"image size:  {size}",
    ]
    counts = Counter((r.meta.camera, r.meta.condition) for r in records)
    if counts:
        cam_w = max(len("camera"), *(len(c) for c, _ in counts))
        cond_w = max(len("condition"), *(len(k or '""') for _, k in counts))
        lines.append("frames per camera and condition:")
        lines.append(f"  {'camera':<{cam_w}}  {'condition':<{cond_w}}  frames")
        for (cam, cond), n in sorted(counts.items()):
            lines.append(f"  {cam:<{cam_w}}  {cond or chr(34) * 2:<{cond_w}}  {n}")
    out.write("\n".join(lines) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vpr-data``. Returns 0; exits with status 2 on a usage or data error."""
    parser = build_parser()
    args = parser.parse_args(argv)
    assert args.command == "info"
    try:
        ds = open_dataset(args.path)
        conditions, cameras, sequences = _values(args.condition), _values(args.camera), _values(args.sequence)
        if conditions is not None or cameras is not None or sequences is not None:
            ds = ds.select(conditions=conditions, cameras=cameras, sequences=sequences)
        summarize(ds, sys.stdout)
    except (ValueError, FileNotFoundError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
