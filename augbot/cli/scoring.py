"""``augbot eval``, ``augbot compare`` and ``augbot report``: how good each estimator was, on
one recording or several."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from augbot.cli.common import (
    EXIT_OK,
    config_option,
    step,
    window_arguments,
)


def eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to score")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    window_arguments(parser)
    parser.add_argument("--tag", metavar="ID", help="score this tag only (default: every tag)")
    config_option(
        parser, "take control points and noise from FILE, not from the config the recording holds"
    )


def eval_command(args: argparse.Namespace) -> int:
    from augbot.analysis.evaluation import evaluate  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config) if args.config else None
    result = evaluate(args.recording, config, start_s=args.start, end_s=args.end, tag=args.tag)
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(result.table())
    if result.truncated:
        print(f"note: {args.recording} is truncated; scored what it holds", file=sys.stderr)
    return EXIT_OK


def compare_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recordings", type=Path, nargs="+", metavar="FILE.mcap", help="recordings to compare"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="write the error CDF figure (PNG and SVG) here"
    )
    config_option(parser, "take control points and noise from FILE, not from the recordings")
    window_arguments(parser)
    parser.add_argument("--tag", metavar="ID", help="score this tag only (default: every tag)")


def compare_command(args: argparse.Namespace) -> int:
    from augbot.analysis.compare import compare  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config) if args.config else None
    result = compare(args.recordings, config, start_s=args.start, end_s=args.end, tag=args.tag,
                     out=args.out, progress=step("compare"))  # fmt: skip
    print(json.dumps(result.to_json(), indent=2) if args.json else result.table())
    for path in result.figures:
        print(path, file=sys.stderr if args.json else sys.stdout)
    return EXIT_OK


def report_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to report on")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write to")
    config_option(parser, "take control points and noise from FILE, not from the recording")


def report_command(args: argparse.Namespace) -> int:
    from augbot.analysis.report import write_report  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config) if args.config else None
    for path in write_report(args.recording, args.out, config, progress=step("report")):
        print(path)
    return EXIT_OK
