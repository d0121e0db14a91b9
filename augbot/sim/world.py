"""The simulated world: a pymunk robot body driven around a path, and the sensors that watch it.

The world advances in fixed physics steps of integer nanoseconds, so simulated time never drifts
and a seed plus a config reproduce every message exactly. :meth:`World.step` returns the messages
due at that step, in a fixed order (ground truth, IMU, UWB, control points).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pymunk

from augbot import bus
from augbot.bus import Topic
from augbot.config import Config
from augbot.messages import (
    Anchor,
    AnchorConfig,
    AnchorRange,
    GroundTruth,
    ImuSample,
    Point,
    Quaternion,
    SyncPoint,
    UwbFrame,
    Vector3,
)

STANDARD_GRAVITY = 9.80665
ROBOT_RADIUS_M = 0.11  # the AlphaBot2 chassis is about 22 cm across
ROBOT_MASS_KG = 0.9

Output = tuple[Topic[Any], Any]


def wrap_angle(angle: float) -> float:
    """``angle`` wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def yaw_quaternion(yaw: float) -> Quaternion:
    """The unit quaternion of a rotation by ``yaw`` about +z."""
    return Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class PathDriver:
    """The original's scripted driving: turn on the spot to face the next corner, drive to it.

    Commands are chosen so that the body lands on each corner and heading exactly, which keeps the
    scripted path identical lap after lap.
    """

    def __init__(self, path: list[tuple[float, float]], laps: int, speed: float, turn_rate: float):
        self.path = path
        self.laps = laps
        self.speed = speed
        self.turn_rate = turn_rate
        self.lap = 0
        self.target = 0
        self.turning = True

    @property
    def finished(self) -> bool:
        """True once every lap has been driven."""
        return self.lap >= self.laps

    def command(self, x: float, y: float, yaw: float, dt: float) -> tuple[float, float]:
        """Linear and angular velocity for the next step of length ``dt``."""
        if self.finished:
            return 0.0, 0.0
        tx, ty = self.path[self.target]
        dx, dy = tx - x, ty - y
        distance = math.hypot(dx, dy)
        if distance < 1e-6:
            self._next_corner()
            return 0.0, 0.0
        error = wrap_angle(math.atan2(dy, dx) - yaw)
        if self.turning:
            if abs(error) < 1e-9:
                self.turning = False
            else:
                return 0.0, max(-self.turn_rate, min(self.turn_rate, error / dt))
        linear = min(self.speed, distance / dt)
        angular = max(-self.turn_rate, min(self.turn_rate, 5.0 * error))
        return linear, angular

    def _next_corner(self) -> None:
        self.turning = True
        self.target += 1
        if self.target == len(self.path):
            self.target = 0
            self.lap += 1


class World:
    """One robot with a UWB tag and an IMU in a room of anchors and control points."""

    def __init__(self, config: Config, seed: int) -> None:
        sim = config.sim
        self.config = config
        self.tag_id = config.tag.id
        self.tag_height = config.tag.height_m
        self.rng = np.random.default_rng(seed)
        self.step_ns = 1_000_000_000 // sim.physics_hz
        self.dt = self.step_ns / 1e9
        self.steps = 0
        self._gt_every = sim.physics_hz // sim.ground_truth_hz
        self._uwb_every = sim.physics_hz // sim.uwb.rate_hz
        self._imu_every = sim.physics_hz // sim.imu.rate_hz
        self.anchors = tuple(Anchor(spec.id, Point(*spec.position)) for spec in config.anchors)
        self.driver = PathDriver(sim.path, sim.laps, sim.speed_m_s, sim.turn_rate_rad_s)

        self.space = pymunk.Space()
        moment = pymunk.moment_for_circle(ROBOT_MASS_KG, 0, ROBOT_RADIUS_M)
        self.body = pymunk.Body(ROBOT_MASS_KG, moment)
        self.body.position = sim.start
        first = sim.path[0]
        self.body.angle = math.atan2(first[1] - sim.start[1], first[0] - sim.start[0])
        self.space.add(self.body, pymunk.Circle(self.body, ROBOT_RADIUS_M))
        self._last_velocity = (0.0, 0.0)

        self._control_points = [(cp.name, cp.position) for cp in config.control_points]
        self._reach = sim.control_point_reach_m
        self._inside: set[int] = set()
        self._last_sync_ns: int | None = None

    @property
    def time_ns(self) -> int:
        """Simulated time of the current state."""
        return self.steps * self.step_ns

    @property
    def finished(self) -> bool:
        """True once the driver has completed its laps."""
        return self.driver.finished

    def start(self) -> list[Output]:
        """Messages describing the world at time zero (the anchor layout, the first pose)."""
        return [
            (bus.ANCHOR_CONFIG, AnchorConfig(0, self.anchors)),
            (bus.GROUND_TRUTH, self._ground_truth()),
        ]

    def step(self) -> list[Output]:
        """Advance one physics step and return the messages due at the new time."""
        body = self.body
        x, y = body.position
        yaw = body.angle
        linear, angular = self.driver.command(x, y, yaw, self.dt)
        body.velocity = (linear * math.cos(yaw), linear * math.sin(yaw))
        body.angular_velocity = angular
        self.space.step(self.dt)
        self.steps += 1

        out: list[Output] = []
        n = self.steps
        if n % self._gt_every == 0:
            out.append((bus.GROUND_TRUTH, self._ground_truth()))
        if n % self._imu_every == 0:
            out.append((bus.IMU, self._imu()))
        if n % self._uwb_every == 0:
            out.append((bus.UWB, self._uwb()))
        sync = self._control_point()
        if sync is not None:
            out.append((bus.SYNC_POINT, sync))
        return out

    def _ground_truth(self) -> GroundTruth:
        x, y = self.body.position
        return GroundTruth(self.time_ns, self.tag_id, x, y, wrap_angle(self.body.angle))

    def _imu(self) -> ImuSample:
        imu = self.config.sim.imu
        body = self.body
        yaw = body.angle
        vx, vy = body.velocity
        dt = self.dt * self._imu_every
        ax = (vx - self._last_velocity[0]) / dt
        ay = (vy - self._last_velocity[1]) / dt
        self._last_velocity = (vx, vy)
        cos_y, sin_y = math.cos(yaw), math.sin(yaw)
        forward = cos_y * ax + sin_y * ay
        left = -sin_y * ax + cos_y * ay
        noise = self.rng.normal(0.0, 1.0, 4).tolist()
        heading = yaw + math.radians(imu.heading_noise_std_deg) * noise[0]
        accel = Vector3(
            forward + imu.accel_noise_std * noise[1],
            left + imu.accel_noise_std * noise[2],
            STANDARD_GRAVITY + imu.accel_noise_std * noise[3],
        )
        return ImuSample(
            self.time_ns,
            self.tag_id,
            yaw_quaternion(wrap_angle(heading)),
            Vector3(0.0, 0.0, 0.0),  # the micro:bit has no gyroscope
            accel,
        )

    def _uwb(self) -> UwbFrame:
        uwb = self.config.sim.uwb
        x, y = self.body.position
        z = self.tag_height
        noise = self.rng.normal(uwb.noise_mean, uwb.noise_std, len(self.anchors)).tolist()
        ranges = tuple(
            AnchorRange(
                anchor.anchor_id,
                anchor.position,
                math.sqrt(
                    (anchor.position.x - x) ** 2
                    + (anchor.position.y - y) ** 2
                    + (anchor.position.z - z) ** 2
                )
                + error,
            )
            for anchor, error in zip(self.anchors, noise, strict=True)
        )
        return UwbFrame(self.time_ns, self.tag_id, ranges)

    def _control_point(self) -> SyncPoint | None:
        x, y = self.body.position
        for index, (name, (cx, cy)) in enumerate(self._control_points):
            distance = math.hypot(cx - x, cy - y)
            if index in self._inside:
                if distance > 2 * self._reach:
                    self._inside.discard(index)
                continue
            if distance <= self._reach:
                self._inside.add(index)
                now = self.time_ns
                since = None if self._last_sync_ns is None else (now - self._last_sync_ns) / 1e9
                self._last_sync_ns = now
                return SyncPoint(now, self.tag_id, index, name, since)
        return None
