"""The simulated AlphaBot2: a pymunk body pushed by two wheels, with motor lag and no side slip.

Each wheel drives the body towards its target ground speed with a force proportional to the
speed error (traction and motor lag in one time constant), and resists sideways motion (the tyres'
grip). Targets come from motor powers (what the real motor driver takes), or from a body velocity
command (the original's Gazebo ``Twist``).
"""

from __future__ import annotations

import math

import pymunk

from augbot.core.settings import RobotModelConfig
from augbot.drive.control import MotorPower
from augbot.messages import VelocityCommand

#: Sideways grip: a wheel's lateral slip decays with this time constant (s).
LATERAL_TIME_CONSTANT_S = 0.01
ROBOT_CATEGORY = 0b1


class DiffDriveRobot:
    """A two-wheeled robot body in ``space``; call :meth:`apply_wheel_forces` before each step."""

    def __init__(
        self,
        space: pymunk.Space,
        model: RobotModelConfig,
        position: tuple[float, float],
        yaw: float,
    ) -> None:
        self.model = model
        moment = pymunk.moment_for_circle(model.mass_kg, 0, model.radius_m)
        self.body = pymunk.Body(model.mass_kg, moment)
        self.body.position = position
        self.body.angle = yaw
        shape = pymunk.Circle(self.body, model.radius_m)
        shape.filter = pymunk.ShapeFilter(categories=ROBOT_CATEGORY)
        shape.friction = 0.5
        space.add(self.body, shape)
        self.shape = shape
        self.half_track = model.wheel_track_m / 2
        self._traction = model.mass_kg / (2 * model.motor_time_constant_s)
        self._grip = model.mass_kg / (2 * max(LATERAL_TIME_CONSTANT_S, 1e-3))
        self.left_target = 0.0
        self.right_target = 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) of the axle centre; yaw is not wrapped."""
        x, y = self.body.position
        return x, y, self.body.angle

    def set_power(self, power: MotorPower) -> None:
        """Motor powers −100..100, as the AlphaBot2's motor driver takes them."""
        top = self.model.max_wheel_speed_m_s
        self.left_target = max(-100.0, min(100.0, power.left)) / 100 * top
        self.right_target = max(-100.0, min(100.0, power.right)) / 100 * top

    def set_velocity(self, linear: float, angular: float) -> None:
        """A body velocity command (m/s, rad/s), turned into wheel speeds."""
        self.left_target = linear - angular * self.half_track
        self.right_target = linear + angular * self.half_track

    def command(self, twist: VelocityCommand) -> None:
        """Follow a :class:`~augbot.messages.VelocityCommand`."""
        self.set_velocity(twist.linear_m_s, twist.angular_rad_s)

    def apply_wheel_forces(self) -> None:
        """Push the body from each wheel's contact point towards that wheel's target speed.

        The two wheel forces are summed into one force and one torque about the centre (the
        wheels sit on the axle, so a wheel at lateral offset ``±h`` moves at ``v ∓ ω·h`` forward
        and at the body's own sideways speed).
        """
        body = self.body
        yaw = body.angle
        fx, fy = math.cos(yaw), math.sin(yaw)
        vx, vy = body.velocity
        forward_speed = vx * fx + vy * fy
        side_speed = -vx * fy + vy * fx
        spin = body.angular_velocity
        h = self.half_track
        left = self._traction * (self.left_target - (forward_speed - spin * h))
        right = self._traction * (self.right_target - (forward_speed + spin * h))
        forward = left + right
        sideways = -2.0 * self._grip * side_speed
        body.force = (forward * fx - sideways * fy, forward * fy + sideways * fx)
        # left wheel at +h (body left), right at -h: torque = h·(right - left)
        body.torque = h * (right - left)


class HolonomicBody:
    """A body pushed towards a wanted world velocity (a walker's legs, a drone's rotors); its
    heading is set, not steered."""

    def __init__(
        self,
        space: pymunk.Space,
        model: RobotModelConfig,
        position: tuple[float, float],
        heading: float,
        response_s: float,
    ) -> None:
        moment = pymunk.moment_for_circle(model.mass_kg, 0, model.radius_m)
        self.body = pymunk.Body(model.mass_kg, moment)
        self.body.position = position
        self.body.angle = heading
        shape = pymunk.Circle(self.body, model.radius_m)
        shape.filter = pymunk.ShapeFilter(categories=ROBOT_CATEGORY)
        space.add(self.body, shape)
        self.shape = shape
        self._gain = model.mass_kg / response_s

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, heading)."""
        x, y = self.body.position
        return x, y, self.body.angle

    def push(self, vx: float, vy: float) -> None:
        """Force towards the wanted velocity for the next step."""
        bx, by = self.body.velocity
        self.body.force = (self._gain * (vx - bx), self._gain * (vy - by))

    def face(self, heading: float) -> None:
        """Turn the body to ``heading`` (its angular velocity is not simulated)."""
        self.body.angle = heading
        self.body.angular_velocity = 0.0
