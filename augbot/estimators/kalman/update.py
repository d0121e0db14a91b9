"""The one scalar Kalman update, and the gate and robust weighting every range goes through."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Protocol

Matrix = list[list[float]]


class State(Protocol):
    """What an update changes: a state vector and its covariance, replaced, never changed in
    place (the smoother's trace keeps references to the old ones)."""

    state: list[float]
    cov: Matrix


def scalar_update(f: State, ph: list[float], variance: float, innovation: float) -> None:
    """The scalar Kalman update with ``ph`` = P Hᵀ and ``variance`` = H P Hᵀ + R:
    x += K ν and P -= K (P Hᵀ)ᵀ, with K = P Hᵀ / variance.

    The five- and four-state filters (differential drive, planar holonomic) take an unrolled
    row, twice as fast in plain Python and the same arithmetic, so the same result to the last
    bit."""
    gain = [v / variance for v in ph]
    f.state = [x + g * innovation for x, g in zip(f.state, gain, strict=True)]
    if len(ph) == 5:
        h0, h1, h2, h3, h4 = ph
        f.cov = [
            [r0 - g * h0, r1 - g * h1, r2 - g * h2, r3 - g * h3, r4 - g * h4]
            for (r0, r1, r2, r3, r4), g in zip(f.cov, gain, strict=True)
        ]
        return
    if len(ph) == 4:  # the planar holonomic model's
        h0, h1, h2, h3 = ph
        f.cov = [
            [r0 - g * h0, r1 - g * h1, r2 - g * h2, r3 - g * h3]
            for (r0, r1, r2, r3), g in zip(f.cov, gain, strict=True)
        ]
        return
    f.cov = [
        [v - g * w for v, w in zip(row, ph, strict=True)]
        for row, g in zip(f.cov, gain, strict=True)
    ]


#: The robust likelihood's outlier density (per metre of range error): a share of about 5% of
#: ranges anywhere within about 2 m (NLoS), so that an outlier costs every model alike and
#: cannot decide between models on its own.
OUTLIER_DENSITY = 0.025
_LOG_2PI = math.log(2 * math.pi)


def robust_loglik(z2: float, variance: float) -> float:
    """A measurement's log-likelihood from its squared normalised innovation ``z2`` and its
    predicted variance: a Gaussian contaminated by a uniform outlier density
    (:data:`OUTLIER_DENSITY`)."""
    return math.log(math.exp(-0.5 * (z2 + _LOG_2PI)) / math.sqrt(variance) + OUTLIER_DENSITY)


@dataclass(slots=True)
class RobustGate:
    """A measurement's Mahalanobis gate and its Huber down-weighting.

    A measurement whose normalised innovation ``z`` passes ``gate_sigma`` is rejected (counted
    ``gated``); past ``huber_k`` (infinite: never) its noise variance is inflated by ``|z| / k``,
    Huber's weight ``k / |z|`` as one IRLS step (counted ``downweighted``), so that a biased range
    still informs the fix instead of being thrown away.
    """

    gate2: float
    huber_k: float
    rejected: Counter[str]
    #: When scoring (the multiple-model EKF's): the measurements' robust log-likelihood since
    #: it was last reset, and how many measurements it sums.
    scoring: bool = False
    loglik: float = 0.0
    scored: int = 0

    def noise(self, innovation: float, spread: float, noise: float) -> float | None:
        """The variance to give a measurement with ``spread`` = H P Hᵀ and noise variance
        ``noise``; None (counted) when the gate rejects it."""
        variance = spread + noise
        z2 = innovation * innovation / variance
        if self.scoring:
            self.loglik += robust_loglik(z2, variance)
            self.scored += 1
        if z2 > self.gate2:
            self.rejected["gated"] += 1
            return None
        k = self.huber_k
        if z2 > k * k:
            self.rejected["downweighted"] += 1
            return noise * math.sqrt(z2) / k
        return noise
