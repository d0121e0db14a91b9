"""The BBC micro:bit IMU as a source: its JSON lines, through :mod:`augbot.codecs.microbit`."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Self

from augbot.codecs.microbit import parse_line, to_sample
from augbot.core.clock import now_ns
from augbot.core.parts import RunContext
from augbot.core.settings import ImuSerialConfig
from augbot.sources.serial_link import (
    Opener,
    SerialLineSource,
    SerialLink,
    check_port,
    serial_opener,
)
from augbot.topics import DIAGNOSTICS, IMU, Topic


class MicrobitSource(SerialLineSource):
    """The micro:bit as a source of :class:`ImuSample` (and its counters on /diagnostics)."""

    topics = (IMU, DIAGNOSTICS)
    kind = "imu"

    @classmethod
    def for_run(cls, settings: ImuSerialConfig, run: RunContext) -> list[Self]:
        """The micro:bit, unless ``imu.enabled`` is off; a port that can never be a serial
        device is a :class:`ConfigError` now, naming it."""
        if not settings.enabled:
            return []
        check_port(settings.port, "imu.port")
        return [cls(settings, tag_id=run.tag_id)]

    def __init__(
        self,
        settings: ImuSerialConfig,
        *,
        tag_id: str = "tag0",
        opener: Opener | None = None,
        clock: Callable[[], int] = now_ns,
        backoff_s: tuple[float, float] = (0.2, 5.0),
    ) -> None:
        imu = settings
        link = SerialLink(
            f"imu {imu.port}", opener or serial_opener(imu.port, imu.baud), backoff_s=backoff_s
        )
        super().__init__(link, clock=clock, stall_s=imu.stall_s)
        self.tag_id = tag_id
        self.offset = imu.heading_offset_deg

    def _parse(self, line: bytes, stamp_ns: int) -> tuple[Topic[Any], Any] | None:
        if not line.strip():
            self.counts["skipped_empty"] += 1
            return None
        reading = parse_line(line)
        self.counts["samples"] += 1
        sample = to_sample(
            reading, stamp_ns=stamp_ns, tag_id=self.tag_id, heading_offset_deg=self.offset
        )
        return IMU, sample
