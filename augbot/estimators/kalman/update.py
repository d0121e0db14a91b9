"""The one scalar Kalman update, and the gate and robust weighting every range goes through."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Protocol

from augbot.estimators.kalman import compiled

Matrix = list[list[float]]


class State(Protocol):
    """What an update changes: a state vector and its covariance, replaced, never changed in
    place (whatever took a reference to the old ones keeps them as they were)."""

    state: list[float]
    cov: Matrix


def scalar_update(f: State, ph: list[float], variance: float, innovation: float) -> None:
    """The scalar Kalman update with ``ph`` = P Hᵀ and ``variance`` = H P Hᵀ + R:
    x += K ν and P -= K (P Hᵀ)ᵀ, with K = P Hᵀ / variance.

    The four- to seven-state filters take an unrolled update (:func:`updated5`), twice as fast
    in plain Python and the same arithmetic, so the same result to the last bit; the compiled
    kernel (:mod:`.compiled`), where it runs, the same again in C."""
    kernel = compiled.kernel
    if compiled.KERNEL == "c" and kernel is not None and len(ph) <= compiled.MAX_STATES:
        f.state, f.cov = kernel.scalar_update(f.state, f.cov, ph, variance, innovation)
        return
    f.state, f.cov = scalar_updated(f.state, f.cov, ph, variance, innovation)


def scalar_updated(
    s: list[float], cov: Matrix, ph: list[float], variance: float, innovation: float
) -> tuple[list[float], Matrix]:
    """:func:`scalar_update`'s Python: the new state and covariance."""
    gain = [v / variance for v in ph]
    return _UNROLLED.get(len(ph), updated)(s, cov, gain, ph, innovation)


def spreads(cov: Matrix, rows: list[list[float]]) -> list[float]:
    """Each row's H P Hᵀ (the state's length each); compiled where the kernel runs, the same
    arithmetic as :func:`spreads_python`."""
    kernel = compiled.kernel
    if compiled.KERNEL == "c" and kernel is not None and len(cov) <= compiled.MAX_STATES:
        return kernel.spreads(cov, rows)
    return spreads_python(cov, rows)


def spreads_python(cov: Matrix, rows: list[list[float]]) -> list[float]:
    """:func:`spreads`' arithmetic (:func:`_spread`)."""
    return [_spread(cov, _nonzero(h, len(cov)))[0] for h in rows]


def update_rows(
    f: State, rows: list[list[float]], innovations: list[float], variances: list[float]
) -> None:
    """Measurements with Jacobian rows ``rows`` (each the state's length), ``innovations`` at
    the state as it is now and noise ``variances``, applied one scalar update after another:
    each row's P Hᵀ at the covariance the last update left, its innovation less H times how
    far the updates before have moved the state. Together, the joint update with them all
    (independent noises) without its matrix inverse; the compiled kernel, where it runs, the same
    arithmetic in C (:func:`update_rows_python`)."""
    kernel = compiled.kernel
    if compiled.KERNEL == "c" and kernel is not None and len(f.state) <= compiled.MAX_STATES:
        f.state, f.cov = kernel.update_rows(f.state, f.cov, rows, innovations, variances)
        return
    f.state, f.cov = update_rows_python(f.state, f.cov, rows, innovations, variances)


def update_rows_python(
    state: list[float],
    cov: Matrix,
    rows: list[list[float]],
    innovations: list[float],
    variances: list[float],
) -> tuple[list[float], Matrix]:
    """:func:`update_rows`' arithmetic: the new state and covariance (the given ones unchanged)."""
    if not len(rows) == len(innovations) == len(variances):
        raise ValueError("update_rows: as many innovations and variances as rows")
    s, p = state, cov
    for h, innovation, noise in zip(rows, innovations, variances, strict=True):
        terms = _nonzero(h, len(s))
        spread, ph = _spread(p, terms)
        moved = 0.0
        for j, a in terms:
            moved += a * (s[j] - state[j])
        s, p = scalar_updated(s, p, ph, spread + noise, innovation - moved)
    return s, p


def _nonzero(h: list[float], n: int) -> list[tuple[int, float]]:
    """A row's entries other than zero, with their places (a range's row is zero but on the
    few states it measures: a zero's product adds nothing, so it is not taken)."""
    if len(h) != n:
        raise ValueError("a row is not the state's length")
    return [(j, a) for j, a in enumerate(h) if a != 0.0]


def _spread(cov: Matrix, terms: list[tuple[int, float]]) -> tuple[float, list[float]]:
    """H P Hᵀ and P Hᵀ for the row of ``terms``: each sum added from 0.0 in the row's order,
    one rounding at a time, as the C adds it."""
    ph = []
    for row in cov:
        total = 0.0
        for j, a in terms:
            total += row[j] * a
        ph.append(total)
    spread = 0.0
    for j, a in terms:
        spread += a * ph[j]
    return spread, ph


def updated(
    s: list[float], cov: Matrix, gain: list[float], ph: list[float], innovation: float
) -> tuple[list[float], Matrix]:
    """x + K ν and P − K (P Hᵀ)ᵀ, with K the ``gain``."""
    state = [x + g * innovation for x, g in zip(s, gain, strict=True)]
    return state, [
        [v - g * w for v, w in zip(row, ph, strict=True)] for row, g in zip(cov, gain, strict=True)
    ]


def updated4(
    s: list[float], cov: Matrix, gain: list[float], ph: list[float], innovation: float
) -> tuple[list[float], Matrix]:
    """:func:`updated5` for a four-state filter."""
    g0, g1, g2, g3 = gain
    p0, p1, p2, p3 = ph
    x0, x1, x2, x3 = s
    state = [x0 + g0 * innovation, x1 + g1 * innovation, x2 + g2 * innovation, x3 + g3 * innovation]
    (a00, a01, a02, a03), (a10, a11, a12, a13), (a20, a21, a22, a23), (a30, a31, a32, a33) = cov
    return state, [
        [a00 - g0 * p0, a01 - g0 * p1, a02 - g0 * p2, a03 - g0 * p3],
        [a10 - g1 * p0, a11 - g1 * p1, a12 - g1 * p2, a13 - g1 * p3],
        [a20 - g2 * p0, a21 - g2 * p1, a22 - g2 * p2, a23 - g2 * p3],
        [a30 - g3 * p0, a31 - g3 * p1, a32 - g3 * p2, a33 - g3 * p3],
    ]


def updated5(
    s: list[float], cov: Matrix, gain: list[float], ph: list[float], innovation: float
) -> tuple[list[float], Matrix]:
    """x + K ν and P − K (P Hᵀ)ᵀ for a five-state filter, unrolled."""
    g0, g1, g2, g3, g4 = gain
    p0, p1, p2, p3, p4 = ph
    x0, x1, x2, x3, x4 = s
    state = [
        x0 + g0 * innovation,
        x1 + g1 * innovation,
        x2 + g2 * innovation,
        x3 + g3 * innovation,
        x4 + g4 * innovation,
    ]
    (a00, a01, a02, a03, a04), (a10, a11, a12, a13, a14), (a20, a21, a22, a23, a24) = cov[:3]
    (a30, a31, a32, a33, a34), (a40, a41, a42, a43, a44) = cov[3:]
    return state, [
        [a00 - g0 * p0, a01 - g0 * p1, a02 - g0 * p2, a03 - g0 * p3, a04 - g0 * p4],
        [a10 - g1 * p0, a11 - g1 * p1, a12 - g1 * p2, a13 - g1 * p3, a14 - g1 * p4],
        [a20 - g2 * p0, a21 - g2 * p1, a22 - g2 * p2, a23 - g2 * p3, a24 - g2 * p4],
        [a30 - g3 * p0, a31 - g3 * p1, a32 - g3 * p2, a33 - g3 * p3, a34 - g3 * p4],
        [a40 - g4 * p0, a41 - g4 * p1, a42 - g4 * p2, a43 - g4 * p3, a44 - g4 * p4],
    ]


def updated6(
    s: list[float], cov: Matrix, gain: list[float], ph: list[float], innovation: float
) -> tuple[list[float], Matrix]:
    """:func:`updated5` for a six-state filter."""
    g0, g1, g2, g3, g4, g5 = gain
    p0, p1, p2, p3, p4, p5 = ph
    state = [x + g * innovation for x, g in zip(s, gain, strict=True)]
    (a00, a01, a02, a03, a04, a05), (a10, a11, a12, a13, a14, a15) = cov[:2]
    (a20, a21, a22, a23, a24, a25), (a30, a31, a32, a33, a34, a35) = cov[2:4]
    (a40, a41, a42, a43, a44, a45), (a50, a51, a52, a53, a54, a55) = cov[4:]
    return state, [
        [a00 - g0 * p0, a01 - g0 * p1, a02 - g0 * p2, a03 - g0 * p3, a04 - g0 * p4, a05 - g0 * p5],
        [a10 - g1 * p0, a11 - g1 * p1, a12 - g1 * p2, a13 - g1 * p3, a14 - g1 * p4, a15 - g1 * p5],
        [a20 - g2 * p0, a21 - g2 * p1, a22 - g2 * p2, a23 - g2 * p3, a24 - g2 * p4, a25 - g2 * p5],
        [a30 - g3 * p0, a31 - g3 * p1, a32 - g3 * p2, a33 - g3 * p3, a34 - g3 * p4, a35 - g3 * p5],
        [a40 - g4 * p0, a41 - g4 * p1, a42 - g4 * p2, a43 - g4 * p3, a44 - g4 * p4, a45 - g4 * p5],
        [a50 - g5 * p0, a51 - g5 * p1, a52 - g5 * p2, a53 - g5 * p3, a54 - g5 * p4, a55 - g5 * p5],
    ]


def updated7(
    s: list[float], cov: Matrix, gain: list[float], ph: list[float], innovation: float
) -> tuple[list[float], Matrix]:
    """:func:`updated5` for a seven-state filter (the differential-drive one with both offsets)."""
    p0, p1, p2, p3, p4, p5, p6 = ph
    g0, g1, g2, g3, g4, g5, g6 = gain
    state = [x + g * innovation for x, g in zip(s, gain, strict=True)]
    a00, a01, a02, a03, a04, a05, a06 = cov[0]
    a10, a11, a12, a13, a14, a15, a16 = cov[1]
    a20, a21, a22, a23, a24, a25, a26 = cov[2]
    a30, a31, a32, a33, a34, a35, a36 = cov[3]
    a40, a41, a42, a43, a44, a45, a46 = cov[4]
    a50, a51, a52, a53, a54, a55, a56 = cov[5]
    a60, a61, a62, a63, a64, a65, a66 = cov[6]
    return state, [
        [
            a00 - g0 * p0,
            a01 - g0 * p1,
            a02 - g0 * p2,
            a03 - g0 * p3,
            a04 - g0 * p4,
            a05 - g0 * p5,
            a06 - g0 * p6,
        ],
        [
            a10 - g1 * p0,
            a11 - g1 * p1,
            a12 - g1 * p2,
            a13 - g1 * p3,
            a14 - g1 * p4,
            a15 - g1 * p5,
            a16 - g1 * p6,
        ],
        [
            a20 - g2 * p0,
            a21 - g2 * p1,
            a22 - g2 * p2,
            a23 - g2 * p3,
            a24 - g2 * p4,
            a25 - g2 * p5,
            a26 - g2 * p6,
        ],
        [
            a30 - g3 * p0,
            a31 - g3 * p1,
            a32 - g3 * p2,
            a33 - g3 * p3,
            a34 - g3 * p4,
            a35 - g3 * p5,
            a36 - g3 * p6,
        ],
        [
            a40 - g4 * p0,
            a41 - g4 * p1,
            a42 - g4 * p2,
            a43 - g4 * p3,
            a44 - g4 * p4,
            a45 - g4 * p5,
            a46 - g4 * p6,
        ],
        [
            a50 - g5 * p0,
            a51 - g5 * p1,
            a52 - g5 * p2,
            a53 - g5 * p3,
            a54 - g5 * p4,
            a55 - g5 * p5,
            a56 - g5 * p6,
        ],
        [
            a60 - g6 * p0,
            a61 - g6 * p1,
            a62 - g6 * p2,
            a63 - g6 * p3,
            a64 - g6 * p4,
            a65 - g6 * p5,
            a66 - g6 * p6,
        ],
    ]


#: The unrolled :func:`updated` by the state's size.
_UNROLLED = {4: updated4, 5: updated5, 6: updated6, 7: updated7}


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
