"""What the EKF's motion models share: one filter per tag, started, checked and restarted alike.

A tag's filter starts at the first frame that gives a least-squares fix. Each later frame
predicts it to the frame's stamp and applies every usable range on its own, through the filter
core's range model and its robust gate (:mod:`augbot.estimators.kalman`), which may reject a
range. The filter restarts from that frame's fix when most of a frame's ranges failed the gate
``restart_after`` times in a row, when its position variance passes :data:`LOST_VARIANCE` or its
state is not finite, and, with anchors near one line, when least squares puts the tag on the
line's other side; while a frame cannot tell the two sides apart, nothing is published
(``ambiguous_geometry``). Every case is counted in ``rejected``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from array import array
from collections import Counter
from dataclasses import dataclass, field
from itertools import chain
from typing import TYPE_CHECKING

from augbot.estimators import time_break
from augbot.estimators.kalman import compiled
from augbot.estimators.kalman.noise import RangeNoises
from augbot.estimators.kalman.range import apply_ranges
from augbot.estimators.kalman.update import RobustGate
from augbot.estimators.least_squares import LeastSquares
from augbot.geometry.multilateration import Fix, corrected_range, dilution
from augbot.messages import Estimate, Message, UwbFrame

if TYPE_CHECKING:
    from augbot.estimators import Common
    from augbot.estimators.ekf import EkfConfig

#: A filter whose position variance grows beyond this (m²) is restarted from the next fix.
LOST_VARIANCE = 1e4
#: Position is the first two states of every model.
X, Y = 0, 1

Matrix = list[list[float]]
Point3 = tuple[float, float, float]


@dataclass(slots=True)
class Filter:
    """One tag's filter: its state, covariance and time."""

    state: list[float]
    #: Replaced, never changed in place, by every prediction and update (the smoother's trace
    #: keeps packed copies; whatever else takes a reference keeps what it saw).
    cov: Matrix
    stamp_ns: int
    #: Consecutive frames in which most ranges failed the gate.
    bad_frames: int = 0
    #: When traced for smoothing: its steps, oldest first (:class:`Step`); None otherwise.
    trace: list[Step] | None = None
    #: The anchors whose ranges the last frame applied, and where they were.
    used: tuple[str, ...] = ()
    used_at: tuple[tuple[float, float, float], ...] = ()


@dataclass(slots=True)
class FrameMemo:
    """What :meth:`FilterBank.usable` and :meth:`FilterBank.thin` found of the last frame they
    were asked about (each its own frame: a bank may ask one and not the other)."""

    frame: UwbFrame | None = None
    ids: tuple[str, ...] = ()
    ranges: list[tuple[float, float, float, float]] = field(default_factory=list)
    at: tuple[Point3, ...] = ()
    thin_frame: UwbFrame | None = None
    thin: bool = False


@dataclass(slots=True)
class Step:
    """One prediction of a traced filter, for the Rauch–Tung–Striebel smoother: the transition
    Jacobian from the previous step, the predicted state and covariance, and (once the filter
    moves on) the filtered ones after every update at this time.

    Each vector and matrix is kept packed (:func:`packed`, :func:`packed_matrix`: its doubles,
    row by row): a trace holds two lags of steps (over a thousand at 60 Hz), and as lists of
    lists of floats its matrices took six times the memory, out of the cache, and slowed every
    allocation of the filter they were traced from."""

    transition: bytes | None
    predicted_state: bytes
    predicted_cov: bytes
    #: The filter's time at this step.
    stamp_ns: int = 0
    state: bytes | None = None
    cov: bytes | None = None
    #: The estimates the forward filter published at this step.
    published: list[Estimate] | None = None
    #: The smoother's gain ``C_k = P_k|k F_k+1ᵀ P_k+1|k⁻¹`` from this step to the next, packed,
    #: once computed: it needs no smoothed value, so a step the fixed-lag smoother holds through
    #: two passes has it computed once.
    gain: bytes | None = None


def robust_gate(settings: EkfConfig, rejected: Counter[str]) -> RobustGate:
    """The EKF's range gate (``gate_sigma``) and Huber weighting (``robust``, ``huber_k``), the
    same for both its motion models."""
    huber_k = settings.huber_k if settings.robust == "huber" else math.inf
    return RobustGate(settings.gate_sigma**2, huber_k, rejected)


def start_covariance(fix: Fix, range_var: float, size: int) -> Matrix:
    """A ``size``×``size`` covariance holding ``fix``'s position block, zero elsewhere."""
    c = fix.unit_covariance
    cov: Matrix = [[0.0] * size for _ in range(size)]
    cov[X][X], cov[X][Y] = c[0] * range_var, c[1] * range_var
    cov[Y][X], cov[Y][Y] = c[3] * range_var, c[4] * range_var
    return cov


class FilterBank(ABC):
    """The per-tag filters of one motion model; see the module docstring."""

    def __init__(
        self,
        settings: EkfConfig,
        common: Common,
        init: LeastSquares,
        name: str,
        rejected: Counter[str],
    ) -> None:
        """Filters as ``settings`` (the gate, the restart) and ``common`` (the range noise and
        biases, the tag height, the longest gap) say, each started from ``init``'s fix."""
        self.name = name
        range_var = common.range_std_m**2
        gate = robust_gate(settings, rejected)
        height = common.tag_height_m
        max_gap_ns = common.max_gap_ns
        bias = common.range_bias()
        restart_after = settings.restart_after_bad_frames
        self._init = init
        #: Every range's noise variance (m²), and its gate and robust weighting.
        self.range_var = range_var
        self.gate = gate
        #: The tag's height (m) where z is not a state.
        self.height = height
        #: Where z is in the state (None: in the plane, at :attr:`height`).
        self.z_index: int | None = None
        #: Where the ranges' common offset is in the state (None: not estimated).
        self.offset_index: int | None = None
        self.max_gap_ns = max_gap_ns
        self.bias = bias
        self.restart_after = restart_after
        self.rejected = rejected
        self._filters: dict[str, Filter] = {}
        #: A filter a restart replaced, by tag, until the new one starts (:meth:`_carry`).
        self._carried: dict[str, Filter] = {}
        #: The last frame's usable ranges and whether its anchors are thin.
        self.memo = FrameMemo()
        #: Each tag's learnt range noise (None: the configured noise for every range).
        self.noises = RangeNoises(range_var) if settings.learn_noise else None
        #: Traced filters (every filter started once :attr:`tracing` is set), by tag, in order.
        self.traces: dict[str, list[list[Step]]] | None = None
        #: State indices that are angles (wrapped when the smoother differences them).
        self.angles: tuple[int, ...] = ()
        #: State indices of x, y (and z, for a 3D model).
        self.position_index: tuple[int, ...] = (X, Y)
        #: Whether estimates carry their dilution of precision (off: the multiple-model EKF
        #: computes it once, for the mixture).
        self.dilutions = True

    @abstractmethod
    def update(self, message: Message) -> list[Estimate]:
        """Predict and correct with one message; an estimate after each UWB frame."""

    @abstractmethod
    def retune(self, settings: EkfConfig) -> None:
        """The gate and the noise densities from now on; the filters go on."""

    @abstractmethod
    def _initial(self, fix: Fix, frame: UwbFrame) -> Filter:
        """The model's filter at ``fix``, the first fix of ``frame``'s tag."""

    @abstractmethod
    def _predict_to(self, f: Filter, stamp_ns: int) -> bool:
        """Advance ``f`` to ``stamp_ns``; False (and counted) for a frame from its past."""

    def _frame(self, frame: UwbFrame) -> Filter | None:
        """The tag's filter after ``frame``, or None when there is nothing to publish."""
        f = self._filters.get(frame.tag_id)
        if f is not None and (why := time_break(f.stamp_ns, frame.stamp_ns, self.max_gap_ns)):
            self.rejected[why] += 1  # a new timeline, or too long to predict across
            self.forget(frame.tag_id)
            f = None
        if f is None:
            f = self._start(frame)
            if f is None:
                return None
        elif not self._predict_to(f, frame.stamp_ns):
            return None
        else:
            ids, usable, at = self.usable(frame)
            applied = apply_ranges(
                f,
                usable,
                noise=self.range_var,
                gate=self.gate,
                height=self.height,
                z_index=self.z_index,
                learnt=None if self.noises is None else self.noises.of(frame.tag_id),
                offset_index=self.offset_index,
            )
            if all(applied):
                f.used, f.used_at = ids, at
                f.bad_frames = 0
            else:
                f.used = tuple(i for i, ok in zip(ids, applied, strict=True) if ok)
                f.used_at = tuple(u for u, ok in zip(at, applied, strict=True) if ok)
                gated = len(applied) - len(f.used)
                f.bad_frames = f.bad_frames + 1 if gated > len(f.used) else 0
            if f.bad_frames >= self.restart_after:
                f = self._restart(frame, carry=True)
                if f is None:
                    return None
        if f.cov[X][X] + f.cov[Y][Y] > LOST_VARIANCE or not all(map(math.isfinite, f.state)):
            f = self._restart(frame)
            if f is None:
                return None
        # anchors near one line: publish only when the frame tells the line's sides apart, and
        # restart where least squares puts the tag when the filter drifted onto the mirror side
        side = self._init.side_of(frame, f.state[X], f.state[Y]) if self.thin(frame) else "ok"
        if side == "ambiguous":
            self.rejected["ambiguous_geometry"] += 1
            return None
        if side == "other_side":
            f = self._restart(frame, carry=True)
        return f

    def usable(
        self, frame: UwbFrame
    ) -> tuple[tuple[str, ...], list[tuple[float, float, float, float]], tuple[Point3, ...]]:
        """``frame``'s usable ranges (:func:`corrected_range`): their anchors, (anchor x, y, z,
        corrected range) for each, and where the anchors are. Remembered for the last frame in
        :attr:`memo`, which the multiple-model EKF's two banks share (their biases are one)."""
        memo = self.memo
        if memo.frame is not frame:
            bias = self.bias.of(frame.tag_id)
            ids: list[str] = []
            usable: list[tuple[float, float, float, float]] = []
            for r in frame.ranges:
                value = corrected_range(r, bias)
                if value is not None:
                    p = r.position
                    ids.append(r.anchor_id)
                    usable.append((p.x, p.y, p.z, value))
            memo.frame, memo.ids, memo.ranges = frame, tuple(ids), usable
            memo.at = tuple(u[:3] for u in usable)
        return memo.ids, memo.ranges, memo.at

    def thin(self, frame: UwbFrame) -> bool:
        """:meth:`LeastSquares.thin` of ``frame``, remembered in :meth:`usable`'s memo (the
        anchor layout is the frame's, whichever bank asks)."""
        memo = self.memo
        if memo.thin_frame is not frame:
            memo.thin_frame, memo.thin = frame, self._init.thin(frame)
        return memo.thin

    def _restart(self, frame: UwbFrame, *, carry: bool = False) -> Filter | None:
        """A new filter from ``frame``'s least-squares fix; with ``carry`` (a restart for a burst
        of bad frames or the mirror side, not for a filter that diverged), what the old one had
        learnt of the slow states (:meth:`_carry`) goes on in the new one."""
        self.rejected["filter_restarted"] += 1
        old = self._filters.pop(frame.tag_id)
        close_step(old)
        if carry:  # until a frame gives the new filter its fix
            self._carried[frame.tag_id] = old
        return self._start(frame)

    def _carry(self, old: Filter, new: Filter) -> None:
        """Put into ``new`` what ``old`` learnt of the states that change slowly and that a fix
        does not give: the ranges' common offset, when it is one (a model with more such states
        adds its own)."""
        if self.offset_index is not None:
            self.carry_state(old, new, self.offset_index)

    @staticmethod
    def carry_state(old: Filter, new: Filter, index: int) -> float | None:
        """``old``'s estimate of state ``index`` into ``new``, with its variance and no
        correlation with the rest (the new filter's other states are a fresh fix's), when it
        is finite and learnt (less uncertain than ``new``'s start); the value carried, or None."""
        value, variance = old.state[index], old.cov[index][index]
        if not (math.isfinite(value) and 0.0 < variance < new.cov[index][index]):
            return None
        new.state[index] = value
        for row in new.cov:
            row[index] = 0.0
        new.cov[index] = [0.0] * len(new.state)
        new.cov[index][index] = variance
        return value

    def _start(self, frame: UwbFrame) -> Filter | None:
        """The tag's filter from ``frame``'s fix, with what the filter a restart replaced had
        learnt (:meth:`_carry`)."""
        fix = self._init.solve(frame)
        if fix is None:
            self.rejected["waiting_for_first_fix"] += 1
            return None
        f = self._filters[frame.tag_id] = self._initial(fix, frame)
        carried = self._carried.pop(frame.tag_id, None)
        if carried is not None:
            self._carry(carried, f)
        f.used, _, f.used_at = self.usable(frame)
        if self.traces is not None:
            f.trace = [Step(None, packed(f.state), packed_matrix(f.cov), f.stamp_ns)]
            self.traces.setdefault(frame.tag_id, []).append(f.trace)
        return f

    def quality(self, f: Filter, z: float) -> tuple[tuple[str, ...], float | None]:
        """The anchors the filter's last frame applied, and their dilution of precision at the
        filter's position (None when it applied none, or when :attr:`dilutions` is off)."""
        if not f.used or not self.dilutions:
            return f.used, None
        gdop = dilution(f.used_at, (f.state[X], f.state[Y], z))
        return f.used, gdop if math.isfinite(gdop) else None

    def least_squares_fix(self, frame: UwbFrame) -> Fix | None:
        """The frame's own least-squares fix (None when it gives none), apart from the filter."""
        return self._init.solve(frame)

    def forget(self, tag_id: str) -> None:
        """Drop the tag's filter (its trace, if traced, ends there); the next frame starts one,
        afresh."""
        self._carried.pop(tag_id, None)
        f = self._filters.pop(tag_id, None)
        if f is not None:
            close_step(f)

    def current(self, tag_id: str) -> Filter | None:
        """The tag's filter now, if it has one."""
        return self._filters.get(tag_id)

    def close_all(self) -> None:
        """Record every traced filter's present state as its last step's filtered one."""
        for f in self._filters.values():
            close_step(f)


def packed(values: list[float]) -> bytes:
    """A vector's doubles, exactly, as ``numpy.frombuffer`` reads them."""
    return array("d", values).tobytes()


def packed_matrix(matrix: Matrix) -> bytes:
    """A matrix's doubles, row by row, exactly: by the compiled kernel where it runs."""
    kernel = compiled.kernel
    if compiled.KERNEL == "c" and kernel is not None:
        return kernel.pack(matrix, len(matrix))
    return array("d", chain.from_iterable(matrix)).tobytes()


def trace_predict(f: Filter, transition: Matrix) -> None:
    """Before ``f`` is predicted with ``transition``: close its step; open the next one (its
    predicted values are filled in by :func:`trace_predicted`)."""
    assert f.trace is not None
    close_step(f)
    f.trace.append(Step(packed_matrix(transition), b"", b""))


def trace_predicted(f: Filter) -> None:
    """After ``f`` was predicted: its new step's predicted state and covariance."""
    assert f.trace is not None
    step = f.trace[-1]
    step.stamp_ns = f.stamp_ns
    step.predicted_state = packed(f.state)
    step.predicted_cov = packed_matrix(f.cov)


def trace_stepped(f: Filter, packs: tuple[bytes, bytes, bytes, bytes, bytes]) -> None:
    """:func:`trace_predict` and :func:`trace_predicted` at once, from what they pack (the
    compiled IMU step packs it in C): the closed step's state and covariance, the new step's
    transition and predicted state and covariance; ``f`` is at the new step's time."""
    assert f.trace is not None
    closed_state, closed_cov, transition, predicted_state, predicted_cov = packs
    if f.trace:
        step = f.trace[-1]
        step.state, step.cov = closed_state, closed_cov
    f.trace.append(Step(transition, predicted_state, predicted_cov, f.stamp_ns))


def close_step(f: Filter) -> None:
    """``f``'s present state and covariance as the filtered values of its latest step."""
    if f.trace:
        step = f.trace[-1]
        step.state = packed(f.state)
        step.cov = packed_matrix(f.cov)
