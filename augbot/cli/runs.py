"""``augbot run`` and ``augbot replay``: a live run (robot or simulator), and a recording fed
through the estimators again."""

from __future__ import annotations

import argparse
import asyncio
import datetime
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from augbot.cli.common import (
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    config_arguments,
    duration,
    live_argument,
    log,
    overwrite_argument,
    progress_argument,
    seed,
    sigterm_like_ctrl_c,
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
    parser.add_argument(
        "recordings",
        type=Path,
        nargs="+",
        metavar="FILE.mcap",
        help="recording(s) to replay; several are replayed side by side (--out-dir)",
    )
    parser.add_argument(
        "--out-dir",
        type=Path,
        metavar="DIR",
        help="record each replay to DIR/<its file name> (needed with several recordings)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="with several recordings, replay N at a time (default: one per core)",
    )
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
    from augbot.runtime.batch import ReplayJob, replay_config, require_replayable  # noqa: PLC0415

    for path in args.recordings:
        if not path.is_file():
            raise RecordingError(f"{path}: no such recording")
    if len(args.recordings) > 1 or args.out_dir is not None:
        return replay_many(args)
    (recording,) = args.recordings
    require_replayable(recording)
    job = ReplayJob(recording, args.record, tuple(args.config), tuple(with_live(args)),
                    args.stored_config, args.speed)  # fmt: skip
    config = replay_config(job)
    for flag, path in (("--record", args.record), ("--record-sensors", args.record_sensors)):
        if path is not None and path.resolve() == recording.resolve():
            raise ConfigError(f"{flag} {path}: would overwrite the recording being replayed")
    check_outputs(args)
    options = runtime.Options(
        mode="replay",
        record=args.record,
        record_sensors=args.record_sensors,
        speed=args.speed,
        replay=recording,
        progress=args.progress,
    )
    return asyncio.run(runtime.run(config, options))


def replay_many(args: argparse.Namespace) -> int:
    """Each recording replayed into ``--out-dir``, side by side, one per core; the worst exit
    code of them (each failure named)."""
    from augbot.core.progress import Progress  # noqa: PLC0415
    from augbot.recording import RecordingReader  # noqa: PLC0415
    from augbot.runtime.batch import INTERRUPTED, ReplayDone, ReplayJob, replay_all  # noqa: PLC0415

    folder = args.out_dir
    if folder is None:
        raise ConfigError("several recordings: say where their replays go with --out-dir DIR")
    for flag, given in (("--record", args.record), ("--record-sensors", args.record_sensors),
                        ("--live", args.live)):  # fmt: skip
        if given:
            raise ConfigError(f"{flag} replays one recording; with --out-dir each goes to DIR")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: at least 1")
    if not folder.is_dir():
        raise ConfigError(f"--out-dir {folder}: no such folder")
    outs = [folder / path.name for path in args.recordings]
    if len({o.resolve() for o in outs}) != len(outs):
        raise ConfigError("--out-dir: two recordings share a file name; replay them apart")
    for path, out in zip(args.recordings, outs, strict=True):
        if out.resolve() == path.resolve():
            raise ConfigError(f"--out-dir {folder}: would overwrite {path} with its own replay")
        if out.exists() and not args.overwrite:
            raise ConfigError(f"{out}: exists; pass --overwrite to write over it")
    laid = (tuple(args.config), tuple(args.overrides), args.stored_config, args.speed)
    jobs = [ReplayJob(path, out, *laid) for path, out in zip(args.recordings, outs, strict=True)]
    span_of = {path: RecordingReader(path).span_s() or 0.0 for path in args.recordings}
    total = sum(span_of.values())
    progress = Progress(f"replay {len(jobs)} recordings", total) if args.progress else None
    done_s = 0.0

    def finished(result: ReplayDone, count: int) -> None:
        nonlocal done_s
        done_s += span_of[result.job.recording]
        state = ("done" if result.code == 0 else result.error if result.code == INTERRUPTED
                 else f"FAILED (exit {result.code}): {result.error}")  # fmt: skip
        share = 100 * done_s / max(total, 1e-9)
        log.info("replay %d/%d files, %.0f%% of %.0f s: %s %s", count, len(jobs), share, total,
                 result.job.recording.name, state)  # fmt: skip
        if progress is not None:
            progress.update(done_s, detail=f"{count}/{len(jobs)} files")

    try:
        with sigterm_like_ctrl_c() as terminated:
            results = replay_all(jobs, workers=args.workers, on_done=finished)
    except KeyboardInterrupt as stop:
        if progress is not None:
            progress.close()
        by = "SIGTERM" if terminated else "Ctrl-C"
        _said_interrupted(jobs, stop.args[0] if stop.args else [], folder, by)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    if progress is not None:
        progress.close()
    failed = [r for r in results if r.code != 0]
    for result in failed:
        log.error("replay of %s failed: %s", result.job.recording, result.error)
    log.info("replayed %d of %d recordings into %s", len(results) - len(failed), len(results),
             folder)  # fmt: skip
    return max((r.code for r in results), default=0)


def _said_interrupted(jobs: Sequence[Any], results: Sequence[Any], folder: Path, by: str) -> None:
    """What Ctrl-C (or SIGTERM: ``by``) left of ``replay --out-dir``: the replays done, and the
    files with none."""
    done = {r.job.recording for r in results if r.code == 0}
    missing = [job.recording.name for job in jobs if job.recording not in done]
    shown = ", ".join(missing[:10])
    if len(missing) > 10:
        shown += f" and {len(missing) - 10} more"
    log.warning("replay interrupted (%s): %d of %d recordings replayed into %s; none of %s "
                "(a replay under way is stopped and its file removed: it would hold less than "
                "the whole replay)", by, len(done), len(jobs), folder, shown)  # fmt: skip


def with_live(args: argparse.Namespace) -> list[str]:
    """The ``--set`` overrides, with ``viz.enabled=true`` first for ``--live``."""
    return ["viz.enabled=true", *args.overrides] if args.live else list(args.overrides)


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
