"""Progress of long work (simulation, replay, reports) for the person watching.

On a terminal: one line rewritten in place, at most a few times a second; a log record written
meanwhile clears the line, is printed on a line of its own, and the progress line is drawn again
under it (:class:`LogHandler`). Elsewhere (systemd, pipes, CI logs): a log record at every tenth
of the work, so journald is not flooded.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable
from typing import ClassVar, TextIO

log = logging.getLogger("augbot.core.progress")

#: Back to the start of the line and clear it.
CLEAR_LINE = "\r\033[K"


class Progress:
    """Reports work done: ``done`` seconds of data, and the share of the whole work (by default
    ``done`` out of ``total``; a simulation says its share from its laps)."""

    #: The progress line on the terminal now, if any (one at a time: the run's).
    active: ClassVar[Progress | None] = None

    def __init__(
        self,
        what: str,
        total: float,
        *,
        stream: TextIO | None = None,
        interactive: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
        unit: str = "",
    ) -> None:
        self.what = what
        #: What ``done`` counts, when not seconds of data (``cases``).
        self.unit = unit
        self.total = max(total, 1e-9)
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = self.stream.isatty() if interactive is None else interactive
        self._clock = clock
        self._start = self._clock()
        self._last_draw = -1.0
        self._last_decile = 0
        self._done = 0.0
        self._fraction = 0.0
        self._detail = ""
        self._drawn = ""
        if self.interactive:
            Progress.active = self

    @property
    def fraction(self) -> float:
        """The share of the work done, 0 to 1."""
        return self._fraction

    def update(self, done: float, *, fraction: float | None = None, detail: str = "") -> None:
        """``done`` seconds of data so far; ``fraction`` of the work (default done/total)."""
        self._done = done
        share = done / self.total if fraction is None else fraction
        self._fraction = min(max(share, self._fraction), 1.0)  # never backwards
        self._detail = detail
        if self.interactive:
            now = self._clock()
            if now - self._last_draw >= 0.2:
                self._last_draw = now
                self._draw(now)
            return
        decile = int(self._fraction * 10)
        if decile > self._last_decile:
            self._last_decile = decile
            log.info("%s", self._line(self._clock()))

    def close(self) -> None:
        """Draw the final state and end the line."""
        if self.interactive:
            self._draw(self._clock())
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = ""
            if Progress.active is self:
                Progress.active = None

    def clear(self) -> None:
        """Take the line off the terminal (a log record is about to be written)."""
        if self._drawn:
            self.stream.write(CLEAR_LINE)
            self.stream.flush()

    def redraw(self) -> None:
        """Put the line back after :meth:`clear`."""
        if self._drawn:
            self.stream.write(self._drawn)
            self.stream.flush()

    def _draw(self, now: float) -> None:
        self._drawn = self._line(now)
        self.stream.write(CLEAR_LINE + self._drawn)
        self.stream.flush()

    def _line(self, now: float) -> str:
        elapsed = max(now - self._start, 1e-9)
        rate = self._done / elapsed
        detail = f", {self._detail}" if self._detail else ""
        if self.unit:
            return (f"{self.what}: {self._fraction:4.0%} ({self._done:.0f} of {self.total:.0f} "
                    f"{self.unit}{detail})")  # fmt: skip
        return (
            f"{self.what}: {self._fraction:4.0%} ({self._done:.1f} s of data{detail}), "
            f"{rate:.0f}x real time"
        )


class LogHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """A stream handler that never writes over a progress line on the same terminal."""

    def emit(self, record: logging.LogRecord) -> None:
        active = Progress.active
        if active is None or active.stream is not self.stream:
            super().emit(record)
            return
        active.clear()
        super().emit(record)
        active.redraw()


def log_to_stderr(level: str | int) -> None:
    """One stderr handler (:class:`LogHandler`) on the ``augbot`` logger, at ``level``; no
    timestamps under journald (it adds them). The command's, and a pool worker's (whose lines
    then read as the command's own)."""
    under_journald = "JOURNAL_STREAM" in os.environ or "INVOCATION_ID" in os.environ
    fmt = "%(levelname)s %(name)s: %(message)s"
    if not under_journald:
        fmt = "%(asctime)s " + fmt
    root = logging.getLogger("augbot")
    for handler in list(root.handlers):
        if getattr(handler, "_augbot", False):
            root.removeHandler(handler)
    handler = LogHandler(sys.stderr)  # never over the progress line
    handler.setFormatter(logging.Formatter(fmt))
    handler._augbot = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
