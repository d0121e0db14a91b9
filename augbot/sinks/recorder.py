"""The recorder sink: the bus's messages, written to one MCAP recording.

A recorder that cannot write (disk full, device gone) says so once, with the file and the
reason, and stops; it unsubscribes, so nothing waits on it, and the rest of augbot keeps running
(the run then exits 1, naming it).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Self

from augbot import __version__
from augbot.core import forking
from augbot.core.bus import Publisher, Subscription
from augbot.core.clock import anchor
from augbot.core.parts import Options, RunContext
from augbot.core.settings import BaseConfig, RecordConfig
from augbot.errors import RecordingError
from augbot.recording import RUN_METADATA, RecordingReader
from augbot.recording.files import create
from augbot.recording.foxglove import FoxgloveView
from augbot.recording.session import RecordingSession, Rotation
from augbot.sinks import Sink
from augbot.topics import SENSOR_TOPICS

if TYPE_CHECKING:
    from augbot.sinks.recorder_process import Piped

log = logging.getLogger(__name__)

#: Live, messages reach the recorder at most this often, in batches (a bus queue holds
#: thousands, so nothing is dropped for it): fewer wake-ups on the robot.
LIVE_BATCH_S = 0.1


__all__ = ["LIVE_BATCH_S", "Recorder", "Rotation", "run_metadata"]


class Recorder(Sink):
    """Writes every message of its subscription to ``path``, flushing every second.

    ``clock`` measures that second. Live, it is the wall clock; in simulation and replay it is
    ``None`` and the second is one of message time, so that chunk boundaries — and with them the
    file's bytes — depend only on the data: the same seed gives the same file. With a
    :class:`~augbot.recording.foxglove.FoxgloveView`, the Foxglove records derived from each
    message are written beside it. With ``process``, the file is written by a child process
    (:mod:`~augbot.sinks.recorder_process`), the same file; the files themselves are its
    :class:`~augbot.recording.session.RecordingSession`'s, here or there.
    """

    @classmethod
    def for_run(cls, settings: RecordConfig, run: RunContext) -> list[Self]:
        """``--record`` (every topic, Foxglove's too) and ``--record-sensors`` (sensors only)."""
        options = run.options
        clock = time.monotonic if run.live else None
        metadata = {RUN_METADATA: run_metadata(run.config, options)}
        process = forking.worth_a_child(settings.process, options.speed)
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
        #: The files, as they are written (here, or by the recorder's process: as it reports).
        self.session = RecordingSession(Path(path), clock=clock, metadata=metadata or {},
                                        view=view, rotation=rotation or Rotation())  # fmt: skip
        self.subscribes = patterns
        self.label = label
        self._subscription: Subscription | None = None
        #: Write in a process of its own (:mod:`~augbot.sinks.recorder_process`).
        self.process = process
        self._piped: Piped | None = None

    @property
    def path(self) -> Path:
        """The file being written (the last one, once rotated)."""
        return self.session.path

    @property
    def paths(self) -> list[Path]:
        """The files written so far, in order."""
        return self.session.paths

    @property
    def failure(self) -> RecordingError | None:  # type: ignore[override]
        """The error that stopped this recorder, if one did."""
        return self.session.failure

    @property
    def rejected(self) -> Counter[str]:
        """Messages that could not be written (a stamp out of range), by topic."""
        return self.session.rejected

    async def __aenter__(self) -> Self:
        session = self.session
        if self.process:
            from augbot.sinks.recorder_process import Piped  # noqa: PLC0415 - only when asked

            stream = create(session.path)  # a path that cannot be written fails here, as inline
            try:
                self._piped = Piped.start(session, stream)
            except OSError as exc:
                log.warning("%s: cannot start the recorder's process (%s); recording in this one",
                            session.path, exc)  # fmt: skip
                self.process = False
            else:
                log.info("recording to %s (in a process of its own)", session.path)
                return self
        session.open()
        log.info("recording to %s", session.path)
        return self

    async def aclose(self) -> None:
        """Finish the file (summary and index). Idempotent."""
        if self._piped is not None:
            await self._piped.close()
        self.close()

    def close(self) -> None:
        """Finish the file (summary and index) and unsubscribe. Idempotent."""
        if self._subscription is not None:
            self._subscription.close()
        self.session.close()

    def _fail(self, exc: RecordingError) -> None:
        """Stop recording for ``exc``; unsubscribe, so that nothing waits on it."""
        self.session.fail(exc)
        if self._subscription is not None:
            self._subscription.close()

    @property
    def counters(self) -> Mapping[str, int]:
        """``written``, and ``rejected:<topic>`` for messages that could not be written."""
        written = self.session.written + (0 if self._piped is None else self._piped.written)
        rejected = {f"rejected:{t}": n for t, n in self.session.rejected.items()}
        return {"written": written, **rejected}

    async def run(
        self, subscription: Subscription | None = None, publisher: Publisher | None = None
    ) -> None:
        """Write until the subscription ends, or until writing fails."""
        if subscription is None:
            raise RecordingError(f"{self.path}: a recorder needs a subscription")
        self._subscription = subscription
        session = self.session
        if not session.writing and self._piped is None:
            subscription.close()  # failed before the first message: hold no one up
            return
        # live, nothing waits for the recorder: it takes what came in batches, fewer wake-ups
        every_s = LIVE_BATCH_S if session.clock is not None else 0.0
        if self._piped is not None:
            await self._piped.run(subscription, every_s)
            if session.failure is not None:
                subscription.close()
            return
        take = session.take
        try:
            while batch := await subscription.next_batch(every_s=every_s):
                for topic, message in batch:
                    take(topic, message.stamp_ns, message)
        except RecordingError as exc:
            self._fail(exc)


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
