"""Control points on the robot: the IR obstacle sensors see a cardboard box beside the line.

Each first sight after the hold-off (the original waited 5 s) is a ``SyncPoint``: the next
control point of the configured sequence, the time since the previous one, and a beep.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, Self

from augbot.core.clock import now_ns
from augbot.core.parts import RunContext
from augbot.core.settings import DriveConfig
from augbot.drive.alphabot2 import AlphaBot2, robot_of
from augbot.messages import SyncPoint
from augbot.sources import Source
from augbot.topics import SYNC_POINT, Topic

log = logging.getLogger(__name__)

POLL_S = 0.01


class ControlPointSource(Source):
    """Polls the obstacle sensors; yields a :class:`SyncPoint` per control point passed."""

    topics = (SYNC_POINT,)

    @classmethod
    def for_run(cls, settings: DriveConfig, run: RunContext) -> list[Self]:
        """The robot's obstacle sensors, when it drives (``drive.enabled``)."""
        if not settings.enabled:
            return []
        return [cls(settings, robot_of(run), points=list(run.control_points), tag_id=run.tag_id)]

    def __init__(
        self,
        settings: DriveConfig,
        robot: AlphaBot2,
        *,
        points: Sequence[str],
        tag_id: str = "tag0",
        clock: Callable[[], int] = now_ns,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        self.robot = robot
        self.tag_id = tag_id
        self.points = list(points)
        self.holdoff_ns = round(settings.control_point_holdoff_s * 1e9)
        self.beep_s = settings.beep_s
        self._clock = clock
        self._sleep = sleep
        self._seen_before = False
        self._last_ns: int | None = None
        self._passes = 0
        self._closed = False

    async def aclose(self) -> None:
        """Stop polling; the buzzer is left off. Idempotent."""
        self._closed = True
        if not self.robot.buzzer.closed:
            self.robot.buzzer.off()

    async def __anext__(self) -> tuple[Topic[Any], Any]:
        while not self._closed:
            seen = self.robot.obstacle
            fresh = seen and not self._seen_before
            self._seen_before = seen
            now = self._clock()
            if (
                fresh
                and self.points
                and (self._last_ns is None or now - self._last_ns >= self.holdoff_ns)
            ):
                index = self._passes % len(self.points)
                since = None if self._last_ns is None else (now - self._last_ns) / 1e9
                self._last_ns = now
                self._passes += 1
                self._beep()
                log.info("control point %s", self.points[index])
                return SYNC_POINT, SyncPoint(now, self.tag_id, index, self.points[index], since)
            await self._sleep(POLL_S)
        raise StopAsyncIteration

    def _beep(self) -> None:
        buzzer = self.robot.buzzer
        buzzer.on()
        asyncio.get_running_loop().call_later(
            self.beep_s, lambda: None if buzzer.closed else buzzer.off()
        )
