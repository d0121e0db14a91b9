"""The MCAP logger sink: every message on the bus, written to one recording."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Self

from augbot.bus import Subscription
from augbot.recording import RecordingWriter

log = logging.getLogger(__name__)

#: The longest the logger keeps messages in memory before pushing them to the file.
FLUSH_INTERVAL_S = 1.0


class McapLogger:
    """Writes each delivery of ``subscription`` to ``path``, flushing every second.

    ``clock`` measures that second. Live, it is the wall clock; in simulation and replay it is
    ``None`` and the second is one of message time, so that chunk boundaries — and with them the
    file's bytes — depend only on the data: the same seed gives the same file.
    """

    def __init__(
        self,
        path: Path | str,
        subscription: Subscription,
        *,
        clock: Callable[[], float] | None = time.monotonic,
        metadata: dict[str, dict[str, str]] | None = None,
    ) -> None:
        self.path = Path(path)
        self.metadata = metadata or {}
        self.subscription = subscription
        self._clock = clock
        self._writer: RecordingWriter | None = None

    async def __aenter__(self) -> Self:
        self._writer = RecordingWriter(self.path)
        for name, data in self.metadata.items():
            self._writer.add_metadata(name, data)
        log.info("recording to %s", self.path)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Finish the file (summary and index) and unsubscribe. Idempotent."""
        self.subscription.close()
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()
            log.info("recorded %d messages to %s", writer.count, self.path)

    async def run(self) -> None:
        """Write until the subscription ends."""
        writer = self._writer
        if writer is None:
            raise RuntimeError("McapLogger.run() outside 'async with'")
        clock = self._clock
        interval = FLUSH_INTERVAL_S if clock is not None else FLUSH_INTERVAL_S * 1e9
        last_flush: float | None = None
        async for topic, message in self.subscription:
            writer.write(topic, message)
            now = clock() if clock is not None else message.stamp_ns
            if last_flush is None:
                last_flush = now
            elif now - last_flush >= interval:
                writer.flush()
                last_flush = now
