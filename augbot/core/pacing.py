"""Pacing of message streams by their stamps: real time, N times real time, or as fast as possible.

A :class:`Pacer` maps message stamps to wall-clock deadlines. The clock and the sleep function are
injected, so tests run paced streams at full speed without patching ``time``.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable

from augbot.errors import ConfigError

Clock = Callable[[], float]
Sleep = Callable[[float], Awaitable[None]]

#: How many messages an unpaced (``max``) stream may pass before it lets other tasks run.
YIELD_EVERY = 256


def parse_speed(text: str) -> float:
    """``"max"`` → infinity; otherwise a positive real-time factor (``"1"``, ``"0.5"``, ``"5"``)."""
    if text.strip().lower() == "max":
        return math.inf
    try:
        speed = float(text)
    except ValueError:
        speed = math.nan
    if not math.isfinite(speed) or speed <= 0:
        raise ConfigError(f"--speed {text!r}: expected a positive number or 'max'")
    return speed


class Pacer:
    """Waits until the wall clock reaches each stamp, scaled by ``speed`` (``inf`` = no waiting)."""

    def __init__(
        self, speed: float, *, clock: Clock = time.monotonic, sleep: Sleep = asyncio.sleep
    ) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.speed = speed
        self._clock = clock
        self._sleep = sleep
        self._origin: tuple[int, float] | None = None
        self._since_yield = 0

    async def wait_until(self, stamp_ns: int) -> None:
        """Return when the message stamped ``stamp_ns`` is due."""
        if math.isinf(self.speed):
            self._since_yield += 1
            if self._since_yield >= YIELD_EVERY:
                self._since_yield = 0
                await self._sleep(0)
            return
        if self._origin is None:
            self._origin = (stamp_ns, self._clock())
        first_stamp, first_wall = self._origin
        due = first_wall + (stamp_ns - first_stamp) / 1e9 / self.speed
        delay = due - self._clock()
        if delay > 0:
            await self._sleep(delay)
