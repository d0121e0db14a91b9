"""What steers the simulated robot: the scripted square, or the line-follow PID on the tape."""

from __future__ import annotations

import math

from augbot.config import SquareConfig
from augbot.drive.control import LineFollowPid, MotorPower
from augbot.geometry.angles import wrap_angle
from augbot.sim.sensors import ReflectanceArray

#: Within this distance of a corner the driver stops and turns (m).
ARRIVED_M = 0.005
#: Facing the next corner to within this, with the body at rest, the driver sets off (rad).
ALIGNED_RAD = math.radians(0.2)


class SquareDriver:
    """The original's scripted driving: turn on the spot to face the next corner, drive to it.

    Velocity commands (the Gazebo ``Twist``): drive at the set speed, slowing into each corner,
    steering back onto the bearing of the corner; at the corner stop, turn, set off again.
    """

    def __init__(self, config: SquareConfig, laps: int) -> None:
        self.path = config.path
        self.laps = laps
        self.speed = config.speed_m_s
        self.turn_rate = config.turn_rate_rad_s
        self.lap = 0
        self.target = 0
        self.turning = True

    @property
    def finished(self) -> bool:
        """True once every lap has been driven."""
        return self.lap >= self.laps

    def command(self, x: float, y: float, yaw: float, spin: float) -> tuple[float, float]:
        """(linear m/s, angular rad/s) for a body at (x, y, yaw) turning at ``spin`` rad/s."""
        if self.finished:
            return 0.0, 0.0
        tx, ty = self.path[self.target]
        dx, dy = tx - x, ty - y
        distance = math.hypot(dx, dy)
        if self.turning:
            error = wrap_angle(math.atan2(dy, dx) - yaw)
            if abs(error) >= ALIGNED_RAD or abs(spin) >= 0.05:
                return 0.0, max(-self.turn_rate, min(self.turn_rate, 4.0 * error))
            self.turning = False
        if distance < ARRIVED_M:
            self._next_corner()
            return 0.0, 0.0
        error = wrap_angle(math.atan2(dy, dx) - yaw) if distance > 0.05 else 0.0
        linear = min(self.speed, 3.0 * distance)
        angular = max(-self.turn_rate, min(self.turn_rate, 4.0 * error))
        return linear, angular

    def _next_corner(self) -> None:
        self.turning = True
        self.target += 1
        if self.target == len(self.path):
            self.target = 0
            self.lap += 1


class LineFollowDriver:
    """The robot mode's PID on the simulated reflectance array, every ``loop_steps`` steps."""

    def __init__(self, pid: LineFollowPid, array: ReflectanceArray, loop_steps: int) -> None:
        self.pid = pid
        self.array = array
        self.loop_steps = loop_steps
        self.power = MotorPower(0.0, 0.0)
        self.last_values: list[float] = []

    def command(self, step: int, x: float, y: float, yaw: float) -> MotorPower:
        """Motor powers for physics step ``step``; the PID runs on its own loop period."""
        if step % self.loop_steps == 0:
            self.last_values = self.array.read(x, y, yaw)
            self.power = self.pid.update(self.last_values)
        return self.power
