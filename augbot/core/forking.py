"""A child forked from the run's process, where that is safe: the recorder's and the world's.

A forked child starts at once, with everything imported and the run's state as it stands (the
world a simulation has built); started afresh, it would import and build all that first. A
fork is safe only on Linux (macOS's own libraries are not safe to use after a fork without an
exec) and from a process of one thread (a lock another thread holds would stay held in the
child for ever). The child runs in a session of its own (a terminal's Ctrl-C is the run's, not
the child's), ignores SIGINT and SIGTERM, drops the run's log handlers (its progress line among
them), keeps the standard streams and the descriptors it is given and closes every other one it
inherited (the run's sockets, its event loop's: a broker would otherwise not see the run's
connection close until the child ended), and ends with ``os._exit``, never running the run's
cleanup.
"""

from __future__ import annotations

import contextlib
import fcntl
import gc
import logging
import math
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Collection
from typing import IO

#: The exit code of a child whose work raised before it could say why (EX_SOFTWARE).
FAILED = 70


def safe() -> bool:
    """Whether this process may fork a child that goes on without an exec: see the module."""
    return sys.platform == "linux" and threading.active_count() == 1


def worth_a_child(setting: str, speed: float) -> bool:
    """A ``process`` setting (``record.process``, ``sim.process``): ``on``, ``off``, or
    ``auto``, which takes a process of its own at full speed on more than one core, unless this
    process is a pool's worker (a study, ``replay --out-dir``: every core is taken)."""
    if setting != "auto":
        return setting == "on"
    worker = multiprocessing.parent_process() is not None
    return math.isinf(speed) and (os.cpu_count() or 1) > 1 and not worker


def widen_pipe(fd: int, size: int) -> None:
    """Ask for a pipe of ``size`` bytes (Linux): fewer system calls, and a child further
    ahead; where the system's limit is lower, the pipe stays as it is."""
    with contextlib.suppress(OSError):
        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), size)


def ignore_stops() -> None:
    """SIGINT and SIGTERM ignored: the run stops its child, by closing its input or killing it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def fork(work: Callable[[], int], keep: Collection[int]) -> int:
    """The child's pid, forked to run ``work`` (its exit code) with the descriptors ``keep``
    and the standard streams. The run's objects are frozen across the fork (never collected in
    the child, so never copied by it)."""
    gc.freeze()
    try:
        pid = os.fork()
    except OSError:
        gc.unfreeze()
        raise
    if pid == 0:  # the child: never returns
        code = FAILED
        try:
            _detach(keep)
            code = work()
        finally:
            os._exit(code)
    gc.unfreeze()
    return pid


def _detach(keep: Collection[int]) -> None:
    os.setsid()
    ignore_stops()
    with contextlib.suppress(ValueError):
        signal.set_wakeup_fd(-1)  # the run's event loop's, closed below
    logging.getLogger().handlers.clear()  # the run's: as a child started afresh, it has none
    low = 3
    for kept in sorted(set(keep)):
        os.closerange(low, kept)
        low = kept + 1
    os.closerange(low, os.sysconf("SC_OPEN_MAX"))


class Forked:
    """A forked child, as a run uses a :class:`subprocess.Popen`: its pipes, its exit code."""

    def __init__(self, pid: int, stdin: IO[bytes] | None, stdout: IO[bytes] | None) -> None:
        self.pid = pid
        self.stdin = stdin
        self.stdout = stdout
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self) -> int:
        if self.returncode is None:
            _, status = os.waitpid(self.pid, 0)
            self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def kill(self) -> None:
        if self.returncode is None:
            os.kill(self.pid, signal.SIGKILL)
