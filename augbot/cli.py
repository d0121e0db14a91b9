"""The ``augbot`` command line: ``run``, ``replay``, ``eval`` and ``bench``.

Exit codes: 0 success, 1 runtime failure, 2 usage, configuration or input error, 130 stopped
by Ctrl-C (``eval``, ``report``, ``bench``, ...; ``run`` and ``replay`` stop cleanly with 0), 141
stdout closed by its reader.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime
import json
import logging
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Protocol

from augbot import __version__
from augbot.core.pacing import parse_speed
from augbot.core.progress import LogHandler
from augbot.errors import AugbotError, ConfigError, RecordingError

log = logging.getLogger("augbot")

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
#: Stopped by Ctrl-C (128 + SIGINT), as a shell reports a process killed by it.
EXIT_INTERRUPTED = 130
#: The reader of stdout went away (128 + SIGPIPE).
EXIT_BROKEN_PIPE = 141

DESCRIPTION = """\
augbot locates a robot or tagged asset indoors from UWB ranges and IMU readings, and runs the
same estimators live, in a simulator and on recordings.

quick start:
  augbot run --mode sim --duration 60 --speed max --record a.mcap   simulate a minute, record it
  augbot eval a.mcap                                                error of every estimator
  augbot replay a.mcap --record b.mcap                              recompute the estimates
  augbot bench                                                      performance figures
"""

CONFIG_HELP = (
    "TOML config file (see configs/; default: the built-in defaults, which are configs/sim.toml); "
    "repeat it to lay one file over another, e.g. a scenario and then its calibration fragment"
)
SET_HELP = (
    "override one config value, e.g. --set sim.uwb.noise_std=0 or --set tag.id=robot1 "
    "(TOML syntax for the value; repeatable)"
)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="augbot",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"augbot {__version__}")
    _log_level_argument(parser, default=None)
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, command in COMMANDS.items():
        sub = commands.add_parser(name, help=command.help, description=command.description)
        command.arguments(sub)
        _log_level_argument(sub, default=argparse.SUPPRESS)  # before or after the command
    return parser


LOG_LEVELS = ("debug", "info", "warning", "error")


def _log_level_argument(parser: argparse.ArgumentParser, default: object) -> None:
    parser.add_argument(
        "--log-level",
        default=default,
        choices=LOG_LEVELS,
        help="how much to log on stderr: debug adds per-second detail of each part "
        "(default: info, or $AUGBOT_LOG_LEVEL)",
    )


def _log_level(args: argparse.Namespace) -> str:
    """``--log-level``, else ``$AUGBOT_LOG_LEVEL``, else info; a bad one is a usage error."""
    if args.log_level is not None:
        return str(args.log_level)
    level = os.environ.get("AUGBOT_LOG_LEVEL", "info").strip().lower() or "info"
    if level not in LOG_LEVELS:
        raise ConfigError(f"AUGBOT_LOG_LEVEL={level!r}: expected one of {', '.join(LOG_LEVELS)}")
    return level


def _run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--mode", required=True, choices=["robot", "sim"], help="robot hardware, or the simulator"
    )
    _config_arguments(parser)
    parser.add_argument(
        "--record",
        type=Path,
        metavar="FILE.mcap",
        help="record every topic to FILE ({time} in the name becomes the UTC start time)",
    )
    parser.add_argument(
        "--record-sensors",
        type=Path,
        metavar="FILE.mcap",
        help="also record the sensor topics alone (/uwb, /imu, /sync_point, /ground_truth, "
        "/anchor_config) to FILE: the data a replay needs, nothing derived",
    )
    parser.add_argument(
        "--duration",
        type=_duration,
        metavar="S",
        help="stop after S seconds (simulated seconds in sim mode; default: sim runs its laps, "
        "robot runs until stopped)",
    )
    parser.add_argument(
        "--speed",
        type=_speed,
        default=1.0,
        metavar="X|max",
        help="sim only: X times real time, or 'max' for as fast as the CPU allows (default: 1)",
    )
    parser.add_argument(
        "--seed",
        type=_seed,
        default=0,
        metavar="N",
        help="sim only: random seed, an integer >= 0 (default: 0)",
    )
    _overwrite_argument(parser)
    _live_argument(parser)
    _progress_argument(parser)


def _live_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--live",
        action="store_true",
        help="serve a Foxglove live view (viz.enabled; ws://127.0.0.1:8765 unless viz.host and "
        "viz.port say otherwise)",
    )


def _overwrite_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="write over an existing --record/--record-sensors file (refused otherwise)",
    )


def _replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to replay")
    _config_arguments(parser)
    parser.add_argument(
        "--speed",
        type=_speed,
        default=math.inf,
        metavar="X|max",
        help="X times the recorded pace, or 'max' (default: max)",
    )
    parser.add_argument(
        "--record", type=Path, metavar="OUT.mcap", help="record the replayed and recomputed topics"
    )
    parser.add_argument(
        "--no-stored-config",
        dest="stored_config",
        action="store_false",
        help="ignore the config the recording holds (by default --config and --set are laid "
        "over it)",
    )
    parser.add_argument(
        "--record-sensors", type=Path, metavar="OUT.mcap", help="record the sensor topics alone"
    )
    _overwrite_argument(parser)
    _live_argument(parser)
    _progress_argument(parser)


def _eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to score")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    _window_arguments(parser)
    parser.add_argument("--tag", metavar="ID", help="score this tag only (default: every tag)")
    _config_option(
        parser, "take control points and noise from FILE, not from the config the recording holds"
    )


def _window_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--from",
        dest="start",
        type=_seconds,
        metavar="S",
        help="score from S s after the recording's first message (default: its start)",
    )
    parser.add_argument(
        "--to",
        dest="end",
        type=_seconds,
        metavar="S",
        help="score until S s after the recording's first message (default: its end)",
    )


def _calibrate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to use")
    _config_option(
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


def _survey_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recording", type=Path, metavar="FILE.mcap", help="a recording of tags moving about"
    )
    _config_option(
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


def _export_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to export")
    parser.add_argument(
        "--csv", type=Path, required=True, metavar="DIR", help="folder for the CSVs"
    )


def _report_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to report on")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write to")
    _config_option(parser, "take control points and noise from FILE, not from the recording")


def _import_rosbag_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, metavar="FILE.bag", help="ROS1 bag to read")
    parser.add_argument(
        "--out", type=Path, required=True, metavar="FILE.mcap", help="recording to write"
    )
    _config_option(
        parser, "config for the recording (control points, tag id): default the original robot's"
    )


def _import_csv_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", type=Path, metavar="SPEC.toml", help="the import spec")
    parser.add_argument(
        "--out", type=Path, required=True, metavar="FILE.mcap", help="recording to write"
    )
    parser.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="where the spec's files are (default: the spec's own folder)",
    )
    parser.add_argument(
        "--from",
        dest="start",
        type=_seconds,
        metavar="S",
        help="keep from S s after the first range",
    )
    parser.add_argument(
        "--to", dest="end", type=_seconds, metavar="S", help="keep until S s after the first range"
    )


def _import_uart_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", type=Path, metavar="CAPTURE.log", help="the terminal capture")
    parser.add_argument(
        "--out", type=Path, required=True, metavar="FILE.mcap", help="recording to write"
    )
    _config_arguments(parser)
    parser.add_argument(
        "--rate-hz",
        type=_rate,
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


def _info_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to describe")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _recover_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="the cut recording")
    parser.add_argument(
        "--out",
        type=Path,
        metavar="OUT.mcap",
        help="where to write it (default: FILE.recovered.mcap beside it; never over a file)",
    )


def _bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="tiny workloads: checks that every benchmark runs; the figures mean little",
    )


def _config_option(parser: argparse.ArgumentParser, help_text: str) -> None:
    """``--config FILE``, repeatable: later files are laid over earlier ones."""
    parser.add_argument(
        "--config", type=Path, action="append", default=[], metavar="FILE", help=help_text
    )


def _config_arguments(parser: argparse.ArgumentParser) -> None:
    _config_option(parser, CONFIG_HELP)
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help=SET_HELP,
    )


def _progress_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--no-progress", dest="progress", action="store_false", help="do not report progress"
    )


def _speed(text: str) -> float:
    try:
        return parse_speed(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _number(*, zero_allowed: bool, expected: str) -> Callable[[str], float]:
    """An argparse type: a finite number, positive (or, with ``zero_allowed``, not negative)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or value < 0 or (value == 0 and not zero_allowed):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


_duration = _number(zero_allowed=False, expected="a positive number of seconds")
_rate = _number(zero_allowed=False, expected="a positive rate in Hz")
_seconds = _number(zero_allowed=True, expected="seconds >= 0")


def setup_logging(level: str) -> None:
    """One stderr handler on the ``augbot`` logger; no timestamps under journald (it adds them)."""
    under_journald = "JOURNAL_STREAM" in os.environ or "INVOCATION_ID" in os.environ
    fmt = "%(levelname)s %(name)s: %(message)s"
    if not under_journald:
        fmt = "%(asctime)s " + fmt
    root = logging.getLogger("augbot")
    for handler in list(root.handlers):
        if getattr(handler, "_augbot", False):
            root.removeHandler(handler)
    handler = LogHandler(sys.stderr)  # never over the progress line
    handler.setFormatter(logging.Formatter(fmt))
    handler._augbot = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper())


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``augbot`` command line; returns the exit code."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else EXIT_USAGE
    try:
        setup_logging(_log_level(args))
        code = COMMANDS[args.command].handler(args)
        sys.stdout.flush()  # a closed stdout fails here, where it is caught, not at exit
    except (ConfigError, RecordingError) as exc:
        print(f"augbot: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except AugbotError as exc:
        print(f"augbot: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:  # Ctrl-C outside run/replay (which stop cleanly on SIGINT)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `augbot eval x.mcap | head`: the reader has gone; so do we
        _stdout_to_devnull()
        return EXIT_BROKEN_PIPE
    return code


def _stdout_to_devnull() -> None:
    """Point stdout at /dev/null so that Python's own flush at exit does not fail again."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())


def _run(args: argparse.Namespace) -> int:
    from augbot import runtime  # noqa: PLC0415 - keep `augbot --help` fast
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config, _with_live(args))
    _check_outputs(args)
    options = runtime.Options(
        mode=args.mode,
        record=args.record,
        record_sensors=args.record_sensors,
        duration_s=args.duration,
        speed=args.speed if args.mode == "sim" else 1.0,
        seed=args.seed,
        progress=args.progress,
    )
    return asyncio.run(runtime.run(config, options))


def _replay(args: argparse.Namespace) -> int:
    from augbot import runtime  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.recording import RecordingReader  # noqa: PLC0415

    if not args.recording.is_file():
        raise RecordingError(f"{args.recording}: no such recording")
    _require_replayable(args.recording)
    base = None
    origin = f"{args.recording}'s stored config"
    if args.stored_config:
        stored = RecordingReader(args.recording).run_metadata().get("config", "")
        if stored:
            base = json.loads(stored)
            base.pop("mqtt", None)  # a replay publishes only where this command says
        else:
            log.warning("%s holds no config; replaying with %s", args.recording,
                        " + ".join(map(str, args.config)) or "the built-in defaults")  # fmt: skip
    config = load_config(args.config, _with_live(args), base=base, base_origin=origin)
    used = [origin] if base is not None else []
    used += [str(p) for p in args.config] + [f"--set {o}" for o in args.overrides]
    log.info("replay: config from %s", " + ".join(used) or "the built-in defaults")
    for flag, path in (("--record", args.record), ("--record-sensors", args.record_sensors)):
        if path is not None and path.resolve() == args.recording.resolve():
            raise ConfigError(f"{flag} {path}: would overwrite the recording being replayed")
    _check_outputs(args)
    options = runtime.Options(
        mode="replay",
        record=args.record,
        record_sensors=args.record_sensors,
        speed=args.speed,
        replay=args.recording,
        progress=args.progress,
    )
    return asyncio.run(runtime.run(config, options))


def _with_live(args: argparse.Namespace) -> list[str]:
    """The ``--set`` overrides, with ``viz.enabled=true`` first for ``--live``."""
    return ["viz.enabled=true", *args.overrides] if args.live else list(args.overrides)


def _require_replayable(path: Path) -> None:
    """A recording with no sensor message is refused: a replay of it would do nothing."""
    from augbot.recording import RecordingReader  # noqa: PLC0415
    from augbot.topics import GROUND_TRUTH, IMU, SYNC_POINT, UWB  # noqa: PLC0415

    reader = RecordingReader(path)
    names = [t.name for t in (UWB, IMU, SYNC_POINT, GROUND_TRUTH)]  # an anchor layout alone: no
    if next(iter(reader.messages(names)), None) is None:
        counts = reader.topic_counts()
        held = ", ".join(f"{t} ({n})" for t, n in sorted(counts.items())) or "no messages at all"
        raise RecordingError(
            f"{path}: nothing to replay: no {', '.join(names)} message; it holds {held}"
        )


def expand_time(path: Path | None) -> Path | None:
    """``{time}`` in a recording path becomes the UTC start time, ``20261213T201500Z``."""
    if path is None or "{time}" not in str(path):
        return path
    now = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path(str(path).replace("{time}", now))


def _check_outputs(args: argparse.Namespace) -> None:
    from augbot.recording.files import rotated_parts  # noqa: PLC0415
    from augbot.runtime import check_writable  # noqa: PLC0415

    args.record = expand_time(args.record)
    args.record_sensors = expand_time(args.record_sensors)

    outputs = [("--record", args.record), ("--record-sensors", args.record_sensors)]
    for flag, path in outputs:
        if path is not None:
            check_writable(path, flag)
            # a device (/dev/null) is no file
            taken = [p for p in (path, *rotated_parts(path)) if p.is_file()]
            if taken and not args.overwrite:
                raise ConfigError(
                    f"{flag} {path}: {taken[0]} exists (with {len(taken) - 1} rotated part(s)); "
                    "pass --overwrite to write over it, or choose another name "
                    "({time} in the name becomes the start time)"
                )
    both = args.record is not None and args.record_sensors is not None
    if both and args.record.resolve() == args.record_sensors.resolve():
        raise ConfigError("--record and --record-sensors name the same file")


def _eval(args: argparse.Namespace) -> int:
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


def _calibrate(args: argparse.Namespace) -> int:
    from augbot.analysis.calibration import calibrate  # noqa: PLC0415
    from augbot.analysis.evaluation import load  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config) if args.config else None
    result = calibrate(args.recording, load(args.recording, config))
    return _fragment_written(args, result, ".calibration.toml")


class _Fragment(Protocol):
    """What ``calibrate`` and ``survey`` find: a config fragment, a table, its JSON."""

    def fragment(self) -> str: ...
    def table(self) -> str: ...
    def to_json(self) -> dict[str, Any]: ...


def _fragment_written(args: argparse.Namespace, result: _Fragment, suffix: str) -> int:
    """Write ``result``'s config fragment to ``--out`` (or beside the recording, ``suffix``)
    and print the result (its table, or with ``--json`` everything)."""
    out = args.out or args.recording.with_suffix(suffix)
    try:
        out.write_text(result.fragment(), encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write: {exc}") from exc
    if args.json:
        print(json.dumps({**result.to_json(), "fragment": str(out)}, indent=2))
    else:
        print(result.table())
        print(f"wrote {out}: use it with --config SCENARIO.toml --config {out}")
    return EXIT_OK


def _survey(args: argparse.Namespace) -> int:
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
                    biases=args.biases, progress=_step("survey"))  # fmt: skip
    return _fragment_written(args, result, ".survey.toml")


def _export(args: argparse.Namespace) -> int:
    from augbot.analysis.export import export_csv  # noqa: PLC0415

    for path, rows in export_csv(args.recording, args.csv).items():
        print(f"{path}: {rows} rows")
    return EXIT_OK


def _report(args: argparse.Namespace) -> int:
    from augbot.analysis.report import write_report  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config) if args.config else None
    for path in write_report(args.recording, args.out, config, progress=_step("report")):
        print(path)
    return EXIT_OK


def _step(what: str) -> Callable[[str], None]:
    """A progress callback for work in a few long steps: one log line as each starts."""
    return lambda step: log.info("%s: %s ...", what, step)


def _compare_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "recordings", type=Path, nargs="+", metavar="FILE.mcap", help="recordings to compare"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="write the error CDF figure (PNG and SVG) here"
    )
    _config_option(parser, "take control points and noise from FILE, not from the recordings")
    _window_arguments(parser)
    parser.add_argument("--tag", metavar="ID", help="score this tag only (default: every tag)")


def _compare(args: argparse.Namespace) -> int:
    from augbot.analysis.compare import compare  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config) if args.config else None
    result = compare(args.recordings, config, start_s=args.start, end_s=args.end, tag=args.tag,
                     out=args.out, progress=_step("compare"))  # fmt: skip
    print(json.dumps(result.to_json(), indent=2) if args.json else result.table())
    for path in result.figures:
        print(path, file=sys.stderr if args.json else sys.stdout)
    return EXIT_OK


def _import_rosbag(args: argparse.Namespace) -> int:
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.importers.rosbag import import_bag  # noqa: PLC0415
    from augbot.runtime import check_writable  # noqa: PLC0415

    check_writable(args.out, "--out")
    if not args.bag.is_file():
        raise RecordingError(f"{args.bag}: no such bag")
    config = load_config(args.config) if args.config else None
    counts = import_bag(args.bag, args.out, config)
    for topic, count in sorted(counts.items()):
        print(f"{topic}: {count}")
    return EXIT_OK


def _import_csv(args: argparse.Namespace) -> int:
    from augbot.importers.tabular import import_csv  # noqa: PLC0415
    from augbot.runtime import check_writable  # noqa: PLC0415

    check_writable(args.out, "--out")
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise ConfigError(f"--to {args.end:g} must come after --from {args.start:g}")
    report = import_csv(args.spec, args.out, data_dir=args.data, start_s=args.start, end_s=args.end)
    for topic, count in sorted(report.written.items()):
        print(f"{topic}: {count}")
    print(f"tags: {', '.join(report.tags)}; {report.span_s:.1f} s")
    for reason, count in sorted(report.dropped.items()):
        print(f"left out: {count} {reason}")
    return EXIT_OK


def _import_uart(args: argparse.Namespace) -> int:
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.importers.uart import import_uart  # noqa: PLC0415
    from augbot.runtime import check_writable  # noqa: PLC0415

    config = load_config(args.config, args.overrides)
    check_writable(args.out, "--out")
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


def _info(args: argparse.Namespace) -> int:
    from augbot.analysis.info import info  # noqa: PLC0415

    result = info(args.recording)
    print(json.dumps(result.to_json(), indent=2) if args.json else result.table())
    return EXIT_OK


def _recover(args: argparse.Namespace) -> int:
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
    return EXIT_OK


def _bench(args: argparse.Namespace) -> int:
    from augbot.bench import run_benchmarks, table  # noqa: PLC0415

    def progress(k: int, n: int, name: str, seconds: float | None) -> None:
        if seconds is None:
            log.info("bench [%d/%d] %s ...", k, n, name)
        else:
            log.info("bench [%d/%d] %s: done in %.1f s", k, n, name, seconds)

    figures = run_benchmarks(quick=args.quick, progress=progress)
    print(json.dumps(figures, indent=2) if args.json else table(figures))
    return EXIT_OK


class Command(NamedTuple):
    """One subcommand: its help line, its description, its arguments, what it does."""

    help: str
    description: str
    arguments: Callable[[argparse.ArgumentParser], None]
    handler: Callable[[argparse.Namespace], int]


#: Every subcommand, in the order ``augbot --help`` lists them.
COMMANDS: dict[str, Command] = {
    "run": Command(
        "run live: on the robot, or in the simulator",
        "Run sources, estimators and sinks until the data ends or SIGINT/SIGTERM.",
        _run_arguments,
        _run,
    ),
    "replay": Command(
        "feed a recording's sensor data through the estimators again",
        "Replay /uwb, /imu, /sync_point (and /ground_truth) from a recording; every "
        "estimate is recomputed, so a different --config tries different estimator settings on "
        "exactly the same data.",
        _replay_arguments,
        _replay,
    ),
    "eval": Command(
        "error statistics of every estimator in a recording",
        "Score each /estimate/* topic against /ground_truth interpolated at each "
        "estimate's stamp, or, in a recording without ground truth (the real robot), against the "
        "surveyed control points at each /sync_point, per lap and overall: n, RMSE, mean, 95th "
        "percentile and maximum planar error, beside the Cramér-Rao bound.",
        _eval_arguments,
        _eval,
    ),
    "info": Command(
        "what a recording holds: topics, rates, tags, gaps, cut short or not, its config",
        "Topics with counts and rates, the tags, the duration, gaps in each tag's UWB stream, "
        "whether the file was cut short or had unreadable chunks, and the stored config's "
        "summary (where the data came from, anchors, estimators).",
        _info_arguments,
        _info,
    ),
    "recover": Command(
        "a cut recording (SIGKILL, power loss) rewritten with its summary and index",
        "Read every record a cut recording still holds and write them, unchanged, to a new file "
        "finished with its summary and index, which the mcap package and Foxglove need.",
        _recover_arguments,
        _recover,
    ),
    "calibrate": Command(
        "measure anchor range biases and the IMU heading offset from a recording",
        "From a recording with a reference (ground truth, or control points), "
        "measure each anchor's range bias and the IMU heading offset, print them, and write a "
        "config fragment: replay or run with --config SCENARIO --config FRAGMENT to use them.",
        _calibrate_arguments,
        _calibrate,
    ),
    "survey": Command(
        "estimate the anchors' positions from a recording of tags moving about",
        "Solve the anchors' x, y (heights given) jointly with every tag's path, from all the "
        "ranges of a recording (a lap, a walk), NLoS-robust; the frame fixed by three anchors or "
        "by the control points passed. Prints each anchor with its standard deviation and range "
        "residuals, names anchors poorly determined or inconsistent, and writes a config "
        "fragment.",
        _survey_arguments,
        _survey,
    ),
    "export": Command(
        "write each topic of a recording as a CSV file",
        "One CSV per topic, flat columns (nested fields joined with '.', ranges one "
        "row each), units in the headers.",
        _export_arguments,
        _export,
    ),
    "report": Command(
        "figures and a summary of a recording (PNG, SVG and Markdown)",
        "One trajectory panel per estimator over the room, the error over time (rolling "
        "median), the error CDF, the error at each control point across laps, and a Markdown "
        "summary with the evaluation table.",
        _report_arguments,
        _report,
    ),
    "compare": Command(
        "the same estimators on several recordings, side by side",
        "One table (RMSE, median, p95, max, n, refused) of every estimator on every recording "
        "(several runs, seeds, or replays of one recording with other settings), and with --out "
        "one error CDF figure of them all.",
        _compare_arguments,
        _compare,
    ),
    "import-rosbag": Command(
        "convert an original AugBot ROS1 bag to an augbot recording",
        "Convert /UWB (Augbot/tagFull), /imu (sensor_msgs/Imu), /synchPoints "
        "(Augbot/synchPoint) and the Augbot/position estimate topics of an original AugBot ROS1 "
        "bag into an MCAP recording that replays and evaluates like a native one.",
        _import_rosbag_arguments,
        _import_rosbag,
    ),
    "import-csv": Command(
        "convert a tabular UWB log (CSV) and its ground truth to an augbot recording",
        "Read the range log, anchors and ground truth that SPEC.toml describes (wide or long "
        "layout, time formats and offsets, lever arms, frame transform; see "
        "configs/import/lias_planar.toml) into a recording that replays and evaluates like a "
        "native one, one tag_id per tag.",
        _import_csv_arguments,
        _import_csv,
    ),
    "import-uart": Command(
        "convert a terminal capture of a DWM1001's UART (lec, les, lep, listener) to a recording",
        "Run the live DWM1001 parser over a text capture (screen, minicom -C, grabserial -t, ts): "
        "every valid range kept, prompts, echoes and log lines skipped, corrupt lines rejected and "
        "counted, as a live run counts them; a listener's lines give one tag each.",
        _import_uart_arguments,
        _import_uart,
    ),
    "bench": Command(
        "measure performance figures, each beside its baseline",
        "Measure augbot's performance figures in this process, each next to the "
        "baseline it is compared with, measured in the same run.",
        _bench_arguments,
        _bench,
    ),
}
