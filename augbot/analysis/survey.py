"""Anchors that survey themselves: their positions from a recording in which tags moved about.

A batch nonlinear least squares over the whole recording: the unknowns are each anchor's x, y
(their heights, and the tags', are given: a tape measure does that well) and every tag's
position at each epoch; the residuals are every range and a smoothness prior on each tag's path
(a bounded acceleration; no IMU needed). It models the way UWB errs: a range blocked by
something (NLoS) is the straight line plus a delay, and whether it is blocked depends on where
the tag is, so for stretches of its path; an expectation-maximisation fits the ranges less
their expected delay (:class:`_Delays`).
``scipy.optimize.least_squares`` with the residuals' Jacobian written out, sparse (each range
touches one epoch and one anchor; :meth:`_Problem.jacobian`), solves a 5-lap run in seconds.

The frame is fixed the way a user can fix it:

* ``anchors``: three anchors' relations: the first at the origin, the second on +x, the third
  in the +y half-plane (the positions come out in that frame);
* ``control_points``: the control points the tag passed (each ``/sync_point`` holds the tag at
  its surveyed position, within :data:`CONTROL_POINT_STD_M`): the positions come out in the
  frame the control points were surveyed in.

It starts from the anchor positions the recording's config has (a floor plan's guess is enough:
tested from positions a metre off). Each half of the recording is surveyed on its own too. Each
anchor's standard deviation is the Gauss-Newton covariance's at the solution (scaled by the
residuals) with half the halves' difference added (what the covariance cannot see: errors along
one path are correlated, NLoS is systematic); an anchor whose deviation passes
:data:`POOR_STD_M` is named as poorly determined (geometry), one the two halves put apart, or
whose range residuals shift over the recording, as inconsistent (moved part-way, NLoS from one
side).
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csc_matrix, csr_matrix
from scipy.sparse.linalg import splu
from scipy.special import expit, log_ndtr

from augbot.analysis.evaluation import RecordingData
from augbot.config import Config
from augbot.errors import ConfigError
from augbot.messages import SyncPoint, UwbFrame

FloatArray = np.ndarray[Any, np.dtype[np.float64]]
IntArray = np.ndarray[Any, np.dtype[np.integer[Any]]]
Frame = Literal["anchors", "control_points"]

#: Epochs per second of each tag's path (its UWB frames nearest a grid of this rate).
EPOCH_HZ = 2.0
#: The smoothness prior: a tag's acceleration between epochs has this standard deviation.
ACCEL_STD = 1.0
#: Epochs further apart than this are not tied by the prior (a gap in the data).
MAX_PRIOR_GAP_S = 3.0
#: How well the tag is at a control point when the sensor says it passed it (m).
CONTROL_POINT_STD_M = 0.05
#: The NLoS model (:class:`_Delays`): a range's chance of being late is decided by this many
#: ranges of its link around it (about a second at 10 Hz), taken as blocked or clear together;
LOS_WINDOW = 11
#: ... each anchor's share of clear ranges starts here and stays within these bounds;
INITIAL_LOS_SHARE = 0.7
MIN_LOS_SHARE = 0.1
MAX_LOS_SHARE = 0.98
#: ... its mean delay starts at this many range deviations, and never goes below this many.
INITIAL_DELAY_SIGMAS = 3.0
MIN_DELAY_SIGMAS = 0.5
#: The survey is done when no anchor moves more than this between rounds (m) ...
CONVERGED_M = 2e-4
#: ... or after this many.
EM_ROUNDS = 25
#: With link biases solved for: their prior (m), loose: biases of a few tenths are common.
BIAS_PRIOR_STD_M = 0.5
#: ... and a link's own part beside its anchor's (the same anchor differs a little by tag).
LINK_BIAS_STD_M = 0.05
#: An anchor whose standard deviation (the larger of x and y) passes this is poorly determined.
POOR_STD_M = 0.05
#: An anchor whose median residual moves by more than this many range standard deviations (and
#: at least :data:`SHIFT_MIN_M`) between parts of the recording is inconsistent.
SHIFT_SIGMAS = 1.5
SHIFT_MIN_M = 0.05
#: ... in this many parts, in time.
SHIFT_PARTS = 6
#: Each half of the recording surveyed on its own puts an anchor this far from the other half's
#: (in deviations of the difference, and at least this many metres): it moved part-way.
HALVES_SIGMAS = 4.0
HALVES_MIN_M = 0.15


@dataclass
class SurveyResult:
    """The surveyed anchors, how well they are known, and what to look at."""

    frame: str
    #: Anchor id → x, y (surveyed), z (given).
    anchors: dict[str, tuple[float, float, float]]
    #: Anchor id → standard deviation of x and y (0 for a coordinate the frame fixes).
    std: dict[str, tuple[float, float]]
    #: Anchor id → RMS and median of its range residuals (m), and how many ranges it had.
    residual_rms: dict[str, float]
    residual_median: dict[str, float]
    ranges: dict[str, int]
    #: Anchor id → largest shift of its median residual between parts of the recording (m).
    shift: dict[str, float]
    warnings: list[str] = field(default_factory=list)
    #: Anchor id → how far apart the recording's two halves, surveyed each on its own, put it.
    halves_m: dict[str, float] = field(default_factory=dict)
    #: With ``biases``: each tag–anchor link's range bias (m), tag → anchor → bias.
    link_bias_m: dict[str, dict[str, float]] = field(default_factory=dict)
    epochs: int = 0
    tags: tuple[str, ...] = ()
    range_std_m: float = 0.0

    def table(self) -> str:
        """The human-readable summary."""
        lines = [
            f"survey of {len(self.anchors)} anchors from {self.epochs} epochs of "
            f"{', '.join(self.tags)}; frame: {self.frame}",
            f"{'anchor':<10}{'x':>9}{'y':>9}{'z':>7}{'σx':>8}{'σy':>8}"
            f"{'resid rms':>11}{'median':>8}{'shift':>7}{'ranges':>8}",
        ]
        for a, (x, y, z) in self.anchors.items():
            sx, sy = self.std[a]
            lines.append(
                f"{a:<10}{x:9.3f}{y:9.3f}{z:7.2f}{sx:8.3f}{sy:8.3f}"
                f"{self.residual_rms[a]:11.3f}{self.residual_median[a]:8.3f}"
                f"{self.shift[a]:7.3f}{self.ranges[a]:8d}"
            )
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)

    def fragment(self) -> str:
        """A config fragment with the surveyed anchors (TOML), to lay over a scenario."""
        out = [
            f"# anchors surveyed by augbot survey; frame: {self.frame}",
            "# σ is each coordinate's standard deviation; check the residuals before use",
            *(f"# warning: {w}" for w in self.warnings),
        ]
        for a, (x, y, z) in self.anchors.items():
            sx, sy = self.std[a]
            out += [
                "",
                "[[anchors]]",
                f'id = "{a}"',
                f"position = [{x:.4f}, {y:.4f}, {z:.4f}]"
                f"  # σ {sx:.3f}, {sy:.3f} m; residuals rms {self.residual_rms[a]:.3f} m",
            ]
        for tag, biases in self.link_bias_m.items():
            out += ["", f"[estimators.link_bias_m.{tag}]"]
            out += [f"{anchor} = {b:.3f}" for anchor, b in biases.items()]
        return "\n".join(out) + "\n"

    def to_json(self) -> dict[str, Any]:
        """The result as plain data."""
        return {
            "frame": self.frame,
            "epochs": self.epochs,
            "tags": list(self.tags),
            "range_std_m": self.range_std_m,
            "anchors": {
                a: {"position": list(p), "std_m": list(self.std[a]),
                    "residual_rms_m": self.residual_rms[a],
                    "residual_median_m": self.residual_median[a],
                    "residual_shift_m": self.shift[a], "ranges": self.ranges[a],
                    "halves_apart_m": self.halves_m.get(a)}
                for a, p in self.anchors.items()
            },
            "link_bias_m": self.link_bias_m,
            "warnings": list(self.warnings),
        }  # fmt: skip


@dataclass
class _Problem:
    """The unknowns' layout and the data, as arrays."""

    anchor_ids: list[str]
    heights: FloatArray  # per anchor
    #: Per anchor: the parameter index of x and of y, -1 where the frame fixes it (to 0).
    ax: np.ndarray[Any, np.dtype[np.int64]]
    ay: np.ndarray[Any, np.dtype[np.int64]]
    n_anchor_params: int
    epoch_tag: list[str]
    epoch_t: FloatArray
    epoch_z: FloatArray
    # ranges: epoch index, anchor index, measured range
    r_epoch: np.ndarray[Any, np.dtype[np.int64]]
    r_anchor: np.ndarray[Any, np.dtype[np.int64]]
    r_value: FloatArray
    # smoothness triples (k-1, k, k+1) and their two time steps
    triples: np.ndarray[Any, np.dtype[np.int64]]
    triple_dt: FloatArray
    # control points: epoch index, x, y
    c_epoch: np.ndarray[Any, np.dtype[np.int64]]
    c_xy: FloatArray
    range_std: float
    #: The frame's third anchor (its y must come out positive); -1 for other frames.
    frame_third: int = -1
    #: Each range's tag–anchor link, and the links ((tag, anchor id)); with ``biases`` each
    #: link's range bias is an unknown too (a constant offset, which the motion separates from
    #: the geometry), under a prior of :data:`BIAS_PRIOR_STD_M`.
    r_link: np.ndarray[Any, np.dtype[np.int64]] = field(
        default_factory=lambda: np.zeros(0, dtype=np.int64)
    )
    links: list[tuple[str, str]] = field(default_factory=list)
    biases: bool = False
    #: Each link's anchor (an index into ``anchor_ids``).
    link_anchor: np.ndarray[Any, np.dtype[np.int64]] = field(init=False)
    _pattern: tuple[IntArray, IntArray, tuple[int, int]] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        index = {a: k for k, a in enumerate(self.anchor_ids)}
        self.link_anchor = np.array([index[a] for _, a in self.links], dtype=np.int64)

    @property
    def n_bias(self) -> int:
        """An anchor's bias each, and each link's own part beside it."""
        return len(self.anchor_ids) + len(self.links) if self.biases else 0

    @property
    def base(self) -> int:
        """Where the epochs' parameters start."""
        return self.n_anchor_params + self.n_bias

    @property
    def n_epochs(self) -> int:
        return len(self.epoch_t)

    def unpack(self, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Anchor x, y and epoch x, y from the parameter vector."""
        params = np.concatenate([p[: self.n_anchor_params], [0.0]])
        x = params[self.ax]  # -1 indexes the appended 0
        y = params[self.ay]
        tags = p[self.base :].reshape(-1, 2)
        return x, y, tags[:, 0], tags[:, 1]

    def bias(self, p: FloatArray) -> FloatArray:
        """Each link's bias: its anchor's and its own part (zeros without ``biases``)."""
        if not self.biases:
            return np.zeros(len(self.links))
        n = len(self.anchor_ids)
        params = p[self.n_anchor_params : self.base]
        biases: FloatArray = params[:n][self.link_anchor] + params[n:]
        return biases

    def misfit(self, p: FloatArray) -> FloatArray:
        """Each range measured minus fitted (m): positive is late."""
        ax, ay, tx, ty = self.unpack(p)
        e, a = self.r_epoch, self.r_anchor
        d = np.sqrt((ax[a] - tx[e]) ** 2 + (ay[a] - ty[e]) ** 2
                    + (self.heights[a] - self.epoch_z[e]) ** 2)  # fmt: skip
        if self.biases:
            d = d + self.bias(p)[self.r_link]
        late: FloatArray = self.r_value - d
        return late

    def residuals(self, p: FloatArray) -> FloatArray:
        """Every residual, in standard deviations: the ranges, the path prior, the control
        points, the biases' priors."""
        _, _, tx, ty = self.unpack(p)
        parts = [-self.misfit(p) / self.range_std]
        if len(self.triples):
            k0, k1, k2 = self.triples.T
            dt0, dt1 = self.triple_dt.T
            for t in (tx, ty):
                accel = ((t[k2] - t[k1]) / dt1 - (t[k1] - t[k0]) / dt0) / ((dt0 + dt1) / 2)
                parts.append(accel / ACCEL_STD)
        if len(self.c_epoch):
            parts.append((tx[self.c_epoch] - self.c_xy[:, 0]) / CONTROL_POINT_STD_M)
            parts.append((ty[self.c_epoch] - self.c_xy[:, 1]) / CONTROL_POINT_STD_M)
        if self.biases:
            n = len(self.anchor_ids)
            params = p[self.n_anchor_params : self.base]
            parts.append(params[:n] / BIAS_PRIOR_STD_M)
            parts.append(params[n:] / LINK_BIAS_STD_M)
        return np.concatenate(parts)

    def jacobian(self, p: FloatArray) -> csr_matrix:
        """The residuals' Jacobian at ``p``, exactly (:meth:`residuals`' derivatives, row by
        row as they are): where :meth:`sparsity` has its ones, the values. A finite-difference
        one took one evaluation of every residual per group of columns (about fifty), most of
        a survey's time."""
        ax, ay, tx, ty = self.unpack(p)
        e, a = self.r_epoch, self.r_anchor
        dx, dy = ax[a] - tx[e], ay[a] - ty[e]
        d = np.sqrt(dx**2 + dy**2 + (self.heights[a] - self.epoch_z[e]) ** 2)
        # d/d(anchor x) of (d - range) / σ; 0 where tag and anchor coincide (no direction)
        scale = np.divide(1.0, d * self.range_std, out=np.zeros_like(d), where=d > 0.0)
        gx, gy = dx * scale, dy * scale
        values: list[Any] = []
        for columns, g in ((self.ax[a], gx), (self.ay[a], gy)):
            values.append(g[columns >= 0])
        n_r = len(self.r_value)
        if self.biases:
            values += [np.full(n_r, 1.0 / self.range_std)] * 2
        values += [-gx, -gy]
        if len(self.triples):
            dt0, dt1 = self.triple_dt.T
            w = 2.0 / ((dt0 + dt1) * ACCEL_STD)  # accel = w ((t2-t1)/dt1 - (t1-t0)/dt0)
            per_k = (w / dt0, -w / dt1 - w / dt0, w / dt1)  # d/dt0, d/dt1, d/dt2
            values += [*per_k, *per_k]  # x, then y
        if len(self.c_epoch):
            values += [np.full(len(self.c_epoch), 1.0 / CONTROL_POINT_STD_M)] * 2
        if self.biases:
            n = len(self.anchor_ids)
            values += [np.full(n, 1.0 / BIAS_PRIOR_STD_M),
                       np.full(len(self.links), 1.0 / LINK_BIAS_STD_M)]  # fmt: skip
        rows, cols, shape = self._structure()
        return csr_matrix((np.concatenate(values), (rows, cols)), shape=shape)

    def _structure(self) -> tuple[IntArray, IntArray, tuple[int, int]]:
        """:meth:`sparsity`'s rows and columns (in :meth:`jacobian`'s order), and its shape,
        found once."""
        if self._pattern is None:
            pattern = self.sparsity()
            self._pattern = (pattern.row, pattern.col, pattern.shape)
        return self._pattern

    def sparsity(self) -> coo_matrix:
        """Which parameters each residual depends on."""
        rows: list[Any] = []
        cols: list[Any] = []
        base = self.base
        n_r = len(self.r_value)
        idx = np.arange(n_r)
        for columns in (self.ax[self.r_anchor], self.ay[self.r_anchor]):
            keep = columns >= 0
            rows.append(idx[keep])
            cols.append(columns[keep])
        if self.biases:
            rows += [idx, idx]
            cols += [self.n_anchor_params + self.r_anchor,
                     self.n_anchor_params + len(self.anchor_ids) + self.r_link]  # fmt: skip
        rows += [idx, idx]
        cols += [base + 2 * self.r_epoch, base + 2 * self.r_epoch + 1]
        row = n_r
        n_t = len(self.triples)
        if n_t:
            for axis in (0, 1):
                r = row + np.arange(n_t)
                for k in self.triples.T:
                    rows.append(r)
                    cols.append(base + 2 * k + axis)
                row += n_t
        n_c = len(self.c_epoch)
        if n_c:
            for axis in (0, 1):
                rows.append(row + np.arange(n_c))
                cols.append(base + 2 * self.c_epoch + axis)
                row += n_c
        if self.biases:
            rows.append(row + np.arange(self.n_bias))
            cols.append(self.n_anchor_params + np.arange(self.n_bias))
            row += self.n_bias
        all_rows, all_cols = np.concatenate(rows), np.concatenate(cols)
        n = base + 2 * self.n_epochs
        return coo_matrix((np.ones(len(all_rows)), (all_rows, all_cols)), shape=(row, n))


def survey(
    data: RecordingData,
    config: Config,
    *,
    frame: Frame = "anchors",
    frame_anchors: Sequence[str] | None = None,
    range_std_m: float | None = None,
    biases: bool = False,
    progress: Callable[[str], None] | None = None,
) -> SurveyResult:
    """Survey the anchors of ``data`` (its UWB frames; its sync points for the
    ``control_points`` frame); ``config`` gives the anchors' heights and first guesses, the
    tag's height and the control points."""
    say = progress or (lambda _: None)
    guesses = {a.id: a.position for a in config.anchors}
    for layouts in data.anchors[:1]:
        for a in layouts.anchors:
            guesses.setdefault(a.anchor_id, (a.position.x, a.position.y, a.position.z))
    seen = sorted({r.anchor_id for frames in data.frames.values() for f in frames
                   for r in f.ranges})  # fmt: skip
    missing = [a for a in seen if a not in guesses]
    if missing:
        raise ConfigError(
            f"survey: no height or first guess for anchor(s) {', '.join(missing)}: give them in "
            "the config's [[anchors]] (a floor plan's positions are enough)"
        )
    ids = [a for a in guesses if a in seen]
    if len(ids) < 3:
        raise ConfigError(f"survey: ranges to {len(ids)} anchor(s); it needs at least 3")
    sigma = range_std_m if range_std_m is not None else _range_std(config)
    options = _Options(guesses, frame, frame_anchors, sigma, biases)
    say(f"solving for {len(ids)} anchors")
    problem, p, std = _fit(data, config, ids, options)
    out = _result(problem, frame, p, std)
    say("each half on its own")
    _compare_halves(data, config, ids, options, out)
    _warn(out)
    return out


def _fit(
    data: RecordingData, config: Config, ids: list[str], options: _Options
) -> tuple[_Problem, FloatArray, FloatArray]:
    """The problem ``data`` poses, its solution (the frame's third anchor in the +y
    half-plane) and each anchor parameter's standard deviation."""
    problem, init = _problem(data, config, ids, options)
    result = _solve(problem, init)
    p: FloatArray = result.x
    if problem.frame_third >= 0 and problem.unpack(p)[1][problem.frame_third] < 0:
        # the reflection: y of every anchor parameter and every epoch turned over
        p = p.copy()
        p[problem.ay[problem.ay >= 0]] *= -1
        p[problem.base + 1 :: 2] *= -1
    return problem, p, _anchor_std(problem, result)


def _compare_halves(
    data: RecordingData, config: Config, ids: list[str], options: _Options, out: SurveyResult
) -> None:
    """Survey each half of the recording on its own: an anchor whose two positions differ by
    more than :data:`HALVES_SIGMAS` of their deviations and :data:`HALVES_MIN_M` was moved
    (or something changed round it) part-way; named as inconsistent."""
    stamps = sorted(f.stamp_ns for frames in data.frames.values() for f in frames)
    middle = stamps[len(stamps) // 2]
    halves = []
    for first in (True, False):
        part = copy.copy(data)
        part.frames = {t: [f for f in fs if (f.stamp_ns < middle) == first]
                       for t, fs in data.frames.items()}  # fmt: skip
        part.syncs = {t: [s for s in ss if (s.stamp_ns < middle) == first]
                      for t, ss in data.syncs.items()}  # fmt: skip
        try:
            problem, solution, std = _fit(part, config, ids, options)
        except ConfigError:
            return  # too little in a half (control point passes, say): no comparison
        ax, ay, _, _ = problem.unpack(solution)
        std = np.concatenate([std, [0.0]])
        halves.append((ax, ay, std[problem.ax], std[problem.ay]))
    (ax1, ay1, sx1, sy1), (ax2, ay2, sx2, sy2) = halves
    for k, anchor in enumerate(ids):
        dx, dy = ax2[k] - ax1[k], ay2[k] - ay1[k]
        moved = math.hypot(dx, dy)
        spread = math.sqrt(sx1[k] ** 2 + sy1[k] ** 2 + sx2[k] ** 2 + sy2[k] ** 2)
        out.halves_m[anchor] = moved
        # the halves' difference is a measured error the covariance does not see (errors along
        # one path are correlated, NLoS is systematic): half of it is the standard error of the
        # whole's mean, added to the covariance's
        sx, sy = out.std[anchor]
        out.std[anchor] = (math.hypot(sx, dx / 2), math.hypot(sy, dy / 2))
        if moved > max(HALVES_SIGMAS * spread, HALVES_MIN_M):
            out.warnings.append(
                f"{anchor} is inconsistent: the recording's two halves put it {moved:.2f} m "
                "apart (moved part-way, or something changed round it); check it and survey "
                "again"
            )


def _solve(problem: _Problem, init: FloatArray) -> Any:
    """Expectation-maximisation over the ranges' NLoS delays (see :class:`_Delays`): each round
    a least squares of the ranges less their expected delay, then each range's chance of being
    late and its expected delay at that fit, until the anchors move less than
    :data:`CONVERGED_M` (or :data:`EM_ROUNDS`)."""
    n_ranges = len(problem.r_value)
    delays = _Delays(problem)
    shift = np.zeros(n_ranges)
    x = init
    result: Any = None
    for _ in range(EM_ROUNDS):

        def shifted(p: FloatArray, shift: FloatArray = shift) -> FloatArray:
            r = problem.residuals(p)
            r[:n_ranges] += shift / problem.range_std  # the ranges less their expected delay
            return r

        result = least_squares(shifted, x, jac=problem.jacobian, method="trf",
                               tr_solver="lsmr", max_nfev=50)  # fmt: skip
        k = problem.n_anchor_params
        moved = float(np.max(np.abs(result.x[:k] - x[:k]))) if k else 0.0
        x = result.x
        shift = delays.expected(problem.misfit(x))
        if moved < CONVERGED_M:
            break
    return result


class _Delays:
    """What each range's NLoS delay is expected to be, given the fit's misfits.

    A range is the distance plus noise N(0, σ²) when the line of sight is clear, and plus a delay
    too when something blocks it: exponential, of mean μ (one per anchor), so the misfit is
    exponentially-modified Gaussian. Whether the line is blocked depends on where the tag is, so
    it holds for stretches of the tag's path: a range's chance of being late is decided by the
    two models' likelihood ratio over the :data:`LOS_WINDOW` ranges around it on the same link,
    in time, as if they were all blocked or all clear (one range with a small delay is noise on
    its own; a stretch of them is NLoS). Each anchor's share of clear ranges π and mean delay μ
    are re-estimated from those chances (π at least :data:`MIN_LOS_SHARE`: an anchor never in
    sight is one whose distance and a constant delay cannot be told apart). The expected delay
    of a range is then ``(1 − P(LoS)) · E[delay | misfit, NLoS]``, the last a truncated normal's
    mean."""

    def __init__(self, problem: _Problem) -> None:
        self.sigma = problem.range_std
        key = problem.r_link
        t = problem.epoch_t[problem.r_epoch]
        #: Per anchor: its ranges, and their order along each of its links in time.
        self.anchors: list[tuple[np.ndarray, list[np.ndarray]]] = []
        for a in range(len(problem.anchor_ids)):
            mine = np.flatnonzero(problem.r_anchor == a)
            runs = []
            for link in np.unique(key[mine]):
                idx = np.flatnonzero(key[mine] == link)
                runs.append(idx[np.argsort(t[mine][idx], kind="stable")])
            self.anchors.append((mine, runs))
        self.share = [INITIAL_LOS_SHARE] * len(self.anchors)
        self.mean = [INITIAL_DELAY_SIGMAS * self.sigma] * len(self.anchors)

    def expected(self, misfit: FloatArray) -> FloatArray:
        """Each range's expected delay (m) at ``misfit`` (measured minus fitted)."""
        sigma = self.sigma
        out = np.zeros_like(misfit)
        kernel = np.ones(LOS_WINDOW)
        for a, (mine, runs) in enumerate(self.anchors):
            e = misfit[mine]
            share, mean = self.share[a], self.mean[a]
            for _ in range(3):  # the anchor's share and mean delay, with the chances they give
                ratio = _log_clear(e, sigma) - _log_late(e, sigma, mean)
                local = np.empty_like(ratio)
                for run in runs:
                    padded = np.pad(ratio[run], LOS_WINDOW // 2, mode="edge")
                    local[run] = np.convolve(padded, kernel, mode="valid")
                clear = expit(local + math.log(share / (1.0 - share)))
                late = 1.0 - clear
                delay = _delay_given(e, sigma, mean)
                share = float(np.clip(clear.mean(), MIN_LOS_SHARE, MAX_LOS_SHARE))
                if late.sum() > 1.0:
                    mean = max(float(np.sum(late * delay) / late.sum()), MIN_DELAY_SIGMAS * sigma)
            self.share[a], self.mean[a] = share, mean
            out[mine] = late * delay
        return out


_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _log_clear(misfit: FloatArray, sigma: float) -> FloatArray:
    """log N(misfit; 0, σ²): a range in sight."""
    z = misfit / sigma
    out: FloatArray = -0.5 * z * z - math.log(sigma) - _HALF_LOG_2PI
    return out


def _log_late(misfit: FloatArray, sigma: float, mean: float) -> FloatArray:
    """The log density of misfit = delay + N(0, σ²), the delay exponential of ``mean`` (an
    exponentially-modified Gaussian; scipy.stats' ``exponnorm``, whose import alone takes most of
    a second)."""
    rate = 1.0 / mean
    out: FloatArray = (math.log(rate) + 0.5 * (rate * sigma) ** 2 - rate * misfit
                       + log_ndtr(misfit / sigma - rate * sigma))  # fmt: skip
    return out


def _delay_given(misfit: FloatArray, sigma: float, mean: float) -> FloatArray:
    """E[delay | misfit] for misfit = delay + N(0, σ²), delay exponential of ``mean``: the
    normal N(misfit − σ²/mean, σ²) truncated at 0, its mean."""
    m = misfit - sigma * sigma / mean
    z = m / sigma
    delay: FloatArray = np.maximum(m + sigma * np.exp(_log_clear(z, 1.0) - log_ndtr(z)), 0.0)
    return delay


def _range_std(config: Config) -> float:
    """The range noise to weigh by: the simulator's when the data is simulated, else the
    estimators' ``range_std_m``."""
    sim = config.sim.uwb.noise_std
    return sim if sim > 0 else config.estimators.range_std_m


@dataclass
class _Layout:
    """Which anchor coordinates are unknowns (the frame fixes the others) and their first guess."""

    ax: np.ndarray[Any, np.dtype[np.int64]]
    ay: np.ndarray[Any, np.dtype[np.int64]]
    n_params: int
    init: FloatArray
    guess: FloatArray  # every anchor's x, y in the frame
    third: int


def _layout(
    ids: list[str],
    guesses: Mapping[str, tuple[float, float, float]],
    frame: Frame,
    frame_anchors: Sequence[str] | None,
) -> _Layout:
    index = {a: k for k, a in enumerate(ids)}
    n = len(ids)
    guess = np.array([guesses[a][:2] for a in ids], dtype=np.float64)
    third = -1
    free_x = free_y = list(range(n))
    if frame == "anchors":
        chosen = list(frame_anchors) if frame_anchors else ids[:3]
        if len(chosen) != 3 or len(set(chosen)) != 3 or any(a not in index for a in chosen):
            raise ConfigError(
                f"survey --frame-anchors: three different anchors of {', '.join(ids)}, "
                f"got {', '.join(chosen)}"
            )
        origin, on_x, third = (index[a] for a in chosen)
        # the first guess in that frame: origin at the first, the second on +x, the third +y
        guess = guess - guess[origin]
        angle = math.atan2(guess[on_x, 1], guess[on_x, 0])
        cos, sin = math.cos(-angle), math.sin(-angle)
        guess = guess @ np.array([[cos, sin], [-sin, cos]])
        if guess[third, 1] < 0:
            guess[:, 1] = -guess[:, 1]
        free_x = [k for k in range(n) if k != origin]
        free_y = [k for k in range(n) if k not in (origin, on_x)]
    ax = np.full(n, -1, dtype=np.int64)
    ay = np.full(n, -1, dtype=np.int64)
    ax[free_x] = np.arange(len(free_x))
    ay[free_y] = len(free_x) + np.arange(len(free_y))
    init = np.concatenate([guess[free_x, 0], guess[free_y, 1]])
    return _Layout(ax, ay, len(free_x) + len(free_y), init, guess, third)


@dataclass
class _Observations:
    """The epochs chosen, their ranges, the path prior's triples, the control point passes."""

    tags: list[str] = field(default_factory=list)
    t: list[float] = field(default_factory=list)
    r_epoch: list[int] = field(default_factory=list)
    r_anchor: list[int] = field(default_factory=list)
    r_value: list[float] = field(default_factory=list)
    r_link: list[int] = field(default_factory=list)
    links: dict[tuple[str, str], int] = field(default_factory=dict)
    triples: list[tuple[int, int, int]] = field(default_factory=list)
    triple_dt: list[tuple[float, float]] = field(default_factory=list)
    c_epoch: list[int] = field(default_factory=list)
    c_xy: list[tuple[float, float]] = field(default_factory=list)

    def add_tag(self, tag: str, chosen: list[UwbFrame], index: Mapping[str, int]) -> None:
        first = len(self.t)
        for frame in chosen:
            k = len(self.t)
            self.tags.append(tag)
            self.t.append(frame.stamp_ns / 1e9)
            for r in frame.ranges:
                if r.anchor_id in index and math.isfinite(r.range_m) and r.range_m > 0:
                    self.r_epoch.append(k)
                    self.r_anchor.append(index[r.anchor_id])
                    self.r_value.append(r.range_m)
                    self.r_link.append(self.links.setdefault((tag, r.anchor_id), len(self.links)))
        t = self.t
        for k in range(first + 1, len(t) - 1):
            dt0, dt1 = t[k] - t[k - 1], t[k + 1] - t[k]
            if 0 < dt0 <= MAX_PRIOR_GAP_S and 0 < dt1 <= MAX_PRIOR_GAP_S:
                self.triples.append((k - 1, k, k + 1))
                self.triple_dt.append((dt0, dt1))

    def add_passes(
        self, first: int, chosen: list[UwbFrame], passes: Sequence[SyncPoint],
        points: Mapping[str, tuple[float, float]],
    ) -> None:  # fmt: skip
        stamps = np.array([f.stamp_ns for f in chosen])
        for sync in passes:
            if sync.name in points and len(stamps):
                k = int(np.argmin(np.abs(stamps - sync.stamp_ns)))
                if abs(stamps[k] - sync.stamp_ns) < 0.2e9:
                    self.c_epoch.append(first + k)
                    self.c_xy.append(points[sync.name])


def _problem(data: RecordingData, config: Config, ids: list[str], options: _Options) -> tuple[
    _Problem, FloatArray
]:  # fmt: skip
    index = {a: k for k, a in enumerate(ids)}
    layout = _layout(ids, options.guesses, options.frame, options.frame_anchors)
    points = config.control_point_positions()
    seen = _Observations()
    by_points = options.frame == "control_points"
    for tag, frames in sorted(data.frames.items()):
        passes = data.syncs.get(tag, []) if by_points else []
        chosen = _epochs(frames, [sync.stamp_ns for sync in passes])
        first = len(seen.t)
        seen.add_tag(tag, chosen, index)
        if by_points:
            seen.add_passes(first, chosen, passes, points)
    if by_points and len(seen.c_epoch) < 3:
        raise ConfigError(
            f"survey --frame control_points: {len(seen.c_epoch)} control point pass(es) in the "
            "recording (with the control points in its config); it needs at least 3"
        )
    if not seen.t:
        raise ConfigError("survey: the recording has no UWB frame with ranges")
    heights = np.array([options.guesses[a][2] for a in ids], dtype=np.float64)
    problem = _Problem(
        ids, heights, layout.ax, layout.ay, layout.n_params, seen.tags, np.array(seen.t),
        np.full(len(seen.t), config.tag.height_m), np.array(seen.r_epoch, dtype=np.int64),
        np.array(seen.r_anchor, dtype=np.int64), np.array(seen.r_value),
        np.array(seen.triples, dtype=np.int64).reshape(-1, 3),
        np.array(seen.triple_dt, dtype=np.float64).reshape(-1, 2),
        np.array(seen.c_epoch, dtype=np.int64),
        np.array(seen.c_xy, dtype=np.float64).reshape(-1, 2), options.sigma, layout.third,
        np.array(seen.r_link, dtype=np.int64), list(seen.links), options.biases,
    )  # fmt: skip
    path = _initial_path(problem, layout.guess)
    return problem, np.concatenate([layout.init, np.zeros(problem.n_bias), path.ravel()])


@dataclass(frozen=True)
class _Options:
    guesses: Mapping[str, tuple[float, float, float]]
    frame: Frame
    frame_anchors: Sequence[str] | None
    sigma: float
    biases: bool


def _epochs(frames: list[UwbFrame], keep_near: list[int]) -> list[UwbFrame]:
    """A tag's frames nearest a grid of :data:`EPOCH_HZ`, with at least 3 ranges, and those
    nearest each stamp of ``keep_near``."""
    usable = [f for f in frames if len(f.ranges) >= 3]
    if not usable:
        return []
    period = 1e9 / EPOCH_HZ
    chosen: dict[int, UwbFrame] = {}
    for f in usable:
        slot = int(f.stamp_ns // period)
        chosen.setdefault(slot, f)
    stamps = np.array([f.stamp_ns for f in usable])
    extra = {int(np.argmin(np.abs(stamps - s))) for s in keep_near}
    picked = {id(f): f for f in chosen.values()}
    for k in extra:
        picked[id(usable[k])] = usable[k]
    return sorted(picked.values(), key=lambda f: f.stamp_ns)


def _initial_path(problem: _Problem, guess: FloatArray) -> FloatArray:
    """Each epoch's position from the first-guess anchors: a few vectorised Gauss-Newton steps
    from the anchors' centroid."""
    n = problem.n_epochs
    pos = np.tile(guess.mean(axis=0), (n, 1))
    e, a = problem.r_epoch, problem.r_anchor
    dz2 = (problem.heights[a] - problem.epoch_z[e]) ** 2
    for _ in range(15):
        dx = pos[e, 0] - guess[a, 0]
        dy = pos[e, 1] - guess[a, 1]
        d = np.sqrt(dx * dx + dy * dy + dz2) + 1e-9
        res = d - problem.r_value
        jx, jy = dx / d, dy / d
        # per-epoch 2x2 normal equations, accumulated
        h11 = np.bincount(e, jx * jx, n) + 1e-6
        h12 = np.bincount(e, jx * jy, n)
        h22 = np.bincount(e, jy * jy, n) + 1e-6
        g1 = np.bincount(e, jx * res, n)
        g2 = np.bincount(e, jy * res, n)
        det = h11 * h22 - h12 * h12
        step_x = (h22 * g1 - h12 * g2) / det
        step_y = (h11 * g2 - h12 * g1) / det
        pos[:, 0] -= np.clip(step_x, -2.0, 2.0)
        pos[:, 1] -= np.clip(step_y, -2.0, 2.0)
    return pos


def _anchor_std(problem: _Problem, result: Any) -> FloatArray:
    """Each anchor parameter's standard deviation: the anchor block of (JᵀJ)⁻¹, scaled by the
    residuals' variance (the robust cost's)."""
    jac = csc_matrix(result.jac)
    m, n = jac.shape
    hessian = (jac.T @ jac).tocsc()
    k = problem.n_anchor_params
    scale = 2.0 * float(result.cost) / max(m - n, 1)
    try:
        solver = splu(hessian)
    except RuntimeError:  # singular: something is not determined at all
        return np.full(k, math.inf)
    unit = np.eye(n, k)
    block = solver.solve(unit)[:k]
    var = np.clip(np.diag(block), 0.0, None) * scale
    std: FloatArray = np.sqrt(var)
    return std


def _result(problem: _Problem, frame: Frame, p: FloatArray, std: FloatArray) -> SurveyResult:
    ax, ay, _, _ = problem.unpack(p)
    link_bias = problem.bias(p)
    sigma = problem.range_std
    e, a = problem.r_epoch, problem.r_anchor
    residual = problem.misfit(p)
    out = SurveyResult(frame, {}, {}, {}, {}, {}, {}, epochs=problem.n_epochs,
                       tags=tuple(sorted(set(problem.epoch_tag))), range_std_m=sigma)  # fmt: skip
    if problem.biases:
        for (tag, anchor), b in zip(problem.links, link_bias, strict=True):
            out.link_bias_m.setdefault(tag, {})[anchor] = float(b)
    std_of = np.concatenate([std, [0.0]])
    t = problem.epoch_t[e]
    edges = np.quantile(problem.epoch_t, np.linspace(0, 1, SHIFT_PARTS + 1))
    for k, anchor in enumerate(problem.anchor_ids):
        mine = a == k
        res = residual[mine]
        out.anchors[anchor] = (float(ax[k]), float(ay[k]), float(problem.heights[k]))
        out.std[anchor] = (float(std_of[problem.ax[k]]), float(std_of[problem.ay[k]]))
        out.ranges[anchor] = int(mine.sum())
        out.residual_rms[anchor] = float(np.sqrt(np.mean(res**2))) if res.size else math.nan
        out.residual_median[anchor] = float(np.median(res)) if res.size else math.nan
        medians = []
        for lo, hi in itertools.pairwise(edges):
            part = res[(t[mine] >= lo) & (t[mine] <= hi)]
            if part.size >= 10:
                medians.append(float(np.median(part)))
        out.shift[anchor] = max(medians) - min(medians) if len(medians) >= 2 else 0.0
    return out


def _warn(out: SurveyResult) -> None:
    """Name the anchors poorly determined or inconsistent."""
    limit = max(SHIFT_SIGMAS * out.range_std_m, SHIFT_MIN_M)
    for anchor in out.anchors:
        sx, sy = out.std[anchor]
        if max(sx, sy) > POOR_STD_M:
            out.warnings.append(
                f"{anchor} is poorly determined (σ {sx:.3f}, {sy:.3f} m): the tag's path gives "
                "its ranges too little geometry; walk around it, or measure it"
            )
        if out.shift[anchor] > limit:
            out.warnings.append(
                f"{anchor} is inconsistent: its range residuals shift by {out.shift[anchor]:.2f} m "
                "over the recording (an anchor moved part-way, or NLoS from one side); check it "
                "and survey again"
            )


def rigid_alignment(
    surveyed: Mapping[str, tuple[float, float, float]],
    reference: Mapping[str, tuple[float, float, float]],
) -> dict[str, float]:
    """Each anchor's planar distance from ``reference`` after the rotation and translation
    that fit the two best (least squares; no scale, no reflection): how well the survey has the
    anchors' relations, whatever frame it put them in."""
    ids = [a for a in surveyed if a in reference]
    p = np.array([surveyed[a][:2] for a in ids])
    q = np.array([reference[a][:2] for a in ids])
    pc, qc = p - p.mean(axis=0), q - q.mean(axis=0)
    u, _, vt = np.linalg.svd(pc.T @ qc)
    d = np.sign(np.linalg.det(u @ vt))
    rotation = u @ np.diag([1.0, d]) @ vt
    moved = pc @ rotation + q.mean(axis=0)
    return {a: float(np.hypot(*(moved[k] - q[k]))) for k, a in enumerate(ids)}
