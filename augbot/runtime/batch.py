"""Replays of several recordings at once, one per core: each the replay of that file alone.

A replay is one process's work on one core (the estimators are plain Python). Several recordings
are replayed in a process pool (:class:`~concurrent.futures.ProcessPoolExecutor`), each worker
running exactly what ``augbot replay FILE --record OUT`` runs, from the same config (the
recording's own, with the command's ``--config`` and ``--set`` over it), so each output is the
one a replay of that file alone writes. A replay that fails is reported with its error and does
not stop the others.

Ctrl-C (SIGINT to the terminal's process group: the pool's workers too) stops the replays under
way, starts none of those waiting, and keeps no output of a replay it cut short: a recording of
less than the whole file would look like its replay. A worker between two jobs takes the signal
as a note to start no more (:func:`pool_worker`), not as an error: a KeyboardInterrupt there
would print multiprocessing's traceback, and could cut the queue the workers share mid-message.
A pool's workers end with the process that started them, however it ends (:func:`worker_pool`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import multiprocessing
import multiprocessing.context
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Coroutine, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, TypeVar

from augbot.config import Config, load_config
from augbot.core.once import info_once
from augbot.core.parts import Options
from augbot.core.progress import log_to_stderr
from augbot.errors import AugbotError, RecordingError
from augbot.recording import RecordingReader
from augbot.recording.files import rotated_parts
from augbot.runtime.assembly import run
from augbot.topics import GROUND_TRUTH, IMU, SYNC_POINT, UWB

log = logging.getLogger(__name__)

T = TypeVar("T")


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
    """How one replay ended: its exit code (0 done, 1 failed while running, 2 refused, 130
    stopped by Ctrl-C or SIGTERM, mid-way or before it began), and the error when it did not
    finish."""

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


#: In a pool's worker: whether it is one, whether Ctrl-C (or its parent's end) has reached it
#: (it then starts no more work), and whether it is at work.
_worker = {"pooled": False, "stopping": False, "busy": False}


@contextlib.contextmanager
def at_work() -> Iterator[None]:
    """A pool's job, whole (its clean-up included): a worker whose parent has ended waits for
    it to end before the worker does (a decorator of the job's function)."""
    _worker["busy"] = True
    try:
        yield
    finally:
        _worker["busy"] = False


#: The exit code of a replay stopped by Ctrl-C (the shell's for SIGINT), or by its command's
#: stop (SIGTERM, its end).
INTERRUPTED = 130


@at_work()  # in a pool's worker: its clean-up too, before an orphan ends
def replay_one(job: ReplayJob, *, progress: bool = False) -> ReplayDone:
    """Replay ``job`` in this process; what :class:`ReplayDone` says, never an exception. A
    replay that fails or that Ctrl-C cuts short leaves no output (its file and rotated parts
    are removed): a recording of part of the file would look like its replay."""
    try:
        with interruptible():
            require_replayable(job.recording)
            config = replay_config(job)
            options = Options(mode="replay", record=job.out, speed=job.speed,
                              replay=job.recording, progress=progress,
                              stop_on_signals=False)  # fmt: skip
            code = run_stopping_on_ctrl_c(lambda: run(config, options))
    except KeyboardInterrupt:
        return ReplayDone(job, INTERRUPTED, _discard(job.out))
    except AugbotError as exc:
        return ReplayDone(job, 2, _failed(job.out, str(exc)))
    except Exception as exc:
        log.exception("replay of %s failed", job.recording)
        return ReplayDone(job, 1, _failed(job.out, f"{type(exc).__name__}: {exc}"))
    return ReplayDone(job, code, "" if code == 0 else _failed(job.out, f"exit {code}"))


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


def _removed(out: Path | None) -> bool:
    """Whether a replay left anything at ``out`` (or its rotated parts), now removed."""
    removed = [] if out is None else [p for p in (out, *rotated_parts(out)) if p.exists()]
    for path in removed:
        path.unlink(missing_ok=True)
    return bool(removed)


def _failed(out: Path | None, error: str) -> str:
    """``error``, the failed replay's output removed (and said): it is not the whole replay."""
    if _removed(out):
        return f"{error} (its output, less than the whole replay, removed)"
    return error


def _discard(out: Path | None) -> str:
    """Remove what a replay cut short wrote to ``out`` (its rotated parts too); what was done."""
    if _removed(out):
        return (
            f"stopped (Ctrl-C, SIGTERM) before it ended: {out} (less than the whole replay) removed"
        )
    if out is None:
        return "stopped (Ctrl-C, SIGTERM) before it ended"
    return "stopped (Ctrl-C, SIGTERM) before it began"


def worker_pool(
    count: int, preload: Sequence[str] = ("augbot.runtime.batch",), *, level: int | None = None
) -> tuple[ProcessPoolExecutor, Connection]:
    """A pool of ``count`` workers (:func:`pool_context`, each started by :func:`pool_worker`,
    logging at ``level`` or above WARNING when given), and this process's end of the pipe that
    tells them it is there: keep it open until the pool is shut down. However this process
    ends (killed outright too), that end closes with it, and each worker stops its work and
    ends: none is left running, or waiting for work forever, behind it."""
    context = pool_context(preload)
    alive_r, alive_w = context.Pipe(duplex=False)
    pool = ProcessPoolExecutor(count, mp_context=context, initializer=pool_worker,
                               initargs=(alive_r, level))  # fmt: skip
    return pool, alive_w


def pool_worker(parent: Connection | None = None, level: int | None = None) -> None:
    """A pool worker's start: Ctrl-C stops the work it is doing (:func:`interruptible`) and
    keeps it from starting more, but never raises between two pieces of work, in
    multiprocessing's own reading of its queue; with ``parent`` (:func:`worker_pool`), the end
    of its parent ends it too; with ``level``, it logs what goes wrong, not each run's closing
    lines (the parent says those)."""
    _worker["pooled"] = True
    signal.signal(signal.SIGINT, _ctrl_c_between_work)
    # its lines as the command's own (a started worker has no handler: Python's last resort
    # would print each message bare, with no level, no logger and no time)
    log_to_stderr(max(level or logging.WARNING, logging.WARNING))
    if parent is not None:
        threading.Thread(target=_orphaned, args=(parent,), name="augbot-pool-parent",
                         daemon=True).start()  # fmt: skip


def _orphaned(parent: Connection) -> None:
    """Wait for the pool's parent to end (nothing is ever sent: its end closes with it); then
    stop the work under way as Ctrl-C stops it (a replay's partial output is removed) and end
    the worker, which nobody is left to give work or to hear from."""
    with contextlib.suppress(EOFError, OSError):
        parent.recv_bytes()
    _worker["stopping"] = True
    os.kill(os.getpid(), signal.SIGINT)
    while _worker["busy"]:
        time.sleep(0.05)
    os._exit(INTERRUPTED)


def _ctrl_c_between_work(signum: int, frame: object) -> None:
    _worker["stopping"] = True


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Work that Ctrl-C stops (KeyboardInterrupt, which ``asyncio.run`` turns into a clean stop
    of a run). In a pool's worker that Ctrl-C has reached already, the work does not start; in
    a thread (a Dask worker's), signals are not this thread's to take: the work just runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _worker["stopping"]:
        raise KeyboardInterrupt
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    except KeyboardInterrupt:
        _worker["stopping"] = _worker["pooled"]
        raise
    finally:
        signal.signal(signal.SIGINT, previous)


def run_stopping_on_ctrl_c(main: Callable[[], Coroutine[Any, Any, T]]) -> T:
    """``asyncio.run(main())``, but Ctrl-C (SIGINT) only ever cancels the run (its own clean-ups
    then run), and KeyboardInterrupt is raised once the event loop is closed: Ctrl-C lands at no
    bytecode of the loop's making or closing (``asyncio.run`` takes it as KeyboardInterrupt
    until its loop runs, and a loop cut short in its making prints a traceback when collected).
    A second Ctrl-C while the run stops is noted, not a harder stop: a worker's clean-up (its
    recorder's last chunk, the removal of a partial output) must finish. Outside the main
    thread (a Dask worker's), signals are not this thread's: plain ``asyncio.run``."""
    if threading.current_thread() is not threading.main_thread():
        return asyncio.run(main())
    stopped = False
    running: tuple[asyncio.AbstractEventLoop, asyncio.Task[T]] | None = None

    def on_ctrl_c(signum: int, frame: object) -> None:
        nonlocal stopped
        if not stopped and running is not None and not running[1].done():
            loop, task = running
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(task.cancel)  # wakes the loop in its wait, too
        stopped = True

    previous = signal.signal(signal.SIGINT, on_ctrl_c)
    try:
        with asyncio.Runner() as runner:
            loop = runner.get_loop()
            task = loop.create_task(main())
            running = (loop, task)
            if stopped:  # before the task was there to cancel
                task.cancel()
            try:
                result = loop.run_until_complete(task)
            except asyncio.CancelledError:
                if not stopped:  # cancelled by something else than Ctrl-C
                    raise
    finally:
        signal.signal(signal.SIGINT, previous)
    if stopped:  # cut short, whether the run ended by its cancellation or not
        raise KeyboardInterrupt
    return result


#: A pool whose worker process died (killed, out of memory: every job in it then fails) is
#: started again this many times for the jobs it left unfinished (a study's pool too).
POOL_RESTARTS = 2


#: What a job is said to have met when its pool died every time.
DIED = f"its worker process died, {POOL_RESTARTS + 1} times: killed, or out of memory?"


def restarting(items: list[T], one_pool: Callable[[list[T]], list[T]], what: str) -> list[T]:
    """``one_pool(items)``, which gives back the items a dead worker left unfinished, then again
    for those (:data:`POOL_RESTARTS` times at most, each said); the items still left."""
    left = items
    for attempt in range(POOL_RESTARTS + 1):
        left = one_pool(left)
        if not left:
            break
        if attempt < POOL_RESTARTS:
            log.warning("a worker process died (killed, out of memory?); the %d %s it left "
                        "unfinished run again in a new pool", len(left), what)  # fmt: skip
    return left


def replay_all(
    jobs: Sequence[ReplayJob],
    *,
    workers: int | None = None,
    on_done: Callable[[ReplayDone, int], None] | None = None,
) -> list[ReplayDone]:
    """Every job, ``workers`` at a time (default: every core), each in a process of its own;
    ``on_done(result, finished)`` as each ends. The results in the jobs' order. A worker that
    dies breaks its pool and every job in it: those it left unfinished run again in a new pool
    (:data:`POOL_RESTARTS` times at most), their partial outputs removed first.

    Ctrl-C: the jobs not begun are dropped, those under way end as their workers stop them
    (their outputs removed; each of these :data:`INTERRUPTED`, not given to ``on_done``), and
    then :class:`KeyboardInterrupt` is raised with every job's result so far in its ``args[0]``
    (a second Ctrl-C: at once, without them)."""
    count = min(workers or os.cpu_count() or 1, len(jobs)) or 1
    results: dict[int, ReplayDone] = {}
    left = restarting(
        list(range(len(jobs))),
        lambda some: _replay_in_pool(jobs, some, min(count, len(some)), results, on_done),
        "replays",
    )
    for k in left:
        results[k] = ReplayDone(jobs[k], 1, DIED)
        if on_done is not None:
            on_done(results[k], len(results))
    return [results[k] for k in range(len(jobs))]


def _replay_in_pool(
    jobs: Sequence[ReplayJob],
    indexes: Sequence[int],
    count: int,
    results: dict[int, ReplayDone],
    on_done: Callable[[ReplayDone, int], None] | None,
) -> list[int]:
    """The jobs of ``indexes`` in one pool of ``count`` workers, each result put in ``results``
    (and given to ``on_done``); the indexes of those a dead worker left unfinished, in order."""
    died: list[int] = []
    pool, alive = worker_pool(count, level=logging.getLogger("augbot").getEffectiveLevel())
    with alive, pool:
        pending: dict[Future[ReplayDone], int] = {
            pool.submit(replay_one, jobs[k]): k for k in indexes
        }

        def collect(done: set[Future[ReplayDone]], *, stopping: bool = False) -> None:
            for future in done:
                k = pending.pop(future)
                try:
                    results[k] = future.result()
                except BrokenProcessPool:
                    if stopping:  # its worker ended before it began or ended it
                        results[k] = ReplayDone(jobs[k], INTERRUPTED, _discard(jobs[k].out))
                        continue
                    _removed(jobs[k].out)  # its worker, or another, died: it runs again
                    died.append(k)
                    continue
                except Exception as exc:  # noqa: BLE001 - a job that could not reach its worker
                    results[k] = ReplayDone(jobs[k], 1, f"{type(exc).__name__}: {exc}")
                except KeyboardInterrupt:  # a worker stopped between reading a job and its run
                    results[k] = ReplayDone(jobs[k], INTERRUPTED, _discard(jobs[k].out))
                if on_done is not None and not stopping:
                    on_done(results[k], len(results))

        try:
            while pending:
                collect(wait(pending, return_when=FIRST_COMPLETED)[0])
        except KeyboardInterrupt:
            # the workers stop (also where the signal came to this process alone): each ends
            # the replay under way and begins no other, and the pool's end fails the jobs left.
            # Cancelling those first raced the pool's own thread: a worker ending as it was
            # given one, that thread died setting the cancelled future's exception, and this
            # wait waited for good (Python 3.11; once in a few runs on a loaded machine)
            alive.close()
            collect(wait(pending)[0], stopping=True)  # the caller says what was done
            raise KeyboardInterrupt([results[k] for k in sorted(results)]) from None
    return sorted(died)


def timed_replay_all(jobs: Sequence[ReplayJob], workers: int | None = None) -> float:
    """Seconds of wall time :func:`replay_all` takes for ``jobs`` (for the benchmark)."""
    start = time.perf_counter()
    results = replay_all(jobs, workers=workers)
    failed = [r for r in results if r.code != 0]
    if failed:
        raise RuntimeError(f"replay of {failed[0].job.recording} failed: {failed[0].error}")
    return time.perf_counter() - start
