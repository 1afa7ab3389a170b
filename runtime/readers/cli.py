"""``vpr-data``: look at a dataset folder in any of the formats the readers know.

    vpr-data info PATH [--condition night,fog] [--camera forward] [--sequence NAME]
                       [--intrinsics FX,FY,CX,CY] [--sync-ms MS] [--every N]
                       [--rgb-topic T] [--depth-topic T] [--info-topic T] [--pose-topic T]
                       [--world-frame F] [--camera-frame F]
    vpr-data convert PATH --to tum|rosbag2|rosbag1 OUT [--condition day] [--camera forward] [--sequence NAME]
                     [--tum-depth-scale UNITS]

``info`` prints the format, the number of frames, the sequences, conditions and cameras, the number of
places, the image size (of the first frame, which is loaded and so checked) and a table of frames per
camera and condition. The reader options go to the reader of a format that takes them
(``vpr.runtime.readers.READER_OPTIONS``: ``--intrinsics`` and ``--sync-ms`` for a TUM RGB-D folder and a
ROS bag, ``--depth-scale`` for a TUM folder, the topic and frame flags and ``--every`` for a ROS bag), and
are an error for any other.

``convert`` writes one traversal of one camera (select it with the filters) as a recording:
``--to tum``, a TUM RGB-D folder (``vpr.runtime.readers.tum.write_tum``: 10 Hz from 1000000000.0 s, the
poses as ``groundtruth.txt``, no labels or place ids; depth beyond 13.107 m, the most a TUM depth PNG
holds at TUM's 5000 units a metre, is written as no reading: ``--tum-depth-scale 1000`` stores millimetres
instead, to 65.535 m, for outdoor worlds, read back with ``--depth-scale 1000``); ``--to rosbag2``, a ROS
2 bag folder (sqlite3), and ``--to rosbag1``, a ROS 1 ``.bag`` file
(``vpr.runtime.readers.rosbag_write.write_rosbag2``/``write_rosbag1``: realsense2_camera's topics, 16UC1
millimetre depth, CameraInfo, the poses as ``/camera/pose``, 10 Hz from 1000000000.0 s). It prints how to
read the recording back.

A bad path or a malformed dataset prints ``vpr-data: error: <message>`` and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any, TextIO

from tqdm import tqdm

from vpr.runtime.readers import READER_OPTIONS, Dataset, open_dataset, open_frames, reader_kwargs
from vpr.runtime.readers.rosbag_write import write_rosbag1, write_rosbag2
from vpr.runtime.readers.tum import DEPTH_UNITS_PER_METRE, WRITE_RATE_HZ, WRITE_START, write_tum

PROG = "vpr-data"


def comma_values(option: list[str] | None) -> list[str] | None:
    """``--camera a,b --camera c`` -> ``["a", "b", "c"]``; ``None`` when the option is absent."""
    if option is None:
        return None
    return [v.strip() for item in option for v in item.split(",") if v.strip()]


#: The dataset filters every command that reads a dataset takes (``add_filter_arguments``).
FILTERS = (("--condition", "conditions"), ("--camera", "cameras"), ("--sequence", "sequences"))


def add_filter_arguments(parser: argparse.ArgumentParser, lead: str = "only these") -> None:
    """Add ``--condition``, ``--camera`` and ``--sequence`` (``FILTERS``: comma-separated, repeatable);
    ``filter_values`` reads them. ``lead`` begins each help text (``"train on these"``)."""
    for flag, what in FILTERS:
        parser.add_argument(
            flag,
            action="append",
            metavar="A,B",
            help=f"{lead} {what} (comma-separated, may be repeated); an unknown value is an error listing the "
            f"{what} the dataset has",
        )


def filter_values(args: argparse.Namespace) -> tuple[list[str] | None, list[str] | None, list[str] | None]:
    """The conditions, cameras and sequences ``add_filter_arguments``' options name (None: not given)."""
    return comma_values(args.condition), comma_values(args.camera), comma_values(args.sequence)


def add_reader_arguments(parser: argparse.ArgumentParser, exclude: Collection[str] = ()) -> None:
    """Add the reader options (``READER_OPTIONS``: ``--intrinsics``, ``--sync-ms``, the ROS bag topic and
    frame flags, ``--every``) to ``parser``, but
    those named in ``exclude`` (a command that has the flag already); ``reader_options`` collects them."""
    for name, option in READER_OPTIONS.items():
        if name not in exclude:
            parser.add_argument(option.flag, dest=name, metavar=option.metavar, help=option.help)


def reader_options(args: argparse.Namespace) -> dict[str, Any]:
    """The reader options given on the command line (``None`` for those not given), for
    ``open_frames(options=...)`` / ``reader_kwargs``."""
    return {name: getattr(args, name, None) for name in READER_OPTIONS}


def with_reader_options(path: Path, args: argparse.Namespace) -> Path | Dataset:
    """``path`` as it is when no reader option is given (a command opens it as it always has), else its
    ``Dataset`` opened with them (``open_frames(options=...)``: an error for a format that does not take one)."""
    options = reader_options(args)
    if all(v is None for v in options.values()):
        return path
    return open_frames(path, options=options)


#: ``vpr-data convert --to``: the recording formats it writes.
CONVERT_FORMATS = ("tum", "rosbag2", "rosbag1")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Inspect RGB-D place-recognition datasets: our simulator's format (graphvpr-sim), "
        "SYNTHIA-SEQS, X-View AirSim, TUM RGB-D and ROS bags; convert a traversal into a recording (TUM RGB-D, "
        "ROS 2 or ROS 1 bag).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    info = sub.add_parser(
        "info",
        help="print a summary of a dataset folder",
        description="Open a dataset folder (the format is detected from its layout) and print its format, "
        "frames, sequences, conditions, cameras, places, image size and frames per camera and condition.",
    )
    info.add_argument("path", metavar="PATH", help="the dataset folder")
    convert = sub.add_parser(
        "convert",
        help="write one traversal of a dataset as a recording (a TUM RGB-D folder, a ROS 2 or ROS 1 bag)",
        description="Write one traversal of one camera of a dataset (select it with --condition, --sequence "
        f"and --camera) as a TUM RGB-D folder: rgb/, depth/ (16-bit, 5000 per metre), rgb.txt, depth.txt and "
        f"groundtruth.txt, stamped {WRITE_RATE_HZ:g} Hz from {WRITE_START:.1f} s; no labels or place ids. "
        "Read it back with --intrinsics (printed). --to rosbag2: a ROS 2 bag folder (sqlite3); --to rosbag1: a "
        "ROS 1 .bag file; both with realsense2_camera's topics (/camera/color/image_raw rgb8, "
        "/camera/aligned_depth_to_color/image_raw 16UC1 mm, /camera/color/camera_info) and the poses as "
        "/camera/pose (PoseStamped in map), at the same stamps.",
    )
    convert.add_argument("path", metavar="PATH", help="the dataset folder")
    convert.add_argument("--to", required=True, choices=CONVERT_FORMATS, help="the format to write")
    convert.add_argument(
        "out", metavar="OUT", type=Path, help="the recording to write (TUM: a new or empty folder; a bag: a new path)"
    )
    convert.add_argument("--quiet", action="store_true", help="no progress bar")
    convert.add_argument(
        "--tum-depth-scale",
        type=float,
        default=DEPTH_UNITS_PER_METRE,
        metavar="UNITS",
        help="--to tum: depth PNG units per metre (TUM's 5000 holds 13.1 m; 1000, millimetres, holds 65.5 m)",
    )
    for sp in (info, convert):
        add_filter_arguments(sp)
        add_reader_arguments(sp)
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


def convert(
    ds: Dataset, to: str, out: Path, progress: bool = True, tum_depth_scale: float = DEPTH_UNITS_PER_METRE
) -> Path:
    """Write the frames of ``ds`` (one sequence, one camera, else ``ValueError`` listing them) in the
    format ``to`` (``CONVERT_FORMATS``) to ``out``; returns the folder written. ``tum_depth_scale``: a TUM
    folder's depth PNG units per metre (``write_tum``'s ``depth_scale``)."""
    if to not in CONVERT_FORMATS:
        raise ValueError(f"unknown format {to!r} to convert to; valid: {', '.join(CONVERT_FORMATS)}")
    several = [
        f"{len(values)} {what} ({', '.join(v or chr(34) * 2 for v in values)})"
        for what, values in (("sequences", ds.sequences), ("cameras", ds.cameras))
        if len(values) > 1
    ]
    if several:
        raise ValueError(
            f"{ds.root} has {' and '.join(several)} left: a recording is one traversal of one camera; "
            "choose one with --condition or --sequence, and --camera"
        )
    frames = tqdm(ds, total=len(ds), desc="writing", unit="frame", disable=not progress)
    if to == "rosbag2":
        return write_rosbag2(frames, out)
    if to == "rosbag1":
        return write_rosbag1(frames, out)
    return write_tum(frames, out, depth_scale=tum_depth_scale)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``vpr-data``. Returns 0; exits with status 2 on a usage or data error."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        conditions, cameras, sequences = filter_values(args)
        if args.command == "info":
            ds = open_dataset(args.path, **reader_kwargs(args.path, reader_options(args)))
            if conditions is not None or cameras is not None or sequences is not None:
                ds = ds.select(conditions=conditions, cameras=cameras, sequences=sequences)
            summarize(ds, sys.stdout)
        else:
            ds = open_frames(args.path, conditions, cameras, sequences, options=reader_options(args))
            intrinsics = ",".join(f"{v:g}" for v in ds[0].intrinsics.as_tuple())
            out = convert(ds, args.to, args.out, progress=not args.quiet, tum_depth_scale=args.tum_depth_scale)
            if args.to == "tum":
                mm = args.tum_depth_scale != DEPTH_UNITS_PER_METRE
                scale = f" --depth-scale {args.tum_depth_scale:g}" if mm else ""
                what, how = "a TUM RGB-D folder", f"read it with --intrinsics {intrinsics}{scale}"
            else:
                what = "a ROS 2 bag" if args.to == "rosbag2" else "a ROS 1 bag"
                how = "read it as it is (topics, camera info and poses are found by type)"
            print(f"wrote {out}: {len(ds)} frames, {what} ({WRITE_RATE_HZ:g} Hz from {WRITE_START:.1f} s); {how}")
    except (ValueError, FileNotFoundError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
