"""``augbot import-bag`` (``import-rosbag``), ``import-csv`` and ``import-uart``: other tools'
data as augbot recordings."""

from __future__ import annotations

import argparse
from pathlib import Path

from augbot.cli.common import (
    EXIT_OK,
    config_arguments,
    config_option,
    rate,
    seconds,
)
from augbot.errors import ConfigError, RecordingError


def _source_and_out(parser: argparse.ArgumentParser, name: str, metavar: str, what: str) -> None:
    """An import's input file, ``--out``, the recording it writes, and ``--overwrite``."""
    parser.add_argument(name, type=Path, metavar=metavar, help=what)
    parser.add_argument(
        "--out", type=Path, required=True, metavar="FILE.mcap", help="recording to write"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="write over an existing --out file (refused otherwise)",
    )


def _check_out(args: argparse.Namespace) -> None:
    """``--out`` can be written, and is no existing file unless ``--overwrite`` says so."""
    from augbot.runtime import check_writable  # noqa: PLC0415

    check_writable(args.out, "--out")
    if args.out.is_file() and not args.overwrite:
        raise ConfigError(
            f"--out {args.out}: exists; pass --overwrite to write over it, or choose another name"
        )


def import_bag_arguments(parser: argparse.ArgumentParser) -> None:
    _source_and_out(parser, "bag", "BAG", "a ROS 1 .bag file, or a ROS 2 bag's folder (sqlite3 "
                    "or MCAP storage)")  # fmt: skip
    parser.add_argument(
        "--map",
        type=Path,
        metavar="MAP.toml",
        help="what the bag's types do not say: the ground truth's topic, the IMU's, LinkTrack's "
        "tag ids, the anchors, .msg files for types the bag does not embed",
    )
    config_option(
        parser, "config for the recording (control points, tag id): default the original robot's"
    )


def import_bag_command(args: argparse.Namespace) -> int:
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.importers.rosbag import import_bag, load_map  # noqa: PLC0415

    _check_out(args)
    if not args.bag.exists():
        raise RecordingError(f"{args.bag}: no such bag")
    config = load_config(args.config) if args.config else None
    mapping, folder = load_map(args.map) if args.map is not None else (None, None)
    report = import_bag(args.bag, args.out, config, mapping, folder)
    for line in report.lines():
        print(line)
    return EXIT_OK


def import_csv_arguments(parser: argparse.ArgumentParser) -> None:
    _source_and_out(parser, "spec", "SPEC.toml", "the import spec")
    parser.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="where the spec's files are (default: the spec's own folder)",
    )
    parser.add_argument(
        "--from",
        dest="start",
        type=seconds,
        metavar="S",
        help="keep from S s after the first range",
    )
    parser.add_argument(
        "--to", dest="end", type=seconds, metavar="S", help="keep until S s after the first range"
    )


def import_csv_command(args: argparse.Namespace) -> int:
    from augbot.importers.tabular import import_csv  # noqa: PLC0415

    _check_out(args)
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise ConfigError(f"--to {args.end:g} must come after --from {args.start:g}")
    report = import_csv(args.spec, args.out, data_dir=args.data, start_s=args.start, end_s=args.end)
    for topic, count in sorted(report.written.items()):
        print(f"{topic}: {count}")
    for line in report.lines():
        print(line)
    return EXIT_OK


def import_uart_arguments(parser: argparse.ArgumentParser) -> None:
    _source_and_out(parser, "capture", "CAPTURE.log", "the terminal capture")
    config_arguments(parser)
    parser.add_argument(
        "--rate-hz",
        type=rate,
        default=10.0,
        metavar="HZ",
        help="spacing of the frames of a capture without times (default: 10, the module's)",
    )
    parser.add_argument(
        "--utc-offset",
        type=float,
        default=0.0,
        metavar="H",
        help="the clock of date-time prefixes without a zone, in hours from UTC (default: 0)",
    )


def import_uart_command(args: argparse.Namespace) -> int:
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.importers.uart import import_uart  # noqa: PLC0415

    config = load_config(args.config, args.overrides)
    _check_out(args)
    if not args.capture.is_file():
        raise RecordingError(f"{args.capture}: no such capture")
    report = import_uart(
        args.capture, args.out, config, rate_hz=args.rate_hz, utc_offset_h=args.utc_offset
    )
    print(f"timed by: {report.timed or f'nothing (frames spaced at {args.rate_hz:g} Hz)'}")
    for tag, frames in sorted(report.tags.items()):
        print(f"tag {tag}: {frames} frames")
    for key, count in sorted(report.counts.items()):
        print(f"{key}: {count}")
    return EXIT_OK
