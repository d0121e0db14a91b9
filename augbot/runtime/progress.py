"""Progress of long work (simulation at max speed, replay, reports) for the person watching.

On a terminal: one line rewritten in place, at most a few times a second. Elsewhere (systemd,
pipes, CI logs): a log record at every tenth of the work, so journald is not flooded.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from typing import TextIO

log = logging.getLogger("augbot.runtime.progress")


class Progress:
    """Reports ``done`` out of ``total`` units of ``what`` (seconds of data, usually)."""

    def __init__(
        self,
        what: str,
        total: float,
        *,
        stream: TextIO | None = None,
        interactive: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.what = what
        self.total = max(total, 1e-9)
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = self.stream.isatty() if interactive is None else interactive
        self._clock = clock
        self._start = self._clock()
        self._last_draw = -1.0
        self._last_decile = 0
        self._done = 0.0

    def update(self, done: float) -> None:
        """Record that ``done`` units are finished."""
        self._done = done
        fraction = min(done / self.total, 1.0)
        if self.interactive:
            now = self._clock()
            if now - self._last_draw >= 0.2:
                self._last_draw = now
                self.stream.write(f"\r{self._line(fraction, now)}")
                self.stream.flush()
            return
        decile = int(fraction * 10)
        if decile > self._last_decile:
            self._last_decile = decile
            log.info("%s", self._line(fraction, self._clock()))

    def close(self) -> None:
        """Draw the final state and end the line."""
        if self.interactive:
            self.stream.write(f"\r{self._line(min(self._done / self.total, 1.0), self._clock())}\n")
            self.stream.flush()

    def _line(self, fraction: float, now: float) -> str:
        elapsed = max(now - self._start, 1e-9)
        rate = self._done / elapsed
        return (
            f"{self.what}: {self._done:.1f}/{self.total:.1f} s ({fraction:4.0%}), "
            f"{rate:.0f}x real time"
        )
