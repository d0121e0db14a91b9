"""``least_squares``: per-epoch nonlinear least-squares multilateration from UWB ranges.

2D (the tag height known from config) or 3D. Each epoch is solved by Gauss–Newton with step
halving, warm-started from the tag's previous fix (a closed-form linearised solution when there
is none, or when the warm-started answer's residuals are implausibly large for the configured
range noise). An optional Huber loss (iteratively reweighted) keeps one NLoS range from dragging
the fix. Per-anchor range biases from config are subtracted first.

The solver is plain Python on purpose: for 3–8 anchors it beats numpy, whose per-call overhead
dwarfs a 2×2 or 3×3 solve.

Epochs that cannot give a trustworthy fix give none, and the reason is counted in
:attr:`LeastSquares.rejected`: too few ranges, anchors (near-)collinear in 2D or coplanar in 3D,
a singular normal matrix, or no convergence.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TypeVar

from augbot import bus
from augbot.config import Config
from augbot.messages import Estimate, Message, Point, UwbFrame

NAME = "least_squares"
MIN_RANGES = {2: 3, 3: 4}
#: Anchors whose spread is thinner than this fraction of its extent are degenerate.
FLAT_RATIO = 1e-3
CONVERGED_STEP_M = 1e-5
#: A step this short that cannot lower the cost means the start was already the minimum.
SMALL_STEP_M = 1e-3
MAX_HALVINGS = 12
NO_ROBUST = math.inf

Row = tuple[float, float, float, float]  # anchor x, anchor y, then (2D) dz² or (3D) z, range
S = TypeVar("S", tuple[float, float], tuple[float, float, float])


@dataclass(frozen=True, slots=True)
class Fix:
    """A solved position and its covariance per unit range variance (row-major 3×3)."""

    x: float
    y: float
    z: float
    unit_covariance: tuple[float, ...]
    iterations: int
    #: Sum of squared (or Huber) range residuals at the fix (m²).
    cost: float


class NoFix(Exception):  # noqa: N818 - a reason, not an error: it is counted, never raised out
    """Why an epoch gave no position; ``reason`` is the counter key."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _loss(e: float, c: float) -> float:
    a = abs(e)
    return e * e if a <= c else 2.0 * c * a - c * c


def _weight(e: float, c: float) -> float:
    a = abs(e)
    return 1.0 if a <= c else c / a


def planar_spread_ok(points: Sequence[tuple[float, float]]) -> bool:
    """Whether 2D points span a plane region, not (nearly) a line."""
    n = len(points)
    mx = sum(p[0] for p in points) / n
    my = sum(p[1] for p in points) / n
    sxx = sum((p[0] - mx) ** 2 for p in points)
    syy = sum((p[1] - my) ** 2 for p in points)
    sxy = sum((p[0] - mx) * (p[1] - my) for p in points)
    trace = sxx + syy
    if trace <= 0:
        return False
    det = sxx * syy - sxy * sxy
    disc = math.sqrt(max(trace * trace / 4 - det, 0.0))
    return trace / 2 - disc > FLAT_RATIO**2 * (trace / 2 + disc)


def volume_spread_ok(points: Sequence[tuple[float, float, float]]) -> bool:
    """Whether 3D points span a volume, not (nearly) a plane."""
    n = len(points)
    m = [sum(p[k] for p in points) / n for k in range(3)]
    s = [[sum((p[i] - m[i]) * (p[j] - m[j]) for p in points) for j in range(3)] for i in range(3)]
    trace = s[0][0] + s[1][1] + s[2][2]
    if trace <= 0:
        return False
    # det is the product of the eigenvalues and the two largest multiply to at most (trace/2)²,
    # so 4·det/trace² is a lower bound of the smallest one: compare it with the largest's bound.
    return 4.0 * _det3(s) / (trace * trace) > FLAT_RATIO**2 * trace


def _det3(m: Sequence[Sequence[float]]) -> float:
    return (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )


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


def _cost_2d(rows: Sequence[Row], x: float, y: float, c: float) -> float:
    total = 0.0
    for ax, ay, dz2, r in rows:
        e = r - math.sqrt((x - ax) ** 2 + (y - ay) ** 2 + dz2)
        total += e * e if c == NO_ROBUST else _loss(e, c)
    return total


def solve_2d(
    rows: Sequence[Row], start: tuple[float, float], max_iterations: int, robust: float = NO_ROBUST
) -> Fix:
    """Gauss–Newton on range residuals from ``start``; halves steps that would raise the cost.

    ``robust`` is the Huber threshold in metres (``inf``: plain least squares). Converged when a
    step is shorter than :data:`CONVERGED_STEP_M`, or when no fraction of a step that short lowers
    the cost (the minimum, to within rounding).
    """
    x, y = start
    cost = _cost_2d(rows, x, y, robust)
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
            if robust != NO_ROBUST:
                w = _weight(e, robust)
                a11 += w * jx * jx
                a12 += w * jx * jy
                a22 += w * jy * jy
                b1 += w * jx * e
                b2 += w * jy * e
            else:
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
        unit = (a22 / det, -a12 / det, 0.0, -a12 / det, a11 / det, 0.0, 0.0, 0.0, 0.0)
        if step2 < CONVERGED_STEP_M * CONVERGED_STEP_M:
            return Fix(x + sx, y + sy, 0.0, unit, iteration, cost)
        for _ in range(MAX_HALVINGS):
            nx, ny = x + sx, y + sy
            new_cost = _cost_2d(rows, nx, ny, robust)
            if new_cost <= cost:
                break
            sx *= 0.5
            sy *= 0.5
        else:
            if step2 < SMALL_STEP_M * SMALL_STEP_M:
                return Fix(x, y, 0.0, unit, iteration, cost)
            raise NoFix("no_convergence")
        x, y, cost = nx, ny, new_cost
    raise NoFix("no_convergence")


def linearised_3d(rows: Sequence[Row]) -> tuple[float, float, float]:
    """Closed-form 3D start from range differences (needs 4 anchors not in one plane)."""
    x0, y0, z0, r0 = rows[0]
    n = [[0.0] * 3 for _ in range(3)]
    b = [0.0] * 3
    for xi, yi, zi, ri in rows[1:]:
        a = (2.0 * (xi - x0), 2.0 * (yi - y0), 2.0 * (zi - z0))
        rhs = r0 * r0 - ri * ri + xi * xi - x0 * x0 + yi * yi - y0 * y0 + zi * zi - z0 * z0
        for i in range(3):
            b[i] += a[i] * rhs
            for j in range(3):
                n[i][j] += a[i] * a[j]
    inverse = _inverse3(n)
    return (
        inverse[0] * b[0] + inverse[1] * b[1] + inverse[2] * b[2],
        inverse[3] * b[0] + inverse[4] * b[1] + inverse[5] * b[2],
        inverse[6] * b[0] + inverse[7] * b[1] + inverse[8] * b[2],
    )


def _inverse3(m: Sequence[Sequence[float]]) -> tuple[float, ...]:
    det = _det3(m)
    scale = sum(m[i][i] for i in range(3))
    if abs(det) <= 1e-12 * scale**3:
        raise NoFix("singular")
    (a, b, c), (d, e, f), (g, h, i) = m
    return (
        (e * i - f * h) / det, (c * h - b * i) / det, (b * f - c * e) / det,
        (f * g - d * i) / det, (a * i - c * g) / det, (c * d - a * f) / det,
        (d * h - e * g) / det, (b * g - a * h) / det, (a * e - b * d) / det,
    )  # fmt: skip


def _cost_3d(rows: Sequence[Row], x: float, y: float, z: float, c: float) -> float:
    total = 0.0
    for ax, ay, az, r in rows:
        e = r - math.sqrt((x - ax) ** 2 + (y - ay) ** 2 + (z - az) ** 2)
        total += e * e if c == NO_ROBUST else _loss(e, c)
    return total


def solve_3d(
    rows: Sequence[Row],
    start: tuple[float, float, float],
    max_iterations: int,
    robust: float = NO_ROBUST,
) -> Fix:
    """Gauss–Newton in 3D; as :func:`solve_2d`, with ``rows`` holding anchor z, not dz²."""
    x, y, z = start
    cost = _cost_3d(rows, x, y, z, robust)
    for iteration in range(1, max_iterations + 1):
        n = [[0.0] * 3 for _ in range(3)]
        g = [0.0] * 3
        for ax, ay, az, r in rows:
            dx, dy, dz = x - ax, y - ay, z - az
            d = max(math.sqrt(dx * dx + dy * dy + dz * dz), 1e-9)
            j = (dx / d, dy / d, dz / d)
            e = r - d
            w = 1.0 if robust == NO_ROBUST else _weight(e, robust)
            for p in range(3):
                g[p] += w * j[p] * e
                for q in range(3):
                    n[p][q] += w * j[p] * j[q]
        unit = _inverse3(n)
        sx = unit[0] * g[0] + unit[1] * g[1] + unit[2] * g[2]
        sy = unit[3] * g[0] + unit[4] * g[1] + unit[5] * g[2]
        sz = unit[6] * g[0] + unit[7] * g[1] + unit[8] * g[2]
        step2 = sx * sx + sy * sy + sz * sz
        if step2 < CONVERGED_STEP_M * CONVERGED_STEP_M:
            return Fix(x + sx, y + sy, z + sz, unit, iteration, cost)
        for _ in range(MAX_HALVINGS):
            nx, ny, nz = x + sx, y + sy, z + sz
            new_cost = _cost_3d(rows, nx, ny, nz, robust)
            if new_cost <= cost:
                break
            sx, sy, sz = sx * 0.5, sy * 0.5, sz * 0.5
        else:
            if step2 < SMALL_STEP_M * SMALL_STEP_M:
                return Fix(x, y, z, unit, iteration, cost)
            raise NoFix("no_convergence")
        x, y, z, cost = nx, ny, nz, new_cost
    raise NoFix("no_convergence")


def corrected_ranges(
    frame: UwbFrame, bias: Mapping[str, float]
) -> list[tuple[float, float, float, float]]:
    """(anchor x, y, z, range − bias) of each usable range: finite, positive after correction."""
    out = []
    for r in frame.ranges:
        value = r.range_m - bias.get(r.anchor_id, 0.0)
        if value > 0 and math.isfinite(value):
            p = r.position
            out.append((p.x, p.y, p.z, value))
    return out


class LeastSquares:
    """Multilateration per UWB epoch, per tag, warm-started from the tag's previous fix."""

    name = NAME
    inputs = (bus.UWB,)

    def __init__(self, config: Config, *, name: str = NAME) -> None:
        estimators = config.estimators
        settings = estimators.least_squares
        self.name = name
        self.tag_height = config.tag.height_m
        self.dimensions = settings.dimensions
        self.range_var = estimators.range_std_m**2
        self.max_iterations = settings.max_iterations
        self.robust = (
            settings.huber_k * estimators.range_std_m if settings.robust == "huber" else NO_ROBUST
        )
        self.bias = dict(estimators.range_bias_m)
        #: Mean squared residual above which a warm-started fix is checked against a cold start:
        #: residuals twice the range noise are unlikely at the right minimum.
        self.suspect_cost = 4.0 * self.range_var
        self._last: dict[str, tuple[float, float, float]] = {}
        self._geometry: dict[tuple[tuple[float, float], ...], bool] = {}
        #: Epochs that gave no estimate, by reason.
        self.rejected: Counter[str] = Counter()

    def update(self, message: Message) -> list[Estimate]:
        """A fix for each UWB frame that allows one; nothing for any other message."""
        if not isinstance(message, UwbFrame):
            return []
        fix = self.solve(message)
        if fix is None:
            return []
        var = self.range_var
        covariance = tuple(v * var for v in fix.unit_covariance)
        return [
            Estimate(
                message.stamp_ns, message.tag_id, self.name, Point(fix.x, fix.y, fix.z), covariance
            )
        ]

    def solve(self, frame: UwbFrame) -> Fix | None:
        """The fix for one frame (and remember it as the tag's next warm start), or None."""
        try:
            fix = self._solve(frame)
        except NoFix as why:
            self.rejected[why.reason] += 1
            return None
        self._last[frame.tag_id] = (fix.x, fix.y, fix.z)
        return fix

    def _solve(self, frame: UwbFrame) -> Fix:
        ranges = corrected_ranges(frame, self.bias)
        if len(ranges) < MIN_RANGES[self.dimensions]:
            raise NoFix("too_few_ranges")
        last = self._last.get(frame.tag_id)
        if self.dimensions == 3:
            return self._solve_3d(ranges, last)
        if not self._spread_ok(tuple((r[0], r[1]) for r in ranges)):
            raise NoFix("collinear_anchors")
        z = self.tag_height
        rows = [(ax, ay, (az - z) ** 2, r) for ax, ay, az, r in ranges]
        fix = self._best(
            rows,
            None if last is None else (last[0], last[1]),
            lambda start: solve_2d(rows, start, self.max_iterations, self.robust),
            lambda: linearised_2d(rows),
        )
        return Fix(fix.x, fix.y, z, fix.unit_covariance, fix.iterations, fix.cost)

    def _spread_ok(self, anchors: tuple[tuple[float, float], ...]) -> bool:
        """:func:`planar_spread_ok`, remembered per anchor layout (layouts rarely change)."""
        known = self._geometry.get(anchors)
        if known is None:
            if len(self._geometry) > 1024:
                self._geometry.clear()
            known = self._geometry[anchors] = planar_spread_ok(anchors)
        return known

    def _solve_3d(self, rows: list[Row], last: tuple[float, float, float] | None) -> Fix:
        if not volume_spread_ok([(r[0], r[1], r[2]) for r in rows]):
            raise NoFix("coplanar_anchors")
        return self._best(
            rows,
            last,
            lambda start: solve_3d(rows, start, self.max_iterations, self.robust),
            lambda: linearised_3d(rows),
        )

    def _best(
        self,
        rows: Sequence[Row],
        warm: S | None,
        solve: Callable[[S], Fix],
        cold_start: Callable[[], S],
    ) -> Fix:
        if warm is None:
            return solve(cold_start())
        try:
            fix: Fix | None = solve(warm)
        except NoFix:
            fix = None
        if fix is not None and fix.cost <= self.suspect_cost * len(rows):
            return fix
        # After a jump or a gap the warm start may lead to a wrong local minimum, which shows as
        # residuals larger than the range noise: solve from the closed form too, keep the better.
        try:
            cold: Fix = solve(cold_start())
        except NoFix:
            if fix is None:
                raise
            return fix
        return cold if fix is None or cold.cost < fix.cost else fix
