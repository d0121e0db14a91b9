"""``least_squares``: per-epoch nonlinear least-squares multilateration from UWB ranges.

2D (the tag height known from config) or 3D. Each epoch is solved by Gauss–Newton with step
halving (:mod:`augbot.geometry.multilateration`), warm-started from the tag's previous fix (a
closed-form linearised solution when there is none, or when the warm-started answer's residuals
are implausibly large for the configured range noise). An optional Huber loss keeps one NLoS
range from dragging the fix. Range biases from config (per tag–anchor link, else per anchor)
are subtracted first.

Epochs that cannot give a trustworthy fix give none, and the reason is counted in
:attr:`LeastSquares.rejected`: too few ranges, anchors (near-)collinear in 2D or coplanar in 3D,
a singular normal matrix, no convergence, or a dilution of precision above :data:`MAX_GDOP`. Each
estimate carries the anchors it used and its dilution of precision (``gdop``).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Literal, TypeVar

from pydantic import Field

from augbot.core.settings import RobustSettings
from augbot.estimators import Common, Estimator
from augbot.estimators.dimensions import prior_held
from augbot.estimators.kalman import compiled  # noqa: F401 - AUGBOT_KERNEL chooses its solver too
from augbot.geometry.multilateration import (
    FLAT_RATIO,
    MIN_RANGES,
    NO_ROBUST,
    Axis,
    Fix,
    LevelPlanes,
    NoFix,
    Row,
    corrected_range,
    corrected_ranges,
    linearised_2d,
    linearised_3d,
    principal_axis,
    solve_2d,
    solve_3d,
    unit_dilution,
    volume_spread_ok,
)
from augbot.messages import Estimate, Message, Point, UwbFrame
from augbot.topics import UWB

NAME = "least_squares"
#: Anchors whose spread across their principal line is under this share of the spread along it
#: are near one line: a fix and its mirror image across the line may fit about equally well.
THIN = 0.15
#: The mirror must fit worse by this many range variances (χ², one degree of freedom: 3 σ) for
#: the fix to be kept.
AMBIGUITY_CHI2 = 9.0
#: With anchors near one line, a filter this far from the frame's least-squares fix is taken to
#: be on the mirror side.
SIDE_JUMP_M = 0.5
#: A fix whose anchors dilute the range noise more than this (``gdop``) is refused
#: (``poor_geometry``): its covariance would say metres for centimetres of range noise.
MAX_GDOP = 30.0
S = TypeVar("S", tuple[float, float], tuple[float, float, float])


class LeastSquaresConfig(RobustSettings):
    """Per-epoch multilateration."""

    #: Run least squares.
    enabled: bool = True
    #: 2: solve x, y with the tag height known (``tag.height_m``); 3: solve x, y, z; ``auto``:
    #: 3 where the anchors determine height better than ``tag.height_std_m`` does (said at INFO).
    dimensions: Literal["auto", 2, 3] = "auto"
    #: Gauss-Newton iterations at most per frame.
    max_iterations: int = Field(default=20, ge=1)


class LeastSquares(Estimator):
    """Multilateration per UWB epoch, per tag, warm-started from the tag's previous fix."""

    settings_model = LeastSquaresConfig

    name = NAME
    inputs = (UWB,)

    def __init__(self, settings: LeastSquaresConfig, common: Common, *, name: str = NAME) -> None:
        self.name = name
        self.tag_height = common.tag_height_m
        #: 2 or 3 (``auto``: decided from the anchors, once).
        self.dimensions = common.dimensions(settings.dimensions)
        self.height_var = common.tag_height_std_m**2
        self.range_var = common.range_std_m**2
        self.max_iterations = settings.max_iterations
        self.robust = (
            settings.huber_k * common.range_std_m if settings.robust == "huber" else NO_ROBUST
        )
        self.bias = common.range_bias()
        #: Mean squared residual above which a warm-started fix is checked against a cold start:
        #: residuals twice the range noise are unlikely at the right minimum.
        self.suspect_cost = 4.0 * self.range_var
        self._last: dict[str, tuple[float, float, float]] = {}
        self._axes: dict[tuple[tuple[float, float], ...], Axis] = {}
        #: Anchor layout → the plane they lie in when it is level and thin, None when not.
        self._level = LevelPlanes(THIN)
        #: 3D: the tag-height prior (height, weight per unit range variance), used with anchors
        #: at about one height; and how many fixes needed it.
        self.z_prior = (common.tag_height_m, self.range_var / common.tag_height_std_m**2)
        self.used_prior = 0
        #: Epochs that gave no estimate, by reason.
        self.rejected: Counter[str] = Counter()

    @property
    def counters(self) -> Mapping[str, int]:
        """:attr:`rejected`, and ``z_prior``: the 3D fixes whose z the tag-height prior held."""
        return {**self.rejected, "z_prior": self.used_prior} if self.used_prior else self.rejected

    def update(self, message: Message) -> list[Estimate]:
        """A fix for each UWB frame that allows one; nothing for any other message."""
        if not isinstance(message, UwbFrame):
            return []
        before = self.used_prior
        fix = self.solve(message)
        if fix is None:
            return []
        held = self.used_prior > before  # the prior was in this fix's solve
        var = self.range_var
        covariance = tuple(v * var for v in fix.unit_covariance)
        bias = self.bias.of(message.tag_id)
        used = tuple(r.anchor_id for r in message.ranges if corrected_range(r, bias) is not None)
        position = Point(fix.x, fix.y, fix.z)
        gdop = unit_dilution(fix.unit_covariance)
        # z is the prior's in 2D, and in 3D where the prior was in the solve and the ranges
        # narrowed it less than by half (without the prior in the solve, z is the ranges' alone,
        # however loose the configured range noise says it is)
        from_prior = self.dimensions.value == 2 or (
            held and prior_held(covariance[8], self.height_var)
        )
        return [
            Estimate(message.stamp_ns, message.tag_id, self.name, position, covariance,
                     anchors=used, gdop=gdop, z_from_prior=from_prior)
        ]  # fmt: skip

    def solve(self, frame: UwbFrame) -> Fix | None:
        """The fix for one frame (and remember it as the tag's next warm start), or None; a fix
        whose dilution of precision passes :data:`MAX_GDOP` is none (``poor_geometry``), here
        for every user of the solver (the EKF's start and side checks too)."""
        try:
            fix = self._solve(frame)
        except NoFix as why:
            self.rejected[why.reason] += 1
            return None
        self._last[frame.tag_id] = (fix.x, fix.y, fix.z)
        return fix

    def _solve(self, frame: UwbFrame) -> Fix:
        fix = self._fix(frame)
        if unit_dilution(fix.unit_covariance) > MAX_GDOP:
            raise NoFix("poor_geometry")
        return fix

    def _fix(self, frame: UwbFrame) -> Fix:
        ranges = corrected_ranges(frame, self.bias.of(frame.tag_id))
        dimensions = self.dimensions.value or self.dimensions.decide([r[:3] for r in ranges])
        if len(ranges) < MIN_RANGES[dimensions]:
            raise NoFix("too_few_ranges")
        last = self._last.get(frame.tag_id)
        if dimensions == 3:
            return self._solve_3d(ranges, last)
        axis = self._axis(tuple((r[0], r[1]) for r in ranges))
        if axis.thinness <= FLAT_RATIO:  # a line, or one point: no plane to fix a position in
            raise NoFix("collinear_anchors")
        z = self.tag_height
        rows = [(ax, ay, (az - z) ** 2, r) for ax, ay, az, r in ranges]
        fix = self._best(
            rows,
            None if last is None else (last[0], last[1]),
            lambda start: solve_2d(rows, start, self.max_iterations, self.robust),
            lambda: linearised_2d(rows),
        )
        if axis.thinness < THIN:
            fix = self._unambiguous(rows, fix, axis)
        return Fix(fix.x, fix.y, z, fix.unit_covariance, fix.iterations, fix.cost)

    def _unambiguous(self, rows: Sequence[Row], fix: Fix, axis: Axis) -> Fix:
        """With anchors near one line, the fix's mirror image across it fits almost as well: keep
        the fix only when its mirror fits clearly worse (the better of the two if that is the
        mirror), refuse it otherwise: a confident fix on the wrong side is worse than none."""
        try:
            mirror = solve_2d(rows, axis.mirror(fix.x, fix.y), self.max_iterations, self.robust)
        except NoFix:
            return fix
        if math.hypot(mirror.x - fix.x, mirror.y - fix.y) < 3 * math.sqrt(self.range_var):
            return fix  # the same solution: on the line, there is no other side
        best, other = (fix, mirror) if fix.cost <= mirror.cost else (mirror, fix)
        if other.cost - best.cost < AMBIGUITY_CHI2 * self.range_var:
            raise NoFix("ambiguous_geometry")
        return best

    def side_of(self, frame: UwbFrame, x: float, y: float) -> str:
        """For a filter at ``(x, y)``: ``ok`` (the anchors are spread, or least squares agrees),
        ``ambiguous`` (anchors near one line, and the frame cannot tell its two sides apart), or
        ``other_side`` (least squares puts the tag more than :data:`SIDE_JUMP_M` away: the
        filter drifted onto the mirror side)."""
        if not self.thin(frame):
            return "ok"
        fix = self.solve(frame)
        if fix is None:
            return "ambiguous"
        return "other_side" if math.hypot(fix.x - x, fix.y - y) > SIDE_JUMP_M else "ok"

    def thin(self, frame: UwbFrame) -> bool:
        """Whether the frame's anchors lie near one line seen from above: see
        :meth:`_unambiguous` (in 3D too, where their heights cannot tell its sides apart)."""
        if len(frame.ranges) < 2:
            return False
        axis = self._axis(tuple((r.position.x, r.position.y) for r in frame.ranges))
        return axis.thinness < THIN

    def _axis(self, anchors: tuple[tuple[float, float], ...]) -> Axis:
        """:func:`principal_axis`, remembered per anchor layout (layouts rarely change)."""
        known = self._axes.get(anchors)
        if known is None:
            if len(self._axes) > 1024:
                self._axes.clear()
            known = self._axes[anchors] = principal_axis(anchors)
        return known

    def _solve_3d(self, rows: list[Row], last: tuple[float, float, float] | None) -> Fix:
        """A 3D fix; with anchors near one level plane, z also held by the tag-height prior
        (counted ``z_prior``): solved from both sides of the plane, the better fit (the prior
        included) kept, so the ranges decide where they can and the prior where they cannot."""
        anchors = tuple((r[0], r[1], r[2]) for r in rows)
        plane = self._level.of(anchors)
        if plane is None:
            if not volume_spread_ok(anchors):
                raise NoFix("coplanar_anchors")  # a tilted plane: no prior tells its sides apart
            return self._best(
                rows,
                last,
                lambda start: solve_3d(rows, start, self.max_iterations, self.robust),
                lambda: linearised_3d(rows),
            )
        self.used_prior += 1
        prior = self.z_prior
        level_rows = [(ax, ay, (az - prior[0]) ** 2, r) for ax, ay, az, r in rows]
        # near the plane z is flat in the cost: Gauss-Newton needs more steps there
        iterations = 3 * self.max_iterations

        def solve(start: tuple[float, float, float]) -> Fix:
            return solve_3d(rows, start, iterations, self.robust, prior)

        def cold() -> tuple[float, float, float]:
            return (*linearised_2d(level_rows), prior[0])

        axis = self._axis(tuple((r[0], r[1]) for r in rows))
        if axis.thinness <= FLAT_RATIO:
            raise NoFix("collinear_anchors")
        if axis.thinness < THIN:
            # level anchors near one line: in 3D every point of a circle round the line fits
            # their ranges about equally, and a height prior picks no point of it
            raise NoFix("ambiguous_geometry")
        fix = self._best(rows, last, solve, cold)
        starts = [plane.mirror(fix.x, fix.y, fix.z)]
        if fix.cost > self.suspect_cost * len(rows):
            # residuals far above the range noise: a local minimum (the anchors are thin, not
            # flat, so z is not free); start again above and below the plane, keep the best
            spread = max(math.dist(a[:2], plane.centre[:2]) for a in anchors)
            x0, y0, _ = cold()
            for k in (0.5, 1.0, 2.0):
                starts += [(x0, y0, plane.centre[2] + k * spread),
                           (x0, y0, plane.centre[2] - k * spread)]  # fmt: skip
        for start in starts:
            try:
                other = solve(start)
            except NoFix:
                continue
            if other.cost < fix.cost:
                fix = other
        return fix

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
