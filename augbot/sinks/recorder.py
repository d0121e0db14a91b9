"""The MCAP logger sink: the bus's messages, written to one recording.

A logger that cannot write (disk full, device gone) says so once, with the file and the reason,
and stops; it unsubscribes, so nothing waits on it, and the rest of augbot keeps running.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Self

from augbot.errors import RecordingError
from augbot.recording import RecordingWriter
from augbot.recording.foxglove import FoxgloveView
from augbot.runtime.bus import Subscription

log = logging.getLogger(__name__)

#: The longest the logger keeps messages in memory before pushing them to the file.
FLUSH_INTERVAL_S = 1.0


class McapLogger:
    """Writes each delivery of ``subscription`` to ``path``, flushing every second.

    ``clock`` measures that second. Live, it is the wall clock; in simulation and replay it is
    ``None`` and the second is one of message time, so that chunk boundaries — and with them the
    file's bytes — depend only on the data: the same seed gives the same file. With a
    :class:`~augbot.recording.foxglove.FoxgloveView`, the Foxglove records derived from each
    message are written beside it.
    """

    def __init__(
        self,
        path: Path | str,
        subscription: Subscription,
        *,
        clock: Callable[[], float] | None = time.monotonic,
        metadata: dict[str, dict[str, str]] | None = None,
        view: FoxgloveView | None = None,
    ) -> None:
        self.path = Path(path)
        self.subscription = subscription
        self.metadata = metadata or {}
        self.view = view
        self._clock = clock
        self._writer: RecordingWriter | None = None
        #: The error that stopped this logger, if one did.
        self.failure: RecordingError | None = None

    async def __aenter__(self) -> Self:
        self._writer = RecordingWriter(self.path)
        log.info("recording to %s", self.path)
        try:
            for name, data in self.metadata.items():
                self._writer.add_metadata(name, data)
        except RecordingError as exc:
            self._fail(exc)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Finish the file (summary and index) and unsubscribe. Idempotent."""
        self.subscription.close()
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.close()
        except RecordingError as exc:
            self._fail(exc)
            return
        log.info("recorded %d messages to %s", writer.count, self.path)

    def _fail(self, exc: RecordingError) -> None:
        if self.failure is None:
            self.failure = exc
            log.error("recording stopped: %s; augbot keeps running without it", exc)
        self.subscription.close()
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abandon()

    async def run(self) -> None:
        """Write until the subscription ends, or until writing fails."""
        writer = self._writer
        if writer is None:
            return  # failed before the first message
        clock = self._clock
        view = self.view
        interval = FLUSH_INTERVAL_S if clock is not None else FLUSH_INTERVAL_S * 1e9
        last_flush: float | None = None
        try:
            while batch := await self.subscription.next_batch():
                for topic, message in batch:
                    writer.write(topic, message)
                    if view is not None:
                        for extra_topic, record, stamp in view.convert(topic, message):
                            writer.write_record(extra_topic, record, stamp)
                    now = clock() if clock is not None else message.stamp_ns
                    if last_flush is None:
                        last_flush = now
                    elif now - last_flush >= interval:
                        writer.flush()
                        last_flush = now
        except RecordingError as exc:
            self._fail(exc)
