"""Multilateration geometry: range solvers, their closed-form start, anchor spread, bias correction.

Pure functions on plain tuples, shared by the estimators (``least_squares``, the EKF's start) and
the simulated DWM1001 firmware fix. 2D solves x, y with the tag height known (rows hold the
squared height difference); 3D solves x, y, z. Gauss–Newton with step halving, optionally with a
Huber loss (iteratively reweighted) so one NLoS range cannot drag the fix.

Plain Python on purpose: for 3–8 anchors it beats numpy, whose per-call overhead dwarfs a 2×2 or
3×3 solve. What cannot give a trustworthy fix raises :class:`NoFix` with a reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from augbot.messages import AnchorRange, UwbFrame

MIN_RANGES = {2: 3, 3: 4}
#: Anchors whose spread is thinner than this fraction of its extent are degenerate.
FLAT_RATIO = 1e-3
CONVERGED_STEP_M = 1e-5
#: A step this short that cannot lower the cost means the start was already the minimum.
SMALL_STEP_M = 1e-3
MAX_HALVINGS = 12
NO_ROBUST = math.inf

try:  # the solvers compiled (_multilateration.c), where pip found a C compiler to build them
    from augbot.geometry import _multilateration
except ImportError:
    _multilateration = None  # type: ignore[assignment]
_built: Any = _multilateration
_compiled: Any = _built


def compiled_solver(on: bool) -> str:
    """Whether :func:`solve_2d` and :func:`solve_3d` run compiled (where they were built;
    ``AUGBOT_KERNEL=python`` turns them off with the EKF's hot path,
    :mod:`augbot.estimators.kalman.compiled`); which run: ``"c"`` or ``"python"``."""
    global _compiled  # noqa: PLW0603 - the one switch, for the process
    _compiled = _built if on else None
    return solver()


def solver() -> str:
    """Which solvers run in this process: ``"c"`` (compiled) or ``"python"``."""
    return "python" if _compiled is None else "c"


Row = tuple[float, float, float, float]  # anchor x, anchor y, then (2D) dz² or (3D) z, range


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


@dataclass(frozen=True, slots=True)
class Axis:
    """The principal line of a set of 2D points: through ``(mx, my)``, along ``(ux, uy)``; and
    how thin the set is across it (std across / std along, 0 for collinear points)."""

    mx: float
    my: float
    ux: float
    uy: float
    thinness: float

    def mirror(self, x: float, y: float) -> tuple[float, float]:
        """``(x, y)`` reflected across the line."""
        dx, dy = x - self.mx, y - self.my
        along = dx * self.ux + dy * self.uy
        return self.mx + 2 * along * self.ux - dx, self.my + 2 * along * self.uy - dy


def principal_axis(points: Sequence[tuple[float, float]]) -> Axis:
    """The :class:`Axis` of ``points`` (at least one)."""
    n = len(points)
    mx = sum(p[0] for p in points) / n
    my = sum(p[1] for p in points) / n
    sxx = sum((p[0] - mx) ** 2 for p in points)
    syy = sum((p[1] - my) ** 2 for p in points)
    sxy = sum((p[0] - mx) * (p[1] - my) for p in points)
    half = (sxx + syy) / 2
    disc = math.sqrt(max(half * half - (sxx * syy - sxy * sxy), 0.0))
    big, small = half + disc, max(half - disc, 0.0)
    angle = 0.5 * math.atan2(2 * sxy, sxx - syy)
    thinness = math.sqrt(small / big) if big > 0 else 0.0
    return Axis(mx, my, math.cos(angle), math.sin(angle), thinness)


#: A plane of anchors counts as level when its normal is within this of the vertical (rad).
LEVEL_TILT = math.radians(25.0)


@dataclass(frozen=True, slots=True)
class Plane:
    """The plane that points lie nearest: through ``centre``, with unit ``normal``; ``thinness``
    is their smallest principal spread over the largest (0: exactly in it)."""

    centre: tuple[float, float, float]
    normal: tuple[float, float, float]
    thinness: float

    @property
    def level(self) -> bool:
        """Whether its normal is within :data:`LEVEL_TILT` of the vertical."""
        return abs(self.normal[2]) >= math.cos(LEVEL_TILT)

    def height_at(self, x: float, y: float) -> float:
        """The plane's z above (x, y)."""
        (cx, cy, cz), (nx, ny, nz) = self.centre, self.normal
        return cz - (nx * (x - cx) + ny * (y - cy)) / nz

    def mirror(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """The point's mirror image across the plane."""
        (cx, cy, cz), (nx, ny, nz) = self.centre, self.normal
        d = 2 * ((x - cx) * nx + (y - cy) * ny + (z - cz) * nz)
        return x - d * nx, y - d * ny, z - d * nz


def best_plane(points: Sequence[tuple[float, float, float]]) -> Plane | None:
    """The plane ``points`` lie nearest (least squares), or None for fewer than 3 or a point."""
    n = len(points)
    if n < 3:
        return None
    m = [sum(p[k] for p in points) / n for k in range(3)]
    c = [
        [sum((p[i] - m[i]) * (p[j] - m[j]) for p in points) / n for j in range(3)] for i in range(3)
    ]
    low, _, high = _symmetric_eigenvalues(c)
    if high <= 0:
        return None
    shifted = [[c[i][j] - (low if i == j else 0.0) for j in range(3)] for i in range(3)]
    normal = _null_direction(shifted) or (0.0, 0.0, 1.0)
    if normal[2] < 0:
        normal = (-normal[0], -normal[1], -normal[2])
    return Plane((m[0], m[1], m[2]), normal, math.sqrt(max(low, 0.0) / high))


class LevelPlanes:
    """Anchor layout → the :class:`Plane` its anchors lie in when it is level and thinner than
    ``thin``, None otherwise; remembered per layout (layouts rarely change)."""

    def __init__(self, thin: float) -> None:
        self.thin = thin
        self._known: dict[tuple[tuple[float, float, float], ...], Plane | None] = {}

    def of(self, anchors: tuple[tuple[float, float, float], ...]) -> Plane | None:
        """The level plane of ``anchors``, or None."""
        if anchors in self._known:
            return self._known[anchors]
        if len(self._known) > 1024:
            self._known.clear()
        best = best_plane(anchors)
        level = best is not None and best.level and best.thinness < self.thin
        plane = self._known[anchors] = best if level else None
        return plane


def _symmetric_eigenvalues(m: Sequence[Sequence[float]]) -> tuple[float, float, float]:
    """The eigenvalues of a symmetric 3×3 matrix, ascending (the trigonometric closed form)."""
    p1 = m[0][1] ** 2 + m[0][2] ** 2 + m[1][2] ** 2
    q = (m[0][0] + m[1][1] + m[2][2]) / 3
    if p1 == 0:
        low, mid, high = sorted((m[0][0], m[1][1], m[2][2]))
        return low, mid, high
    p = math.sqrt(((m[0][0] - q) ** 2 + (m[1][1] - q) ** 2 + (m[2][2] - q) ** 2 + 2 * p1) / 6)
    b = [[(m[i][j] - (q if i == j else 0.0)) / p for j in range(3)] for i in range(3)]
    phi = math.acos(max(-1.0, min(1.0, _det3(b) / 2))) / 3
    high = q + 2 * p * math.cos(phi)
    low = q + 2 * p * math.cos(phi + 2 * math.pi / 3)
    return low, 3 * q - high - low, high


def _null_direction(m: Sequence[Sequence[float]]) -> tuple[float, float, float] | None:
    """A unit vector ``v`` with ``m v ≈ 0`` for a singular symmetric 3×3 ``m``: the longest cross
    product of two of its rows; None when ``m`` is (nearly) zero."""
    best: tuple[float, float, float] | None = None
    length = 0.0
    for a, b in ((0, 1), (0, 2), (1, 2)):
        u, w = m[a], m[b]
        v = (u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0])
        size = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
        if size > length:
            best, length = v, size
    if best is None or length <= 1e-18:
        return None
    return best[0] / length, best[1] / length, best[2] / length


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
    the cost (the minimum, to within rounding). Compiled where it was built (:func:`solver`):
    :func:`solve_2d_python`'s results to the bit, its exceptions too.
    """
    if _compiled is None:
        return solve_2d_python(rows, start, max_iterations, robust)
    x, y = start
    got = _compiled.solve_2d(rows, x, y, max_iterations, robust, CONVERGED_STEP_M, SMALL_STEP_M,
                             MAX_HALVINGS)  # fmt: skip
    if isinstance(got, str):
        raise NoFix(got)
    return Fix(*got)


def solve_2d_python(
    rows: Sequence[Row], start: tuple[float, float], max_iterations: int, robust: float = NO_ROBUST
) -> Fix:
    """:func:`solve_2d` in Python: what the compiled solver does, operation for operation."""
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
    scale = m[0][0] + m[1][1] + m[2][2]  # not sum(), which Python 3.12 compensates
    if abs(det) <= 1e-12 * scale**3:
        raise NoFix("singular")
    (a, b, c), (d, e, f), (g, h, i) = m
    return (
        (e * i - f * h) / det, (c * h - b * i) / det, (b * f - c * e) / det,
        (f * g - d * i) / det, (a * i - c * g) / det, (c * d - a * f) / det,
        (d * h - e * g) / det, (b * g - a * h) / det, (a * e - b * d) / det,
    )  # fmt: skip


#: A z prior: (height, weight), the weight being range variance / height variance.
ZPrior = tuple[float, float]


def _cost_3d(
    rows: Sequence[Row], x: float, y: float, z: float, c: float, *, prior: ZPrior | None = None
) -> float:
    total = 0.0
    for ax, ay, az, r in rows:
        e = r - math.sqrt((x - ax) ** 2 + (y - ay) ** 2 + (z - az) ** 2)
        total += e * e if c == NO_ROBUST else _loss(e, c)
    if prior is not None:
        total += prior[1] * (prior[0] - z) ** 2
    return total


def solve_3d(
    rows: Sequence[Row],
    start: tuple[float, float, float],
    max_iterations: int,
    robust: float = NO_ROBUST,
    prior: ZPrior | None = None,
) -> Fix:
    """Gauss–Newton in 3D; as :func:`solve_2d`, with ``rows`` holding anchor z, not dz². With a
    ``prior`` (height, weight) z is also pulled to that height, as one more (pseudo-)range of
    that weight: anchors in one plane then still give a fix, and its covariance says how little
    the ranges told about z. Compiled where it was built: :func:`solve_3d_python` to the bit."""
    if _compiled is None:
        return solve_3d_python(rows, start, max_iterations, robust, prior)
    x, y, z = start
    height, weight = (0.0, 0.0) if prior is None else prior
    got = _compiled.solve_3d(rows, x, y, z, max_iterations, robust, prior is not None, height,
                             weight, CONVERGED_STEP_M, SMALL_STEP_M, MAX_HALVINGS)  # fmt: skip
    if isinstance(got, str):
        raise NoFix(got)
    return Fix(*got)


def solve_3d_python(
    rows: Sequence[Row],
    start: tuple[float, float, float],
    max_iterations: int,
    robust: float = NO_ROBUST,
    prior: ZPrior | None = None,
) -> Fix:
    """:func:`solve_3d` in Python: what the compiled solver does, operation for operation."""
    x, y, z = start
    cost = _cost_3d(rows, x, y, z, robust, prior=prior)
    for iteration in range(1, max_iterations + 1):
        n = [[0.0] * 3 for _ in range(3)]
        g = [0.0] * 3
        if prior is not None:
            n[2][2] = prior[1]
            g[2] = prior[1] * (prior[0] - z)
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
            new_cost = _cost_3d(rows, nx, ny, nz, robust, prior=prior)
            if new_cost <= cost:
                break
            sx, sy, sz = sx * 0.5, sy * 0.5, sz * 0.5
        else:
            if step2 < SMALL_STEP_M * SMALL_STEP_M:
                return Fix(x, y, z, unit, iteration, cost)
            raise NoFix("no_convergence")
        x, y, z, cost = nx, ny, nz, new_cost
    raise NoFix("no_convergence")


def dilution(
    anchors: Sequence[tuple[float, float, float]], at: tuple[float, float, float]
) -> float:
    """The planar dilution of precision (HDOP) of ranges from ``anchors`` at ``at``:
    ``sqrt(trace((HᵀH)⁻¹))`` over x, y, with H the ranges' unit gradients; infinity when they fix
    no position (fewer than two directions)."""
    a = b = c = 0.0
    x, y, z = at
    for ax, ay, az in anchors:
        dx, dy, dz = x - ax, y - ay, z - az
        d2 = dx * dx + dy * dy + dz * dz
        if d2 <= 0:
            continue
        a += dx * dx / d2
        b += dx * dy / d2
        c += dy * dy / d2
    det = a * c - b * b
    if det <= 1e-12 * max(a + c, 1e-300) ** 2:
        return math.inf
    return math.sqrt((a + c) / det)


def unit_dilution(unit_covariance: Sequence[float]) -> float:
    """The dilution of precision of a fix from its covariance per unit range variance."""
    return math.sqrt(max(unit_covariance[0] + unit_covariance[4] + unit_covariance[8], 0.0))


class RangeBias:
    """Range biases (m) to subtract: per tag–anchor link where calibrated, else per anchor.

    ``anchors`` maps an anchor id to its bias for every tag; ``links`` maps a tag id to its own
    anchor → bias table, which takes precedence for that tag (``estimators.link_bias_m``).
    """

    __slots__ = ("_by_tag", "anchors", "links")

    def __init__(
        self,
        anchors: Mapping[str, float] | None = None,
        links: Mapping[str, Mapping[str, float]] | None = None,
    ) -> None:
        self.anchors = dict(anchors or {})
        self.links = {tag: dict(table) for tag, table in (links or {}).items()}
        self._by_tag: dict[str, dict[str, float]] = {}

    def of(self, tag_id: str) -> Mapping[str, float]:
        """Anchor id → bias for ``tag_id``."""
        table = self._by_tag.get(tag_id)
        if table is None:
            table = self._by_tag[tag_id] = {**self.anchors, **self.links.get(tag_id, {})}
        return table


def corrected_range(r: AnchorRange, bias: Mapping[str, float]) -> float | None:
    """``r``'s range less its anchor's bias; None when that is not a usable distance."""
    value = r.range_m - bias.get(r.anchor_id, 0.0)
    return value if value > 0 and math.isfinite(value) else None


def corrected_ranges(
    frame: UwbFrame, bias: Mapping[str, float]
) -> list[tuple[float, float, float, float]]:
    """(anchor x, y, z, range − bias) of each usable range: finite, positive after correction."""
    out = []
    for r in frame.ranges:
        value = corrected_range(r, bias)
        if value is not None:
            p = r.position
            out.append((p.x, p.y, p.z, value))
    return out


def vertical_dilution(
    anchors: Sequence[tuple[float, float, float]], at: tuple[float, float, float]
) -> float:
    """The vertical dilution of precision (VDOP) of ranges from ``anchors`` at ``at``:
    ``sqrt(((HᵀH)⁻¹)_zz)`` with H the ranges' unit gradients in 3D; infinity when they fix no
    3D position (anchors in one plane with the point, or fewer than three directions)."""
    m = [[0.0] * 3 for _ in range(3)]
    x, y, z = at
    for ax, ay, az in anchors:
        d = (x - ax, y - ay, z - az)
        d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        if d2 <= 0:
            continue
        for i in range(3):
            for j in range(3):
                m[i][j] += d[i] * d[j] / d2
    try:
        inverse = _inverse3(m)
    except NoFix:
        return math.inf
    return math.sqrt(inverse[8]) if inverse[8] > 0 else math.inf
