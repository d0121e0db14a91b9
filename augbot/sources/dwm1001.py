"""The DWM1001 tag as a source: shell mode on a serial link, its lines through the codec.

Shell mode is entered with two ``\\r`` within a second; ``lec``, ``les`` and ``lep`` then stream
one line per epoch (10 Hz). The same command again stops the stream (a bare ``\\r`` repeats the
last command), so the source notes whether it started the stream and stops it on close, leaving
the module as it found it. Lines are parsed by :mod:`augbot.codecs.dwm1001`.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Mapping
from typing import Any, Self

from augbot.codecs.dwm1001 import Limits, decode
from augbot.core.clock import now_ns
from augbot.core.parts import RunContext
from augbot.core.settings import UwbSerialConfig
from augbot.messages import AnchorRange, Point, UwbFrame
from augbot.sources.serial_link import (
    Opener,
    SerialLineSource,
    SerialLink,
    check_port,
    serial_opener,
)
from augbot.topics import DIAGNOSTICS, UWB, Topic

log = logging.getLogger(__name__)


class Dwm1001Source(SerialLineSource):
    """The DWM1001 tag as a source of :class:`UwbFrame` (and its counters on /diagnostics).

    On every (re)connection: two ``\\r`` paced per byte to enter shell mode; if frames already
    flow, they are used as they are; otherwise the stream command (``lec`` or ``les``) is sent
    and frames must follow. On close, a stream this source started is stopped again.
    """

    topics = (UWB, DIAGNOSTICS)
    kind = "uwb"
    restartable = True

    @classmethod
    def for_run(cls, settings: list[UwbSerialConfig], run: RunContext) -> list[Self]:
        """One source per ``[[uwb]]`` entry that is enabled, each for its own tag; a port that
        can never be a serial device is a :class:`ConfigError` now, naming it."""
        for k, source in enumerate(settings):
            if source.enabled:
                check_port(source.port, "uwb.port" if len(settings) == 1 else f"uwb.{k}.port")
        placed = {a.id: Point(*a.position) for a in run.config.anchors}
        sources = [
            cls(
                source,
                tag_id=source.tag_id or run.tag_id,
                positions=placed if source.anchor_positions == "config" else None,
            )
            for source in settings
            if source.enabled
        ]
        if len(settings) > 1:
            for made in sources:
                made.label = f"uwb {made.tag_id}"
        return sources

    def __init__(
        self,
        settings: UwbSerialConfig,
        *,
        tag_id: str = "tag0",
        opener: Opener | None = None,
        clock: Callable[[], int] = now_ns,
        backoff_s: tuple[float, float] = (0.2, 5.0),
        pace_s: float = 0.01,
        settle_s: float = 0.5,
        confirm_s: float = 2.0,
        positions: Mapping[str, Point] | None = None,
    ) -> None:
        uwb = settings
        link = SerialLink(
            f"uwb {uwb.port}", opener or serial_opener(uwb.port, uwb.baud), backoff_s=backoff_s
        )
        super().__init__(link, clock=clock, stall_s=uwb.stall_s)
        self.port = uwb.port
        self.command = uwb.stream.encode()
        self.tag_id = tag_id
        self.limits = Limits(settings.max_range_m, settings.max_coordinate_m)
        self._pace = pace_s
        self._settle = settle_s
        self._confirm = confirm_s
        self._started_stream = False
        #: With ``uwb.anchor_positions = "config"``: each anchor's position by id.
        self.positions = positions
        self._unknown: set[str] = set()

    def _parse(self, line: bytes, stamp_ns: int) -> tuple[Topic[Any], Any] | None:
        frame = decode(line, stamp_ns, self.tag_id, self.counts, self.limits)
        if frame is None:
            return None
        if self.positions is not None:
            frame = self._placed(frame, self.positions)
        return UWB, frame

    def _placed(self, frame: UwbFrame, positions: Mapping[str, Point]) -> UwbFrame:
        """``frame`` with each anchor where the config has it."""
        ranges = []
        for r in frame.ranges:
            known = positions.get(r.anchor_id)
            if known is None:
                self.counts["anchor_not_in_config"] += 1
                if r.anchor_id not in self._unknown:
                    self._unknown.add(r.anchor_id)
                    log.warning(
                        "uwb: anchor %s is not in the config's [[anchors]] "
                        "(uwb.anchor_positions = 'config'): its position is the module's, %s",
                        r.anchor_id, r.position,
                    )  # fmt: skip
                ranges.append(r)
            else:
                ranges.append(AnchorRange(r.anchor_id, known, r.range_m, r.quality))
        return UwbFrame(frame.stamp_ns, frame.tag_id, tuple(ranges), frame.firmware)

    async def _start(self) -> None:
        """Shell mode, then the stream, unless it is already running."""
        self._started_stream = False
        await self.link.write(b"\r\r", pace_s=self._pace)
        if await self._frames_within(self._settle):
            log.info("uwb: frames already flowing on %s", self.port)
            return
        for attempt in (1, 2):
            await self.link.write(self.command + b"\r", pace_s=self._pace)
            if await self._frames_within(self._confirm):
                self._started_stream = True
                log.info("uwb: %s stream started on %s", self.command.decode(), self.port)
                return
            # the command toggles: a module that was streaming unseen is now stopped; once more
            log.warning("uwb: no frames after %s (attempt %d)", self.command.decode(), attempt)
        log.warning("uwb: %s sends no frames; listening anyway", self.port)

    async def _frames_within(self, seconds: float) -> bool:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + seconds
        while (left := deadline - loop.time()) > 0:
            line = await self.link.readline(wait_s=left)
            if line is not None and self._take(line) is UWB:
                return True
        return False

    async def _stop(self) -> None:
        if self._started_stream:
            await self.link.write(self.command + b"\r", pace_s=self._pace)
            self._started_stream = False
