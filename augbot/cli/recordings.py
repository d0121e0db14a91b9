"""``augbot info``, ``augbot recover`` and ``augbot export``: what a recording holds, a cut one
finished, its topics as CSV."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from augbot.cli.common import (
    EXIT_OK,
)
from augbot.errors import ConfigError, RecordingError


def info_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to describe")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def info_command(args: argparse.Namespace) -> int:
    from augbot.analysis.info import info  # noqa: PLC0415

    result = info(args.recording)
    print(json.dumps(result.to_json(), indent=2) if args.json else result.table())
    return EXIT_OK


def recover_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="the cut recording")
    parser.add_argument(
        "--out",
        type=Path,
        metavar="OUT.mcap",
        help="where to write it (default: FILE.recovered.mcap beside it; never over a file)",
    )


def recover_command(args: argparse.Namespace) -> int:
    from augbot.recording.recover import recover  # noqa: PLC0415

    if not args.recording.is_file():
        raise RecordingError(f"{args.recording}: no such recording")
    out = args.out or args.recording.with_suffix(".recovered.mcap")
    if out.exists():
        raise ConfigError(f"--out {out}: exists; augbot does not write over a file")
    result = recover(args.recording, out)
    print(
        f"{out}: {result.messages} messages on {result.channels} channels, "
        f"{result.metadata} metadata records, with its summary and index"
    )
    if result.cut:
        print(f"the source was cut: {result.cut}; everything before the cut is kept")
    if result.corrupt_chunks:
        print(f"{result.corrupt_chunks} unreadable chunk(s) skipped", file=sys.stderr)
    if result.orphans:
        print(f"{result.orphans} message(s) left out: their channel was lost", file=sys.stderr)
    if result.skipped_bytes:
        print(f"{result.skipped_bytes} byte(s) skipped unread (records over the size ceiling, "
              "garbage between records)", file=sys.stderr)  # fmt: skip
    return EXIT_OK


def export_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to export")
    parser.add_argument("--csv", type=Path, metavar="DIR", help="folder for the CSVs")
    parser.add_argument(
        "--ros2",
        type=Path,
        metavar="DIR",
        help="a ROS 2 bag to write (a new folder): the estimates as PoseWithCovarianceStamped, "
        "the IMU, the ground truth, the anchors",
    )


def export_command(args: argparse.Namespace) -> int:
    from augbot.analysis.export import export_csv  # noqa: PLC0415

    if args.csv is None and args.ros2 is None:
        raise ConfigError("export: give --csv DIR, --ros2 DIR or both")
    if args.csv is not None:
        for path, rows in export_csv(args.recording, args.csv).items():
            print(f"{path}: {rows} rows")
    if args.ros2 is not None:
        from augbot.analysis.ros2_export import export_ros2  # noqa: PLC0415

        for topic, count in sorted(export_ros2(args.recording, args.ros2).items()):
            print(f"{args.ros2} {topic}: {count} messages")
    return EXIT_OK
