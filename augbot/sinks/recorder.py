"""The recorder sink: the bus's messages, written to one MCAP recording.

A recorder that cannot write (disk full, device gone) says so once, with the file and the
reason, and stops; it unsubscribes, so nothing waits on it, and the rest of augbot keeps running
(the run then exits 1, naming it).
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Self

from augbot import __version__
from augbot.core.bus import Publisher, Subscription
from augbot.core.clock import anchor
from augbot.core.parts import Options, RunContext
from augbot.core.settings import BaseConfig, RecordConfig
from augbot.errors import RecordingError, UnwritableMessageError
from augbot.recording import RUN_METADATA, RecordingReader, RecordingWriter
from augbot.recording.files import create, part_path
from augbot.recording.foxglove import FoxgloveView
from augbot.sinks import Sink
from augbot.topics import ANCHOR_CONFIG, SENSOR_TOPICS

if TYPE_CHECKING:
    from augbot.sinks.recorder_process import Piped

log = logging.getLogger(__name__)

#: The longest the recorder keeps messages in memory before pushing them to the file.
FLUSH_INTERVAL_S = 1.0
#: Live, messages reach the recorder at most this often, in batches (a bus queue holds
#: thousands, so nothing is dropped for it): fewer wake-ups on the robot.
LIVE_BATCH_S = 0.1


class Recorder(Sink):
    """Writes every message of its subscription to ``path``, flushing every second.

    ``clock`` measures that second. Live, it is the wall clock; in simulation and replay it is
    ``None`` and the second is one of message time, so that chunk boundaries — and with them the
    file's bytes — depend only on the data: the same seed gives the same file. With a
    :class:`~augbot.recording.foxglove.FoxgloveView`, the Foxglove records derived from each
    message are written beside it.
    """

    @classmethod
    def for_run(cls, settings: RecordConfig, run: RunContext) -> list[Self]:
        """``--record`` (every topic, Foxglove's too) and ``--record-sensors`` (sensors only)."""
        options = run.options
        clock = time.monotonic if run.live else None
        metadata = {RUN_METADATA: run_metadata(run.config, options)}
        process = in_process_of_its_own(settings.process, options.speed)
        recorders = []
        if options.record is not None:
            view = None
            if settings.foxglove:
                view = FoxgloveView.of(run.config, settings.foxglove_ground_truth_hz)
            recorders.append(
                cls(options.record, ("*",), clock=clock, metadata=metadata, view=view,
                    label="mcap", rotation=Rotation.of(settings), process=process)
            )  # fmt: skip
        if options.record_sensors is not None:
            sensors = tuple(t.name for t in SENSOR_TOPICS)
            recorders.append(
                cls(
                    options.record_sensors,
                    sensors,
                    clock=clock,
                    metadata=metadata,
                    label="mcap-sensors",
                    rotation=Rotation.of(settings),
                    process=process,
                )
            )
        return recorders

    def __init__(
        self,
        path: Path | str,
        patterns: tuple[str, ...] = ("*",),
        *,
        clock: Callable[[], float] | None = time.monotonic,
        metadata: Mapping[str, dict[str, str]] | None = None,
        view: FoxgloveView | None = None,
        label: str = "mcap",
        rotation: Rotation | None = None,
        process: bool = False,
    ) -> None:
        self.path = Path(path)
        self.first_path = self.path
        self.rotation = rotation or Rotation()
        #: The files written so far, in order.
        self.paths: list[Path] = [self.path]
        self._started_ns: int | None = None
        self._layout: tuple[str, Any] | None = None
        self.subscribes = patterns
        self.label = label
        self.metadata = dict(metadata or {})
        self.view = view
        self._clock = clock
        self._writer: RecordingWriter | None = None
        self._subscription: Subscription | None = None
        #: The error that stopped this recorder, if one did.
        self.failure: RecordingError | None = None
        #: Messages that could not be written (a stamp out of range), by topic.
        self.rejected: Counter[str] = Counter()
        self._written = 0
        #: When the file was last flushed (the clock's time, or message time without one).
        self._last_flush: float | None = None
        self._flush_interval = FLUSH_INTERVAL_S if clock is not None else FLUSH_INTERVAL_S * 1e9
        #: Write in a process of its own (:mod:`~augbot.sinks.recorder_process`).
        self.process = process
        self._piped: Piped | None = None

    async def __aenter__(self) -> Self:
        if not self.process:
            self.open()
            return self
        from augbot.sinks.recorder_process import Piped  # noqa: PLC0415 - only when asked

        stream = create(self.path)  # a path that cannot be written fails here, as inline
        log.info("recording to %s (in a process of its own)", self.path)
        self._piped = Piped.start(self, stream)
        return self

    def open(self, stream: IO[bytes] | None = None) -> None:
        """Create the file (or write to ``stream``, open on it) and its metadata."""
        self._writer = RecordingWriter(self.path, stream=stream)
        if not self.process:
            log.info("recording to %s", self.path)
        try:
            for name, data in self.metadata.items():
                self._writer.add_metadata(name, data)
        except RecordingError as exc:
            self._fail(exc)

    async def aclose(self) -> None:
        """Finish the file (summary and index). Idempotent."""
        piped = self._piped
        if piped is not None:
            await piped.close()
            self._piped = None
            self._written += piped.written
        self.close()

    def close(self) -> None:
        """Finish the file (summary and index) and unsubscribe. Idempotent."""
        if self._subscription is not None:
            self._subscription.close()
        writer, self._writer = self._writer, None
        if writer is None:
            return
        self._written += writer.count
        try:
            writer.close()
        except RecordingError as exc:
            self._fail(exc)
            return
        log.info("recorded %d messages to %s", writer.count, self.path)

    def _fail(self, exc: RecordingError, *, said: bool = False) -> None:
        """Stop recording for ``exc`` (logged, unless the recorder's process ``said`` it)."""
        if self.failure is None:
            self.failure = exc
            if not said:
                log.error("recording stopped: %s; augbot keeps running without it", exc)
        if self._subscription is not None:
            self._subscription.close()
        writer, self._writer = self._writer, None
        if writer is not None:
            self._written += writer.count
            writer.abandon()

    @property
    def counters(self) -> Mapping[str, int]:
        """``written``, and ``rejected:<topic>`` for messages that could not be written."""
        written = self._written + (0 if self._writer is None else self._writer.count)
        written += 0 if self._piped is None else self._piped.written
        return {"written": written, **{f"rejected:{t}": n for t, n in self.rejected.items()}}

    def _reject(self, topic: str, exc: UnwritableMessageError) -> None:
        self.rejected[topic] += 1
        count = self.rejected[topic]
        if count in (1, 10, 100) or count % 10_000 == 0:
            log.warning("%s (%d on %s so far; the recording goes on)", exc, count, topic)

    async def run(
        self, subscription: Subscription | None = None, publisher: Publisher | None = None
    ) -> None:
        """Write until the subscription ends, or until writing fails."""
        if subscription is None:
            raise RecordingError(f"{self.path}: a recorder needs a subscription")
        self._subscription = subscription
        if self._writer is None and self._piped is None:
            subscription.close()  # failed before the first message: hold no one up
            return
        # live, nothing waits for the recorder: it takes what came in batches, fewer wake-ups
        every_s = LIVE_BATCH_S if self._clock is not None else 0.0
        if self._piped is not None:
            await self._piped.run(subscription, every_s)
            return
        take = self.take
        try:
            while batch := await subscription.next_batch(every_s=every_s):
                for topic, message in batch:
                    take(topic, message.stamp_ns, message)
        except RecordingError as exc:
            self._fail(exc)

    @property
    def clock_is_live(self) -> bool:
        """Whether it flushes by the wall clock (live) rather than by message time."""
        return self._clock is not None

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
            self._reject(topic, exc)
            return
        clock = self._clock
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


def in_process_of_its_own(setting: str, speed: float) -> bool:
    """``record.process``: ``on``, ``off``, or ``auto``, which writes in a process of its own
    at full speed on more than one core, unless this process is a pool's worker."""
    if setting != "auto":
        return setting == "on"
    worker = multiprocessing.parent_process() is not None
    return math.isinf(speed) and (os.cpu_count() or 1) > 1 and not worker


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


def run_metadata(config: BaseConfig, options: Options) -> dict[str, str]:
    """Provenance for the recording; a replay keeps the config that produced its sensor data."""
    effective = config.model_dump_json()
    data_config = effective
    data_mode: str = options.mode
    if options.mode == "replay" and options.replay is not None:
        source = RecordingReader(options.replay).run_metadata()
        data_config = source.get("data_config", "")
        data_mode = source.get("data_mode", "") or source.get("mode", "")
    return {
        "mode": options.mode,
        #: where the sensor data came from: sim, robot or import (a replay keeps its source's)
        "data_mode": data_mode,
        "seed": str(options.seed) if options.mode == "sim" else "",
        "config": effective,
        "data_config": data_config,
        "augbot_version": __version__,
        #: live runs: the wall-clock time their monotonic stamps are anchored to
        "clock_wall_anchor_ns": str(anchor()[0]) if options.mode == "robot" else "",
    }
