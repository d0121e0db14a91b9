"""The EKF's holonomic motion model: constant velocity in x, y (and z), heading left out.

For a platform whose heading and direction of travel are independent — a pushed trolley, a tag
carried by a person, a drone — the differential-drive model (heading = direction of travel,
compass fused) is false, and fusing the compass makes the filter worse than least squares.
State ``[x, y, vx, vy]``, or in 3D (``estimators.ekf.dimensions``, by default decided from the
anchors: :mod:`augbot.estimators.dimensions`) ``[x, y, vx, vy, z, vz]``;
white-acceleration process noise (``estimators.ekf.accel_noise``), one scalar update per range.
The IMU is not used (counted ``imu_unused``).

In 3D the filter starts from a 3D least-squares fix (with the tag-height prior when the anchors
lie near one plane, see :mod:`augbot.estimators.least_squares`). Ranges then carry z; when they
stop doing so, so that z grows more uncertain than the prior (``tag.height_std_m``) says, the
prior is applied once more (counted ``z_prior``), so z never wanders further than the prior
allows. With anchors in a level plane a range cannot tell above it from below: the filter is kept
on the prior's side, reflected back when it drifts across (counted ``mirror_side``).

In the plane (``dimensions`` 2), the ranges' common offset is a state too
(``estimators.ekf.range_offset``, on by default): uncalibrated ranges all run long by about the
antenna delay, and a tag among anchors on every side tells that apart from its position (on the
shared trolley, uncalibrated: 0.18/0.16/0.14 m without it, 0.09/0.09/0.09 m with it, against
least squares' 0.18/0.16/0.15 m). Not in 3D: with anchors near one plane, a common offset and
the height move every range alike (measured on ``sim_drone.toml``: 3D errors 0.11 → 0.22 m).

Range updates are robust when ``estimators.ekf.robust = "huber"``: a range whose normalised
innovation exceeds ``huber_k`` is down-weighted (its variance inflated by the ratio, one Huber
IRLS step), not thrown away; only beyond ``gate_sigma`` is it rejected (``gated``). So biased
ranges still inform the fix instead of being discarded one by one.
"""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING

from augbot.estimators import Common
from augbot.estimators.dimensions import prior_held
from augbot.estimators.filter_bank import (
    Filter,
    FilterBank,
    Matrix,
    start_covariance,
    trace_predict,
    trace_predicted,
)
from augbot.estimators.kalman import compiled
from augbot.estimators.kalman.height import height_update
from augbot.estimators.least_squares import NAME as LEAST_SQUARES
from augbot.estimators.least_squares import THIN, LeastSquares, LeastSquaresConfig
from augbot.geometry.multilateration import Fix, LevelPlanes
from augbot.messages import Estimate, ImuSample, Message, Point, UwbFrame

if TYPE_CHECKING:
    from augbot.estimators.ekf import EkfConfig

X, Y, VX, VY, Z, VZ = range(6)
INITIAL_SPEED_STD = 1.0
#: The ranges' common offset (m): its start-up uncertainty, and its drift (m/√s).
INITIAL_OFFSET_STD = 0.3
OFFSET_DRIFT = 0.01


class HolonomicFilters(FilterBank):
    """One constant-velocity filter per tag; :meth:`update` as an estimator's."""

    def __init__(
        self, settings: EkfConfig, common: Common, name: str, rejected: Counter[str]
    ) -> None:
        self._solver_settings = common.section(LEAST_SQUARES, LeastSquaresConfig)
        self._common = common
        super().__init__(
            settings, common, LeastSquares(self._solver_settings, common, name=name), name,
            rejected,
        )  # fmt: skip
        self.height_var = common.tag_height_std_m**2
        # calibrated ranges (biases configured) have had their common part taken out already
        self.range_offset = settings.range_offset and not common.calibrated
        self.retune(settings)
        #: Anchor layout → the plane they lie in when level and thin (None when not).
        self._planes = LevelPlanes(THIN)
        #: 2 or 3 (``auto``: decided from the anchors, once, by :meth:`_dimensions`).
        self._chooser = common.dimensions(settings.dimensions)
        self.dimensions: int = 0
        if self._chooser.value is not None:
            self._dimensions(self._chooser.value)

    def _dimensions(self, dimensions: int) -> None:
        """The state's size and the start's solver for ``dimensions``."""
        self.dimensions = dimensions
        solver = self._solver_settings.model_copy(update={"dimensions": dimensions})
        self._init = LeastSquares(solver, self._common, name=self.name)
        self.n = 6 if dimensions == 3 else 4
        #: (position, velocity) index pairs.
        self.pairs = ((X, VX), (Y, VY), (Z, VZ))[:dimensions]
        self.position_index = (X, Y, Z)[:dimensions]
        self.z_index = Z if dimensions == 3 else None
        self.offset_index = None
        if self.range_offset and dimensions == 2:
            self.offset_index = self.n
            self.n += 1

    def retune(self, settings: EkfConfig) -> None:
        """The gate and the acceleration noise from now on; the filters go on."""
        self.gate.gate2 = settings.gate_sigma**2
        self.accel_q = settings.accel_noise**2

    def update(self, message: Message) -> list[Estimate]:
        """A prediction and a correction per UWB frame; the IMU is counted and left out."""
        if isinstance(message, UwbFrame):
            if not self.dimensions:
                layout = [(r.position.x, r.position.y, r.position.z) for r in message.ranges]
                self._dimensions(self._chooser.decide(layout))
            f = self._frame(message)
            if f is None:
                return []
            if self.dimensions == 3:
                self._prior_side(f, message)
            c = f.cov
            s = f.state
            if self.dimensions == 3:
                covariance = tuple(c[i][j] for i in (X, Y, Z) for j in (X, Y, Z))
                position = Point(s[X], s[Y], s[Z])
                # the ranges have not narrowed z much below the prior's spread
                from_prior = prior_held(c[Z][Z], self.height_var)
            else:
                covariance = (c[X][X], c[X][Y], 0.0, c[Y][X], c[Y][Y], 0.0, 0.0, 0.0, 0.0)
                position = Point(s[X], s[Y], self.height)
                from_prior = True
            anchors, gdop = self.quality(f, position.z)
            return [
                Estimate(message.stamp_ns, message.tag_id, self.name, position, covariance,
                         anchors=anchors, gdop=gdop, z_from_prior=from_prior)
            ]  # fmt: skip
        if isinstance(message, ImuSample):
            self.rejected["imu_unused"] += 1
        return []

    def _initial(self, fix: Fix, frame: UwbFrame) -> Filter:
        cov = start_covariance(fix, self.range_var, self.n)
        cov[VX][VX] = cov[VY][VY] = INITIAL_SPEED_STD**2
        state = [fix.x, fix.y, 0.0, 0.0]
        if self.dimensions == 3:
            u = fix.unit_covariance
            cov[Z][Z] = u[8] * self.range_var
            cov[X][Z] = cov[Z][X] = u[2] * self.range_var
            cov[Y][Z] = cov[Z][Y] = u[5] * self.range_var
            cov[VZ][VZ] = INITIAL_SPEED_STD**2
            state += [fix.z, 0.0]
        if self.offset_index is not None:
            cov[self.offset_index][self.offset_index] = INITIAL_OFFSET_STD**2
            state.append(0.0)
        return Filter(state, cov, frame.stamp_ns)

    def _predict_to(self, f: Filter, stamp_ns: int) -> bool:
        if stamp_ns < f.stamp_ns:
            self.rejected["out_of_order"] += 1
            return False
        self._predict(f, stamp_ns)
        if self.dimensions == 3 and f.cov[Z][Z] > self.height_var:
            self._update_z(f)
        return True

    def _predict(self, f: Filter, stamp_ns: int) -> None:
        dt = (stamp_ns - f.stamp_ns) / 1e9
        f.stamp_ns = stamp_ns
        if dt == 0.0:
            return
        if f.trace is not None:
            trace_predict(f, self._transition(dt))
        kernel = compiled.kernel
        if compiled.KERNEL == "c" and kernel is not None:
            o = self.offset_index
            f.cov = kernel.predict_holonomic(
                f.state, f.cov, dt, self.pairs, self.accel_q, -1 if o is None else o,
                OFFSET_DRIFT**2,
            )  # fmt: skip
        else:
            self._predict_python(f, dt)
        if f.trace is not None:
            trace_predicted(f)

    def _predict_python(self, f: Filter, dt: float) -> None:
        """The prediction by ``dt`` (s), in Python (as the compiled one computes it)."""
        s = f.state
        rows = [list(r) for r in f.cov]
        for pos, vel in self.pairs:
            s[pos] += s[vel] * dt
            # P = F P Fᵀ with F = I + dt·e_pos e_velᵀ: the row, then the column
            rp, rv = rows[pos], rows[vel]
            for j in range(self.n):
                rp[j] += dt * rv[j]
            for r in rows:
                r[pos] += dt * r[vel]
        q = self.accel_q
        q3, q2, q1 = q * dt**3 / 3, q * dt**2 / 2, q * dt
        for pos, vel in self.pairs:
            rows[pos][pos] += q3
            rows[pos][vel] += q2
            rows[vel][pos] += q2
            rows[vel][vel] += q1
        if self.offset_index is not None:
            rows[self.offset_index][self.offset_index] += OFFSET_DRIFT**2 * dt
        f.cov = rows

    def _transition(self, dt: float) -> Matrix:
        f = [[1.0 if i == j else 0.0 for j in range(self.n)] for i in range(self.n)]
        for pos, vel in self.pairs:
            f[pos][vel] = dt
        return f

    def _prior_side(self, f: Filter, frame: UwbFrame) -> None:
        """With anchors in a level plane, ranges fit a tag above it exactly as well as its mirror
        image below: keep the filter on the side the height prior is on, reflecting it (z and vz)
        back when it drifts across (counted ``mirror_side``)."""
        anchors = tuple((r.position.x, r.position.y, r.position.z) for r in frame.ranges)
        plane = self._planes.of(anchors)
        if plane is None:
            return
        x, y, z = f.state[X], f.state[Y], f.state[Z]
        surface = plane.height_at(x, y)
        if (z - surface) * (self.height - surface) >= 0:
            return
        self.rejected["mirror_side"] += 1
        # the reflection R = I - 2 n nᵀ, on the position and on the velocity: J P Jᵀ
        n = plane.normal
        r = [[(1.0 if i == j else 0.0) - 2 * n[i] * n[j] for j in range(3)] for i in range(3)]
        j = [[1.0 if a == b else 0.0 for b in range(self.n)] for a in range(self.n)]
        for block in ((X, Y, Z), (VX, VY, VZ)):
            for bi, a in enumerate(block):
                for bj, b in enumerate(block):
                    j[a][b] = r[bi][bj]
        v = [f.state[VX], f.state[VY], f.state[VZ]]
        f.state[X], f.state[Y], f.state[Z] = plane.mirror(x, y, z)
        f.state[VX], f.state[VY], f.state[VZ] = (
            sum(r[i][k] * v[k] for k in range(3)) for i in range(3)
        )
        jp = [
            [sum(j[a][k] * f.cov[k][b] for k in range(self.n)) for b in range(self.n)]
            for a in range(self.n)
        ]
        f.cov = [
            [sum(jp[a][k] * j[b][k] for k in range(self.n)) for b in range(self.n)]
            for a in range(self.n)
        ]

    def _update_z(self, f: Filter) -> None:
        """The tag-height prior as one measurement of z."""
        self.rejected["z_prior"] += 1
        height_update(f, self.height, index=Z, noise=self.height_var)
