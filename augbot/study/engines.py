"""Where a study's cases run: a process pool over this machine's cores (the default, nothing to
start), or a Dask distributed cluster (``--cluster tcp://HOST:8786``).

Each engine runs :func:`~augbot.study.cases.run_case` on every task and says each result as it
arrives. On a cluster, Dask's scheduler does the scheduling: a worker that dies mid-case has its
cases run again on another (each case is deterministic, so the result is the same); augbot keeps
no scheduler of its own.
"""

from __future__ import annotations

import hashlib
import importlib
import logging
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from augbot.errors import AugbotError, ConfigError
from augbot.runtime.batch import DIED, restarting, worker_pool
from augbot.study.cases import CaseTask, run_case

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Done:
    """One task's end: its result, or why there is none."""

    key: str
    label: str
    result: dict[str, Any] | None = None
    error: str = ""


def _failure(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, AugbotError) else f"{type(exc).__name__}: {exc}"


class Engine(Protocol):
    """Runs tasks; ``done`` is called in this process as each ends."""

    name: str

    def run(self, tasks: Sequence[CaseTask], done: Callable[[Done], None]) -> None: ...

    def slots(self) -> int:
        """How many cases run at once."""
        ...


class LocalEngine:
    """A process pool on this machine: ``workers`` processes (default: one per core)."""

    def __init__(self, workers: int | None = None) -> None:
        if workers is not None and workers < 1:
            raise ConfigError(f"--workers {workers}: at least 1")
        self.workers = workers or os.cpu_count() or 1
        self.name = f"{self.workers} local worker{'s' if self.workers > 1 else ''}"

    def slots(self) -> int:
        return self.workers

    def run(self, tasks: Sequence[CaseTask], done: Callable[[Done], None]) -> None:
        for task in restarting(list(tasks), lambda some: self._pool(some, done), "cases"):
            done(Done(task.key, task.label, error=DIED))

    def _pool(self, tasks: Sequence[CaseTask], done: Callable[[Done], None]) -> list[CaseTask]:
        """Run ``tasks`` in one pool; those a dead worker left unfinished."""
        count = min(self.workers, len(tasks)) or 1
        # run_case quiets its logging; Ctrl-C stops a worker's case, never a worker between two;
        # the workers end with this process, however it ends
        pool, alive = worker_pool(count, ["augbot.study.cases"])
        pending: dict[Future[dict[str, Any]], CaseTask] = {
            pool.submit(run_case, task): task for task in tasks
        }
        unfinished: list[CaseTask] = []
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    task = pending.pop(future)
                    try:
                        done(Done(task.key, task.label, future.result()))
                    except BrokenProcessPool:
                        unfinished.append(task)
                    except Exception as exc:  # noqa: BLE001 - reported, the rest go on
                        done(Done(task.key, task.label, error=_failure(exc)))
        except KeyboardInterrupt:
            # Ctrl-C reaches the workers too (one process group; and closing ``alive`` stops
            # them where it came to this process alone): their cases end unfinished, and
            # nothing of them is kept; the queued cases are dropped as the workers end (not
            # cancelled here: a worker ending as the pool's thread gave it one, that thread
            # died setting a cancelled future's exception, a traceback on Python 3.11)
            alive.close()
            pool.shutdown(wait=False)
            raise
        pool.shutdown()
        alive.close()
        order = {task.key: k for k, task in enumerate(tasks)}
        return sorted(unfinished, key=lambda task: order[task.key])


def _given(data: bytes) -> bytes:
    return data


def task_digest(path: Path) -> str:
    """A key for a recording's bytes on the cluster (its path and size, enough to tell apart
    the recordings of one study)."""
    return hashlib.sha256(f"{path.resolve()}:{path.stat().st_size}".encode()).hexdigest()[:16]


class DaskEngine:
    """A Dask distributed cluster at ``address`` (``tcp://HOST:8786``). The workers read each
    recording at its path (a shared filesystem), or get its bytes (``send_recordings``)."""

    def __init__(
        self, address: str, *, send_recordings: bool = False, connect_timeout_s: float = 15.0
    ) -> None:
        self.address = address
        self.connect_timeout_s = connect_timeout_s
        self.send_recordings = send_recordings
        self.name = f"the Dask cluster at {address}"
        self._slots = 1

    def _client(self) -> Any:
        try:
            distributed = importlib.import_module("distributed")
        except ImportError as exc:
            raise AugbotError(
                "--cluster needs Dask: pip install 'augbot[cluster]' (./install.sh installs it)"
            ) from exc
        try:
            return distributed.Client(self.address, timeout=f"{self.connect_timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise AugbotError(
                f"--cluster {self.address}: no Dask scheduler answers: {exc}"
            ) from exc

    def slots(self) -> int:
        return self._slots

    def run(self, tasks: Sequence[CaseTask], done: Callable[[Done], None]) -> None:
        distributed = importlib.import_module("distributed")
        with self._client() as client:
            self._slots = max(1, sum(client.nthreads().values()))
            sent: dict[Path, Any] = {}
            if self.send_recordings:
                held = {t.recording: t.recording_sha256 for t in tasks if t.recording is not None}
                for path, sha256 in held.items():
                    # a task that gives the bytes, not scattered data: the scheduler holds the
                    # task, so when the workers holding its result die it runs again elsewhere;
                    # keyed by the bytes themselves (another file at that path is another key)
                    sent[path] = client.submit(
                        _given,
                        path.read_bytes(),
                        pure=False,
                        key=f"augbot-recording-{sha256[:32] or task_digest(path)}",
                    )
            futures = {}
            for task in tasks:
                data = sent.get(task.recording) if task.recording is not None else None
                future = client.submit(
                    run_case, task, data, key=f"augbot-case-{task.key}", pure=False
                )
                futures[future] = task
            try:
                for future in distributed.as_completed(futures):
                    task = futures[future]
                    try:
                        done(Done(task.key, task.label, future.result()))
                    except Exception as exc:  # noqa: BLE001 - reported, the rest go on
                        done(Done(task.key, task.label, error=_failure(exc)))
            except KeyboardInterrupt:
                client.cancel(list(futures))
                raise


__all__ = ["DaskEngine", "Done", "Engine", "LocalEngine"]
