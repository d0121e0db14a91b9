"""``augbot study``: recordings × settings × seeds in one command, cached, ranked and drawn."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from augbot.cli.common import (
    EXIT_FAILURE,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_TERMINATED,
    progress_argument,
    sigterm_like_ctrl_c,
)
from augbot.errors import ConfigError


def study_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("study", type=Path, metavar="STUDY.toml", help="the study file")
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="where the table, leaderboard, figures and the cache go",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="run N cases at a time on this machine (default: one per core)",
    )
    parser.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help="run the cases on the Dask cluster whose scheduler is at ADDRESS "
        "(tcp://HOST:8786; needs augbot[cluster])",
    )
    parser.add_argument(
        "--send-recordings",
        action="store_true",
        help="with --cluster: send each recording to the workers as bytes (no shared "
        "filesystem needed)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="lay this config override over every case (repeatable), e.g. sim.laps=1",
    )
    parser.add_argument(
        "--only",
        default="",
        metavar="PATTERN",
        help="run only the cases whose label ('input/variant') matches the shell pattern, "
        "e.g. 'drone.*/default'",
    )
    parser.add_argument(
        "--no-figures", dest="figures", action="store_false", help="write the tables only"
    )
    parser.add_argument(
        "--json", action="store_true", help="print the study's JSON (study.json) on stdout"
    )
    progress_argument(parser)


def study_command(args: argparse.Namespace) -> int:
    from augbot.study import (  # noqa: PLC0415 - keep `augbot --help` fast
        DaskEngine,
        LocalEngine,
        load_study,
        run_study,
        write_outputs,
    )

    if args.cluster is not None and args.workers is not None:
        raise ConfigError("--workers is for this machine; a cluster has the workers it has")
    if args.send_recordings and args.cluster is None:
        raise ConfigError("--send-recordings is for --cluster")
    study = load_study(args.study)
    engine: Any = (
        DaskEngine(args.cluster, send_recordings=args.send_recordings)
        if args.cluster
        else LocalEngine(args.workers)
    )
    on_progress = _progress(study.study.name, engine) if args.progress else None
    with sigterm_like_ctrl_c() as terminated:  # a kill stops it as Ctrl-C does, said
        run = run_study(
            study,
            args.out,
            engine,
            extra=tuple(args.overrides),
            only=args.only,
            on_progress=on_progress,
        )
    if on_progress is not None:
        on_progress.close()
    written = write_outputs(run, args.out, draw=args.figures)
    if args.json:
        print((args.out / "study.json").read_text(encoding="utf-8"))
    else:
        print((args.out / "study.md").read_text(encoding="utf-8").split("\n## Cases")[0])
        for path in written:
            print(path)
    if run.interrupted:
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    return EXIT_FAILURE if run.count("failed") else EXIT_OK


class _progress:  # noqa: N801 - a callable, named for what it is called for
    """The progress line: cases done, running, failed, from the cache, and the time left."""

    def __init__(self, name: str, engine: Any) -> None:
        self.name = name
        self.engine = engine
        self.line: Any = None
        self.start = time.monotonic()
        self.first_left: int | None = None

    def __call__(self, run: Any, left: int) -> None:
        from augbot.core.progress import Progress  # noqa: PLC0415

        total = len(run.outcomes)
        if self.line is None:
            self.line = Progress(f"study {self.name}", total, unit="cases")
            self.first_left = left
            self.start = time.monotonic()
        finished = (self.first_left or 0) - left  # run here, done or failed
        running = min(self.engine.slots(), left)
        detail = (
            f"{run.count('computed')} done, {running} running, {run.count('failed')} failed, "
            f"{run.count('cached')} cached"
        )
        if finished and left:
            minutes, seconds = divmod(round((time.monotonic() - self.start) / finished * left), 60)
            detail += f", {minutes} min {seconds:02d} s left"
        self.line.update(total - left, detail=detail)

    def close(self) -> None:
        if self.line is not None:
            self.line.close()
