"""``rigid_body``: a body's position and heading from the ranges of every UWB tag it carries.

The tags sit at known lever arms on the body (``body.lever_arms``: x forward, y left); a range
from tag k to an anchor is ``|p + R(yaw)·aₖ − anchor|``, so ranges from two or more tags tell the
heading with no compass, and every tag's ranges improve the same position. An extended Kalman
filter over the body's pose:

* ``holonomic`` (default): state ``[x, y, yaw, vx, vy, turn rate]``, constant velocity and turn
  rate, heading apart from travel (a pushed trolley, a person, a robot that slides);
  ``differential_drive``: ``[x, y, yaw, speed, turn rate]``, the body moving along its heading
  (the AlphaBot2), so its travel tells the heading too.
* Each UWB frame (of any of the body's tags, each at its own stamp: tags on their own serial
  links are not synchronised) predicts to its stamp and updates with all its ranges, after a
  Mahalanobis gate on each range (NLoS, counted ``gated``) against the prediction. The ranges that
  pass are applied one scalar update after another, each innovation carried forward linearly
  from the prediction's: the joint update of them all, without its matrix inverse. A frame up
  to ``max_late_s`` older than the filter is applied at the filter's time (``applied_late``);
  older ones are dropped (``out_of_order``). After ``restart_after_bad_frames`` frames in a row
  of each tag (that many times the number of tags) in which most ranges fail the gate, the
  filter is taken to be wrong and starts again (``restarts``).
* An IMU sample of the body (its ``tag_id`` the body's or one of its tags') predicts and, when it
  measures a turn rate, updates the turn rate with it. The micro:bit has no gyroscope (its rates
  are exactly zero): such samples are counted ``no_turn_rate`` and only predict.
* The filter starts from the tags' own least-squares fixes within ``start_window_s`` of each
  other: the rigid alignment of the lever arms onto them gives position and heading, with their
  uncertainty. A body with one tag starts with its heading unknown (travel may teach it, with
  ``differential_drive``).

Estimates carry the body's id as ``tag_id``, its yaw, the position covariance and the full
(x, y, yaw) covariance (``pose_covariance``); one follows every frame that updated the filter.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Mapping
from typing import Literal

from augbot.core.settings import NonNegative, PositiveFloat
from augbot.estimators import Common, Estimator, time_break
from augbot.estimators.kalman.noise import RangeNoise
from augbot.estimators.kalman.range_lever_arm import lever_arm_rows
from augbot.estimators.kalman.settings import FilterSettings
from augbot.estimators.kalman.update import (
    Matrix,
    RobustGate,
    scalar_update,
    spreads,
    update_rows,
)
from augbot.estimators.least_squares import NAME as LEAST_SQUARES
from augbot.estimators.least_squares import LeastSquares, LeastSquaresConfig
from augbot.geometry.angles import wrap_angle
from augbot.geometry.multilateration import corrected_range, dilution
from augbot.messages import Estimate, ImuSample, Message, Point, UwbFrame
from augbot.topics import IMU, UWB

log = logging.getLogger(__name__)

NAME = "rigid_body"
X, Y, YAW = 0, 1, 2
#: A body's start from fixes taken up to this far apart (s) is uncertain by this speed times
#: their spread (m/s): the body may have moved in between.
START_SPEED_M_S = 1.0
#: ``differential_drive``: the share of the acceleration noise that moves the body sideways.
SLIP = 0.01
#: Start-up uncertainty of the velocity and turn-rate states.
INITIAL_SPEED_STD = 1.0
INITIAL_TURN_STD = 1.0
#: The ranges' common offset (m): its start-up uncertainty, and its drift (m/√s).
INITIAL_OFFSET_STD = 0.3
OFFSET_DRIFT = 0.01


class RigidBodyConfig(FilterSettings):
    """``rigid_body``: the body's position and heading from the ranges of every tag on it
    (``body.lever_arms``), fused with the IMU's turn rate when it measures one; no compass.

    On only when ``body.lever_arms`` names the body's tags.
    """

    #: Run it (when ``body.lever_arms`` is given).
    enabled: bool = True

    #: ``holonomic``: constant velocity in x, y and constant turn rate, heading apart from travel
    #: (a trolley, a person); ``differential_drive``: the body moves along its heading (the
    #: AlphaBot2), so travel tells the heading too.
    motion_model: Literal["holonomic", "differential_drive"] = "holonomic"
    #: Process noise of the turn rate (rad/s²/√Hz).
    angular_accel_noise: PositiveFloat = 0.3
    #: Fuse the IMU's turn rate (angular velocity z) when it has one (the micro:bit has none:
    #: its samples carry zero rates and are counted ``no_turn_rate``).
    use_gyro: bool = True
    #: The turn rate's noise the filter assumes (deg/s).
    gyro_std_deg_s: PositiveFloat = 1.0
    #: The filter starts from the tags' least-squares fixes no further apart in time than this.
    start_window_s: PositiveFloat = 0.2
    #: A frame up to this much older than the filter (several tags on their own serial links
    #: arrive a little out of order) is applied at the filter's time (counted ``applied_late``);
    #: older, it is dropped (``out_of_order``).
    max_late_s: NonNegative = 0.1


class _Pose:
    """The filter of one body: state, covariance (lists of floats, replaced by each step),
    time, bad frames in a row."""

    __slots__ = ("bad", "cov", "stamp_ns", "state")

    def __init__(self, state: list[float], cov: Matrix, stamp_ns: int) -> None:
        self.state = state
        self.cov = cov
        self.stamp_ns = stamp_ns
        self.bad = 0


def align(
    arms: list[tuple[float, float]], points: list[tuple[float, float]]
) -> tuple[float, float, float]:
    """The body pose (x, y, yaw) that best puts lever arms ``arms`` on ``points`` (2D Procrustes,
    rotation only: a body cannot be mirrored)."""
    n = len(arms)
    ax = sum(a[0] for a in arms) / n
    ay = sum(a[1] for a in arms) / n
    px = sum(p[0] for p in points) / n
    py = sum(p[1] for p in points) / n
    cross = dot = 0.0
    for (a0, a1), (p0, p1) in zip(arms, points, strict=True):
        u, v, s, t = a0 - ax, a1 - ay, p0 - px, p1 - py
        cross += u * t - v * s
        dot += u * s + v * t
    yaw = math.atan2(cross, dot) if cross or dot else 0.0
    c, s = math.cos(yaw), math.sin(yaw)
    return px - (c * ax - s * ay), py - (s * ax + c * ay), yaw


class RigidBody(Estimator):
    """The body's pose filter; see the module docstring."""

    settings_model = RigidBodyConfig

    name = NAME
    inputs = (UWB, IMU)
    tunable = ("gate_sigma", "accel_noise", "angular_accel_noise")

    def __init__(self, settings: RigidBodyConfig, common: Common) -> None:
        self.body_id = common.body_id
        self.arms = dict(common.lever_arms)
        self.on_body = common.on_body
        self.height = common.tag_height_m
        self.range_var = common.range_std_m**2
        self.bias = common.range_bias()
        self.holonomic = settings.motion_model == "holonomic"
        self.n = 6 if self.holonomic else 5
        self.turn = self.n - 1
        #: Where the ranges' common offset is in the state (None: not estimated).
        self.offset: int | None = None
        if settings.range_offset and not common.calibrated:  # calibration took it out
            self.offset = self.n
            self.n += 1
        self.gyro_var = math.radians(settings.gyro_std_deg_s) ** 2 if settings.use_gyro else None
        # frames in a row of each tag: the body's frames interleave its tags', so with three tags
        # three bad frames were one epoch of each, and a burst of NLoS restarted a body that was
        # right (the trolley: a heading 1° off started again 132° off, from that burst's fixes)
        self.restart_after = settings.restart_after_bad_frames * max(1, len(self.arms))
        self.max_gap_ns = common.max_gap_ns
        self.max_late_ns = round(settings.max_late_s * 1e9)
        self.start_window_ns = round(settings.start_window_s * 1e9)
        #: Inputs or ranges not used, by reason.
        self.rejected: Counter[str] = Counter()
        #: Each range's gate (no robust weighting: a frame's ranges are applied together).
        self.gate = RobustGate(settings.gate_sigma**2, math.inf, self.rejected)
        #: The body's range noise learnt from its ranges' innovations (None: the configured).
        self.noises = RangeNoise(self.range_var, self.range_var) if settings.learn_noise else None
        self._tune(settings)
        #: Each tag's own fixes, for the start.
        self.solver = LeastSquares(
            common.section(LEAST_SQUARES, LeastSquaresConfig), common, name=NAME
        )
        self._fixes: dict[str, tuple[int, float, float, float]] = {}
        self._pose: _Pose | None = None
        self._said_no_gyro = False
        #: Frames applied at the filter's time, a little after their own.
        self.applied_late = 0

    def _tune(self, settings: RigidBodyConfig) -> None:
        self.gate.gate2 = settings.gate_sigma**2
        self.accel_q = settings.accel_noise**2
        self.turn_q = settings.angular_accel_noise**2

    def retune(self, settings: RigidBodyConfig, common: Common) -> None:
        """The gate and the noise densities from now on; the filter goes on."""
        self._tune(settings)

    @property
    def counters(self) -> Mapping[str, int]:
        """:attr:`rejected`, and ``applied_late`` when some frames were."""
        if self.applied_late:
            return {**self.rejected, "applied_late": self.applied_late}
        return self.rejected

    def update(self, message: Message) -> list[Estimate]:
        """Predict and correct with one message; an estimate after each UWB frame it used."""
        if isinstance(message, UwbFrame):
            return self._uwb(message)
        if isinstance(message, ImuSample):
            self._imu(message)
        return []

    # -- inputs ---------------------------------------------------------------------------

    def _imu(self, sample: ImuSample) -> None:
        if sample.tag_id not in self.on_body:
            self.rejected["imu_not_on_body"] += 1
            return
        pose = self._going_on(sample.stamp_ns)
        if pose is None:
            self.rejected["imu_before_start"] += 1
            return
        if not self._advance(pose, sample.stamp_ns):
            return
        rate = sample.angular_velocity
        if self.gyro_var is None:
            return
        if rate.x == 0.0 and rate.y == 0.0 and rate.z == 0.0:
            self.rejected["no_turn_rate"] += 1
            if not self._said_no_gyro:
                self._said_no_gyro = True
                log.info("%s: the IMU measures no turn rate (a micro:bit): heading from the "
                         "ranges alone", self.name)  # fmt: skip
            return
        t = self.turn
        ph = [row[t] for row in pose.cov]
        scalar_update(pose, ph, ph[t] + self.gyro_var, rate.z - pose.state[t])
        pose.state[YAW] = wrap_angle(pose.state[YAW])

    def _uwb(self, frame: UwbFrame) -> list[Estimate]:
        arm = self.arms.get(frame.tag_id)
        if arm is None:
            self.rejected["tag_not_on_body"] += 1
            return []
        pose = self._going_on(frame.stamp_ns)
        if pose is None:
            return self._start(frame)
        if not self._advance(pose, frame.stamp_ns):
            return []
        ranges = self._usable(frame)
        if not ranges:
            self.rejected["no_usable_range"] += 1
            return []
        used = self._ranges(pose, arm, ranges)
        if used is None:  # the filter, not most anchors, is wrong: start again
            self.rejected["restarts"] += 1
            self._pose = None
            self._fixes.clear()
            return self._start(frame)
        if not used:
            self.rejected["all_ranges_gated"] += 1
            return []
        at = [(p.x, p.y, p.z) for anchor, p, _ in ranges if anchor in used]
        return [self._estimate(pose, frame, used, self._dilution(pose, arm, at))]

    def _usable(self, frame: UwbFrame) -> list[tuple[str, Point, float]]:
        """The frame's usable ranges: (anchor, its position, range less bias)."""
        bias = self.bias.of(frame.tag_id)
        return [
            (r.anchor_id, r.position, value)
            for r in frame.ranges
            if (value := corrected_range(r, bias)) is not None
        ]

    def _dilution(
        self, pose: _Pose, arm: tuple[float, float], anchors: list[tuple[float, float, float]]
    ) -> float | None:
        """The used anchors' dilution of precision at the tag (None when they fix no position)."""
        s = pose.state
        c, si = math.cos(s[YAW]), math.sin(s[YAW])
        at = (s[X] + c * arm[0] - si * arm[1], s[Y] + si * arm[0] + c * arm[1], self.height)
        gdop = dilution(anchors, at)
        return gdop if math.isfinite(gdop) else None

    def _going_on(self, stamp_ns: int) -> _Pose | None:
        """The filter, unless there is none or an input at ``stamp_ns`` must start it afresh
        (a long gap, a clock stepped back: counted)."""
        pose = self._pose
        if pose is not None and (why := time_break(pose.stamp_ns, stamp_ns, self.max_gap_ns)):
            self.rejected[why] += 1
            pose = self._pose = None
            self._fixes.clear()
        return pose

    # -- the start ------------------------------------------------------------------------

    def _start(self, frame: UwbFrame) -> list[Estimate]:
        fix = self.solver.solve(frame)
        if fix is None:  # why is in the solver's counters, which are not ours: say it here
            self.rejected["no_start_fix"] += 1
            return []
        u = fix.unit_covariance
        self._fixes[frame.tag_id] = (
            frame.stamp_ns,
            fix.x,
            fix.y,
            (u[0] + u[4]) / 2 * self.range_var,
        )
        recent = {
            tag: f
            for tag, f in self._fixes.items()
            if frame.stamp_ns - f[0] <= self.start_window_ns
        }
        if len(recent) < min(2, len(self.arms)):
            self.rejected["held_for_start"] += 1  # its fix waits for another tag's
            return []
        arms = [self.arms[tag] for tag in recent]
        x, y, yaw = align(arms, [(f[1], f[2]) for f in recent.values()])
        spread_s = (frame.stamp_ns - min(f[0] for f in recent.values())) / 1e9
        var = max(f[3] for f in recent.values()) + (START_SPEED_M_S * spread_s) ** 2
        mx = sum(a[0] for a in arms) / len(arms)
        my = sum(a[1] for a in arms) / len(arms)
        spread = sum((a[0] - mx) ** 2 + (a[1] - my) ** 2 for a in arms)
        yaw_var = min(var / spread, math.pi**2) if spread > 0 else math.pi**2
        state = [0.0] * self.n
        state[:3] = (x, y, yaw)
        cov = [[0.0] * self.n for _ in range(self.n)]
        lever = math.hypot(mx, my)
        cov[X][X] = cov[Y][Y] = var / len(arms) + yaw_var * lever**2
        cov[YAW][YAW] = yaw_var
        for i in range(3, self.turn):
            cov[i][i] = INITIAL_SPEED_STD**2
        cov[self.turn][self.turn] = INITIAL_TURN_STD**2
        if self.offset is not None:
            cov[self.offset][self.offset] = INITIAL_OFFSET_STD**2
        self._pose = pose = _Pose(state, cov, frame.stamp_ns)
        self._fixes.clear()
        return [self._estimate(pose, frame, tuple(r[0] for r in self._usable(frame)))]

    # -- the filter -----------------------------------------------------------------------

    def _advance(self, pose: _Pose, stamp_ns: int) -> bool:
        """Predict ``pose`` to ``stamp_ns``; a little late is applied now, more is refused."""
        if stamp_ns < pose.stamp_ns:
            if pose.stamp_ns - stamp_ns > self.max_late_ns:
                self.rejected["out_of_order"] += 1
                return False
            self.applied_late += 1
            return True
        dt = (stamp_ns - pose.stamp_ns) / 1e9
        pose.stamp_ns = stamp_ns
        if dt > 0.0:
            self._predict(pose, dt)
        return True

    def _predict(self, pose: _Pose, dt: float) -> None:
        """x ← f(x) and P ← F P Fᵀ + Q, with F the identity but for the few entries of each
        motion model's step (``moves``: a state, and the others it takes in with their factors)
        and Q's few entries (``noise``: row, column, value)."""
        s = list(pose.state)
        qa, qt = self.accel_q, self.turn_q
        t = self.turn
        moves: tuple[tuple[int, tuple[tuple[int, float], ...]], ...]
        noise: list[tuple[int, int, float]] = []
        if self.holonomic:
            moves = ((X, ((3, dt),)), (Y, ((4, dt),)), (YAW, ((t, dt),)))
            s[X] += s[3] * dt
            s[Y] += s[4] * dt
            for at, vel in ((X, 3), (Y, 4)):
                noise += [(at, at, qa * dt**3 / 3), (at, vel, qa * dt**2 / 2),
                          (vel, at, qa * dt**2 / 2), (vel, vel, qa * dt)]  # fmt: skip
        else:
            c, si, speed = math.cos(s[YAW]), math.sin(s[YAW]), s[3]
            moves = (
                (X, ((YAW, -speed * si * dt), (3, c * dt))),
                (Y, ((YAW, speed * c * dt), (3, si * dt))),
                (YAW, ((t, dt),)),
            )
            s[X] += speed * c * dt
            s[Y] += speed * si * dt
            noise += [(X, X, SLIP * qa * dt**3 / 3), (Y, Y, SLIP * qa * dt**3 / 3),
                      (3, 3, qa * dt)]  # fmt: skip
        s[YAW] = wrap_angle(s[YAW] + s[t] * dt)
        noise += [(YAW, YAW, qt * dt**3 / 3), (YAW, t, qt * dt**2 / 2), (t, YAW, qt * dt**2 / 2),
                  (t, t, qt * dt)]  # fmt: skip
        if self.offset is not None:
            noise.append((self.offset, self.offset, OFFSET_DRIFT**2 * dt))
        pose.state = s
        p = pose.cov
        fp = list(p)  # F P: each moving row takes in the others' (new lists; the rest shared)
        for i, terms in moves:
            row = p[i]
            for j, factor in terms:
                row = [a + factor * b for a, b in zip(row, p[j], strict=True)]
            fp[i] = row
        cov = []
        for row in fp:  # (F P) Fᵀ: the same on the columns, in a new row each
            new = list(row)
            for i, terms in moves:
                new[i] = row[i] + sum(factor * row[j] for j, factor in terms)
            cov.append(new)
        for i, j, v in noise:
            cov[i][j] += v
        pose.cov = cov

    def _ranges(
        self, pose: _Pose, arm: tuple[float, float], ranges: list[tuple[str, Point, float]]
    ) -> tuple[str, ...] | None:
        """Update with one tag's ranges (anchor, its position, range less bias); the anchors
        used, or None when the frame is one too many in which most failed the gate."""
        prior = pose.state
        rows, innovations = lever_arm_rows(
            prior, arm, [(a, m) for _, a, m in ranges], height=self.height, size=self.n
        )
        if self.offset is not None:  # every range is its distance plus the common offset
            k = self.offset
            for row in rows:
                row[k] = 1.0
            innovations = [v - prior[k] for v in innovations]
        spread = spreads(pose.cov, rows)
        noise = self.range_var
        learnt = self.noises
        if learnt is not None:
            noise = learnt.var  # the body's learnt noise, as the frame found it
            for v, w in zip(innovations, spread, strict=True):
                learnt.observe(v, w)
        noises = [self.gate.noise(v, w, noise) for v, w in zip(innovations, spread, strict=True)]
        gated = noises.count(None)
        if 2 * gated > len(noises):
            pose.bad += 1
            if pose.bad >= self.restart_after:
                return None
        else:
            pose.bad = 0
        if gated == len(noises):
            return ()
        kept: tuple[list[list[float]], list[float], list[float]] = ([], [], [])
        for row, v, r in zip(rows, innovations, noises, strict=True):
            if r is not None:
                kept[0].append(row)
                kept[1].append(v)
                kept[2].append(r)
        update_rows(pose, *kept)
        pose.state[YAW] = wrap_angle(pose.state[YAW])
        return tuple(r[0] for r, n in zip(ranges, noises, strict=True) if n is not None)

    def _estimate(
        self, pose: _Pose, frame: UwbFrame, anchors: tuple[str, ...], gdop: float | None = None
    ) -> Estimate:
        p = pose.cov
        s = pose.state
        return Estimate(
            frame.stamp_ns,
            self.body_id,
            NAME,
            Point(s[X], s[Y], self.height),
            (p[X][X], p[X][Y], 0.0, p[Y][X], p[Y][Y], 0.0, 0.0, 0.0, 0.0),
            wrap_angle(s[YAW]),
            anchors,
            gdop,
            tuple(v for row in p[:3] for v in row[:3]),
        )
