"""``least_squares``: per-epoch nonlinear least-squares multilateration from UWB ranges.

2D with the tag height known from config: each epoch solves for (x, y) by Gauss–Newton with
step halving, warm-started from the tag's previous fix (a closed-form linearised solution when
there is none). The solver is plain Python on purpose: for 3–8 anchors it beats numpy, whose
per-call overhead dwarfs a 2×2 solve.

Epochs that cannot give a trustworthy fix give none, and the reason is counted in
:attr:`LeastSquares.rejected`: too few ranges, anchors (near-)collinear, a singular normal
matrix, or no convergence.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

from augbot import bus
from augbot.config import Config
from augbot.messages import Estimate, Message, Point, UwbFrame

NAME = "least_squares"
MIN_RANGES_2D = 3
#: Anchors whose planar spread is thinner than this fraction of its length are "collinear".
COLLINEAR_RATIO = 1e-3
CONVERGED_STEP_M = 1e-5
#: A step this short that cannot lower the cost means the start was already the minimum.
SMALL_STEP_M = 1e-3
MAX_HALVINGS = 12


@dataclass(frozen=True, slots=True)
class Fix:
    """A solved position with its normal-matrix inverse (covariance per unit range variance)."""

    x: float
    y: float
    cxx: float
    cxy: float
    cyy: float
    iterations: int
    #: Sum of squared range residuals at the fix (m²).
    cost: float


class NoFix(Exception):  # noqa: N818 - a reason, not an error: it is counted, never raised out
    """Why an epoch gave no position; ``reason`` is the counter key."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


Row = tuple[float, float, float, float]  # anchor x, anchor y, (anchor z - tag z)², range


def _planar_spread_ok(rows: Sequence[Row]) -> bool:
    n = len(rows)
    mx = sum(r[0] for r in rows) / n
    my = sum(r[1] for r in rows) / n
    sxx = sum((r[0] - mx) ** 2 for r in rows)
    syy = sum((r[1] - my) ** 2 for r in rows)
    sxy = sum((r[0] - mx) * (r[1] - my) for r in rows)
    trace = sxx + syy
    if trace <= 0:
        return False
    det = sxx * syy - sxy * sxy
    # smallest/largest eigenvalue of the 2x2 scatter matrix, without the square roots
    disc = math.sqrt(max(trace * trace / 4 - det, 0.0))
    smallest = trace / 2 - disc
    largest = trace / 2 + disc
    return smallest > COLLINEAR_RATIO**2 * largest


def linearised_2d(rows: Sequence[Row]) -> tuple[float, float]:
    """Closed-form start: subtract the first range equation from the others and solve the rest."""
    x0, y0, dz0, r0 = rows[0]
    h0 = r0 * r0 - dz0
    a11 = a12 = a22 = b1 = b2 = 0.0
    for xi, yi, dzi, ri in rows[1:]:
        ax = 2.0 * (xi - x0)
        ay = 2.0 * (yi - y0)
        rhs = h0 - (ri * ri - dzi) + xi * xi - x0 * x0 + yi * yi - y0 * y0
        a11 += ax * ax
        a12 += ax * ay
        a22 += ay * ay
        b1 += ax * rhs
        b2 += ay * rhs
    det = a11 * a22 - a12 * a12
    if abs(det) <= 1e-12 * (a11 + a22) ** 2:
        raise NoFix("singular")
    return (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det


def _cost(rows: Sequence[Row], x: float, y: float) -> float:
    total = 0.0
    for ax, ay, dz2, r in rows:
        e = r - math.sqrt((x - ax) ** 2 + (y - ay) ** 2 + dz2)
        total += e * e
    return total


def solve_2d(rows: Sequence[Row], start: tuple[float, float], max_iterations: int) -> Fix:
    """Gauss–Newton on range residuals from ``start``; halves steps that would raise the cost.

    Converged when a step is shorter than :data:`CONVERGED_STEP_M`, or when no fraction of a
    step that short lowers the cost (the minimum, to within rounding).
    """
    x, y = start
    cost = _cost(rows, x, y)
    for iteration in range(1, max_iterations + 1):
        a11 = a12 = a22 = b1 = b2 = 0.0
        for ax, ay, dz2, r in rows:
            dx = x - ax
            dy = y - ay
            d = math.sqrt(dx * dx + dy * dy + dz2)
            d = max(d, 1e-9)
            jx = dx / d
            jy = dy / d
            e = r - d
            a11 += jx * jx
            a12 += jx * jy
            a22 += jy * jy
            b1 += jx * e
            b2 += jy * e
        det = a11 * a22 - a12 * a12
        if det <= 1e-9 * (a11 + a22) ** 2:
            raise NoFix("singular")
        sx = (a22 * b1 - a12 * b2) / det
        sy = (a11 * b2 - a12 * b1) / det
        step2 = sx * sx + sy * sy
        if step2 < CONVERGED_STEP_M * CONVERGED_STEP_M:
            return Fix(x + sx, y + sy, a22 / det, -a12 / det, a11 / det, iteration, cost)
        for _ in range(MAX_HALVINGS):
            nx, ny = x + sx, y + sy
            new_cost = _cost(rows, nx, ny)
            if new_cost <= cost:
                break
            sx *= 0.5
            sy *= 0.5
        else:
            if step2 < SMALL_STEP_M * SMALL_STEP_M:
                return Fix(x, y, a22 / det, -a12 / det, a11 / det, iteration, cost)
            raise NoFix("no_convergence")
        x, y, cost = nx, ny, new_cost
    raise NoFix("no_convergence")


class LeastSquares:
    """Multilateration per UWB epoch, per tag, warm-started from the tag's previous fix."""

    name = NAME
    inputs = (bus.UWB,)

    def __init__(self, config: Config) -> None:
        settings = config.estimators.least_squares
        self.tag_height = config.tag.height_m
        self.range_var = settings.range_std_m**2
        self.max_iterations = settings.max_iterations
        #: Mean squared residual above which a warm-started fix is checked against a cold start:
        #: residuals twice the range noise are unlikely at the right minimum.
        self.suspect_cost = 4.0 * self.range_var
        self._last: dict[str, tuple[float, float]] = {}
        #: Epochs that gave no estimate, by reason.
        self.rejected: Counter[str] = Counter()

    def update(self, message: Message) -> list[Estimate]:
        """A fix for each UWB frame that allows one; nothing for any other message."""
        if not isinstance(message, UwbFrame):
            return []
        try:
            fix = self._solve(message)
        except NoFix as why:
            self.rejected[why.reason] += 1
            return []
        self._last[message.tag_id] = (fix.x, fix.y)
        var = self.range_var
        covariance = (
            fix.cxx * var, fix.cxy * var, 0.0,
            fix.cxy * var, fix.cyy * var, 0.0,
            0.0, 0.0, 0.0,
        )  # fmt: skip
        return [
            Estimate(
                message.stamp_ns,
                message.tag_id,
                NAME,
                Point(fix.x, fix.y, self.tag_height),
                covariance,
            )
        ]

    def _solve(self, frame: UwbFrame) -> Fix:
        z = self.tag_height
        rows = [
            (r.position.x, r.position.y, (r.position.z - z) ** 2, r.range_m)
            for r in frame.ranges
            if r.range_m > 0 and math.isfinite(r.range_m)
        ]
        if len(rows) < MIN_RANGES_2D:
            raise NoFix("too_few_ranges")
        if not _planar_spread_ok(rows):
            raise NoFix("collinear_anchors")
        start = self._last.get(frame.tag_id)
        if start is None:
            return solve_2d(rows, linearised_2d(rows), self.max_iterations)
        try:
            fix = solve_2d(rows, start, self.max_iterations)
        except NoFix:
            fix = None
        if fix is not None and fix.cost <= self.suspect_cost * len(rows):
            return fix
        # After a jump or a gap the warm start may lead to a wrong local minimum, which shows as
        # residuals larger than the range noise: solve from the closed form too, keep the better.
        if fix is None:
            return solve_2d(rows, linearised_2d(rows), self.max_iterations)
        try:
            cold = solve_2d(rows, linearised_2d(rows), self.max_iterations)
        except NoFix:
            return fix
        return cold if cold.cost < fix.cost else fix
