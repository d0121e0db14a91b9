"""The line-follow PID driving the AlphaBot2's motors, and its watchdog.

The loop reads the reflectance array every ``drive.loop_ms``, runs the shared
:class:`~augbot.drive.control.LineFollowPid` and sets the motors. The motors stop when every
sensor reads dark (lifted, off the floor; the PID says so), when no reading was taken for
``drive.watchdog_ms`` (the watchdog, a task of its own), on any error, and on shutdown: the
node is cancelled first when the process stops, and stopping the motors is the first thing its
cleanup does.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Self

from augbot.core.bus import Publisher, Subscription
from augbot.core.parts import RunContext
from augbot.core.settings import DriveConfig
from augbot.drive.alphabot2 import AlphaBot2, robot_of
from augbot.drive.control import STOP, LineFollowPid, MotorPower
from augbot.sinks import Sink

log = logging.getLogger(__name__)


class LineFollower(Sink):
    """Calibrate, wait for the button, then follow the line until cancelled.

    A sink of no topic: it drives hardware from hardware, and it is cancelled with the sources
    when the run stops, so the motors stop before anything else.
    """

    stops_with_sources = True

    @classmethod
    def for_run(cls, settings: DriveConfig, run: RunContext) -> list[Self]:
        """The AlphaBot2's drive, when ``drive.enabled`` (robot mode)."""
        return [cls(settings, robot_of(run))] if settings.enabled else []

    def __init__(
        self,
        settings: DriveConfig,
        robot: AlphaBot2,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        drive = settings
        self.drive = drive
        self.robot = robot
        self.pid = LineFollowPid(drive.kp, drive.ki, drive.kd, drive.max_power)
        self.period_s = drive.loop_ms / 1000
        self.watchdog_s = drive.watchdog_ms / 1000
        self._clock = clock
        self._sleep = sleep
        self._last_reading = clock()
        #: Times the watchdog stopped the motors.
        self.watchdog_stops = 0
        self.loops = 0

    async def aclose(self) -> None:
        """Nothing to release: :meth:`run` stops the motors however it ends, and the robot is
        closed (motors off, pins released) once the whole run is over."""

    async def run(
        self, subscription: Subscription | None = None, publisher: Publisher | None = None
    ) -> None:
        """The whole drive: calibration, the button, the loop; motors off however it ends."""
        watchdog = asyncio.create_task(self._watchdog(), name="drive:watchdog")
        try:
            if self.drive.calibrate:
                await self.calibrate()
            if self.drive.wait_for_button:
                log.info("drive: calibrated; press the joystick button to start")
                while not self.robot.button.is_pressed:
                    self._last_reading = self._clock()  # waiting is not a stall
                    await self._sleep(0.02)
            log.info("drive: following the line")
            await self._follow()
        finally:
            self.robot.motors.stop()
            watchdog.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watchdog

    async def calibrate(self) -> None:
        """Turn right, left, right on the spot, widening each sensor's min/max."""
        power = self.drive.calibration_power
        quarter = self.drive.calibration_s / 4
        for left, right, seconds in ((power, -power, quarter), (-power, power, 2 * quarter),
                                     (power, -power, quarter)):  # fmt: skip
            self.robot.motors.set(MotorPower(left, right))
            end = self._clock() + seconds
            while self._clock() < end:
                self.robot.line.calibrate_step()
                self._last_reading = self._clock()
                await self._sleep(self.period_s)
        self.robot.motors.stop()
        log.info(
            "drive: reflectance calibrated, min %s max %s",
            self.robot.line.minimum,
            self.robot.line.maximum,
        )

    async def _follow(self) -> None:
        while True:
            values = self.robot.line.read()
            self._last_reading = self._clock()
            power = self.pid.update(values)
            if power == STOP and self.robot.motors.power != STOP:
                log.warning("drive: every sensor dark (lifted or off the floor); motors stopped")
            self.robot.motors.set(power)
            self.loops += 1
            await self._sleep(self.period_s)

    async def _watchdog(self) -> None:
        while True:
            await self._sleep(self.watchdog_s / 4)
            if self._clock() - self._last_reading > self.watchdog_s:
                if self.robot.motors.power != STOP:
                    self.watchdog_stops += 1
                    log.error(
                        "drive: no line reading for %.0f ms; motors stopped", self.watchdog_s * 1000
                    )
                self.robot.motors.stop()
