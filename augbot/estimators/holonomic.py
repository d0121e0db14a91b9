"""The EKF's holonomic motion model: constant velocity in x and y, heading left out.

For a platform whose heading and direction of travel are independent — a pushed trolley, a tag
carried by a person, a drone at one height — the differential-drive model (heading = direction
of travel, compass fused) is false, and fusing the compass makes the filter worse than least
squares. State ``[x, y, vx, vy]``, white-acceleration process noise
(``estimators.ekf.accel_noise``),
one scalar update per range. The IMU is not used (counted ``imu_unused``).

Range updates are robust when ``estimators.ekf.robust = "huber"``: a range whose normalised
innovation exceeds ``huber_k`` is down-weighted (its variance inflated by the ratio, one Huber
IRLS step), not thrown away; only beyond ``gate_sigma`` is it rejected (``gated``). So biased
ranges still inform the fix instead of being discarded one by one.
"""

from __future__ import annotations

import math
from collections import Counter

from augbot.config import EkfConfig
from augbot.estimators import Common
from augbot.estimators.filter_bank import (
    Filter,
    FilterBank,
    start_covariance,
    trace_predict,
    trace_predicted,
)
from augbot.estimators.least_squares import LeastSquares
from augbot.geometry.multilateration import Fix
from augbot.messages import Estimate, ImuSample, Message, Point, UwbFrame

N = 4
X, Y, VX, VY = range(N)
INITIAL_SPEED_STD = 1.0


class HolonomicFilters(FilterBank):
    """One constant-velocity filter per tag; :meth:`update` as an estimator's."""

    def __init__(
        self, settings: EkfConfig, common: Common, name: str, rejected: Counter[str]
    ) -> None:
        init = LeastSquares(common.least_squares, common, name=name)
        super().__init__(init, common.range_bias(), settings.restart_after_bad_frames, rejected)
        self.name = name
        self.height = common.tag_height_m
        self.range_var = common.range_std_m**2
        self.gate2 = settings.gate_sigma**2
        self.huber_k = settings.huber_k if settings.robust == "huber" else math.inf
        self.accel_q = settings.accel_noise**2

    def update(self, message: Message) -> list[Estimate]:
        """A prediction and a correction per UWB frame; the IMU is counted and left out."""
        if isinstance(message, UwbFrame):
            f = self._frame(message)
            if f is None:
                return []
            c = f.cov
            covariance = (c[X][X], c[X][Y], 0.0, c[Y][X], c[Y][Y], 0.0, 0.0, 0.0, 0.0)
            position = Point(f.state[X], f.state[Y], self.height)
            return [Estimate(message.stamp_ns, message.tag_id, self.name, position, covariance)]
        if isinstance(message, ImuSample):
            self.rejected["imu_unused"] += 1
        return []

    def _initial(self, fix: Fix, frame: UwbFrame) -> Filter:
        cov = start_covariance(fix, self.range_var, N)
        cov[VX][VX] = cov[VY][VY] = INITIAL_SPEED_STD**2
        return Filter([fix.x, fix.y, 0.0, 0.0], cov, frame.stamp_ns)

    def _predict_to(self, f: Filter, stamp_ns: int) -> bool:
        if stamp_ns < f.stamp_ns:
            self.rejected["out_of_order"] += 1
            return False
        self._predict(f, stamp_ns)
        return True

    def _predict(self, f: Filter, stamp_ns: int) -> None:
        dt = (stamp_ns - f.stamp_ns) / 1e9
        f.stamp_ns = stamp_ns
        if dt == 0.0:
            return
        if f.trace is not None:
            trace_predict(f, [[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]])
        s = f.state
        s[X] += s[VX] * dt
        s[Y] += s[VY] * dt
        # P = F P Fᵀ + Q with F = I + dt·(e_x e_vxᵀ + e_y e_vyᵀ)
        p0, p1, p2, p3 = f.cov
        a0 = [u + dt * w for u, w in zip(p0, p2, strict=True)]
        a1 = [u + dt * w for u, w in zip(p1, p3, strict=True)]
        rows = [[r0 + dt * r2, r1 + dt * r3, r2, r3] for r0, r1, r2, r3 in (a0, a1, p2, p3)]
        q = self.accel_q
        q3, q2, q1 = q * dt**3 / 3, q * dt**2 / 2, q * dt
        for pos, vel in ((X, VX), (Y, VY)):
            rows[pos][pos] += q3
            rows[pos][vel] += q2
            rows[vel][pos] += q2
            rows[vel][vel] += q1
        f.cov = rows
        if f.trace is not None:
            trace_predicted(f)

    def _update_range(self, f: Filter, ax: float, ay: float, az: float, measured: float) -> bool:
        """Apply one range, down-weighted past ``huber_k``; False when the gate rejected it."""
        s = f.state
        dx, dy, dz = s[X] - ax, s[Y] - ay, self.height - az
        predicted = math.sqrt(dx * dx + dy * dy + dz * dz)
        if predicted < 1e-6:
            return True
        h0, h1 = dx / predicted, dy / predicted
        p = f.cov
        ph = [p[i][X] * h0 + p[i][Y] * h1 for i in range(N)]
        spread = h0 * ph[X] + h1 * ph[Y]
        innovation = measured - predicted
        z2 = innovation * innovation / (spread + self.range_var)
        if z2 > self.gate2:
            self.rejected["gated"] += 1
            return False
        noise = self.range_var
        k = self.huber_k
        if z2 > k * k:
            noise *= math.sqrt(z2) / k  # Huber's weight k/|z|, as an inflated variance
            self.rejected["downweighted"] += 1
        variance = spread + noise
        gain = [v / variance for v in ph]
        f.state = [x + g * innovation for x, g in zip(s, gain, strict=True)]
        g0, g1, g2, g3 = ph
        f.cov = [
            [r0 - g * g0, r1 - g * g1, r2 - g * g2, r3 - g * g3]
            for (r0, r1, r2, r3), g in zip(p, gain, strict=True)
        ]
        return True
