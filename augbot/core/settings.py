"""The settings models every part shares, the root's base, and how configs are read.

A config is a tree of :class:`Section` models. This module holds what is truly shared: the
value types, the room (anchors, control points, the tag, the body), the simulated world, the
devices, the sinks' sections, the estimators' common keys (:class:`EstimatorsShared`) and the
base of the root (:class:`BaseConfig`); each estimator's own section lives beside the estimator
(``augbot/estimators/<name>.py``), and :mod:`augbot.config` gathers them from the estimator
registry into the root. Below the parts, a run's config is typed as :class:`BaseConfig`.

Unknown keys and wrong types are errors that name the file (or the ``--set`` flag), the dotted
key and what was expected, so nothing starts on a bad configuration.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, Self, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from augbot.errors import ConfigError
from augbot.ids import checked_id


def _list_to_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
# TOML has arrays, not tuples: take an array of the right length, then check each number strictly
# (TOML spells nan and inf: a coordinate must be neither).
XY = Annotated[tuple[Finite, Finite], BeforeValidator(_list_to_tuple)]
XYZ = Annotated[tuple[Finite, Finite, Finite], BeforeValidator(_list_to_tuple)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
#: An id (tag, anchor, control point): printable, no bidirectional controls (augbot.ids).
Id = Annotated[str, AfterValidator(checked_id)]


class Section(BaseModel):
    """A config table: unknown keys and wrong types are errors; TOML types are taken as given."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class AnchorSpec(Section):
    """A surveyed UWB anchor."""

    #: Anchor id, as the DWM1001 names it (e.g. ``1151``) or as you like in sim.
    id: Id
    #: Surveyed x, y, z (m).
    position: XYZ


class ControlPointSpec(Section):
    """A surveyed control point (the cardboard boxes of the original experiment)."""

    #: Its name (``A``, ``B``, ...), as the SyncPoint carries it.
    name: Id
    #: Surveyed x, y (m).
    position: XY


class TagConfig(Section):
    """The tag carried by the robot."""

    #: The robot's UWB tag id, as its frames carry it.
    id: Id = "tag0"
    #: Height of the tag's antenna above the floor; 2D estimators take it as known.
    height_m: Finite = 0.15
    #: How well that height is known (m): with anchors at about one height (a plane, where a
    #: range cannot tell above from below), 3D estimators hold z to ``height_m`` with this
    #: standard deviation (a prior) instead of giving nothing.
    height_std_m: PositiveFloat = 0.5


class AnchorNoiseConfig(Section):
    """One anchor's own range error model; unset fields take the ``sim.uwb`` values."""

    #: This anchor's own noise mean (unset: ``sim.uwb``'s).
    noise_mean: Finite | None = None
    #: This anchor's own noise standard deviation.
    noise_std: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    #: This anchor's own bias.
    bias_m: Finite | None = None
    #: This anchor's own dropout chance.
    dropout_probability: Annotated[float, Field(ge=0, le=1)] | None = None


class NlosConfig(Section):
    """Non-line-of-sight ranging: the anchor→tag segment crosses an obstacle that blocks UWB."""

    #: Ranges through a ``blocks_uwb`` obstacle are delayed (NLoS).
    enabled: bool = True
    #: Distribution of the extra delay, as a positive range error (m).
    distribution: Literal["exponential", "uniform", "constant"] = "exponential"
    #: Exponential: mean; uniform: maximum (from 0); constant: the value.
    delay_m: NonNegative = 0.3
    #: Extra Gaussian spread on blocked ranges (m).
    extra_std_m: NonNegative = 0.1
    #: Firmware quality factor lost per blocked anchor.
    quality_penalty: int = Field(default=15, ge=0, le=100)


class SimUwbConfig(Section):
    """Simulated DWM1001 ranging: Gaussian noise, biases, dropouts, range limit, NLoS."""

    #: UWB epochs per second.
    rate_hz: int = Field(default=10, gt=0)
    #: Mean of the Gaussian range noise (m).
    noise_mean: Finite = 0.0
    #: Standard deviation of the Gaussian range noise (m).
    noise_std: NonNegative = 0.5
    #: Constant range bias added to every range (m).
    bias_m: Finite = 0.0
    #: Chance that a range is missing from an epoch.
    dropout_probability: Annotated[float, Field(ge=0, le=1)] = 0.0
    #: Anchors further away give no range.
    max_range_m: PositiveFloat = 60.0
    #: Ranges are reported rounded to this step (the DWM1001 prints cm); 0 = no rounding.
    resolution_m: NonNegative = 0.0
    #: Per-anchor overrides, by anchor id.
    anchors: dict[str, AnchorNoiseConfig] = Field(default_factory=dict)
    nlos: NlosConfig = NlosConfig()
    #: Produce the firmware's own position estimate (``les``/``lec`` ``POS``) in each frame.
    firmware_estimate: bool = True


class SimImuConfig(Section):
    """Simulated micro:bit: compass heading (noise, constant offset, drift) and accelerometer."""

    #: IMU samples per second.
    rate_hz: int = Field(default=50, gt=0)
    #: Noise of the compass heading.
    heading_noise_std_deg: NonNegative = 4.0
    #: A compass error nobody calibrated away (what ``augbot calibrate`` estimates).
    heading_offset_deg: Finite = 0.0
    #: Drift of the compass heading.
    heading_drift_deg_s: Finite = 0.0
    #: Noise of each acceleration axis (m/s²).
    accel_noise_std: NonNegative = 0.0
    #: Simulate a gyroscope too (the micro:bit has none: its samples carry zero rates): the
    #: samples' angular velocity z is the body's true turn rate plus noise and bias.
    gyro: bool = False
    #: The gyroscope's noise (deg/s).
    gyro_noise_std_deg_s: NonNegative = 0.5
    #: The gyroscope's constant bias (deg/s).
    gyro_bias_deg_s: Finite = 0.0


class RobotModelConfig(Section):
    """The simulated two-wheeled robot, sized like an AlphaBot2."""

    #: Body radius.
    radius_m: PositiveFloat = 0.06
    #: Body mass.
    mass_kg: PositiveFloat = 0.5
    #: Distance between the wheels.
    wheel_track_m: PositiveFloat = 0.09
    #: Ground speed of a wheel at motor power 100. With 0.7 m/s the original's PID (max power 35,
    #: steering by slowing one wheel) averages the 0.15 m/s the original robot was measured at.
    max_wheel_speed_m_s: PositiveFloat = 0.7
    #: Motor and traction lag: a wheel reaches 63 % of a new speed in this time.
    motor_time_constant_s: PositiveFloat = 0.05
    #: Distance of the IR reflectance array ahead of the wheel axle.
    ir_array_forward_m: PositiveFloat = 0.05
    #: Distance between neighbouring reflectance sensors.
    ir_sensor_spacing_m: PositiveFloat = 0.015
    #: Diameter of the floor patch one reflectance sensor sees.
    ir_footprint_m: PositiveFloat = 0.02
    #: Noise of a reflectance reading (its scale is 0-1000).
    ir_noise: NonNegative = 10.0
    #: Where the two IR obstacle sensors sit: ahead of the axle, and to each side.
    obstacle_sensor_forward_m: Finite = 0.05
    #: ... and their distance to each side of the centre line.
    obstacle_sensor_side_m: NonNegative = 0.04


class SquareConfig(Section):
    """The original's scripted driving: turn on the spot to face each corner, then drive to it."""

    #: Driving speed along each side.
    speed_m_s: PositiveFloat = 0.7
    #: Turning rate on the spot at each corner.
    turn_rate_rad_s: PositiveFloat = 1.0
    #: Where the robot starts (x, y in m).
    start: XY = (0.0, 0.0)
    #: Corners driven in order from ``start``; the last one closes the lap.
    path: list[XY] = Field(
        default_factory=lambda: [(0.0, -10.0), (-10.0, -10.0), (-10.0, 0.0), (0.0, 0.0)],
        min_length=1,
    )


class HolonomicConfig(Section):
    """A body that moves any way it likes (a person carrying the tag, a drone): it walks or flies
    ``path`` (a closed loop from ``start``) at ``speed_m_s``, its heading independent of its
    direction of travel, its tag's height following ``height``."""

    #: Walking or flying speed.
    speed_m_s: PositiveFloat = 1.0
    #: Corners walked in order from ``start``; the last one closes the lap.
    start: XY = (0.0, 0.0)
    #: Corners visited in order from ``start``; the last one closes the lap.
    path: list[XY] = Field(
        default_factory=lambda: [(6.0, 0.0), (6.0, 4.0), (0.0, 4.0), (0.0, 0.0)], min_length=1
    )
    #: Within this of a corner, it heads for the next one (so corners are cut, as a walker does).
    corner_m: NonNegative = 0.5
    #: ``travel``: heading = direction of travel; ``look_around``: travel plus a sway of
    #: ``look_deg`` amplitude over ``look_period_s`` (someone looking about as they walk);
    #: ``spin``: turning at ``spin_rad_s`` whatever the travel (a drone's yaw).
    heading: Literal["travel", "look_around", "spin"] = "look_around"
    #: ``look_around``: how far the heading swings either side of travel.
    look_deg: NonNegative = 70.0
    #: ``look_around``: the period of that swing.
    look_period_s: PositiveFloat = 6.0
    #: ``spin``: the turn rate.
    spin_rad_s: Finite = 0.5
    #: The tag's height: ``tag.height_m`` when None; else (low, high, period s), a sine between.
    height: (
        Annotated[tuple[Finite, Finite, PositiveFloat], BeforeValidator(_list_to_tuple)] | None
    ) = None
    #: Velocity response: the body reaches 63 % of a new velocity in this time.
    response_s: PositiveFloat = 0.4


class TrackConfig(Section):
    """A closed loop of tape on the floor, as a polyline; the robot starts on its first point."""

    #: The taped loop's corners (x, y in m), in driving order.
    points: list[XY] = Field(default_factory=list)
    #: Width of the tape the reflectance array sees.
    tape_width_m: PositiveFloat = 0.019
    #: Where on the loop the robot starts, as a distance along it from the first point (m).
    start_m: NonNegative = 0.0

    @model_validator(mode="after")
    def _distinct_points(self) -> Self:
        for a, b in itertools.pairwise([*self.points, *self.points[:1]]):
            if a == b:
                raise ValueError(f"track.points: repeated point {a}")
        return self


class ObstacleConfig(Section):
    """A wall, table or box in the room: a convex polygon (x, y in m)."""

    #: What it is (for logs and figures).
    name: str
    #: Its outline (x, y in m); two points make a wall.
    points: list[XY] = Field(min_length=2)
    #: Whether the UWB signal is blocked (metal tables, walls) or passes (cardboard).
    blocks_uwb: bool = True
    #: A wall given as two points is a segment of this thickness.
    thickness_m: PositiveFloat = 0.05


class SimConfig(Section):
    """The simulated world: by default the original's 10 m square, 0.7 m/s, 5 laps."""

    #: Physics steps per second; every sensor rate must divide it.
    physics_hz: int = Field(default=50, gt=0)
    #: Ground-truth messages per second.
    ground_truth_hz: int = Field(default=50, gt=0)
    #: ``square``: the scripted AlphaBot2 square; ``line_follow``: the PID on a taped track;
    #: ``holonomic``: a walker or a drone (``sim.holonomic``), heading apart from travel.
    controller: Literal["square", "line_follow", "holonomic"] = "square"
    #: Laps to drive; the run ends after them (or after ``--duration``).
    laps: int = Field(default=5, ge=1)
    #: ``proximity``: a control point is seen when the robot is within reach of it (the original
    #: Gazebo world). ``ir``: a box beside the track is seen by an IR obstacle sensor.
    control_point_sensor: Literal["proximity", "ir"] = "proximity"
    #: Distance at which the robot's IR sensor sees a control point box (10 cm on the AlphaBot2).
    control_point_reach_m: PositiveFloat = 0.1
    #: After a detection, further detections are ignored this long (the original waited 5 s).
    control_point_holdoff_s: NonNegative = 5.0
    #: ``ir`` boxes: their centre's distance from the tape, and which side they stand on.
    control_point_box_offset_m: PositiveFloat = 0.15
    #: Which side of the tape the ``ir`` boxes stand on.
    control_point_box_side: Literal["left", "right"] = "left"
    robot: RobotModelConfig = RobotModelConfig()
    square: SquareConfig = SquareConfig()
    holonomic: HolonomicConfig = HolonomicConfig()
    track: TrackConfig = TrackConfig()
    obstacles: list[ObstacleConfig] = Field(default_factory=list)
    uwb: SimUwbConfig = SimUwbConfig()
    imu: SimImuConfig = SimImuConfig()
    #: Step the world in a process of its own, on another core: ``auto`` does at full speed
    #: (``--speed max``) on a machine of more than one core, unless the run is itself a pool's
    #: worker (a study: every core is taken); ``on`` at any speed. Never where the anchors may
    #: be moved while running (the MQTT bridge's or the live view's layouts) nor where a fork is
    #: not safe (not Linux, or other threads). The messages are the same.
    process: Literal["auto", "on", "off"] = "auto"

    @model_validator(mode="after")
    def _rates_divide_physics(self) -> Self:
        for key, rate in (
            ("ground_truth_hz", self.ground_truth_hz),
            ("uwb.rate_hz", self.uwb.rate_hz),
            ("imu.rate_hz", self.imu.rate_hz),
        ):
            if rate > self.physics_hz or self.physics_hz % rate:
                raise ValueError(
                    f"sim.{key}={rate} must divide sim.physics_hz={self.physics_hz} "
                    "(sensors sample on physics steps)"
                )
        if self.controller == "line_follow" and len(self.track.points) < 3:
            raise ValueError("sim.controller = 'line_follow' needs sim.track.points (>= 3 points)")
        return self


class EstimatorSettings(Section):
    """An estimator's own section (``[estimators.<name>]``), beside the estimator.

    Two hooks let a section depend on the rest of the config without the root knowing the
    estimator: :meth:`check` (a ``ValueError`` names what is wrong) and :meth:`simulated` (the
    section as a simulation of the config runs it).
    """

    #: Run it (a section may leave it unset, on only once it is fully configured: see the dead
    #: reckonings).
    enabled: bool | None = True

    def check(self, config: BaseConfig) -> None:
        """Raise ``ValueError`` when this section does not fit ``config`` (a control point it
        names that does not exist, say)."""

    def simulated(self, config: BaseConfig) -> Self:
        """This section as a simulation of ``config`` runs it (by default: as it is)."""
        return self

    @property
    def held_back_s(self) -> float:
        """How long (s of message time) the estimator holds its estimates back (a smoother's
        lag; 0 for the others): ground truth to score them is kept this much longer."""
        return 0.0


class RobustSettings(EstimatorSettings):
    """Huber down-weighting of ranges, for the estimators that offer it."""

    #: ``huber``: ranges more than ``huber_k`` range-sigmas off count linearly, not squared
    #: (least squares), or have their variance inflated by the ratio, one IRLS step (the EKF),
    #: instead of only being gated.
    robust: Literal["none", "huber"] = "none"
    #: ``huber``: ranges off by more than this many σ are down-weighted.
    huber_k: PositiveFloat = 1.5


class EstimatorsShared(Section):
    """Which estimators run, and their settings; the first keys are shared by all of them."""

    #: Standard deviation of a UWB range (m): least squares' covariance, the EKF's range noise.
    range_std_m: PositiveFloat = 0.5
    #: Per-anchor range bias (m), subtracted from every range before it is used.
    range_bias_m: dict[Id, Finite] = Field(default_factory=dict)
    #: Per tag–anchor link range bias (m), ``[estimators.link_bias_m.<tag>] <anchor> = bias``;
    #: for that tag it replaces the anchor's ``range_bias_m`` (``augbot calibrate`` writes both).
    link_bias_m: dict[Id, dict[Id, Finite]] = Field(default_factory=dict)
    #: Added to the IMU yaw by the heading-using estimators (a compass offset calibration).
    heading_offset_deg: Finite = 0.0
    #: No input for longer than this (s of message time) and an estimator starts the tag afresh
    #: (counted ``time_gap``) instead of predicting or integrating across the gap; a stamp more
    #: than 1 s before the last one (a recording's clock stepped back) starts it afresh too
    #: (``time_went_back``).
    max_gap_s: PositiveFloat = 5.0

    def sections(self) -> dict[str, EstimatorSettings]:
        """Each estimator's own section (the root adds them), by name."""
        return {
            name: section
            for name in type(self).model_fields
            if isinstance(section := getattr(self, name), EstimatorSettings)
        }


class VizConfig(Section):
    """The live view: a Foxglove WebSocket server in the augbot process (off by default)."""

    #: Serve the live view (``--live`` on ``run`` and ``replay`` sets it).
    enabled: bool = False
    #: Address to listen on: loopback by default. The protocol has no authentication: bound
    #: anywhere else, the view is read-only unless ``control`` says otherwise (reach a robot's
    #: view through an SSH tunnel instead: docs/guide/live-view.md).
    host: str = "127.0.0.1"
    #: Let viewers change the run (``set_anchors``, the estimators' settings) when ``host`` is
    #: not loopback: anyone who reaches the port can, so a WARNING names the address at start.
    #: On loopback they always may.
    control: bool = False
    #: Port to listen on (0: any free one, logged).
    port: int = Field(default=8765, ge=0, le=65535)
    #: Ground-truth poses per second in the view.
    ground_truth_hz: PositiveFloat = 10.0
    #: Messages queued for each client (beyond the socket buffers); a client that falls
    #: further behind loses messages, and each time that starts it is logged and counted.
    client_queue: int = Field(default=1024, ge=1)
    #: Each estimator's trail and covariance ellipse, and each tag's range circles, are drawn
    #: this often (per second of message time), here and in recordings, which look alike.
    scene_hz: PositiveFloat = 2.0
    #: How far back each estimator's trail reaches (s).
    trail_s: PositiveFloat = Field(default=5.0, le=60.0)


class RecordConfig(Section):
    """What recordings hold besides augbot's own topics."""

    #: Also write Foxglove's well-known schemas (poses, anchors, frame), for its 3D panel.
    foxglove: bool = True
    #: Ground-truth poses for Foxglove are thinned to this rate (estimates go as they come).
    foxglove_ground_truth_hz: PositiveFloat = 10.0
    #: Start the next file (``NAME-0001.mcap``, ``NAME-0002.mcap``, ... beside ``NAME.mcap``) once
    #: the current one holds this many MB, or this many seconds of message time; each file is
    #: complete (summary, index, the run's metadata, the anchor layout in force). Unset: one file.
    max_size_mb: PositiveFloat | None = None
    #: Start the next file after this much message time (unset: never).
    max_duration_s: PositiveFloat | None = None
    #: Write the recording (and its Foxglove scene) in a process of its own, on another core:
    #: ``auto`` does at full speed (``--speed max``) on a machine of more than one core, unless
    #: the run is itself a pool's worker (a study, ``replay --out-dir``: every core is taken);
    #: live, the recorder stays in the run's process (less CPU in all). The file is the same.
    process: Literal["auto", "on", "off"] = "auto"


class MqttConfig(Section):
    """The MQTT bridge: every estimate to a broker, anchor layouts from it. Off without ``url``."""

    #: ``mqtt://host:port`` or ``mqtts://host:port`` (TLS, the server's certificate verified).
    url: str = Field(default="", pattern=r"^$|^mqtts?://[^\s/:]+(:\d{1,5})?/?$")
    #: User name at the broker (with ``password_file``).
    username: str = ""
    #: A file holding the password (one line); the password itself is never in the config.
    password_file: str = ""
    #: CA certificate(s) to verify the broker with (default: the system's).
    ca_file: str = ""
    #: A client certificate for ``mqtts://`` (with ``client_key``).
    client_cert: str = ""
    #: Its private key.
    client_key: str = ""
    #: ``auto``: MQTT v5, falling back to v3.1.1 when the broker does not speak it.
    protocol: Literal["auto", "5", "3.1.1"] = "auto"
    #: QoS of the estimates.
    qos_estimates: int = Field(default=1, ge=0, le=2)
    #: QoS of the sensor topics.
    qos_sensors: int = Field(default=0, ge=0, le=2)
    #: Also publish the raw sensor topics (/uwb, /imu, /sync_point).
    publish_sensors: bool = True
    #: Messages kept while the broker is unreachable (the oldest go first when full): 50,000 is
    #: over 10 minutes of every estimator at live rates.
    outbox_size: int = Field(default=50_000, ge=1)
    #: First wait before reconnecting (doubling, with jitter) ...
    reconnect_min_s: PositiveFloat = 0.5
    #: ... up to this.
    reconnect_max_s: PositiveFloat = 30.0
    #: Accept anchor layouts on ``augbot/<robot_id>/anchor_config/set``; default: in sim only.
    inbound_anchor_config: bool | None = None
    #: Inbound layouts: coordinates within ±this (m), at most this many anchors.
    anchor_bounds_m: PositiveFloat = 1000.0
    #: Inbound layouts: at most this many anchors.
    max_anchors: int = Field(default=64, ge=1, le=1024)
    #: MQTT keep-alive interval.
    keepalive_s: int = Field(default=10, ge=1)
    #: At shutdown, how long the outbox may take to reach the broker; what is left is counted
    #: (``undelivered``) and logged.
    drain_s: NonNegative = 10.0
    #: Messages that arrive within this long of the last send go out together with it, at
    #: most one send every this long (0: each as soon as it comes). Batching costs a message
    #: up to this much latency and saves most of the per-message CPU (see docs/guide/mqtt.md).
    flush_interval_s: NonNegative = 0.05


class BusConfig(Section):
    """Bus queues. Sim and replay block when full (nothing lost); robot mode drops the oldest."""

    #: Messages each subscriber's queue holds.
    queue_size: int = Field(default=4096, ge=1)


class UwbSerialConfig(Section):
    """A DWM1001 tag on USB serial (robot mode): ``[uwb]`` for one, ``[[uwb]]`` for each of
    several tags on the robot (each on its own serial link, each with its ``tag_id``)."""

    #: Read the DWM1001 in robot mode.
    enabled: bool = True
    #: Its serial port (``configs/udev/99-augbot.rules`` makes ``/dev/augbot-uwb``).
    port: str = "/dev/ttyACM1"
    #: The tag id its frames carry; unset: ``tag.id`` (one tag only: with several ``[[uwb]]``
    #: each names its own).
    tag_id: Id | None = None
    #: Its baud rate.
    baud: int = Field(default=115200, gt=0)
    #: The shell command that starts the stream: ``lec`` (CSV) or ``les``.
    stream: Literal["lec", "les"] = "lec"
    #: Plausibility: longer ranges are dropped and counted (``implausible``), never passed on.
    max_range_m: PositiveFloat = 100.0
    #: Plausibility: a line placing an anchor beyond ±this (m) is refused; a fix beyond, dropped.
    max_coordinate_m: PositiveFloat = 1000.0
    #: No frame for this long with the port open (a module that reset or stalled): the shell and
    #: the stream are started again; still none after as long again, the port is reopened.
    stall_s: PositiveFloat = 3.0
    #: Where each anchor is: ``module``, as the DWM1001 reports it (its anchors' own set-up);
    #: ``config``, the config's ``[[anchors]]`` (by id: a survey's, say), an anchor not there
    #: keeping the module's (counted ``anchor_not_in_config``, logged once per anchor).
    anchor_positions: Literal["module", "config"] = "module"


def _one_or_many(value: Any) -> Any:
    """``[uwb]`` (one table) as a list of one; ``[[uwb]]`` as it is."""
    return [value] if isinstance(value, dict | UwbSerialConfig) else value


class BodyConfig(Section):
    """The robot's body when it carries several UWB tags: where each sits on it. The simulator
    puts its tags there, the ``rigid_body`` estimator solves the body's position and heading
    from all their ranges, and ground truth is the body's (its origin, its x axis)."""

    #: The body's id: the tag id of the ``rigid_body`` estimates and of the body's ground truth.
    id: str = Field(default="body", pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    #: Each tag on the body by id: its (x, y) in the body frame (m; x forward, y left). Empty:
    #: one tag, at the body's origin (no ``rigid_body``).
    lever_arms: dict[Id, XY] = Field(default_factory=dict)


class ImuSerialConfig(Section):
    """The micro:bit IMU on USB serial (robot mode)."""

    #: Read the micro:bit in robot mode (false for a robot without one).
    enabled: bool = True
    #: Its serial port.
    port: str = "/dev/ttyACM0"
    #: Its baud rate.
    baud: int = Field(default=115200, gt=0)
    #: Added to the compass heading to turn it into the room's frame.
    heading_offset_deg: Finite = 10.0
    #: No sample for this long with the port open: the port is reopened.
    stall_s: PositiveFloat = 3.0


class DriveConfig(Section):
    """The AlphaBot2's line-follow PID (robot mode); gains as in the original."""

    #: Drive the AlphaBot2's motors (false: sensors and estimators only).
    enabled: bool = True
    #: PID proportional gain.
    kp: Finite = 0.6
    #: PID integral gain.
    ki: Finite = 0.00005
    #: PID derivative gain.
    kd: Finite = 0.0
    #: Motor power at full speed (0-100).
    max_power: Annotated[float, Field(ge=0, le=100)] = 35.0
    #: PID loop period.
    loop_ms: PositiveFloat = 10.0
    #: Motors stop when no reflectance reading has been taken for this long.
    watchdog_ms: PositiveFloat = 200.0
    #: Calibrate the reflectance array at start by turning on the spot (right, left, right).
    calibrate: bool = True
    #: How long the reflectance calibration turns on the spot.
    calibration_s: PositiveFloat = 4.0
    #: Motor power while calibrating.
    calibration_power: Annotated[float, Field(gt=0, le=100)] = 20.0
    #: Wait for the joystick button before driving (after calibration).
    wait_for_button: bool = True
    #: After a control point, the obstacle sensors are ignored this long (the original: 5 s).
    control_point_holdoff_s: NonNegative = 5.0
    #: Buzzer beep at each control point.
    beep_s: PositiveFloat = 0.1


def _square_control_points() -> list[ControlPointSpec]:
    corners = [
        ("P1", (0.0, -10.0)),
        ("P2", (-10.0, -10.0)),
        ("P3", (-10.0, 0.0)),
        ("P4", (0.0, 0.0)),
    ]
    return [ControlPointSpec(name=name, position=pos) for name, pos in corners]


def _square_anchors() -> list[AnchorSpec]:
    positions = [
        (-1.0, 2.0, 2.0),
        (2.0, -6.0, 2.0),
        (-2.0, -12.0, 2.0),
        (-12.0, -12.0, 2.0),
        (-12.0, -2.0, 2.0),
    ]
    return [AnchorSpec(id=f"A{i}", position=pos) for i, pos in enumerate(positions)]


class BaseConfig(Section):
    """The whole configuration of one augbot process but each estimator's own section: what
    the layers below the estimators see of it (the root, :class:`augbot.config.Config`, adds
    the estimators' sections from their registry)."""

    #: Name of this robot in MQTT topics (``augbot/<robot_id>/...``).
    robot_id: str = Field(default="augbot", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    tag: TagConfig = TagConfig()
    anchors: list[AnchorSpec] = Field(default_factory=_square_anchors)
    control_points: list[ControlPointSpec] = Field(default_factory=_square_control_points)
    sim: SimConfig = SimConfig()
    estimators: EstimatorsShared = EstimatorsShared()
    bus: BusConfig = BusConfig()
    record: RecordConfig = RecordConfig()
    viz: VizConfig = VizConfig()
    mqtt: MqttConfig = MqttConfig()
    #: The DWM1001 tags on USB serial (robot mode): one ``[uwb]`` table, or a ``[[uwb]]`` table
    #: for each of several tags on the robot, each on its own port with its own ``tag_id``.
    uwb: Annotated[list[UwbSerialConfig], BeforeValidator(_one_or_many)] = Field(
        default_factory=lambda: [UwbSerialConfig()], min_length=1
    )
    imu: ImuSerialConfig = ImuSerialConfig()
    drive: DriveConfig = DriveConfig()
    body: BodyConfig = BodyConfig()

    def uwb_tags(self) -> list[tuple[str, UwbSerialConfig]]:
        """Each ``[[uwb]]`` source with the tag id its frames carry."""
        return [(u.tag_id or self.tag.id, u) for u in self.uwb]

    def control_point_positions(self) -> dict[str, tuple[float, float]]:
        """Each control point's surveyed (x, y), by name, in the configured order."""
        return {c.name: c.position for c in self.control_points}

    @model_validator(mode="after")
    def _unique_names(self) -> Self:
        for key, names in (
            ("anchors", [a.id for a in self.anchors]),
            ("control_points", [c.name for c in self.control_points]),
        ):
            if len(set(names)) != len(names):
                raise ValueError(f"{key}: ids must be unique, got {names}")
        known = {a.id for a in self.anchors}
        unknown = sorted(set(self.sim.uwb.anchors) - known)
        if unknown:
            raise ValueError(f"sim.uwb.anchors: no anchor with id {', '.join(unknown)}")
        self._check_tags()
        if self.sim.controller == "line_follow":
            step_ms = 1000 / self.sim.physics_hz
            ratio = self.drive.loop_ms / step_ms
            if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                raise ValueError(
                    f"drive.loop_ms={self.drive.loop_ms} must be a multiple of the physics step "
                    f"({step_ms:g} ms) for the simulated line follower"
                )
        return self

    def _check_tags(self) -> None:
        if len(self.uwb) > 1 and any(u.tag_id is None for u in self.uwb):
            raise ValueError("uwb: with several [[uwb]] sources each needs its own tag_id")
        for key, values in (
            ("port", [u.port for u in self.uwb]),
            ("tag_id", [tag for tag, _ in self.uwb_tags()]),
        ):
            if len(set(values)) != len(values):
                raise ValueError(f"uwb: each [[uwb]] source needs its own {key}, got {values}")
        arms = self.body.lever_arms
        if not arms:
            return
        if self.body.id in arms:
            raise ValueError(f"body.id {self.body.id!r} is also a tag in body.lever_arms")
        if self.tag.id not in arms and self.tag.id != self.body.id:
            raise ValueError(
                f"tag.id {self.tag.id!r} is neither one of body.lever_arms' tags "
                f"({', '.join(arms)}) nor body.id: the IMU's samples and the control points "
                "carry tag.id, so it must name the body or a tag on it"
            )


C = TypeVar("C", bound=BaseConfig)


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``section.key=value`` into its key path and a TOML-typed value (bare text = string)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    path = key.split(".")
    if any(not part for part in path):
        raise ConfigError(f"--set {text!r}: empty part in key {key!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"--set {key}: {raw!r} is not a finite number")
    return path, value


def apply_override(data: dict[str, Any], path: list[str], value: Any, origin: str) -> None:
    node = data
    for depth, part in enumerate(path[:-1]):
        child = node.setdefault(part, {})
        if isinstance(child, list) and path[depth + 1].isdigit():  # uwb.1.port: the second
            index = int(path[depth + 1])
            if len(path) < depth + 3 or index >= len(child) or not isinstance(child[index], dict):
                where = ".".join(path[: depth + 2])
                raise ConfigError(f"{origin}: {where}: there are {len(child)} entries")
            apply_override(child[index], path[depth + 2 :], value, origin)
            return
        if not isinstance(child, dict):
            where = ".".join(path[: depth + 1])
            raise ConfigError(f"{origin}: {where} is a value, not a section")
        node = child
    node[path[-1]] = value


def _describe(error: Mapping[str, Any]) -> str:
    key = ".".join(str(part) for part in error["loc"]) or "<top level>"
    if error["type"] == "extra_forbidden":
        return f"unknown key {key!r}"
    got = error.get("input")
    shown = "" if isinstance(got, dict) else f" (got {got!r})"
    return f"{key}: {error['msg']}{shown}"


def validated(model: type[C], data: Mapping[str, Any], origin: str) -> C:
    """``data`` as a ``model``; a :class:`ConfigError` naming ``origin``, each key and reason."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(_describe(e) for e in exc.errors())
        raise ConfigError(f"{origin}: {problems}") from exc


def merged(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``extra`` laid over ``base``: tables merge key by key, anything else replaces."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


def read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: no such config file") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc


def retuned(config: C, values: Mapping[str, Any], origin: str) -> C:
    """``config`` with ``values`` (by dotted key) laid over it, validated as a config file is
    (by ``config``'s own model, the root's); a :class:`ConfigError` naming ``origin``, the key
    and the reason when it is not valid."""
    data = config.model_dump(mode="json")
    for key, given in values.items():
        path = key.split(".")
        node: Any = data
        for part in path[:-1]:
            node = node.get(part) if isinstance(node, dict) else None
        old = node.get(path[-1]) if isinstance(node, dict) else None
        value = given
        if isinstance(old, int) and not isinstance(old, bool) and isinstance(given, float):
            # a whole number for a count (a setting's values travel as floats)
            value = int(given) if given.is_integer() else given
        apply_override(data, path, value, origin)
    return validated(type(config), data, origin)
