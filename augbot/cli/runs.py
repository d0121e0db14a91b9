"""``augbot run`` and ``augbot replay``: a live run (robot or simulator), and a recording fed
through the estimators again."""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import math
from pathlib import Path

from augbot.cli.common import (
    config_arguments,
    duration,
    live_argument,
    log,
    overwrite_argument,
    progress_argument,
    seed,
    speed,
)
from augbot.errors import ConfigError, RecordingError


def run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--mode", required=True, choices=["robot", "sim"], help="robot hardware, or the simulator"
    )
    config_arguments(parser)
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
        type=duration,
        metavar="S",
        help="stop after S seconds (simulated seconds in sim mode; default: sim runs its laps, "
        "robot runs until stopped)",
    )
    parser.add_argument(
        "--speed",
        type=speed,
        default=1.0,
        metavar="X|max",
        help="sim only: X times real time, or 'max' for as fast as the CPU allows (default: 1)",
    )
    parser.add_argument(
        "--seed",
        type=seed,
        default=0,
        metavar="N",
        help="sim only: random seed, an integer >= 0 (default: 0)",
    )
    overwrite_argument(parser)
    live_argument(parser)
    progress_argument(parser)


def run_command(args: argparse.Namespace) -> int:
    from augbot import runtime  # noqa: PLC0415 - keep `augbot --help` fast
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(args.config, with_live(args))
    check_outputs(args)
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


def replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, metavar="FILE.mcap", help="recording to replay")
    config_arguments(parser)
    parser.add_argument(
        "--speed",
        type=speed,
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
    overwrite_argument(parser)
    live_argument(parser)
    progress_argument(parser)


def replay_command(args: argparse.Namespace) -> int:
    from augbot import runtime  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.recording import RecordingReader  # noqa: PLC0415

    if not args.recording.is_file():
        raise RecordingError(f"{args.recording}: no such recording")
    require_replayable(args.recording)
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
    config = load_config(args.config, with_live(args), base=base, base_origin=origin)
    used = [origin] if base is not None else []
    used += [str(p) for p in args.config] + [f"--set {o}" for o in args.overrides]
    log.info("replay: config from %s", " + ".join(used) or "the built-in defaults")
    for flag, path in (("--record", args.record), ("--record-sensors", args.record_sensors)):
        if path is not None and path.resolve() == args.recording.resolve():
            raise ConfigError(f"{flag} {path}: would overwrite the recording being replayed")
    check_outputs(args)
    options = runtime.Options(
        mode="replay",
        record=args.record,
        record_sensors=args.record_sensors,
        speed=args.speed,
        replay=args.recording,
        progress=args.progress,
    )
    return asyncio.run(runtime.run(config, options))


def with_live(args: argparse.Namespace) -> list[str]:
    """The ``--set`` overrides, with ``viz.enabled=true`` first for ``--live``."""
    return ["viz.enabled=true", *args.overrides] if args.live else list(args.overrides)


def require_replayable(path: Path) -> None:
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


def check_outputs(args: argparse.Namespace) -> None:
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
