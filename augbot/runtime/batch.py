"""Replays of several recordings at once, one per core: each the replay of that file alone.

A replay is one process's work on one core (the estimators are plain Python). Several recordings
are replayed in a process pool (:class:`~concurrent.futures.ProcessPoolExecutor`), each worker
running exactly what ``augbot replay FILE --record OUT`` runs, from the same config (the
recording's own, with the command's ``--config`` and ``--set`` over it), so each output is the
one a replay of that file alone writes. A replay that fails is reported with its error and does
not stop the others.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import multiprocessing
import multiprocessing.context
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from augbot.config import Config, load_config
from augbot.core.once import info_once
from augbot.core.parts import Options
from augbot.errors import AugbotError, RecordingError
from augbot.recording import RecordingReader
from augbot.runtime.assembly import run
from augbot.topics import GROUND_TRUTH, IMU, SYNC_POINT, UWB

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ReplayJob:
    """One recording to replay, where to record it, and the config laid over its own."""

    recording: Path
    out: Path | None
    configs: tuple[Path, ...] = ()
    overrides: tuple[str, ...] = ()
    #: Start from the config the recording holds (``--no-stored-config``: not).
    stored_config: bool = True
    speed: float = math.inf


@dataclass(frozen=True, slots=True)
class ReplayDone:
    """How one replay ended: its exit code (0 done, 1 failed while running, 2 refused), and the
    error when it did not finish."""

    job: ReplayJob
    code: int
    error: str = ""


def require_replayable(path: Path) -> None:
    """A recording with no sensor message is refused: a replay of it would do nothing."""
    reader = RecordingReader(path)
    names = [t.name for t in (UWB, IMU, SYNC_POINT, GROUND_TRUTH)]  # an anchor layout alone: no
    if next(iter(reader.messages(names)), None) is None:
        counts = reader.topic_counts()
        held = ", ".join(f"{t} ({n})" for t, n in sorted(counts.items())) or "no messages at all"
        raise RecordingError(
            f"{path}: nothing to replay: no {', '.join(names)} message; it holds {held}"
        )


def replay_config(job: ReplayJob) -> Config:
    """The config ``job`` replays with: the recording's own (unless told not to; its MQTT left
    out, a replay publishes only where the command says), the command's files and ``--set``
    over it."""
    base: dict[str, Any] | None = None
    origin = f"{job.recording}'s stored config"
    if job.stored_config:
        stored = RecordingReader(job.recording).run_metadata().get("config", "")
        if stored:
            base = json.loads(stored)
            base.pop("mqtt", None)
        else:
            log.warning("%s holds no config; replaying with %s", job.recording,
                        " + ".join(map(str, job.configs)) or "the built-in defaults")  # fmt: skip
    config = load_config(list(job.configs), job.overrides, base=base, base_origin=origin)
    used = [origin] if base is not None else []
    used += [str(p) for p in job.configs] + [f"--set {o}" for o in job.overrides]
    log.info("replay: config from %s", " + ".join(used) or "the built-in defaults")
    return config


def replay_one(job: ReplayJob, *, progress: bool = False) -> ReplayDone:
    """Replay ``job`` in this process; what :class:`ReplayDone` says, never an exception."""
    try:
        require_replayable(job.recording)
        config = replay_config(job)
        options = Options(mode="replay", record=job.out, speed=job.speed,
                          replay=job.recording, progress=progress,
                          stop_on_signals=False)  # fmt: skip
        code = asyncio.run(run(config, options))
    except AugbotError as exc:
        return ReplayDone(job, 2, str(exc))
    except Exception as exc:
        log.exception("replay of %s failed", job.recording)
        return ReplayDone(job, 1, f"{type(exc).__name__}: {exc}")
    return ReplayDone(job, code, "" if code == 0 else f"exit {code}")


#: The forkserver listens on a Unix socket at ``$TMPDIR/pymp-XXXXXXXX/listener-XXXXXXXX``:
#: this many bytes after the temporary directory's own path, and at most
#: :data:`UNIX_SOCKET_PATH_MAX` in all (the kernel's limit, less its terminating NUL).
FORKSERVER_SOCKET_SUFFIX = len("/pymp-12345678/listener-12345678")
UNIX_SOCKET_PATH_MAX = 107


def pool_context(preload: Sequence[str] = ("augbot.runtime.batch",)
                 ) -> multiprocessing.context.BaseContext:  # fmt: skip
    """Workers forked from a server started clean (``forkserver``, ``preload`` imported once),
    not from this process: forking a process with threads (a test runner's, a live view's) can
    deadlock; ``spawn`` where there is no fork, or where the temporary directory's path is too
    long for the forkserver's socket (said once at INFO: ``AF_UNIX path too long`` otherwise,
    and no worker starts)."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        folder = tempfile.gettempdir()
        size = len(os.fsencode(folder))
        if size + FORKSERVER_SOCKET_SUFFIX <= UNIX_SOCKET_PATH_MAX:
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload(list(preload))
            return context
        info_once(log, f"worker processes are spawned, not forked from a server: the temporary "
                       f"directory's path ({folder}, {size} bytes) is too long for the "
                       f"server's socket; a shorter TMPDIR starts them faster")  # fmt: skip
    return multiprocessing.get_context("spawn")


def quiet_worker(level: int = logging.WARNING) -> None:
    """A worker logs what goes wrong, not each run's closing lines (the parent says those)."""
    logging.getLogger("augbot").setLevel(max(level, logging.WARNING))


def replay_all(
    jobs: Sequence[ReplayJob],
    *,
    workers: int | None = None,
    on_done: Callable[[ReplayDone, int], None] | None = None,
) -> list[ReplayDone]:
    """Every job, ``workers`` at a time (default: every core), each in a process of its own;
    ``on_done(result, finished)`` as each ends. The results in the jobs' order."""
    count = min(workers or os.cpu_count() or 1, len(jobs)) or 1
    results: dict[int, ReplayDone] = {}
    level = logging.getLogger("augbot").getEffectiveLevel()
    with ProcessPoolExecutor(count, mp_context=pool_context(), initializer=quiet_worker,
                             initargs=(level,)) as pool:  # fmt: skip
        pending: dict[Future[ReplayDone], int] = {
            pool.submit(replay_one, job): k for k, job in enumerate(jobs)
        }
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                k = pending.pop(future)
                try:
                    results[k] = future.result()
                except Exception as exc:  # noqa: BLE001 - a worker that died (killed, OOM)
                    results[k] = ReplayDone(jobs[k], 1, f"the worker died: {exc!r}")
                if on_done is not None:
                    on_done(results[k], len(results))
    return [results[k] for k in range(len(jobs))]


def timed_replay_all(jobs: Sequence[ReplayJob], workers: int | None = None) -> float:
    """Seconds of wall time :func:`replay_all` takes for ``jobs`` (for the benchmark)."""
    start = time.perf_counter()
    results = replay_all(jobs, workers=workers)
    failed = [r for r in results if r.code != 0]
    if failed:
        raise RuntimeError(f"replay of {failed[0].job.recording} failed: {failed[0].error}")
    return time.perf_counter() - start
