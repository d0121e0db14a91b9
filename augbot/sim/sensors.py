"""Simulated sensors: DWM1001 ranging with NLoS, micro:bit IMU, IR line array, control points.

Every model draws its random numbers in fixed-size blocks per sample, so the sequence of draws —
and therefore every message — depends only on the seed and the config, never on which branch a
sample took.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pymunk

from augbot.codecs import microbit
from augbot.core.settings import (
    AnchorNoiseConfig,
    BaseConfig,
    NlosConfig,
    RobotModelConfig,
    SimConfig,
    SimImuConfig,
    SimUwbConfig,
)
from augbot.geometry.angles import wrap_angle
from augbot.geometry.multilateration import NoFix, linearised_2d, principal_axis
from augbot.messages import (
    Anchor,
    AnchorRange,
    FirmwareEstimate,
    ImuSample,
    Point,
    UwbFrame,
    Vector3,
)
from augbot.sim.track import Track

STANDARD_GRAVITY_MG = 1000.0
UWB_BLOCKER = 0b10
CARDBOARD = 0b100
#: The simulated firmware's quality falls in proportion below this anchor thinness (std across
#: the anchors' line over std along it).
THIN_FIRMWARE = 0.15


@dataclass(frozen=True, slots=True)
class AnchorNoise:
    """The error model of one anchor's ranges."""

    mean: float
    std: float
    bias: float
    dropout: float


class UwbModel:
    """Ranges from every anchor to the tag, as the DWM1001 reports them, with a firmware fix."""

    def __init__(
        self,
        config: SimUwbConfig,
        anchors: Sequence[Anchor],
        space: pymunk.Space,
        rng: np.random.Generator,
        tag_height: float,
    ) -> None:
        self.config = config
        self.nlos: NlosConfig = config.nlos
        self.space = space
        self.rng = rng
        self.tag_height = tag_height
        self._blockers = pymunk.ShapeFilter(mask=UWB_BLOCKER)
        self.anchors: tuple[Anchor, ...] = ()
        self._noise: list[AnchorNoise] = []
        self.set_anchors(anchors)
        #: Anchor ids blocked in the last frame (for tests and diagnostics).
        self.last_blocked: tuple[str, ...] = ()

    def set_anchors(self, anchors: Sequence[Anchor]) -> None:
        """Replace the anchors (a live ``/anchor_config`` change)."""
        self.anchors = tuple(anchors)
        base = self.config
        self._noise = []
        for anchor in self.anchors:
            own = base.anchors.get(anchor.anchor_id) or AnchorNoiseConfig()
            self._noise.append(
                AnchorNoise(
                    mean=_first(own.noise_mean, base.noise_mean),
                    std=_first(own.noise_std, base.noise_std),
                    bias=_first(own.bias_m, base.bias_m),
                    dropout=_first(own.dropout_probability, base.dropout_probability),
                )
            )

    def blocked(self, anchor: Anchor, x: float, y: float) -> bool:
        """Whether the anchor→tag segment (seen from above) crosses a UWB-blocking obstacle."""
        a = anchor.position
        return self.space.segment_query_first((a.x, a.y), (x, y), 0.0, self._blockers) is not None

    def frame(
        self, stamp_ns: int, tag_id: str, x: float, y: float, z: float | None = None
    ) -> UwbFrame:
        """One UWB epoch at tag position (x, y, z), z the tag height when not given."""
        n = len(self.anchors)
        rng = self.rng
        gauss = rng.standard_normal(n).tolist()
        extra = rng.standard_normal(n).tolist()
        delays = rng.random(n).tolist()
        drops = rng.random(n).tolist()
        config = self.config
        nlos = self.nlos
        resolution = config.resolution_m
        z = self.tag_height if z is None else z
        ranges: list[AnchorRange] = []
        blocked_ids: list[str] = []
        for i, anchor in enumerate(self.anchors):
            noise = self._noise[i]
            p = anchor.position
            true = math.sqrt((p.x - x) ** 2 + (p.y - y) ** 2 + (p.z - z) ** 2)
            if true > config.max_range_m or drops[i] < noise.dropout:
                continue
            measured = true + noise.bias + noise.mean + noise.std * gauss[i]
            if nlos.enabled and self.blocked(anchor, x, y):
                blocked_ids.append(anchor.anchor_id)
                measured += _delay(nlos, delays[i]) + nlos.extra_std_m * extra[i]
            measured = max(measured, 0.01)
            if resolution > 0:
                measured = round(measured / resolution) * resolution
            ranges.append(AnchorRange(anchor.anchor_id, p, measured))
        self.last_blocked = tuple(blocked_ids)
        firmware = self._firmware(ranges, len(blocked_ids)) if config.firmware_estimate else None
        return UwbFrame(stamp_ns, tag_id, tuple(ranges), firmware)

    def _firmware(self, ranges: list[AnchorRange], blocked: int) -> FirmwareEstimate | None:
        """The DWM1001's own fix: a closed-form (linearised) multilateration on the ranges it
        has, in cm, with a quality factor; cruder than augbot's least squares, as on the device."""
        if len(ranges) < 3:
            return None
        z = self.tag_height
        rows = [(r.position.x, r.position.y, (r.position.z - z) ** 2, r.range_m) for r in ranges]
        try:
            x, y = linearised_2d(rows)
        except NoFix:
            return None
        missing = len(self.anchors) - len(ranges)
        quality = max(0, 100 - self.nlos.quality_penalty * blocked - 10 * missing)
        # anchors near one line make the closed form ill-conditioned: its fix can be metres (or
        # hundreds of metres) off, and a quality of 100 would say otherwise
        thinness = principal_axis([(r.position.x, r.position.y) for r in ranges]).thinness
        if thinness < THIN_FIRMWARE:
            quality = round(quality * thinness / THIN_FIRMWARE)
        return FirmwareEstimate(
            Point(round(x, 2), round(y, 2), round(z, 2)),
            quality,
            valid=True,
            le_us=1500 + 250 * len(ranges),
        )


def _first(value: float | None, default: float) -> float:
    return default if value is None else value


def _delay(nlos: NlosConfig, uniform: float) -> float:
    """The extra NLoS delay for a uniform draw in [0, 1), by inverse transform."""
    if nlos.distribution == "constant":
        return nlos.delay_m
    if nlos.distribution == "uniform":
        return nlos.delay_m * uniform
    return -nlos.delay_m * math.log1p(-uniform)  # exponential with mean delay_m


class ImuModel:
    """The micro:bit: a compass heading with noise, offset and drift; an accelerometer.

    Samples go through :mod:`augbot.codecs.microbit` exactly as real lines do: integer degrees,
    integer milli-g, the configured heading offset.
    """

    def __init__(
        self, config: SimImuConfig, rng: np.random.Generator, source_offset_deg: float
    ) -> None:
        self.config = config
        self.rng = rng
        self.source_offset_deg = source_offset_deg
        self._last_velocity = (0.0, 0.0)
        self._last_yaw: float | None = None

    def sample(
        self,
        stamp_ns: int,
        tag_id: str,
        yaw: float,
        velocity: tuple[float, float],
        period_s: float,
    ) -> ImuSample:
        """The sample at ``stamp_ns`` for a body at ``yaw`` moving at ``velocity`` (world frame)."""
        config = self.config
        noise = self.rng.standard_normal(4).tolist()
        t = stamp_ns / 1e9
        error_deg = (
            config.heading_offset_deg
            + config.heading_drift_deg_s * t
            + config.heading_noise_std_deg * noise[0]
        )
        heading = microbit.heading_for_yaw(yaw + math.radians(error_deg), self.source_offset_deg)
        vx, vy = velocity
        ax = (vx - self._last_velocity[0]) / period_s
        ay = (vy - self._last_velocity[1]) / period_s
        self._last_velocity = velocity
        cos_y, sin_y = math.cos(yaw), math.sin(yaw)
        mg = 1000.0 / microbit.MILLI_G / 1000.0  # milli-g per m/s²
        reading = microbit.MicrobitReading(
            heading_deg=float(round(heading) % 360),
            accel_x_mg=float(
                round((cos_y * ax + sin_y * ay + config.accel_noise_std * noise[1]) * mg)
            ),
            accel_y_mg=float(
                round((-sin_y * ax + cos_y * ay + config.accel_noise_std * noise[2]) * mg)
            ),
            accel_z_mg=float(round(STANDARD_GRAVITY_MG + config.accel_noise_std * noise[3] * mg)),
            timestamp_ms=stamp_ns // 1_000_000,
        )
        sample = microbit.to_sample(
            reading, stamp_ns=stamp_ns, tag_id=tag_id, heading_offset_deg=self.source_offset_deg
        )
        last_yaw, self._last_yaw = self._last_yaw, yaw
        if not config.gyro:
            return sample
        # its own draw, only when simulated, so that a run without a gyro draws as before
        error = config.gyro_bias_deg_s + config.gyro_noise_std_deg_s * self.rng.standard_normal()
        turn = 0.0 if last_yaw is None else wrap_angle(yaw - last_yaw) / period_s
        rate = Vector3(0.0, 0.0, turn + math.radians(error))
        return dataclasses.replace(sample, angular_velocity=rate)


class ReflectanceArray:
    """The AlphaBot2's 5 downward IR sensors across the front: 0 (white) .. 1000 (black tape)."""

    WHITE = 50.0
    BLACK = 950.0

    def __init__(
        self, model: RobotModelConfig, track: Track, tape_width: float, rng: np.random.Generator
    ) -> None:
        self.track = track
        self.rng = rng
        self.forward = model.ir_array_forward_m
        # sensor 0 is the leftmost: +y in the robot frame
        self.offsets = [(2 - i) * model.ir_sensor_spacing_m for i in range(5)]
        self.footprint = model.ir_footprint_m
        self.half_tape = tape_width / 2
        self.noise = model.ir_noise
        self._hint: int | None = None

    def read(self, x: float, y: float, yaw: float) -> list[float]:
        """Calibrated readings for a robot at (x, y, yaw)."""
        cos_y, sin_y = math.cos(yaw), math.sin(yaw)
        cx = x + self.forward * cos_y
        cy = y + self.forward * sin_y
        noise = self.rng.standard_normal(5).tolist()
        values = []
        half_f = self.footprint / 2
        for offset, n in zip(self.offsets, noise, strict=True):
            sx = cx - offset * sin_y
            sy = cy + offset * cos_y
            segment, distance, _ = self.track.nearest(sx, sy, self._hint)
            self._hint = segment
            # share of the sensor's footprint [d - f/2, d + f/2] that lies on the tape
            covered = min(distance + half_f, self.half_tape) - max(
                distance - half_f, -self.half_tape
            )
            share = max(0.0, covered) / self.footprint
            value = self.WHITE + (self.BLACK - self.WHITE) * share + self.noise * n
            values.append(min(1000.0, max(0.0, value)))
        return values


class ControlPointSensor:
    """Reports each control point once as the robot passes it, then waits out the hold-off."""

    def __init__(self, config: BaseConfig, space: pymunk.Space, track: Track | None) -> None:
        sim = config.sim
        self.mode = sim.control_point_sensor
        self.reach = sim.control_point_reach_m
        self.holdoff_ns = round(sim.control_point_holdoff_s * 1e9)
        self.forward = sim.robot.obstacle_sensor_forward_m
        self.side = sim.robot.obstacle_sensor_side_m
        self.points = [(cp.name, cp.position) for cp in config.control_points]
        #: Each box, with its centre and the radius of the circle round it: an eye further than
        #: the reach from that circle cannot see the box, and is not asked of pymunk.
        self.boxes: list[tuple[pymunk.Shape, tuple[float, float, float]]] = []
        if self.mode == "ir":
            if track is None:
                raise ValueError("sim.control_point_sensor = 'ir' needs a track to place boxes by")
            self.boxes = [
                self._place_box(space, track, position, sim) for _, position in self.points
            ]
        self._seen: set[int] = set()
        self._last_ns: int | None = None

    def _place_box(
        self, space: pymunk.Space, track: Track, position: tuple[float, float], sim: SimConfig
    ) -> tuple[pymunk.Shape, tuple[float, float, float]]:
        """A cardboard box beside the tape, placed so that an IR obstacle sensor first sees it
        with the robot's centre on the control point; with its circumcircle (x, y, radius)."""
        _, _, s = track.nearest(*position)
        _, _, heading = track.point_at(s)
        half = 0.05
        sign = 1.0 if sim.control_point_box_side == "left" else -1.0
        offset = sim.control_point_box_offset_m
        gap = offset - half - self.side
        if gap >= self.reach:
            raise ValueError(
                "sim.control_point_box_offset_m puts the boxes out of the IR sensors' reach"
            )
        lead = self.forward + math.sqrt(self.reach**2 - max(gap, 0.0) ** 2) + half
        cos_h, sin_h = math.cos(heading), math.sin(heading)
        cx = position[0] + lead * cos_h - sign * offset * sin_h
        cy = position[1] + lead * sin_h + sign * offset * cos_h
        corners = [(-half, -half), (half, -half), (half, half), (-half, half)]
        transform = pymunk.Transform.translation(cx, cy).rotated(heading)
        shape = pymunk.Poly(space.static_body, corners, transform)
        shape.filter = pymunk.ShapeFilter(categories=CARDBOARD)
        space.add(shape)
        return shape, (cx, cy, half * math.sqrt(2.0))

    def _near(self, circle: tuple[float, float, float], eyes: list[tuple[float, float]]) -> bool:
        """Whether an eye may see the box in ``circle``: within the reach of its circumcircle
        (a box's distance from a point is at least the distance to its centre less that
        radius), with a millimetre to spare for pymunk's rounding."""
        cx, cy, radius = circle
        limit = self.reach + radius + 1e-3
        return any(math.hypot(ex - cx, ey - cy) <= limit for ex, ey in eyes)

    def check(
        self, now_ns: int, x: float, y: float, yaw: float
    ) -> tuple[int, str, float | None] | None:
        """(index, name, seconds since the previous one) when a control point is first seen."""
        if self.mode == "ir":
            cos_y, sin_y = math.cos(yaw), math.sin(yaw)
            eyes = [
                (x + self.forward * cos_y - side * sin_y, y + self.forward * sin_y + side * cos_y)
                for side in (self.side, -self.side)
            ]
            in_view = [
                index
                for index, (box, circle) in enumerate(self.boxes)
                if self._near(circle, eyes)
                and min(box.point_query(eye).distance for eye in eyes) <= self.reach
            ]
        else:
            in_view = [
                index
                for index, (_, (cx, cy)) in enumerate(self.points)
                if math.hypot(cx - x, cy - y) <= self.reach
            ]
        fresh = [index for index in in_view if index not in self._seen]
        self._seen = set(in_view)
        if not fresh:
            return None
        if self._last_ns is not None and now_ns - self._last_ns < self.holdoff_ns:
            return None
        index = fresh[0]
        since = None if self._last_ns is None else (now_ns - self._last_ns) / 1e9
        self._last_ns = now_ns
        return index, self.points[index][0], since
