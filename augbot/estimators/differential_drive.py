"""The EKF's differential-drive motion model: heading = direction of travel, compass fused.

State ``[x, y, heading, speed, turn rate]``, a constant-speed, constant-turn-rate motion model,
and the ranges' common offset after them (``estimators.ekf.range_offset``, on by default, off when
the ranges are calibrated), as in :mod:`~augbot.estimators.holonomic`: uncalibrated ranges all run
long by about the antenna delay, and a filter without that state predicts them worse than one
with it. Under the ``auto`` model the two would then be told apart by the offset, not by the
motion: an AlphaBot2 with ranges 0.12–0.28 m long was taken as holonomic 99.97% of the time,
and published no heading. Last, the compass's own offset (``estimators.ekf.compass_bias``, on
by default): the compass reads heading plus that offset, a mounting turned a little or a field
bent indoors, which the ranges tell apart from the heading through the motion. Without it, a
compass 10° off (``sim.toml`` seed 1) made ``ekf`` 0.166 → 0.232 m, the model holonomic 98% of
the time and the heading 9.9° off; with it 0.167 m, differential drive, 2.2°.

* Each IMU sample predicts the state to its stamp (its forward acceleration drives the speed when
  ``use_accel`` is on) and then corrects the heading with the compass yaw.
* Each UWB frame predicts to its stamp and applies every range as its own scalar update, after a
  Mahalanobis gate: a range whose innovation is more than ``gate_sigma`` standard deviations off
  is rejected (NLoS, mostly) and counted. When most ranges of a frame fail the gate, it is the
  filter that is wrong, not the anchors; after ``restart_after_bad_frames`` such frames in a row
  the filter restarts from that frame's least-squares fix (keeping its heading).
* The filter starts at the first frame that gives a least-squares fix, with the heading of the
  last compass reading. With several tags on one body (``body.lever_arms``) the IMU's samples
  are every tag's: the compass turns them all.
* Measurements older than the filter's time are dropped and counted (``out_of_order``); they are
  never applied out of order.
* The compass is checked against the direction of travel: over each stretch the filter travels
  (at least 1 m, and 8 times least squares' position sigma, so that the stretch's direction is
  known to a few degrees), the compass's mean against that stretch's direction between the
  least-squares fixes at its ends (never the filter's own track, which follows the compass). When
  4 of the last 5 stretches disagree by more than 30°, the platform is not what this model
  assumes (it moves sideways, or the compass is turned against the body); the compass stops
  being fused for that tag (counted ``compass_disagrees`` once, then ``compass_unused``; logged
  once at WARNING), and the heading is carried by the ranges through the motion alone.

Plain Python on 5×5 lists: at this size that is several times faster than numpy.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from dataclasses import replace
from typing import TYPE_CHECKING

from augbot.estimators import Common, time_break
from augbot.estimators.filter_bank import (
    Filter,
    FilterBank,
    start_covariance,
    trace_predict,
    trace_predicted,
    trace_stepped,
)
from augbot.estimators.holonomic import INITIAL_OFFSET_STD
from augbot.estimators.kalman import compiled
from augbot.estimators.kalman.heading import heading_update
from augbot.estimators.least_squares import NAME as LEAST_SQUARES
from augbot.estimators.least_squares import LeastSquares, LeastSquaresConfig
from augbot.geometry.angles import wrap_angle, yaw_of
from augbot.geometry.multilateration import Fix
from augbot.messages import Estimate, ImuSample, Message, Point, UwbFrame

if TYPE_CHECKING:
    from augbot.estimators.ekf import EkfConfig

log = logging.getLogger(__name__)

N = 5
X, Y, HEADING, SPEED, TURN = range(N)
#: The compass offset's start-up uncertainty (a mounting error, a bent field) and its drift.
INITIAL_COMPASS_BIAS_STD = math.radians(10.0)
COMPASS_BIAS_DRIFT = math.radians(0.01)  # rad/√s
#: ... and its bound: an offset larger than this is no mounting error (see :class:`CompassCheck`).
COMPASS_BIAS_MAX = math.radians(20.0)
#: The ranges' common offset's index in the state, when it is one, and its drift (m/√s): a
#: tenth of the holonomic model's. The antenna delay does not wander; a freer offset soaks up
#: range noise, measured on ``sim.toml`` seed 1 (5 anchors, σ 0.5 m, no offset): ``ekf`` 0.1641 m
#: without the state, 0.1668 with a drift of 0.01, 0.1656 with 0.001 (and, with ranges 0.12–0.28 m
#: long, σ 0.1 m: 0.064 and 0.059 m).
OFFSET = N
OFFSET_DRIFT = 0.001
#: Start-up uncertainty of the states the first fix does not give.
INITIAL_HEADING_STD = math.radians(30)
INITIAL_SPEED_STD = 1.0
INITIAL_TURN_STD = 1.0
Matrix = list[list[float]]


#: The compass is checked against the direction of each stretch the filter travels: at least this
#: long, and this many times least squares' position sigma.
STRETCH_M = 1.0
STRETCH_SIGMAS = 8.0
#: A stretch disagrees when the compass's mean over it is this far from the stretch's direction;
DISAGREE_RAD = math.radians(30.0)
#: ... and the compass is no longer fused when this many of the last :data:`STRETCHES` disagree.
DISAGREE_OF = 4
STRETCHES = 5


class CompassCheck:
    """One tag's compass against its direction of travel: the differential-drive model says they
    are one; on a platform where they are not (a trolley pushed sideways, a tag carried by a
    person, a drone), fusing the compass makes the filter worse than least squares."""

    __slots__ = ("cos", "fix", "length", "recent", "sin", "start", "trusted")

    def __init__(self) -> None:
        self.trusted = True
        #: Where the filter was, and least squares' fix there, when the stretch began.
        self.start: tuple[float, float] | None = None
        self.fix: Fix | None = None
        self.length = STRETCH_M
        self.sin = self.cos = 0.0
        self.recent: deque[bool] = deque(maxlen=STRETCHES)

    def reading(self, yaw: float) -> None:
        """A compass reading during the current stretch."""
        self.sin += math.sin(yaw)
        self.cos += math.cos(yaw)

    def moved(
        self, x: float, y: float, frame: UwbFrame, bank: FilterBank, range_var: float
    ) -> bool:
        """The filter is at (x, y) after ``frame``: True when this ends the compass's trust.

        The filter's own track follows the compass it fuses, so the stretch's direction is taken
        from least squares (which never sees the compass) at its two ends."""
        if self.start is not None and math.dist((x, y), self.start) < self.length:
            return False
        fix = bank.least_squares_fix(frame)
        if self.fix is not None and fix is not None and (self.sin or self.cos):
            dx, dy = fix.x - self.fix.x, fix.y - self.fix.y
            if math.hypot(dx, dy) > self.length / 2:
                compass = math.atan2(self.sin, self.cos)
                self.recent.append(abs(wrap_angle(compass - math.atan2(dy, dx))) > DISAGREE_RAD)
        self.start, self.fix = (x, y), fix
        self.sin = self.cos = 0.0
        if fix is not None:
            # long enough that the ends' own noise turns the direction by a few degrees only
            u = fix.unit_covariance
            self.length = max(STRETCH_M, STRETCH_SIGMAS * math.sqrt((u[0] + u[4]) * range_var))
        if sum(self.recent) >= DISAGREE_OF:
            self.trusted = False
            return True
        return False


def _jacobian(c: float, s: float, speed: float, dt: float, n: int = N) -> Matrix:
    """The motion model's transition Jacobian at heading (cos c, sin s) and ``speed``, for a
    state of ``n`` (the offsets after the fifth carried as they are)."""
    rows: Matrix = [
        [1, 0, -speed * s * dt, c * dt, 0],
        [0, 1, speed * c * dt, s * dt, 0],
        [0, 0, 1, 0, dt],
        [0, 0, 0, 1, 0],
        [0, 0, 0, 0, 1],
    ]
    if n == N:
        return rows
    rest = [0.0] * (n - N)
    return [r + rest for r in rows] + [
        [1.0 if j == k else 0.0 for j in range(n)] for k in range(N, n)
    ]


class DifferentialDriveFilters(FilterBank):
    """One differential-drive filter per tag; :meth:`update` as an estimator's."""

    def __init__(
        self,
        settings: EkfConfig,
        common: Common,
        name: str,
        rejected: Counter[str],
        *,
        advise: bool = True,
    ) -> None:
        """``advise``: when the compass disagrees, suggest the holonomic model in the warning
        (not when the multiple-model EKF already runs it beside this one)."""
        self.advise = advise
        #: Publish the heading only while the tag's compass is fused (the multiple-model EKF's
        #: choice: without one the heading is only the direction of travel; see
        #: :meth:`compass_fused`).
        self.heading_needs_compass = False
        self.use_accel = settings.use_accel
        self.heading_offset = math.radians(common.heading_offset_deg)
        self._last_yaw: dict[str, float] = {}
        self._compass: dict[str, CompassCheck] = {}
        section = common.section(LEAST_SQUARES, LeastSquaresConfig)
        if section.dimensions == "auto":  # a planar model starts from a planar fix
            section = section.model_copy(update={"dimensions": 2})
        solver = LeastSquares(section, common, name=name)
        super().__init__(settings, common, solver, name, rejected)
        self.retune(settings)
        self.angles = (HEADING,)
        # calibrated ranges (biases configured) have had their common part taken out already
        if settings.range_offset and not common.calibrated:
            self.offset_index = OFFSET
        self.n = N if self.offset_index is None else N + 1
        #: The compass offset's index in the state (last), when it is one.
        self.bias_index: int | None = None
        if settings.compass_bias:
            self.bias_index = self.n
            self.n += 1
        #: With several tags on a body (``body.lever_arms``): an IMU sample of the body or of
        #: any of its tags is every tag's (one compass turns them all).
        self._body_tags = tuple(common.lever_arms)
        self._on_body = common.on_body

    def compass_fused(self, tag_id: str) -> bool:
        """Whether the tag's compass is being fused: it has one, and it agrees with the direction
        of travel. Without, the filter's heading is only its direction of travel."""
        check = self._compass.get(tag_id)
        return check is not None and check.trusted

    def retune(self, settings: EkfConfig) -> None:
        """The gate and the noise densities from now on; the filters go on."""
        self.heading_var = math.radians(settings.heading_std_deg) ** 2
        self.gate.gate2 = settings.gate_sigma**2
        self.accel_q = settings.accel_noise**2
        self.turn_q = settings.angular_accel_noise**2

    def update(self, message: Message) -> list[Estimate]:
        """Predict and correct with one message; an estimate after each UWB frame."""
        if isinstance(message, ImuSample):
            if message.tag_id in self._on_body:  # the body's IMU turns every tag on it
                for tag in self._body_tags:
                    self._imu(replace(message, tag_id=tag))
            else:
                self._imu(message)
            return []
        if isinstance(message, UwbFrame):
            return self._uwb(message)
        return []

    # -- measurements ---------------------------------------------------------------------

    def _imu(self, sample: ImuSample) -> None:
        yaw = wrap_angle(yaw_of(sample.orientation) + self.heading_offset)
        check = self._compass.get(sample.tag_id)
        if check is None:
            check = self._compass[sample.tag_id] = CompassCheck()
        # the check reads the compass as it is: a compass turned far against the direction of
        # travel and a body moving sideways look alike, and the offset learnt is kept small
        check.reading(yaw)
        f = self._filters.get(sample.tag_id)
        if check.trusted:
            self._last_yaw[sample.tag_id] = yaw
        if f is None:
            return
        if why := time_break(f.stamp_ns, sample.stamp_ns, self.max_gap_ns):
            self.rejected[why] += 1
            self.forget(sample.tag_id)  # the next UWB frame starts it afresh
            return
        accel = sample.linear_acceleration.x
        fused = yaw if check.trusted else None
        if compiled.KERNEL == "c" and self.n <= compiled.MAX_STATES:
            if not self._imu_compiled(f, sample.stamp_ns, accel, fused):
                return
        else:
            if not self._predict(f, sample.stamp_ns, accel):
                return
            if fused is not None:
                self._fuse_compass(f, fused)
        if fused is None:
            self.rejected["compass_unused"] += 1

    def _fuse_compass(self, f: Filter, yaw: float) -> None:
        """The compass's ``yaw`` applied to the heading (and its own offset, when a state)."""
        b = self.bias_index
        heading_update(f, yaw, index=HEADING, noise=self.heading_var, bias=b)
        if b is not None and abs(f.state[b]) > COMPASS_BIAS_MAX:
            # beyond a mounting error: held at the bound (a body carried sideways is not a
            # compass turned 90°, and this model is not to fit it by turning its compass)
            f.state[b] = math.copysign(COMPASS_BIAS_MAX, f.state[b])

    def _imu_compiled(
        self, f: Filter, stamp_ns: int, accel: float | None, yaw: float | None
    ) -> bool:
        """:meth:`_predict` and :meth:`_fuse_compass` (``yaw`` None: no compass) in one compiled
        call, to the same bits; where they would raise, they run (and raise) themselves."""
        kernel = compiled.kernel
        assert kernel is not None
        if not self._in_order(f, stamp_ns):
            return False
        o, b = self.offset_index, self.bias_index
        done = kernel.drive_imu(
            f.state, f.cov, (stamp_ns - f.stamp_ns) / 1e9, self.use_accel and accel is not None,
            accel or 0.0, self.accel_q, self.turn_q, -1 if o is None else o, OFFSET_DRIFT**2,
            -1 if b is None else b, COMPASS_BIAS_DRIFT**2, f.trace is not None, yaw is not None,
            yaw or 0.0, self.heading_var, COMPASS_BIAS_MAX,
        )  # fmt: skip
        if done is None:  # the Python raises here: let it, with what it changes first
            self._predict(f, stamp_ns, accel)
            if yaw is not None:
                self._fuse_compass(f, yaw)
            return True
        f.stamp_ns = stamp_ns
        f.state, f.cov, packs = done
        if packs is not None:
            trace_stepped(f, packs)
        return True

    def _uwb(self, frame: UwbFrame) -> list[Estimate]:
        f = self._frame(frame)
        if f is None:
            return []
        check = self._compass.get(frame.tag_id)
        if (
            check is not None
            and check.trusted
            and check.moved(f.state[X], f.state[Y], frame, self, self.range_var)
        ):
            self.rejected["compass_disagrees"] += 1
            log.log(
                logging.WARNING if self.advise else logging.INFO,
                "%s: tag %s: the compass disagrees with the direction of travel (by %.0f° or "
                "more on %d of the last %d stretches of %.1f m): it is no longer fused%s",
                self.name,
                frame.tag_id,
                math.degrees(DISAGREE_RAD),
                DISAGREE_OF,
                len(check.recent),
                check.length,
                "; is the platform holonomic (estimators.ekf.motion_model = 'holonomic')?"
                if self.advise
                else " by its differential-drive filter",
            )
        return [self._estimate(f, frame)]

    def _initial(self, fix: Fix, frame: UwbFrame) -> Filter:
        heading = self._last_yaw.get(frame.tag_id)
        cov = start_covariance(fix, self.range_var, self.n)
        cov[HEADING][HEADING] = self.heading_var if heading is not None else math.pi**2
        cov[SPEED][SPEED] = INITIAL_SPEED_STD**2
        cov[TURN][TURN] = INITIAL_TURN_STD**2
        state = [fix.x, fix.y, heading or 0.0, 0.0, 0.0]
        if self.offset_index is not None:
            cov[OFFSET][OFFSET] = INITIAL_OFFSET_STD**2
            state.append(0.0)
        if (b := self.bias_index) is not None:
            # the heading is the compass's less its offset: as uncertain, and against it
            v = INITIAL_COMPASS_BIAS_STD**2
            cov[b][b] = v
            if heading is not None:
                cov[HEADING][HEADING] += v
                cov[HEADING][b] = cov[b][HEADING] = -v
            state.append(0.0)
        return Filter(state, cov, frame.stamp_ns)

    def _carry(self, old: Filter, new: Filter) -> None:
        """The ranges' offset and the compass's go on; a heading taken from the compass is the
        compass less the offset carried, as uncertain as both."""
        super()._carry(old, new)
        b = self.bias_index
        if b is None:
            return
        had = new.cov[HEADING][b] != 0.0  # the new heading is the compass's
        bias = self.carry_state(old, new, b)
        if bias is not None and had:
            v = new.cov[b][b]
            new.state[HEADING] = wrap_angle(new.state[HEADING] - bias)
            new.cov[HEADING][HEADING] = self.heading_var + v
            new.cov[HEADING][b] = new.cov[b][HEADING] = -v

    def _predict_to(self, f: Filter, stamp_ns: int) -> bool:
        return self._predict(f, stamp_ns, None)

    def _estimate(self, f: Filter, frame: UwbFrame) -> Estimate:
        p = f.cov
        covariance = (p[X][X], p[X][Y], 0.0, p[Y][X], p[Y][Y], 0.0, 0.0, 0.0, 0.0)
        anchors, gdop = self.quality(f, self.height)
        return Estimate(
            frame.stamp_ns,
            frame.tag_id,
            self.name,
            Point(f.state[X], f.state[Y], self.height),
            covariance,
            wrap_angle(f.state[HEADING])
            if not self.heading_needs_compass or self.compass_fused(frame.tag_id)
            else None,
            anchors,
            gdop,
            z_from_prior=True,
        )

    # -- the filter -----------------------------------------------------------------------

    def _in_order(self, f: Filter, stamp_ns: int) -> bool:
        """Whether ``stamp_ns`` is not in ``f``'s past (one that is, counted ``out_of_order``)."""
        if stamp_ns < f.stamp_ns:
            self.rejected["out_of_order"] += 1
            return False
        return True

    def _predict(self, f: Filter, stamp_ns: int, accel: float | None) -> bool:
        """Advance ``f`` to ``stamp_ns``; False (and counted) for a message from its past."""
        if not self._in_order(f, stamp_ns):
            return False
        dt = (stamp_ns - f.stamp_ns) / 1e9
        f.stamp_ns = stamp_ns
        if dt == 0.0:
            return True
        kernel = compiled.kernel if compiled.KERNEL == "c" else None
        if f.trace is not None:
            heading, speed = f.state[HEADING], f.state[SPEED]
            c, s = math.cos(heading), math.sin(heading)
            jacobian = _jacobian if kernel is None else kernel.drive_jacobian
            trace_predict(f, jacobian(c, s, speed, dt, self.n))
        if kernel is not None:
            o, b = self.offset_index, self.bias_index
            f.cov = kernel.predict_drive(
                f.state, f.cov, dt, self.use_accel and accel is not None, accel or 0.0,
                self.accel_q, self.turn_q, -1 if o is None else o, OFFSET_DRIFT**2,
                -1 if b is None else b, COMPASS_BIAS_DRIFT**2,
            )  # fmt: skip
        else:
            self._predict_python(f, dt, accel)
        if f.trace is not None:
            trace_predicted(f)
        return True

    def _predict_python(self, f: Filter, dt: float, accel: float | None) -> None:
        """The prediction by ``dt`` (s), in Python (as the compiled one computes it)."""
        s = f.state
        heading, speed = s[HEADING], s[SPEED]
        c, si = math.cos(heading), math.sin(heading)
        s[X] += speed * c * dt
        s[Y] += speed * si * dt
        s[HEADING] = wrap_angle(heading + s[TURN] * dt)
        if self.use_accel and accel is not None:
            s[SPEED] = speed + accel * dt
        # P = F P Fᵀ + Q, with F = I + G and G non-zero only at (0,2) (0,3) (1,2) (1,3) (2,4):
        # F P changes rows 0-2, (F P) Fᵀ then columns 0-2 of every row (the offsets' rows and
        # columns, when there, only there)
        g02, g03 = -speed * si * dt, c * dt
        g12, g13 = speed * c * dt, si * dt
        p0, p1, p2, p3, p4, *offset = f.cov
        a0 = [x0 + g02 * x2 + g03 * x3 for x0, x2, x3 in zip(p0, p2, p3, strict=True)]
        a1 = [x1 + g12 * x2 + g13 * x3 for x1, x2, x3 in zip(p1, p2, p3, strict=True)]
        a2 = [x2 + dt * x4 for x2, x4 in zip(p2, p4, strict=True)]
        if len(offset) == 2:  # the ranges' offset and the compass's
            rows = [
                [r0 + g02 * r2 + g03 * r3, r1 + g12 * r2 + g13 * r3, r2 + dt * r4, r3, r4, r5, r6]
                for r0, r1, r2, r3, r4, r5, r6 in (a0, a1, a2, p3, p4, *offset)
            ]
        elif offset:  # one of them (calibrated ranges, or the compass's not estimated)
            rows = [
                [r0 + g02 * r2 + g03 * r3, r1 + g12 * r2 + g13 * r3, r2 + dt * r4, r3, r4, r5]
                for r0, r1, r2, r3, r4, r5 in (a0, a1, a2, p3, p4, offset[0])
            ]
        else:
            rows = [
                [r0 + g02 * r2 + g03 * r3, r1 + g12 * r2 + g13 * r3, r2 + dt * r4, r3, r4]
                for r0, r1, r2, r3, r4 in (a0, a1, a2, p3, p4)
            ]
        qa = self.accel_q
        qt = self.turn_q
        rows[0][0] += qa * dt**3 / 3
        rows[1][1] += qa * dt**3 / 3
        rows[SPEED][SPEED] += qa * dt
        rows[HEADING][HEADING] += qt * dt**3 / 3
        rows[HEADING][TURN] += qt * dt**2 / 2
        rows[TURN][HEADING] += qt * dt**2 / 2
        rows[TURN][TURN] += qt * dt
        if self.offset_index is not None:
            rows[OFFSET][OFFSET] += OFFSET_DRIFT**2 * dt
        if self.bias_index is not None:
            rows[self.bias_index][self.bias_index] += COMPASS_BIAS_DRIFT**2 * dt
        f.cov = rows
