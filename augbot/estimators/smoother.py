"""``ekf_smoothed``: the EKF's best estimate in hindsight, a Rauch–Tung–Striebel smoother.

It runs its own copy of the ``ekf`` (the same ``[estimators.ekf]`` settings, so the same motion
model and forward estimates; in a run beside the ``ekf`` the two share that one filter, see
:mod:`~augbot.estimators.shared_forward`) and traces every prediction: the transition Jacobian
``F``, the predicted state and covariance, and the filtered ones after the updates at that
time. Once its trace spans twice ``estimators.ekf_smoothed.lag_s``, it runs backwards over it,

    C_k = P_k|k F_k+1ᵀ P_k+1|k⁻¹,  x_k|N = x_k|k + C_k (x_k+1|N − x_k+1|k),
    P_k|N = P_k|k + C_k (P_k+1|N − P_k+1|k) C_kᵀ,

publishes an estimate (with the smoothed covariance) at every UWB frame of the older half where
the ``ekf`` published one, and forgets that half. So every estimate is smoothed with at least
``lag_s`` of input after it — a fixed-lag smoother, the same as the whole-recording one once the
lag exceeds the filter's memory — and its memory stays bounded on a recording of any length. The
rest is smoothed when the input ends. A filter the EKF restarted is smoothed on its own (nothing
is carried across a restart). Offline only: sim and replay, never the robot.

With ``motion_model = "auto"`` each model's filters are smoothed on their own, and each smoothed
estimate is the mixture of the models' smoothed positions
(:func:`~augbot.estimators.multiple_model.mix`) with the models' probabilities smoothed too: at
each frame, given the frames after it as well as those before
(:func:`~augbot.estimators.multiple_model.smoothed_probabilities`, over the frames the smoother
holds, at least ``lag_s`` past it). (With the forward probabilities, about even where a filter
starts, a walker's first second mixed in the differential-drive model's smoothed track, bent to a
heading it did not walk: 0.46 m off where the forward estimate was 0.08, and the smoothed RMSE
0.059 m against the forward 0.022 on ``sim_handheld.toml`` with 3 cm ranges.)
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from augbot.core.lazy import lazy_module
from augbot.core.settings import EstimatorSettings, PositiveFloat
from augbot.estimators import Common, Estimator
from augbot.estimators.ekf import NAME as EKF
from augbot.estimators.ekf import Ekf, EkfConfig
from augbot.estimators.filter_bank import FilterBank, Step, packed, packed_matrix
from augbot.estimators.kalman import compiled
from augbot.estimators.multiple_model import (
    Evidence,
    MultipleModelFilters,
    mix,
    smoothed_probabilities,
)
from augbot.geometry.angles import wrap_angle
from augbot.messages import Estimate, Message, Point, UwbFrame
from augbot.topics import IMU, UWB

if TYPE_CHECKING:
    import numpy as np
else:
    np = lazy_module("numpy")  # loaded when the estimator first computes

NAME = "ekf_smoothed"


class SmootherConfig(EstimatorSettings):
    """``ekf_smoothed``: the ``ekf`` (its own settings) smoothed backwards, Rauch–Tung–Striebel,
    ``lag_s`` behind its input: sim and replay only, never the robot."""

    #: Run the fixed-lag smoother (simulation and replay only).
    enabled: bool = True
    #: Each estimate is smoothed with this much of the input after it (s) and published then; a
    #: longer lag changes nothing once it exceeds the filter's memory (a few seconds), and the
    #: smoother holds about twice this much input, so its memory is bounded on any recording.
    lag_s: PositiveFloat = 10.0

    @property
    def held_back_s(self) -> float:
        """Its estimates come ``lag_s`` after their input."""
        return self.lag_s


class EkfSmoothed(Estimator):
    """A forward EKF whose trace is smoothed backwards ``lag_s`` behind it."""

    settings_model = SmootherConfig

    name = NAME
    inputs = (UWB, IMU)
    holds_back = True

    def __init__(self, settings: SmootherConfig, common: Common) -> None:
        self.forward = Ekf(common.section(EKF, EkfConfig), common)
        self.bank = self.forward.bank
        self.lag_ns = round(settings.lag_s * 1e9)
        height = common.tag_height_m
        #: Forward estimates that got no smoothed one (``unsmoothed``); the forward filter's
        #: own reasons are in its counters (:attr:`counters` has both).
        self.rejected: Counter[str] = Counter()
        bank = self.bank
        if isinstance(bank, MultipleModelFilters):
            self.smoothers = {
                model: Smoother(sub, height, self.rejected) for model, sub in bank.models.items()
            }
        else:
            self.smoothers = {"": Smoother(bank, height, self.rejected)}
        #: With ``auto``: each forward mixture waiting for its models' smoothed estimates, by the
        #: id of each model's forward estimate, and each tag's in time order (their evidence, for
        #: the smoothed probabilities).
        self._mixtures: dict[int, Mixture] = {}
        self._waiting: dict[str, list[Mixture]] = {}

    @property
    def counters(self) -> Mapping[str, int]:
        """The forward filter's counters, and ``unsmoothed``."""
        return {**self.forward.counters, **self.rejected}

    def update(self, message: Message) -> list[Estimate]:
        """Filter forwards; note which step each published estimate belongs to; publish what is
        ``lag_s`` old once the trace spans twice that."""
        return self.step(message)[1]

    def step(self, message: Message) -> tuple[list[Estimate], list[Estimate]]:
        """:meth:`update`'s work: the forward filter's estimates of ``message`` (the ``ekf``'s,
        named so), and the smoothed ones it releases."""
        forward = self.forward.update(message)
        out: list[Estimate] = []
        for estimate in forward:
            if not isinstance(message, UwbFrame):
                continue
            bank = self.bank
            if isinstance(bank, MultipleModelFilters):
                models, probability, evidence = bank.last[estimate.tag_id]
                mixture = Mixture(estimate, probability, dict(models), {}, evidence)
                self._waiting.setdefault(estimate.tag_id, []).append(mixture)
                for model, published in models.items():
                    self.smoothers[model].note(published)
                    self._mixtures[id(published)] = mixture
                smoothers = [self.smoothers[model] for model in models]
            else:
                smoothers = [self.smoothers[""]]
                smoothers[0].note(estimate)
            # the models that published now: their traces reach now
            out += self._emit(
                pair
                for smoother in smoothers
                for pair in smoother.flush(estimate.tag_id, estimate.stamp_ns, self.lag_ns)
            )
        return forward, out

    def finish(self) -> list[Estimate]:
        """Smooth what every trace still holds; its estimates, in time order."""
        self.bank.close_all()
        out = self._emit(pair for s in self.smoothers.values() for pair in s.finish())
        out += self._emit_waiting()
        out.sort(key=lambda e: e.stamp_ns)
        return out

    def _emit(self, pairs: Iterable[tuple[Estimate, Estimate | None]]) -> list[Estimate]:
        """The smoothed estimates of forward ones (None: unsmoothed, counted); with ``auto``,
        each mixture once every model it mixed has its smoothed estimate."""
        if not isinstance(self.bank, MultipleModelFilters):
            return [smoothed for _, smoothed in pairs if smoothed is not None]
        done: list[Mixture] = []
        for forward, smoothed in pairs:
            mixture = self._mixtures.pop(id(forward), None)
            if mixture is None:
                continue
            model = next(m for m, e in mixture.forward.items() if e is forward)
            mixture.smoothed[model] = smoothed
            if len(mixture.smoothed) == len(mixture.forward):
                done.append(mixture)
        return self._mixed(done)

    def _emit_waiting(self) -> list[Estimate]:
        """At the end: mixtures some of whose models were never smoothed, from those that were."""
        self._mixtures.clear()
        return self._mixed([m for waiting in self._waiting.values() for m in waiting])

    def _mixed(self, done: list[Mixture]) -> list[Estimate]:
        """``done``'s mixtures, each with the models' probabilities smoothed over every frame
        its tag's waiting mixtures hold (from its own to the latest); those leave the wait."""
        if not done:
            return []
        leaving = {id(m) for m in done}
        probabilities: dict[int, dict[str, float]] = {}
        for tag in {m.estimate.tag_id for m in done}:
            waiting = self._waiting.get(tag, [])
            first = min(k for k, m in enumerate(waiting) if id(m) in leaving)
            later = waiting[first:]
            for mixture, smoothed in zip(
                later, smoothed_probabilities([m.evidence for m in later]), strict=True
            ):
                if id(mixture) in leaving:
                    probabilities[id(mixture)] = smoothed
            self._waiting[tag] = [m for m in waiting if id(m) not in leaving]
        out: list[Estimate] = []
        for mixture in done:
            result = mixture.result(NAME, probabilities[id(mixture)])
            if result is not None:
                out.append(result)
        return out


@dataclass(slots=True)
class Mixture:
    """A forward ``auto`` estimate waiting for its models' smoothed estimates."""

    estimate: Estimate
    probability: dict[str, float]
    forward: dict[str, Estimate]
    smoothed: dict[str, Estimate | None]
    #: Its frame's evidence for the models' probabilities.
    evidence: Evidence

    def result(self, name: str, probability: Mapping[str, float]) -> Estimate | None:
        """The mixture of the smoothed estimates there are with the models' ``probability``
        (None, counted by the smoother, when none)."""
        done = {m: e for m, e in self.smoothed.items() if e is not None}
        if not done:
            return None
        total = sum(probability[m] for m in done)
        if not total > 0:  # every model it has out of the question: the forward weights
            probability, total = self.probability, sum(self.probability[m] for m in done)
        share = {m: probability[m] / total for m in done}
        return mix(done, share, name, self.estimate.stamp_ns, self.estimate.gdop)


class Smoother:
    """One bank's traces, smoothed ``lag`` behind: pairs of (forward, smoothed) estimates."""

    def __init__(self, bank: FilterBank, height: float, rejected: Counter[str]) -> None:
        self.bank = bank
        bank.traces = {}
        self.height = height
        self.rejected = rejected

    def note(self, estimate: Estimate) -> None:
        """``estimate`` was published at the tag's filter's latest step."""
        f = self.bank.current(estimate.tag_id)
        if f is not None and f.trace:
            step = f.trace[-1]
            step.published = [*(step.published or []), estimate]

    def flush(
        self, tag_id: str, now_ns: int, lag_ns: int
    ) -> list[tuple[Estimate, Estimate | None]]:
        """Smooth what the tag's traces hold that is ``lag_ns`` old, and forget it."""
        segments = (self.bank.traces or {}).get(tag_id, [])
        out: list[tuple[Estimate, Estimate | None]] = []
        while len(segments) > 1:  # filters the EKF restarted: they will not grow any more
            out += self._smoothed(segments.pop(0))
        if segments and now_ns - segments[0][0].stamp_ns >= 2 * lag_ns:
            trace = segments[0]
            last = trace[-1]
            live = self.bank.current(tag_id)
            closed = last.state is not None
            if not closed and live is not None:
                # the step being filtered: its values so far (its next prediction closes it)
                last.state, last.cov = packed(live.state), packed_matrix(live.cov)
            keep = next(
                (k for k, s in enumerate(trace) if s.stamp_ns >= now_ns - lag_ns), len(trace)
            )
            out += self._smoothed(trace, keep)
            del trace[:keep]  # the filter's own list: it goes on appending to what is left
            if not closed:
                last.state = last.cov = None
        return out

    def finish(self) -> list[tuple[Estimate, Estimate | None]]:
        """Smooth what every trace still holds."""
        out: list[tuple[Estimate, Estimate | None]] = []
        for traces in (self.bank.traces or {}).values():
            for trace in traces:
                out += self._smoothed(trace)
        self.bank.traces = {}
        return out

    def _unsmoothed(
        self, trace: list[Step], emit: int | None
    ) -> list[tuple[Estimate, Estimate | None]]:
        """The forward estimates of ``trace[:emit]`` that get no smoothed one, counted."""
        lost = [e for s in trace[:emit] for e in s.published or ()]
        self.rejected["unsmoothed"] += len(lost)
        return [(e, None) for e in lost]

    def _smoothed(
        self, trace: list[Step], emit: int | None = None
    ) -> list[tuple[Estimate, Estimate | None]]:
        """Smooth ``trace`` backwards from its end; the estimates of its first ``emit`` steps
        (all, when None), each beside the forward one it smooths."""
        steps = [s for s in trace if s.state is not None and s.cov is not None]
        if len(steps) != len(trace) or not trace:
            return self._unsmoothed(trace, emit)
        bank = self.bank
        angles = bank.angles
        n = len(steps[0].predicted_state) // 8
        x = _stacked([s.state for s in steps if s.state is not None], n)  # every one: see above
        p = _stacked([s.cov for s in steps if s.cov is not None], n, n)
        states, covariances = x, p
        if len(steps) > 1:
            pred_x = _stacked([s.predicted_state for s in steps[1:]], n)
            pred_p = _stacked([s.predicted_cov for s in steps[1:]], n, n)
            try:
                gains = _gains(steps, p, pred_p, n)
            except np.linalg.LinAlgError:
                return self._unsmoothed(trace, emit)
            backward = compiled.compiled_backward(backward_python) or backward_python
            states, covariances = backward(compiled.Trace(gains, x, p, pred_x, pred_p, angles))
        return self._estimates(steps[:emit], states[:emit], covariances[:emit])

    def _estimates(
        self, steps: list[Step], states: np.ndarray, covariances: np.ndarray
    ) -> list[tuple[Estimate, Estimate | None]]:
        """Each step's published estimates beside their smoothed ones, from its smoothed state
        and covariance (the numbers read out of the arrays all at once, exactly)."""
        angles, index = self.bank.angles, self.bank.position_index
        finite = np.isfinite(states).all(axis=1).tolist()
        xy = states[:, :2].tolist()
        z = states[:, index[2]].tolist() if len(index) == 3 else None
        yaws = states[:, angles[0]].tolist() if angles else None
        blocks = covariances[:, index][:, :, index].tolist()
        out: list[tuple[Estimate, Estimate | None]] = []
        for k, step in enumerate(steps):
            if not step.published:
                continue
            if not finite[k]:
                out += self._unsmoothed([step], None)
                continue
            block = blocks[k]
            covariance: tuple[float, ...]
            if z is not None:
                position = Point(xy[k][0], xy[k][1], z[k])
                covariance = tuple(v for row in block for v in row)
            else:
                position = Point(xy[k][0], xy[k][1], self.height)
                (a, b), (c, d) = block
                covariance = (a, b, 0.0, c, d, 0.0, 0.0, 0.0, 0.0)
            yaw = yaws[k] if yaws is not None else None
            out.extend(
                (f, replace(f, estimator=NAME, position=position, covariance=covariance,
                            yaw_rad=None if f.yaw_rad is None else yaw))
                for f in step.published
            )  # fmt: skip
        return out


def _gains(steps: list[Step], p: np.ndarray, pred_p: np.ndarray, n: int) -> np.ndarray:
    """The gains C_k = P_k|k F_k+1ᵀ P_k+1|k⁻¹ of every step but the last (``p`` the steps'
    filtered covariances, ``pred_p`` the predicted ones of all but the first). They need no
    smoothed value, and neither changes once the next step is traced: each is computed once,
    all those not yet computed at once, and kept on its step (a step is smoothed twice, in the
    pass that emits the half before it and in the one that emits it)."""
    first = next((k for k, s in enumerate(steps[:-1]) if s.gain is None), len(steps) - 1)
    if first < len(steps) - 1:
        f = _stacked([s.transition for s in steps[first + 1 :] if s.transition is not None], n, n)
        new = p[first:-1] @ np.transpose(f, (0, 2, 1)) @ np.linalg.inv(pred_p[first:])
        for step, gain in zip(steps[first:-1], new, strict=True):
            step.gain = gain.tobytes()
    return _stacked([s.gain for s in steps[:-1] if s.gain is not None], n, n)


def backward_python(trace: compiled.Trace) -> tuple[np.ndarray, np.ndarray]:
    """The backward pass from the last step (its filtered values) to the first: each step's
    smoothed state and covariance, in step order (``compiled.compiled_backward`` is the same
    to the bit, in C)."""
    gains, x, p, pred_x, pred_p, angles = trace
    states, covariances = np.empty_like(x), np.empty_like(p)
    xs, ps = x[-1], p[-1]  # the last step's smoothed values are its filtered ones
    states[-1], covariances[-1] = xs, ps
    for k in range(len(x) - 2, -1, -1):
        c = gains[k]
        dx = xs - pred_x[k]
        for i in angles:
            dx[i] = wrap_angle(dx[i])
        xs = x[k] + c @ dx
        for i in angles:
            xs[i] = wrap_angle(xs[i])
        ps = p[k] + c @ (ps - pred_p[k]) @ c.T
        states[k], covariances[k] = xs, ps
    return states, covariances


def _stacked(parts: list[bytes], *shape: int) -> np.ndarray:
    """Packed vectors or matrices (:func:`~augbot.estimators.filter_bank.packed`,
    :func:`~augbot.estimators.filter_bank.packed_matrix`) of ``shape`` as one writable array,
    stacked along a first axis (one copy: the bytes joined into it)."""
    return np.frombuffer(bytearray().join(parts), float).reshape(len(parts), *shape)
