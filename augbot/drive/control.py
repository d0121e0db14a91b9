"""Line following: the AlphaBot2's PID on the 5-sensor reflectance array, for robot and simulator.

The reflectance array reports one value per sensor, 0 (white floor) .. 1000 (black tape), after
min/max calibration. :func:`line_position` turns them into the line's position under the array,
0 (under the leftmost sensor) .. 4000 (rightmost), 2000 centred, as the AlphaBot2's ``TRSensors``
library does. :class:`LineFollowPid` turns positions into left/right motor powers, as the
original's line-follow loop did, so the same code drives the real and the simulated robot.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

SENSORS = 5
CENTRE = 2000
#: A sensor reading above this counts as "on the line" when deciding whether the line is seen.
ON_LINE = 200
#: Readings below this are ignored in the weighted average (noise on the white floor).
NOISE_FLOOR = 50
#: Every sensor above this: the robot is lifted or the array sees no floor; stop the motors.
ALL_DARK = 900


def line_position(values: Sequence[float], last: float) -> float:
    """The line's position 0..4000 under the array; when no sensor sees it, the side it was last.

    ``last`` is the previous position: a line lost to the left reads 0, to the right 4000.
    """
    weighted = total = 0.0
    seen = False
    for index, value in enumerate(values):
        if value > ON_LINE:
            seen = True
        if value > NOISE_FLOOR:
            weighted += value * index * 1000
            total += value
    if not seen or total == 0:
        return 0.0 if last < CENTRE else float((SENSORS - 1) * 1000)
    return weighted / total


def all_dark(values: Sequence[float]) -> bool:
    """True when every sensor reads above :data:`ALL_DARK` (lifted, or off the floor)."""
    return all(value > ALL_DARK for value in values)


@dataclass(frozen=True, slots=True)
class MotorPower:
    """Left and right motor power, 0..100 (the motor driver's PWM duty cycle)."""

    left: float
    right: float


STOP = MotorPower(0.0, 0.0)


class LineFollowPid:
    """The original's line-follow PID: steer by slowing the wheel on the side of the line.

    ``power_difference = kp*error + ki*Σerror + kd*Δerror``, clamped to ±``max_power``, with
    ``error = position - 2000``; a negative difference slows the left motor, a positive one the
    right, the other stays at ``max_power``. Every sensor dark (:func:`all_dark`) stops both.
    """

    def __init__(self, kp: float, ki: float, kd: float, max_power: float) -> None:
        self.kp = kp
        self.ki = ki
        self.kd = kd
        self.max_power = max_power
        self.position = float(CENTRE)
        self._integral = 0.0
        self._last_error = 0.0

    def reset(self) -> None:
        """Forget the integral and the last error (after a stop or a restart)."""
        self._integral = 0.0
        self._last_error = 0.0
        self.position = float(CENTRE)

    def update(self, values: Sequence[float]) -> MotorPower:
        """Motor powers for one loop, from the calibrated sensor readings."""
        if len(values) != SENSORS:
            raise ValueError(f"expected {SENSORS} reflectance readings, got {len(values)}")
        if all_dark(values):
            return STOP
        self.position = line_position(values, self.position)
        error = self.position - CENTRE
        self._integral += error
        derivative = error - self._last_error
        self._last_error = error
        difference = self.kp * error + self.ki * self._integral + self.kd * derivative
        top = self.max_power
        difference = max(-top, min(top, difference))
        if difference < 0:
            return MotorPower(top + difference, top)
        return MotorPower(top, top - difference)
