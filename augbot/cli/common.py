"""What the commands share: exit codes, the arguments several take, the types argparse checks
them with, the log."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

from augbot.core.pacing import parse_speed
from augbot.errors import ConfigError

log = logging.getLogger("augbot")

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
#: Stopped by Ctrl-C (128 + SIGINT), as a shell reports a process killed by it.
EXIT_INTERRUPTED = 130

#: Stopped by SIGTERM (128 + 15): systemd's stop, a batch scheduler's or a user's ``kill``.
EXIT_TERMINATED = 143

#: The reader of stdout went away (128 + SIGPIPE).
EXIT_BROKEN_PIPE = 141


@contextlib.contextmanager
def sigterm_like_ctrl_c() -> Iterator[list[int]]:
    """Within: SIGTERM stops the command as Ctrl-C does (a KeyboardInterrupt in the main
    thread), so that work in a pool stops the same way: what was done said, no partial file and
    no worker left behind. Yields the SIGTERMs received (none: it was Ctrl-C, or neither)."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def stop(signum: int, frame: object) -> None:
        received.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield received
    finally:
        signal.signal(signal.SIGTERM, previous)


CONFIG_HELP = (
    "TOML config file (see configs/; default: the built-in defaults, which are configs/sim.toml); "
    "repeat it to lay one file over another, e.g. a scenario and then its calibration fragment"
)
SET_HELP = (
    "override one config value, e.g. --set sim.uwb.noise_std=0 or --set tag.id=robot1 "
    "(TOML syntax for the value; repeatable)"
)


def live_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--live",
        action="store_true",
        help="serve a Foxglove live view (viz.enabled; ws://127.0.0.1:8765 unless viz.host and "
        "viz.port say otherwise)",
    )


def overwrite_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="write over an existing --record/--record-sensors file (refused otherwise)",
    )


def config_option(parser: argparse.ArgumentParser, help_text: str) -> None:
    """``--config FILE``, repeatable: later files are laid over earlier ones."""
    parser.add_argument(
        "--config", type=Path, action="append", default=[], metavar="FILE", help=help_text
    )


def config_arguments(parser: argparse.ArgumentParser) -> None:
    config_option(parser, CONFIG_HELP)
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help=SET_HELP,
    )


def window_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--from",
        dest="start",
        type=seconds,
        metavar="S",
        help="score from S s after the recording's first message (default: its start)",
    )
    parser.add_argument(
        "--to",
        dest="end",
        type=seconds,
        metavar="S",
        help="score until S s after the recording's first message (default: its end)",
    )


def progress_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--no-progress", dest="progress", action="store_false", help="do not report progress"
    )


def speed(text: str) -> float:
    try:
        return parse_speed(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def number(*, zero_allowed: bool, expected: str) -> Callable[[str], float]:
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


def seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


duration = number(zero_allowed=False, expected="a positive number of seconds")


rate = number(zero_allowed=False, expected="a positive rate in Hz")


seconds = number(zero_allowed=True, expected="seconds >= 0")


def step(what: str) -> Callable[[str], None]:
    """A progress callback for work in a few long steps: one log line as each starts."""
    return lambda step: log.info("%s: %s ...", what, step)


class Fragment(Protocol):
    """What ``calibrate`` and ``survey`` find: a config fragment, a table, its JSON."""

    def fragment(self) -> str: ...
    def table(self) -> str: ...
    def to_json(self) -> dict[str, Any]: ...


def fragment_written(args: argparse.Namespace, result: Fragment, suffix: str) -> int:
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
