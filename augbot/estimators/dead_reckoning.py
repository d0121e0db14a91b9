"""Dead reckoning from the IMU alone, as the original compared it with UWB.

* ``dead_reckoning``: a constant speed along the IMU heading, integrated between IMU samples.
* ``dead_reckoning_sp``: the same, reset to a known position each time the configured control
  point is passed (a ``SyncPoint`` of that name).
* ``dead_reckoning_acc``: the IMU's horizontal accelerations, turned into the room frame by the
  heading and integrated twice (the vertical axis, which carries gravity, is left out).

Integration runs at every IMU sample; estimates are published at ``publish_hz`` on a grid of
message time, so the output depends only on the data (the original published on a wall-clock
timer, which is why its replays drifted from its live runs).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import ClassVar, Self

from pydantic import model_validator

from augbot.core.settings import XY, BaseConfig, EstimatorSettings, NonNegative, PositiveFloat
from augbot.errors import ConfigError
from augbot.estimators import Common, Estimator, time_break
from augbot.geometry.angles import yaw_of
from augbot.messages import Estimate, ImuSample, Message, Point, SyncPoint
from augbot.topics import IMU, SYNC_POINT, Topic

_NOTHING: list[Estimate] = []  # shared, never appended to


class DeadReckoningBaseConfig(EstimatorSettings):
    """A dead reckoning: it knows where it starts only when told, so it runs only when told.

    ``enabled`` left unset means "on when ``start`` (and ``speed_m_s``, where the estimator has
    one) is configured"; ``enabled = true`` without them is a config error. A simulation of the
    square (``sim.controller = "square"``) configures them from its own ``sim.square`` (its speed
    and start), as the original's simulation did; anywhere else (the robot, a replay of real or
    imported data) nobody knows them, and 0.7 m/s from (0, 0) would be a made-up track.
    """

    #: Run it; unset: when what it needs (``start``, and ``speed_m_s`` where it has one) is
    #: configured.
    enabled: bool | None = None
    #: Where the robot starts (x, y in m).
    start: XY | None = None
    #: Estimates are published at this rate (integration runs at every IMU sample).
    publish_hz: PositiveFloat = 10.0
    #: The keys it cannot run without.
    needs: ClassVar[tuple[str, ...]] = ("start",)

    @model_validator(mode="after")
    def _complete_when_enabled(self) -> Self:
        if self.enabled and self.missing():
            raise ValueError(f"enabled = true needs {' and '.join(self.missing())}")
        return self

    def missing(self) -> list[str]:
        """The keys in :attr:`needs` not configured."""
        return [key for key in self.needs if getattr(self, key) is None]

    @property
    def active(self) -> bool:
        """Whether it runs: enabled, or not disabled and fully configured."""
        return self.enabled is True or (self.enabled is None and not self.missing())

    def simulated(self, config: BaseConfig) -> Self:
        """Left unconfigured (``enabled`` and its keys unset) in a simulation of the square, it
        takes the square's start and speed (``sim.square``), which the simulation knows; with
        any other controller nothing is known, and it stays off."""
        if config.sim.controller != "square" or self.enabled is not None or not self.missing():
            return self
        square = config.sim.square
        known = {"start": square.start, "speed_m_s": square.speed_m_s}
        return self.model_copy(update={k: known[k] for k in self.needs if getattr(self, k) is None})


class DeadReckoningConfig(DeadReckoningBaseConfig):
    """``dead_reckoning``: constant speed along the IMU heading, from a known start."""

    #: The robot's assumed constant speed: 0.7 m/s in the simulated square, 0.15 on the robot.
    speed_m_s: NonNegative | None = None
    needs: ClassVar[tuple[str, ...]] = ("start", "speed_m_s")


class DeadReckoningSpConfig(DeadReckoningConfig):
    """``dead_reckoning_sp``: as ``dead_reckoning``, reset on passing a control point."""

    #: The control point (by name, from ``control_points``) that resets the position; by
    #: default the first one listed.
    reset_point: str | None = None
    #: Where it resets to; by default the control point's surveyed position.
    reset_position: XY | None = None

    def check(self, config: BaseConfig) -> None:
        """The reset point must be one of the config's control points."""
        points = {c.name for c in config.control_points}
        if self.reset_point is not None and self.reset_point not in points:
            raise ValueError(
                f"reset_point: no control point named {self.reset_point!r} "
                f"(known: {', '.join(sorted(points)) or 'none'})"
            )


class DeadReckoningAccConfig(DeadReckoningBaseConfig):
    """``dead_reckoning_acc``: double integration of the IMU's accelerations, gravity removed."""


@dataclass(slots=True)
class _Track:
    """One tag's dead-reckoning state."""

    x: float
    y: float
    vx: float = 0.0
    vy: float = 0.0
    stamp_ns: int | None = None
    yaw: float = 0.0
    next_publish_ns: int | None = None


class _DeadReckoningBase(Estimator):
    """Per-tag integration and the publishing grid shared by the three dead reckonings."""

    name = ""
    inputs: tuple[Topic[ImuSample] | Topic[SyncPoint], ...] = (IMU,)

    def __init__(
        self,
        settings: DeadReckoningConfig | DeadReckoningAccConfig,
        common: Common,
    ) -> None:
        if settings.start is None:
            raise ConfigError(f"estimators.{self.name}: no start configured")
        self.start = settings.start
        self.period_ns = round(1e9 / settings.publish_hz)
        self.heading_offset = math.radians(common.heading_offset_deg)
        self.height = common.tag_height_m
        self.max_gap_ns = common.max_gap_ns
        self._tracks: dict[str, _Track] = {}
        #: Inputs that gave no estimate, by reason.
        self.rejected: Counter[str] = Counter()

    def _track(self, tag_id: str) -> _Track:
        track = self._tracks.get(tag_id)
        if track is None:
            track = self._tracks[tag_id] = _Track(*self.start)
        return track

    def update(self, message: Message) -> list[Estimate]:
        """Integrate IMU samples; publish on the grid."""
        if type(message) is not ImuSample:
            if isinstance(message, SyncPoint):
                self._sync(message)
            return []
        track = self._tracks.get(message.tag_id) or self._track(message.tag_id)
        stamp = message.stamp_ns
        yaw = yaw_of(message.orientation) + self.heading_offset
        if track.stamp_ns is not None:
            why = time_break(track.stamp_ns, stamp, self.max_gap_ns)
            if why:
                # a new timeline, or a gap nobody measured: go on from here, not across it
                self.rejected[why] += 1
                track.next_publish_ns = None
            elif stamp < track.stamp_ns:
                self.rejected["out_of_order"] += 1
                return []
            else:
                self._integrate(track, message, (stamp - track.stamp_ns) / 1e9, yaw)
        track.stamp_ns = stamp
        track.yaw = yaw
        if track.next_publish_ns is None:
            track.next_publish_ns = stamp - stamp % self.period_ns
        if stamp < track.next_publish_ns:
            return _NOTHING
        track.next_publish_ns = stamp - stamp % self.period_ns + self.period_ns
        return [
            Estimate(
                stamp, message.tag_id, self.name, Point(track.x, track.y, self.height), yaw_rad=yaw
            )
        ]

    def _integrate(self, track: _Track, sample: ImuSample, dt: float, yaw: float) -> None:
        raise NotImplementedError

    def _sync(self, sync: SyncPoint) -> None:
        """Control points mean nothing to a plain dead reckoning."""


class DeadReckoning(_DeadReckoningBase):
    """Constant speed along the IMU heading (the heading of the sample that starts each step)."""

    settings_model = DeadReckoningConfig

    name = "dead_reckoning"

    def __init__(self, settings: DeadReckoningConfig, common: Common) -> None:
        super().__init__(settings, common)
        if settings.speed_m_s is None:
            raise ConfigError(f"estimators.{self.name}: no speed_m_s configured")
        self.speed = settings.speed_m_s

    def _integrate(self, track: _Track, sample: ImuSample, dt: float, yaw: float) -> None:
        track.x += self.speed * math.cos(track.yaw) * dt
        track.y += self.speed * math.sin(track.yaw) * dt


class DeadReckoningSp(DeadReckoning):
    """:class:`DeadReckoning`, reset to a known position at each pass of one control point."""

    settings_model = DeadReckoningSpConfig

    name = "dead_reckoning_sp"
    inputs = (IMU, SYNC_POINT)

    def __init__(self, settings: DeadReckoningSpConfig, common: Common) -> None:
        super().__init__(settings, common)
        points = common.control_points
        self.reset_point = settings.reset_point or next(iter(points), None)
        position = settings.reset_position
        if position is None and self.reset_point is not None:
            position = points[self.reset_point]
        self.reset_position = position
        #: Resets done so far, over all tags.
        self.resets = 0

    def _sync(self, sync: SyncPoint) -> None:
        if sync.name != self.reset_point or self.reset_position is None:
            return
        track = self._track(sync.tag_id)
        track.x, track.y = self.reset_position
        self.resets += 1


class DeadReckoningAcc(_DeadReckoningBase):
    """Double integration of the horizontal accelerations, rotated by the IMU heading."""

    settings_model = DeadReckoningAccConfig

    name = "dead_reckoning_acc"

    def _integrate(self, track: _Track, sample: ImuSample, dt: float, yaw: float) -> None:
        a = sample.linear_acceleration
        cos_y, sin_y = math.cos(track.yaw), math.sin(track.yaw)
        ax = cos_y * a.x - sin_y * a.y
        ay = sin_y * a.x + cos_y * a.y
        track.x += track.vx * dt + 0.5 * ax * dt * dt
        track.y += track.vy * dt + 0.5 * ay * dt * dt
        track.vx += ax * dt
        track.vy += ay * dt
