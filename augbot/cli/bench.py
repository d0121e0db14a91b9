"""``augbot bench``: the performance figures, each beside its baseline."""

from __future__ import annotations

import argparse
import json

from augbot.cli.common import (
    EXIT_OK,
    log,
)


def bench_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="tiny workloads: checks that every benchmark runs; the figures mean little",
    )


def bench_command(args: argparse.Namespace) -> int:
    from augbot.bench import run_benchmarks, table  # noqa: PLC0415

    def progress(k: int, n: int, name: str, seconds: float | None) -> None:
        if seconds is None:
            log.info("bench [%d/%d] %s ...", k, n, name)
        else:
            log.info("bench [%d/%d] %s: done in %.1f s", k, n, name, seconds)

    figures = run_benchmarks(quick=args.quick, progress=progress)
    print(json.dumps(figures, indent=2) if args.json else table(figures))
    return EXIT_OK
