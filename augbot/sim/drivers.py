"""What steers the simulated robot: the scripted square, or the line-follow PID on the tape."""

from __future__ import annotations

import math

from augbot.core.settings import HolonomicConfig, SquareConfig
from augbot.drive.control import LineFollowPid, MotorPower
from augbot.geometry.angles import wrap_angle
from augbot.sim.sensors import ReflectanceArray

#: Within this distance of a corner the driver stops and turns (m).
ARRIVED_M = 0.005
#: Facing the next corner to within this, with the body at rest, the driver sets off (rad).
ALIGNED_RAD = math.radians(0.2)


def lap_share(
    path: list[tuple[float, float]] | tuple[tuple[float, float], ...],
    target: int,
    x: float,
    y: float,
) -> float:
    """How much of a lap round ``path`` is behind a body at (x, y) heading for corner
    ``target`` (0 to 1): the legs before it, and the part of the current leg covered."""
    points = list(path)
    legs = [math.dist(points[k - 1], points[k]) for k in range(len(points))]
    lap = sum(legs) or 1.0
    leg = legs[target] or 1.0
    covered = min(max(leg - math.dist((x, y), points[target]), 0.0), leg)
    return (sum(legs[:target]) + covered) / lap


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

    def laps_done(self, x: float, y: float) -> float:
        """Laps behind a body at (x, y), with the share of the current one."""
        if self.finished:
            return float(self.lap)
        return self.lap + lap_share(self.path, self.target, x, y)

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


class HolonomicDriver:
    """A walker or a drone going round ``path``: a velocity towards the next corner (slowing into
    the last one of a lap), a heading of its own, a tag height of its own."""

    def __init__(self, config: HolonomicConfig, laps: int) -> None:
        self.config = config
        self.path = config.path
        self.laps = laps
        self.lap = 0
        self.target = 0

    @property
    def finished(self) -> bool:
        """True once every lap has been walked."""
        return self.lap >= self.laps

    def laps_done(self, x: float, y: float) -> float:
        """Laps behind a body at (x, y), with the share of the current one."""
        if self.finished:
            return float(self.lap)
        return self.lap + lap_share(self.path, self.target, x, y)

    def velocity(self, x: float, y: float) -> tuple[float, float]:
        """The wanted world velocity (m/s) at (x, y)."""
        if self.finished:
            return 0.0, 0.0
        tx, ty = self.path[self.target]
        dx, dy = tx - x, ty - y
        distance = math.hypot(dx, dy)
        closing = self.target == len(self.path) - 1
        if distance < (ARRIVED_M * 20 if closing else self.config.corner_m):
            self.target += 1
            if self.target == len(self.path):
                self.target = 0
                self.lap += 1
            return self.velocity(x, y)
        speed = min(self.config.speed_m_s, 2.0 * distance) if closing else self.config.speed_m_s
        return speed * dx / distance, speed * dy / distance

    def heading(self, t: float, vx: float, vy: float, last: float) -> float:
        """The body's heading at time ``t`` s moving at (vx, vy); ``last`` when standing still."""
        c = self.config
        if c.heading == "spin":
            return wrap_angle(c.spin_rad_s * t)
        travel = math.atan2(vy, vx) if math.hypot(vx, vy) > 0.05 else last
        if c.heading == "travel":
            return travel
        sway = math.radians(c.look_deg) * math.sin(math.tau * t / c.look_period_s)
        return wrap_angle(travel + sway)

    def height(self, t: float) -> float | None:
        """The tag's height at time ``t`` s; None when it is the fixed ``tag.height_m``."""
        profile = self.config.height
        if profile is None:
            return None
        low, high, period = profile
        return low + (high - low) * (0.5 - 0.5 * math.cos(math.tau * t / period))
