"""The simulated world: a pymunk robot in a room of anchors, obstacles and control points.

The world advances in fixed physics steps of integer nanoseconds, so simulated time never drifts
and a seed plus a config reproduce every message exactly. :meth:`World.step` returns the messages
due at that step, in a fixed order (ground truth, IMU, UWB, control points).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pymunk

from augbot.core.settings import BaseConfig, ObstacleConfig
from augbot.drive.control import LineFollowPid
from augbot.geometry.angles import wrap_angle
from augbot.messages import Anchor, AnchorConfig, GroundTruth, Point, SyncPoint
from augbot.sim.drivers import HolonomicDriver, LineFollowDriver, SquareDriver
from augbot.sim.robot import DiffDriveRobot, HolonomicBody
from augbot.sim.sensors import (
    CARDBOARD,
    UWB_BLOCKER,
    ControlPointSensor,
    ImuModel,
    ReflectanceArray,
    UwbModel,
)
from augbot.sim.track import Track
from augbot.topics import ANCHOR_CONFIG, GROUND_TRUTH, IMU, SYNC_POINT, UWB, Topic

Output = tuple[Topic[Any], Any]
#: A tag and where it is (x, y).
Placed = tuple[str, tuple[float, float]]

__all__ = ["Output", "World", "wrap_angle"]


def add_obstacle(space: pymunk.Space, obstacle: ObstacleConfig) -> pymunk.Shape:
    """A static shape for a wall (two points: a thick segment) or a convex polygon."""
    category = UWB_BLOCKER if obstacle.blocks_uwb else CARDBOARD
    if len(obstacle.points) == 2:
        shape: pymunk.Shape = pymunk.Segment(
            space.static_body, obstacle.points[0], obstacle.points[1], obstacle.thickness_m / 2
        )
    else:
        shape = pymunk.Poly(space.static_body, obstacle.points)
    shape.filter = pymunk.ShapeFilter(categories=category)
    space.add(shape)
    return shape


class World:
    """One robot with a UWB tag and an IMU, driven by the configured controller."""

    def __init__(self, config: BaseConfig, seed: int) -> None:
        sim = config.sim
        self.config = config
        self.tag_id = config.tag.id
        #: The tags the body carries and where (x forward, y left): one at its origin unless
        #: ``body.lever_arms`` places several; with a body, ground truth is the body's too.
        self.tags: dict[str, tuple[float, float]] = dict(config.body.lever_arms) or {
            self.tag_id: (0.0, 0.0)
        }
        self.body_id = config.body.id if config.body.lever_arms else None
        # one stream per sensor, so that adding draws to one never shifts another's
        streams = np.random.SeedSequence(seed).spawn(3)
        self.step_ns = 1_000_000_000 // sim.physics_hz
        self.dt = self.step_ns / 1e9
        self.steps = 0
        self._gt_every = sim.physics_hz // sim.ground_truth_hz
        self._uwb_every = sim.physics_hz // sim.uwb.rate_hz
        self._imu_every = sim.physics_hz // sim.imu.rate_hz

        self.space = pymunk.Space()
        self.obstacles = [add_obstacle(self.space, o) for o in sim.obstacles]
        self.track = Track(sim.track.points) if sim.track.points else None

        self.square: SquareDriver | None = None
        self.follower: LineFollowDriver | None = None
        self.walker: HolonomicDriver | None = None
        if sim.controller == "holonomic":
            x, y = sim.holonomic.start
            first = sim.holonomic.path[0]
            yaw = math.atan2(first[1] - y, first[0] - x)
            self.walker = HolonomicDriver(sim.holonomic, sim.laps)
        elif sim.controller == "line_follow":
            if self.track is None:
                raise ValueError("line_follow needs sim.track.points")
            x, y, yaw = self.track.point_at(sim.track.start_m)
            drive = config.drive
            pid = LineFollowPid(drive.kp, drive.ki, drive.kd, drive.max_power)
            array = ReflectanceArray(
                sim.robot, self.track, sim.track.tape_width_m, np.random.default_rng(streams[2])
            )
            loop_steps = round(drive.loop_ms / 1000 / self.dt)
            self.follower = LineFollowDriver(pid, array, loop_steps)
        else:
            x, y = sim.square.start
            first = sim.square.path[0]
            yaw = math.atan2(first[1] - y, first[0] - x)
            self.square = SquareDriver(sim.square, sim.laps)
        self._place_body(x, y, yaw)

        anchors = [Anchor(a.id, Point(*a.position)) for a in config.anchors]
        self.uwb = UwbModel(
            sim.uwb, anchors, self.space, np.random.default_rng(streams[0]), config.tag.height_m
        )
        self.imu = ImuModel(
            sim.imu, np.random.default_rng(streams[1]), config.imu.heading_offset_deg
        )
        self.control_points = ControlPointSensor(config, self.space, self.track)
        self._check_points = bool(config.control_points)

        self._progress_m = 0.0
        self._track_hint: int | None = None
        self._track_s: float | None = None
        self._laps = sim.laps

    def _place_body(self, x: float, y: float, yaw: float) -> None:
        sim = self.config.sim
        self.robot: DiffDriveRobot | HolonomicBody
        if self.walker is not None:
            yaw = self.walker.heading(0.0, 0.0, 0.0, yaw)
            self.body = HolonomicBody(self.space, sim.robot, (x, y), yaw, sim.holonomic.response_s)
            self.robot = self.body
        else:
            self.wheels = DiffDriveRobot(self.space, sim.robot, (x, y), yaw)
            self.robot = self.wheels

    # -- state ----------------------------------------------------------------------------

    @property
    def time_ns(self) -> int:
        """Simulated time of the current state."""
        return self.steps * self.step_ns

    @property
    def anchors(self) -> tuple[Anchor, ...]:
        """The anchors as they are now."""
        return self.uwb.anchors

    @property
    def laps_done(self) -> float:
        """Laps behind the body so far, with the share of the current one."""
        if self.square is not None or self.walker is not None:
            x, y, _ = self.robot.pose
            driver = self.square if self.square is not None else self.walker
            assert driver is not None
            return driver.laps_done(x, y)
        if self.track is None:
            return 0.0
        return self._progress_m / self.track.length

    @property
    def laps(self) -> int:
        """The laps the run drives."""
        return self._laps

    @property
    def finished(self) -> bool:
        """True once the configured laps are done."""
        if self.square is not None:
            return self.square.finished
        if self.walker is not None:
            return self.walker.finished
        return self.laps_done >= self._laps

    def over(self, end_ns: int | None) -> bool:
        """Whether a run to ``end_ns`` (None: to the laps' end) has no step left."""
        return self.finished or (end_ns is not None and self.time_ns >= end_ns)

    def lateral_deviation(self) -> float:
        """Distance of the robot's centre from the tape (0 without a track)."""
        if self.track is None:
            return 0.0
        x, y, _ = self.robot.pose
        return self.track.distance(x, y)

    # -- inputs ---------------------------------------------------------------------------

    def set_anchors(self, anchors: Sequence[Anchor]) -> AnchorConfig:
        """Move, add or remove anchors from now on; the new layout, stamped now."""
        self.uwb.set_anchors(anchors)
        return AnchorConfig(self.time_ns, self.uwb.anchors)

    # -- stepping -------------------------------------------------------------------------

    def start(self) -> list[Output]:
        """Messages describing the world at time zero (the anchor layout, the first pose)."""
        x, y, yaw = self.robot.pose
        z = None if self.walker is None else self.walker.height(0.0)
        truths = self._truths(x, y, yaw, z, self._placed(x, y, yaw))
        return [
            (ANCHOR_CONFIG, AnchorConfig(0, self.uwb.anchors)),
            *((GROUND_TRUTH, truth) for truth in truths),
        ]

    def step(self) -> list[Output]:
        """Advance one physics step and return the messages due at the new time."""
        robot = self.robot
        x, y, yaw = robot.pose
        z: float | None = None
        if self.walker is not None:
            self.body.push(*self.walker.velocity(x, y))
        else:
            wheels = self.wheels
            if self.square is not None:
                linear, angular = self.square.command(x, y, yaw, wheels.body.angular_velocity)
                wheels.set_velocity(linear, angular)
            elif self.follower is not None:
                wheels.set_power(self.follower.command(self.steps, x, y, yaw))
            wheels.apply_wheel_forces()
        self.space.step(self.dt)
        self.steps += 1
        if self.walker is not None:
            t = self.steps * self.dt
            vx, vy = self.body.body.velocity
            self.body.face(self.walker.heading(t, vx, vy, yaw))
            z = self.walker.height(t)
        x, y, yaw = robot.pose
        self._track_progress(x, y)

        out: list[Output] = []
        n = self.steps
        now = self.time_ns
        placed = self._placed(x, y, yaw)  # the tags where they are now: truth and ranges alike
        if n % self._gt_every == 0:
            out.extend((GROUND_TRUTH, truth) for truth in self._truths(x, y, yaw, z, placed))
        if n % self._imu_every == 0:
            period = self.dt * self._imu_every
            velocity = tuple(robot.body.velocity)
            out.append(
                (
                    IMU,
                    self.imu.sample(now, self.tag_id, yaw, (velocity[0], velocity[1]), period),
                )
            )
        if n % self._uwb_every == 0:
            for tag, (tx, ty) in placed:
                out.append((UWB, self.uwb.frame(now, tag, tx, ty, z)))
        seen = self.control_points.check(now, x, y, yaw) if self._check_points else None
        if seen is not None:
            index, name, since = seen
            out.append((SYNC_POINT, SyncPoint(now, self.tag_id, index, name, since)))
        return out

    def _track_progress(self, x: float, y: float) -> None:
        if self.track is None or self.square is not None:
            return
        segment, _, s = self.track.nearest(x, y, self._track_hint)
        self._track_hint = segment
        if self._track_s is not None:
            delta = s - self._track_s
            half = self.track.length / 2
            if delta > half:
                delta -= self.track.length
            elif delta < -half:
                delta += self.track.length
            self._progress_m += delta
        self._track_s = s

    def _placed(self, x: float, y: float, yaw: float) -> list[Placed]:
        """Each tag with where it is when the body is at (x, y, yaw)."""
        c, s = math.cos(yaw), math.sin(yaw)
        return [
            (tag, (x + c * ax - s * ay, y + s * ax + c * ay)) for tag, (ax, ay) in self.tags.items()
        ]

    def _truths(
        self, x: float, y: float, yaw: float, z: float | None, placed: list[Placed]
    ) -> list[GroundTruth]:
        """The true pose of the body (with several tags) and of each tag, ``placed``."""
        now, heading = self.time_ns, wrap_angle(yaw)
        body = self.body_id
        truths = [] if body is None else [GroundTruth(now, body, x, y, heading, z=z)]
        truths += [GroundTruth(now, tag, tx, ty, heading, z=z) for tag, (tx, ty) in placed]
        return truths
