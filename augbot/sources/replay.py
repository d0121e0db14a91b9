"""Replay: a recording's sensor topics fed back in the order they were recorded.

Reader plus pacer: :class:`~augbot.recording.RecordingReader` yields the messages in the order
they were published, a :class:`~augbot.core.pacing.Pacer` spaces them by their stamps
(``speed=inf``: as fast as possible). Everything derived (every ``/estimate/*``) is recomputed
by the estimators.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Self

from augbot.core.pacing import Pacer
from augbot.core.parts import RunContext
from augbot.core.progress import Progress
from augbot.errors import ConfigError
from augbot.messages import Counter as DiagnosticCounter
from augbot.messages import Diagnostics
from augbot.recording import Recorded, RecordingReader
from augbot.sources import Source
from augbot.topics import DIAGNOSTICS, SENSOR_TOPICS, Topic


class ReplaySource(Source):
    """Yields the sensor messages of an MCAP recording, paced by their stamps."""

    topics = SENSOR_TOPICS

    @classmethod
    def for_run(cls, settings: None, run: RunContext) -> list[Self]:
        """The recording the command line names, paced as asked, with progress by its span."""
        path = run.options.replay
        if path is None:
            raise ConfigError("replay needs a recording to read")
        source = cls(path, pacer=Pacer(run.options.speed))
        span = source.reader.span_ns()
        if span is not None and run.message_clock is not None:
            run.message_clock.saw(span[0])  # a request before the first message: stamped there
        if run.options.progress and span is not None and span[1] > span[0]:
            source.progress = Progress(f"replay {path.name}", (span[1] - span[0]) / 1e9)
        return [source]

    def __init__(self, path: Path | str, *, pacer: Pacer, progress: Progress | None = None) -> None:
        self.reader = RecordingReader(path)
        self.pacer = pacer
        self.progress = progress
        self._topics = {topic.name: topic for topic in self.topics}
        self._items: Iterator[Recorded] | None = None
        self._first_ns: int | None = None
        self._closed = False
        #: Messages replayed so far.
        self.count = 0
        self._last_ns = 0

    async def aclose(self) -> None:
        """Stop replaying and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._items is not None and hasattr(self._items, "close"):
            self._items.close()
        if self.progress is not None:
            self.progress.close()

    async def __anext__(self) -> tuple[Topic[Any], Any]:
        if self._closed:
            raise StopAsyncIteration
        if self._items is None:
            self._items = self.reader.messages(self._topics)
        item = next(self._items, None)
        if item is None:
            raise StopAsyncIteration
        stamp = item.message.stamp_ns
        await self.pacer.wait_until(stamp)
        self.count += 1
        self._last_ns = stamp
        if self.progress is not None:
            if self._first_ns is None:
                self._first_ns = stamp
            self.progress.update((stamp - self._first_ns) / 1e9)
        return self._topics[item.topic], item.message

    @property
    def counters(self) -> Mapping[str, int]:
        """What it replayed, and what it refused or could not read (each also logged)."""
        reader = self.reader
        counts = {
            "messages": self.count,
            "bad_messages": sum(reader.bad_messages.values()),
            "implausible": sum(reader.implausible.values()),
            "corrupt_chunks": reader.corrupt_chunks,
            "skipped_bytes": reader.skipped_bytes,
        }
        return {key: value for key, value in counts.items() if value or key == "messages"}

    def final(self) -> list[tuple[Topic[Any], Any]]:
        """Its counters at the end, on ``/diagnostics`` (so in the new recording too)."""
        counters = tuple(DiagnosticCounter(k, v) for k, v in sorted(self.counters.items()))
        level = "warn" if len(counters) > 1 else "info"
        note = f"replayed {self.reader.path.name}"
        return [(DIAGNOSTICS, Diagnostics(self._last_ns, "source:replay", level, note, counters))]
