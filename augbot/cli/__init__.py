"""The ``augbot`` command line: :func:`main` takes the arguments and returns the exit code.

The commands are the table :data:`augbot.cli.commands.COMMANDS` (``augbot --help`` lists it), each
in a module of its own. Exit codes: 0 success, 1 runtime failure, 2 usage, configuration or input
error, 130 stopped by Ctrl-C (``eval``, ``report``, ``bench``, ...; ``run`` and ``replay`` of one
recording stop cleanly with 0), 143 ``study`` or ``replay --out-dir`` stopped by SIGTERM, 141
stdout closed by its reader.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import threading
from collections.abc import Sequence

from augbot import __version__
from augbot.cli.commands import COMMANDS, Command
from augbot.cli.common import (
    EXIT_BROKEN_PIPE,
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
)
from augbot.cli.runs import expand_time
from augbot.core.progress import log_to_stderr
from augbot.errors import AugbotError, ConfigError, RecordingError

__all__ = [
    "COMMANDS",
    "EXIT_BROKEN_PIPE",
    "EXIT_FAILURE",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_USAGE",
    "Command",
    "build_parser",
    "expand_time",
    "main",
    "setup_logging",
]


DESCRIPTION = """\
augbot locates a robot or tagged asset indoors from UWB ranges and IMU readings, and runs the
same estimators live, in a simulator and on recordings.

quick start:
  augbot run --mode sim --duration 60 --speed max --record a.mcap   simulate a minute, record it
  augbot eval a.mcap                                                error of every estimator
  augbot replay a.mcap --record b.mcap                              recompute the estimates
  augbot bench                                                      performance figures
"""


def build_parser() -> argparse.ArgumentParser:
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


def setup_logging(level: str) -> None:
    """One stderr handler on the ``augbot`` logger; no timestamps under journald (it adds them)."""
    log_to_stderr(level)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``augbot`` command line; returns the exit code."""
    parser = build_parser()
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
    if argv is None:  # the process's own command line, not a call from Python
        _exit_past_native_threads(code)
    return code


def _exit_past_native_threads(code: int) -> None:
    """End the process now when the live view's server is still stopping (a client that stopped
    reading holds it): that thread waits in the SDK's native code, and returning into Python
    after the interpreter began to shut down aborts the process (SIGABRT, "exception not
    rethrown") after a run that ended well. Everything of the run is closed by now."""
    if not any(t.name == "viz-stop" and t.is_alive() for t in threading.enumerate()):
        return
    logging.getLogger("augbot").debug("exiting past the live view's stopping server")
    with contextlib.suppress(OSError, ValueError):
        sys.stdout.flush()
    with contextlib.suppress(OSError, ValueError):
        sys.stderr.flush()
    os._exit(code)


def _stdout_to_devnull() -> None:
    """Point stdout at /dev/null so that Python's own flush at exit does not fail again."""
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
