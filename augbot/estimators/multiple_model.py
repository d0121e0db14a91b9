"""The EKF's ``auto`` motion model: both models side by side, weighted by how well each predicts.

A platform's motion model is rarely known to a new user, and the wrong one costs more than none:
the differential-drive model (heading = direction of travel, compass fused) makes a filter on a
drone, a trolley pushed sideways or a tag carried by a person worse than least squares, and the
holonomic model (constant velocity, heading left out) leaves the AlphaBot2's compass and
odometry-like prior unused. So by default (``estimators.ekf.motion_model = "auto"``) each tag
runs one filter of each (:mod:`~augbot.estimators.differential_drive`,
:mod:`~augbot.estimators.holonomic`), on the same inputs, and a multiple-model filter decides
between them from the data, continuously:

* every range each filter applies is scored by its robust predictive log-likelihood (Gaussian
  within 3 σ, linear beyond, so one NLoS range cannot decide; see
  :func:`~augbot.estimators.kalman.update.robust_loglik`); a frame's score is the sum;
* the models' probabilities follow a Markov chain that switches with a rate of once per
  :data:`SWITCH_S` seconds, then Bayes' rule with the frame's scores:
  ``μ_j ∝ exp(ℓ_j) Σ_i π_ij(dt) μ_i``, never below :data:`FLOOR` (a model that was wrong for a
  while can win again as soon as it predicts better);
* the published estimate is the probabilities' mixture: the mean of the two positions and their
  covariance with the spread between them (moment matching), the heading of the
  differential-drive filter while it is at least 90% probable and fuses the tag's compass, and
  the probabilities themselves (``model_probabilities``), which ``augbot eval`` summarises as
  each model's share of time. Without a compass (none, or one that disagrees with the direction
  of travel) that heading is only the direction of travel, and the models' odds do not make it
  the way the platform faces: on the shared trolley, pushed sideways and back, it was 100° off
  in the 11% of estimates it would have been published with.

The filters are not mixed into each other (no interaction step): each stays a whole filter of its
model, started, gated and restarted on its own, so either one alone is exactly what
``motion_model = "differential_drive"`` or ``"holonomic"`` would give. A frame in which one of them
starts or restarts scores nothing (its filter saw no prediction to be scored), and the
probabilities carry over unchanged. Each filter's counters are its own, under its model's name
(``holonomic.gated``).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from augbot.estimators import Common
from augbot.estimators.differential_drive import DifferentialDriveFilters
from augbot.estimators.holonomic import HolonomicFilters
from augbot.geometry.multilateration import dilution
from augbot.messages import Estimate, Message, Point, UwbFrame

if TYPE_CHECKING:
    from augbot.estimators.ekf import EkfConfig
    from augbot.estimators.filter_bank import FilterBank

DIFFERENTIAL_DRIVE = "differential_drive"
HOLONOMIC = "holonomic"
#: The models' probabilities switch at this mean interval (s) a priori: long beside a frame, so a
#: few frames of evidence are needed to change the model, short beside a platform's behaviour.
SWITCH_S = 300.0
#: No model's probability goes below this: the loser can always come back.
FLOOR = 1e-3
#: Where the probabilities start: no model preferred.
PRIOR = {DIFFERENTIAL_DRIVE: 0.5, HOLONOMIC: 0.5}
#: The mixture publishes the differential-drive heading (the direction of travel) only while
#: that model is at least this probable: on a platform where neither model is clearly better
#: (a trolley without IMU), the direction of travel is no claim on where it faces.
HEADING_PROBABILITY = 0.9
_ZERO = (0.0,) * 9


@dataclass(slots=True)
class Belief:
    """One tag's model probabilities and their time."""

    probability: dict[str, float] = field(default_factory=lambda: dict(PRIOR))
    stamp_ns: int | None = None


class MultipleModelFilters:
    """One filter of each model per tag, and their probabilities; see the module docstring.

    The smoother (:mod:`augbot.estimators.smoother`) smooths each model's filters on their own
    (:attr:`models`) and mixes the smoothed positions (:func:`mix`) with the probabilities
    smoothed from each frame's :class:`Evidence` (:func:`smoothed_probabilities`)."""

    def __init__(
        self, settings: EkfConfig, common: Common, name: str, rejected: Counter[str]
    ) -> None:
        self.name = name
        self.rejected = rejected
        #: Each model's counters (reported under the model's name).
        self.model_counters: dict[str, Counter[str]] = {
            DIFFERENTIAL_DRIVE: Counter(),
            HOLONOMIC: Counter(),
        }
        drive = DifferentialDriveFilters(
            settings, common, name, self.model_counters[DIFFERENTIAL_DRIVE], advise=False
        )
        # without a compass its heading is the direction of travel, which the models' odds do
        # not make the way the platform faces (a trolley pushed sideways or back)
        drive.heading_needs_compass = True
        self.models: dict[str, FilterBank] = {
            DIFFERENTIAL_DRIVE: drive,
            HOLONOMIC: HolonomicFilters(settings, common, name, self.model_counters[HOLONOMIC]),
        }
        for bank in self.models.values():
            bank.gate.scoring = True
            bank.dilutions = False  # once, for the mixture
            bank.memo = drive.memo  # a frame's usable ranges, found once for both
        self._beliefs: dict[str, Belief] = {}
        #: The last published mixture of each model's estimates, by tag (the smoother's): the
        #: models' estimates, their probabilities, and the frame's evidence.
        self.last: dict[str, tuple[dict[str, Estimate], dict[str, float], Evidence]] = {}

    @property
    def counters(self) -> Mapping[str, int]:
        """The mixture's own counters, and each model's under its name."""
        out: dict[str, int] = dict(self.rejected)
        for model, counts in self.model_counters.items():
            out.update({f"{model}.{k}": v for k, v in counts.items()})
        return out

    def retune(self, settings: EkfConfig) -> None:
        """Both models' gates and noise densities from now on; the filters go on."""
        for bank in self.models.values():
            bank.retune(settings)

    def update(self, message: Message) -> list[Estimate]:
        """Both models' filters on ``message``; after a UWB frame, their mixture."""
        if not isinstance(message, UwbFrame):
            for bank in self.models.values():
                bank.update(message)
            return []
        scores: dict[str, float | None] = {}
        estimates: dict[str, Estimate] = {}
        for model, bank in self.models.items():
            gate = bank.gate
            gate.loglik, gate.scored = 0.0, 0
            out = bank.update(message)
            if out:
                estimates[model] = out[0]
            scores[model] = gate.loglik if gate.scored else None
        if not estimates:
            return []
        belief = self._beliefs.get(message.tag_id)
        if belief is None:
            belief = self._beliefs[message.tag_id] = Belief()
        self._believe(belief, message.stamp_ns, scores)
        probability = {m: p for m, p in belief.probability.items() if m in estimates}
        total = sum(probability.values())
        probability = {m: p / total for m, p in probability.items()}
        evidence = Evidence(message.stamp_ns, dict(belief.probability), scores)
        self.last[message.tag_id] = (estimates, probability, evidence)
        f = self.models[max(estimates, key=probability.__getitem__)].current(message.tag_id)
        used_at = f.used_at if f is not None and f.used else None
        return [mix(estimates, probability, self.name, message.stamp_ns, used_at=used_at)]

    def _believe(self, belief: Belief, stamp_ns: int, scores: Mapping[str, float | None]) -> None:
        """The Markov prediction to ``stamp_ns``, then Bayes' rule with the frame's scores when
        every model scored it."""
        p = belief.probability
        a, b = p[DIFFERENTIAL_DRIVE], p[HOLONOMIC]
        if belief.stamp_ns is not None and stamp_ns > belief.stamp_ns:  # _switched, inlined
            stay = math.exp(-(stamp_ns - belief.stamp_ns) / 1e9 / SWITCH_S)
            a, b = a * stay + b * (1 - stay), b * stay + a * (1 - stay)
        belief.stamp_ns = stamp_ns
        drive, holonomic = scores.get(DIFFERENTIAL_DRIVE), scores.get(HOLONOMIC)
        if drive is not None and holonomic is not None:  # _likelihoods, inlined
            top = holonomic if holonomic > drive else drive
            a, b = a * math.exp(drive - top), b * math.exp(holonomic - top)
            total = 0.0 + a + b
            a, b = a / total, b / total
            a, b = (FLOOR if a < FLOOR else a), (FLOOR if b < FLOOR else b)  # max(), as it picks
            total = 0.0 + a + b
            a, b = a / total, b / total
        p[DIFFERENTIAL_DRIVE], p[HOLONOMIC] = a, b

    def forget(self, tag_id: str) -> None:
        """Drop the tag's filters and probabilities."""
        for bank in self.models.values():
            bank.forget(tag_id)
        self._beliefs.pop(tag_id, None)

    def close_all(self) -> None:
        """Every traced filter's present state as its last step's filtered one."""
        for bank in self.models.values():
            bank.close_all()


@dataclass(slots=True, frozen=True)
class Evidence:
    """One frame's say in the models' probabilities: its time, every model's probability once
    it was taken in (forward), and each model's score of it (None: that model scored nothing)."""

    stamp_ns: int
    probability: dict[str, float]
    scores: Mapping[str, float | None]


def smoothed_probabilities(frames: Sequence[Evidence]) -> list[dict[str, float]]:
    """Each frame's model probabilities given every frame of ``frames`` (in time order), the
    later ones included: the forward probabilities times the backward likelihood of what came
    after, through the same Markov chain and scores (forward–backward), ``P(model_t | all)``.

    A forward probability knows only the past: at a filter's start both models are about even,
    however clearly the rest of the run favours one, and the smoother would mix the wrong model's
    smoothed track (whose start it bends to its own motion) at half weight."""
    out: list[dict[str, float]] = []
    backward = dict.fromkeys(PRIOR, 1.0)
    later: Evidence | None = None
    for frame in reversed(frames):
        if later is not None:
            likely = _likelihoods(later.scores)
            after = backward if likely is None else {m: likely[m] * backward[m] for m in backward}
            backward = _switched(after, frame.stamp_ns, later.stamp_ns)  # symmetric: either way
            total = sum(backward.values())
            backward = {m: v / total for m, v in backward.items()}
        weights = {m: frame.probability[m] * backward[m] for m in backward}
        total = sum(weights.values())
        out.append({m: w / total for m, w in weights.items()})
        later = frame
    out.reverse()
    return out


def _switched(p: Mapping[str, float], from_ns: int, to_ns: int) -> dict[str, float]:
    """The Markov chain's step from ``from_ns`` to ``to_ns`` (none when not later): each model
    keeps its weight with e^{-dt/τ}, τ = :data:`SWITCH_S`, the rest going to the other."""
    a, b = p[DIFFERENTIAL_DRIVE], p[HOLONOMIC]
    if to_ns <= from_ns:
        return {DIFFERENTIAL_DRIVE: a, HOLONOMIC: b}
    stay = math.exp(-(to_ns - from_ns) / 1e9 / SWITCH_S)
    return {DIFFERENTIAL_DRIVE: a * stay + b * (1 - stay), HOLONOMIC: b * stay + a * (1 - stay)}


def _likelihoods(scores: Mapping[str, float | None]) -> dict[str, float] | None:
    """Each model's likelihood of a frame, relative to the best's; None when a model scored
    nothing (the frame then tells them nothing apart)."""
    values = [scores.get(m) for m in PRIOR]
    if any(v is None for v in values):
        return None
    top = max(v for v in values if v is not None)
    return {m: math.exp(v - top) for m, v in zip(PRIOR, values, strict=True) if v is not None}


def mix(
    estimates: Mapping[str, Estimate],
    probability: Mapping[str, float],
    name: str,
    stamp_ns: int,
    gdop: float | None = None,
    *,
    used_at: Sequence[tuple[float, float, float]] | None = None,
) -> Estimate:
    """The mixture of each model's estimate with its probability: the mean position, the
    covariance with the spread between the models (moment matching), the differential-drive
    heading while that model is at least :data:`HEADING_PROBABILITY` probable, the lead model's
    anchors with ``gdop`` (or, given where they are, ``used_at``, their dilution of precision at
    the mixture), and the probabilities. z is measured
    by the models that measure it; when none does, it is the lead's (the height prior)."""
    lead = estimates[max(estimates, key=probability.__getitem__)]
    measured = [e for e in estimates.values() if not e.z_from_prior]
    # written out, with the sums in the same order (model by model) as the loops they replace
    mx = my = mz = 0.0
    for model, e in estimates.items():
        w, p = probability[model], e.position
        mx += w * p.x
        my += w * p.y
        mz += w * p.z
    c0 = c1 = c2 = c3 = c4 = c5 = c6 = c7 = c8 = 0.0
    for model, e in estimates.items():
        w, p = probability[model], e.position
        dx, dy, dz = p.x - mx, p.y - my, p.z - mz
        c = e.covariance or _ZERO
        c0 += w * (c[0] + dx * dx)
        c1 += w * (c[1] + dx * dy)
        c3 += w * (c[3] + dy * dx)
        c4 += w * (c[4] + dy * dy)
        if measured:  # in 3D; in the plane, x and y only
            c2 += w * (c[2] + dx * dz)
            c5 += w * (c[5] + dy * dz)
            c6 += w * (c[6] + dz * dx)
            c7 += w * (c[7] + dz * dy)
            c8 += w * (c[8] + dz * dz)
    mean = [mx, my, mz]
    cov = [c0, c1, c2, c3, c4, c5, c6, c7, c8]
    if not measured:
        mean[2] = lead.position.z
    elif len(measured) < len(estimates):  # z from the model that measures it
        z = measured[0]
        mean[2] = z.position.z
        c = z.covariance or (0.0,) * 9
        for k in (2, 5, 6, 7, 8):
            cov[k] = c[k]
    if used_at is not None:
        gdop = dilution(used_at, (mean[0], mean[1], mean[2]))
        gdop = gdop if math.isfinite(gdop) else None
    drive = estimates.get(DIFFERENTIAL_DRIVE)
    sure = probability.get(DIFFERENTIAL_DRIVE, 0.0) >= HEADING_PROBABILITY
    return Estimate(
        stamp_ns,
        lead.tag_id,
        name,
        Point(mean[0], mean[1], mean[2]),
        tuple(cov),
        drive.yaw_rad if drive is not None and sure else None,
        lead.anchors,
        gdop,
        z_from_prior=not measured,
        model_probabilities={m: round(probability[m], 4) for m in estimates},
    )
