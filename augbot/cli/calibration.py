"""``augbot calibrate`` and ``augbot survey``: range biases, the heading offset and the
anchors' positions, found from a recording."""

from __future__ import annotations

import argparse
from pathlib import Path

from augbot.cli.common import (
    config_option,
    fragment_written,
    step,
)
from augbot.errors import ConfigError


def calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to use")
    config_option(
        parser,
        "take control points and the tag height from FILE instead of the recording's config",
    )
    parser.add_argument(
        "--out",
        type=Path,
        metavar="FRAGMENT.toml",
        help="where to write the fragment (default: FILE.calibration.toml beside the recording)",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print everything found (written or not, sample counts, uncertainties) as JSON",
    )


def calibrate_command(args: argparse.Namespace) -> int:
    from augbot.analysis.calibration import calibrate  # noqa: PLC0415
    from augbot.analysis.evaluation import load  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config) if args.config else None
    result = calibrate(args.recording, load(args.recording, config))
    return fragment_written(args, result, ".calibration.toml")


def survey_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recording", type=Path, metavar="FILE.mcap", help="a recording of tags moving about"
    )
    config_option(
        parser,
        "lay FILE over the recording's config: the anchors (their heights, and positions as "
        "first guesses: a floor plan's are enough), the tag height, the control points",
    )
    parser.add_argument(
        "--frame",
        choices=["anchors", "control_points"],
        default="anchors",
        help="fix the frame by three anchors (the first at the origin, the second on +x, the "
        "third in the +y half-plane; default), or by the control points the tag passed",
    )
    parser.add_argument(
        "--frame-anchors",
        metavar="A,B,C",
        help="the three anchors of --frame anchors (default: the first three configured)",
    )
    parser.add_argument(
        "--biases",
        action="store_true",
        help="also solve for each anchor's and link's range bias (for real modules, whose "
        "ranges run long by a few tenths; needs a path near and far from each anchor)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        metavar="FRAGMENT.toml",
        help="where to write the fragment (default: FILE.survey.toml beside the recording)",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def survey_command(args: argparse.Namespace) -> int:
    from augbot.analysis.evaluation import load  # noqa: PLC0415
    from augbot.analysis.survey import survey  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    data = load(args.recording)
    if args.config:  # laid over the recording's own
        base = data.config.model_dump(mode="json") if data.config is not None else None
        data.config = load_config(args.config, base=base, base_origin=f"{args.recording}'s config")
    if data.config is None:
        raise ConfigError(
            f"{args.recording}: no config stored in it: pass --config with its anchors "
            "(heights, and positions as first guesses) and the tag height"
        )
    chosen = args.frame_anchors.split(",") if args.frame_anchors else None
    result = survey(data, data.config, frame=args.frame, frame_anchors=chosen,
                    biases=args.biases, progress=step("survey"))  # fmt: skip
    return fragment_written(args, result, ".survey.toml")
