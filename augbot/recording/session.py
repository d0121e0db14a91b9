"""One recording's files as it is written: rotation, the Foxglove scene, flushes, refusals.

The part of the recorder that needs no bus and no config, so that the recorder's own process
(:mod:`~augbot.sinks.recorder_process`) starts quickly: it runs the same
:class:`RecordingSession` as a recorder inline, so both write the same file.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from augbot.errors import RecordingError, UnwritableMessageError
from augbot.recording.files import RecordingWriter, part_path
from augbot.topics import ANCHOR_CONFIG

if TYPE_CHECKING:
    from augbot.core.settings import RecordConfig
    from augbot.recording.foxglove import FoxgloveView

#: The recorder's: its records are said as the recorder's, inline or in its own process.
log = logging.getLogger("augbot.sinks.recorder")

#: The longest the recorder keeps messages in memory before pushing them to the file.
FLUSH_INTERVAL_S = 1.0


class RecordingSession:
    """Writes messages to ``path`` (and the next files, with ``rotation``), flushing every
    second of ``clock`` (of message time without one), with ``view``'s Foxglove records."""

    def __init__(
        self,
        path: Path,
        *,
        clock: Callable[[], float] | None,
        metadata: Mapping[str, dict[str, str]],
        view: FoxgloveView | None,
        rotation: Rotation,
    ) -> None:
        self.path = path
        self.first_path = path
        self.rotation = rotation
        #: The files written so far, in order.
        self.paths: list[Path] = [path]
        self.metadata = dict(metadata)
        self.view = view
        self.clock = clock
        self._writer: RecordingWriter | None = None
        self._started_ns: int | None = None
        self._layout: tuple[str, Any] | None = None
        #: The error that stopped it, if one did.
        self.failure: RecordingError | None = None
        #: Messages that could not be written (a stamp out of range), by topic.
        self.rejected: Counter[str] = Counter()
        self._written = 0
        #: When the file was last flushed (the clock's time, or message time without one).
        self._last_flush: float | None = None
        self._flush_interval = FLUSH_INTERVAL_S if clock is not None else FLUSH_INTERVAL_S * 1e9

    @property
    def writing(self) -> bool:
        """Whether a file is open (not yet closed, and not failed)."""
        return self._writer is not None

    @property
    def written(self) -> int:
        """Messages written, over every file."""
        return self._written + (0 if self._writer is None else self._writer.count)

    def open(self, stream: IO[bytes] | None = None) -> None:
        """Create the file (or write to ``stream``, open on it) and its metadata."""
        self._writer = RecordingWriter(self.path, stream=stream)
        try:
            for name, data in self.metadata.items():
                self._writer.add_metadata(name, data)
        except RecordingError as exc:
            self.fail(exc)

    def close(self) -> None:
        """Finish the file (summary and index). Idempotent."""
        writer, self._writer = self._writer, None
        if writer is None:
            return
        self._written += writer.count
        try:
            writer.close()
        except RecordingError as exc:
            self.fail(exc)
            return
        log.info("recorded %d messages to %s", writer.count, self.path)

    def fail(self, exc: RecordingError, *, said: bool = False) -> None:
        """Stop for ``exc`` (logged, unless the recorder's process ``said`` it already)."""
        if self.failure is None:
            self.failure = exc
            if not said:
                log.error("recording stopped: %s; augbot keeps running without it", exc)
        writer, self._writer = self._writer, None
        if writer is not None:
            self._written += writer.count
            writer.abandon()

    def reject(self, topic: str, exc: UnwritableMessageError) -> None:
        """Count a message that cannot be written (said at the 1st, 10th, 100th, ...)."""
        self.rejected[topic] += 1
        count = self.rejected[topic]
        if count in (1, 10, 100) or count % 10_000 == 0:
            log.warning("%s (%d on %s so far; the recording goes on)", exc, count, topic)

    def take(
        self,
        topic: str,
        stamp: int,
        message: Any,
        kind: type[Any] | None = None,
        data: bytes | None = None,
    ) -> None:
        """Write one message (its JSON ``data`` of ``kind`` as it is, when given; then
        ``message`` may be None, for a type the Foxglove view does not show), with its Foxglove
        records; start the next file when one is due, flush when a second has passed.
        Raises :class:`RecordingError` when the file cannot be written."""
        writer = self._writer
        if writer is None:
            raise RecordingError(f"{self.path}: the recording is closed")
        if self.rotation.due(writer, self._started_ns, stamp):
            writer = self._rotate(writer)
            self._last_flush = None
        if self._started_ns is None:
            self._started_ns = stamp
        if topic == ANCHOR_CONFIG.name:
            self._layout = (topic, message)
        view = self.view
        try:
            if data is None:
                writer.write(topic, message)
            else:
                writer.write_encoded(topic, kind or type(message), data, stamp)
            if view is not None and message is not None:
                for extra_topic, record, extra_stamp in view.convert(topic, message):
                    writer.write_record(extra_topic, record, extra_stamp)
        except UnwritableMessageError as exc:
            self.reject(topic, exc)
            return
        clock = self.clock
        now = clock() if clock is not None else stamp
        if self._last_flush is None:
            self._last_flush = now
        elif now - self._last_flush >= self._flush_interval:
            writer.flush()
            self._last_flush = now

    def _rotate(self, writer: RecordingWriter) -> RecordingWriter:
        """Finish this file; the next one, with the metadata and the anchor layout in force."""
        writer.close()
        log.info("recorded %d messages to %s; going on in the next file", writer.count, self.path)
        self._written += writer.count
        part = len(self.paths)
        self.path = part_path(self.first_path, part)
        self.paths.append(self.path)
        fresh = self._writer = RecordingWriter(self.path)
        for name, data in self.metadata.items():
            fresh.add_metadata(name, {**data, "part": str(part)})
        if self.view is not None:
            self.view.restart()
        if self._layout is not None:
            topic, layout = self._layout
            fresh.write(topic, layout)
            for extra_topic, record, stamp in self.view.convert(topic, layout) if self.view else []:
                fresh.write_record(extra_topic, record, stamp)
        self._started_ns = None
        return fresh


@dataclass(frozen=True, slots=True)
class Rotation:
    """When the recorder starts its next file (never, by default)."""

    max_bytes: int | None = None
    max_duration_ns: int | None = None

    @classmethod
    def of(cls, settings: RecordConfig) -> Rotation:
        """From ``record.max_size_mb`` and ``record.max_duration_s``."""
        size, duration = settings.max_size_mb, settings.max_duration_s
        return cls(
            None if size is None else round(size * 1e6),
            None if duration is None else round(duration * 1e9),
        )

    def due(self, writer: RecordingWriter, started_ns: int | None, stamp_ns: int) -> bool:
        """Whether the message at ``stamp_ns`` should open the next file."""
        if (
            self.max_duration_ns is not None
            and started_ns is not None
            and stamp_ns - started_ns >= self.max_duration_ns
        ):
            return True
        return self.max_bytes is not None and writer.size >= self.max_bytes
