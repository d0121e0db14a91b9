"""The range measurement model: the distance from the tag, at the filter's position, to an anchor.

The position is the state's first two entries, x and y; z is a third state (``z_index``) or,
in the plane, the tag's known height. H is the unit vector from the anchor to the tag on those
entries, zero elsewhere.

A frame's ranges are applied one after another, each linearised at the state the one before
left (:func:`apply_ranges`). That loop is the EKF's hot path (ten times a frame under the
``auto`` model), so it is written as one function over local variables: the gate, the robust
score, the learnt noise and the scalar update of :mod:`.update` and :mod:`.noise` inlined, in
the same operations in the same order, so the same result to the last bit as applying
:meth:`.RobustGate.noise`, :meth:`.RangeNoise.observe` and :func:`.scalar_update` range by
range. The state and covariance are still replaced, never changed in place, as every update
does (:class:`.update.State`).

The same loop is compiled (:mod:`.compiled`): the same operations in the same order on C
doubles, so again the same result to the last bit, about ten times faster.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from augbot.estimators.kalman import compiled
from augbot.estimators.kalman.noise import ALPHA, CEILING_M, CLIP, FLOOR_M, RangeNoise
from augbot.estimators.kalman.update import (
    OUTLIER_DENSITY,
    Matrix,
    RobustGate,
    State,
    updated,
    updated4,
    updated5,
    updated6,
    updated7,
)

X, Y = 0, 1
#: Closer than this (m) to an anchor the direction to it is undefined: the range is skipped.
TOO_CLOSE_M = 1e-6
_LOG_2PI = math.log(2 * math.pi)
_FLOOR_VAR = FLOOR_M * FLOOR_M
_CEILING_VAR = CEILING_M * CEILING_M

if compiled.kernel is not None:
    compiled.kernel.configure(
        TOO_CLOSE_M, _LOG_2PI, OUTLIER_DENSITY, ALPHA, CLIP, _FLOOR_VAR, _CEILING_VAR
    )


def apply_ranges(
    f: State,
    ranges: Sequence[tuple[float, float, float, float]],
    *,
    noise: float,
    gate: RobustGate,
    height: float,
    z_index: int | None = None,
    learnt: RangeNoise | None = None,
    offset_index: int | None = None,
) -> list[bool]:
    """Apply each range (anchor x, y, z, range in m), in order; for each, False when the gate
    rejected it. With ``learnt``, its noise replaces ``noise``, and every range teaches it
    (:mod:`.noise`). A range from an anchor the tag is on is skipped (True: not rejected).

    The compiled loop when it runs (:data:`.compiled.KERNEL`), else :func:`apply_ranges_python`."""
    kernel = compiled.kernel
    if compiled.KERNEL == "python" or kernel is None or len(f.state) > compiled.MAX_STATES:
        return apply_ranges_python(
            f, ranges, noise=noise, gate=gate, height=height, z_index=z_index, learnt=learnt,
            offset_index=offset_index,
        )  # fmt: skip
    (state, cov, applied, gate.loglik, scored, gated, downweighted, var, gated_first) = (
        kernel.apply_ranges(
        f.state,
        f.cov,
        ranges if isinstance(ranges, list) else list(ranges),
        noise,
        gate.gate2,
        gate.huber_k,
        gate.scoring,
        gate.loglik,
        height,
        -1 if z_index is None else z_index,
        -1 if offset_index is None else offset_index,
        learnt is not None,
        0.0 if learnt is None else learnt.var,
        0.0 if learnt is None else learnt.configured,
        )
    )  # fmt: skip
    f.state, f.cov = state, cov
    gate.scored += scored
    rejected = gate.rejected
    if gated_first:  # counted in the order the Python loop counts them
        rejected["gated"] += gated
    if downweighted:
        rejected["downweighted"] += downweighted
    if gated and not gated_first:
        rejected["gated"] += gated
    if learnt is not None:
        learnt.var = var
    return applied


def apply_ranges_python(
    f: State,
    ranges: Sequence[tuple[float, float, float, float]],
    *,
    noise: float,
    gate: RobustGate,
    height: float,
    z_index: int | None = None,
    learnt: RangeNoise | None = None,
    offset_index: int | None = None,
) -> list[bool]:
    """Apply each range (anchor x, y, z, range in m), in order; for each, False when the gate
    rejected it. With ``learnt``, its noise replaces ``noise``, and every range teaches it
    (:mod:`.noise`). A range from an anchor the tag is on is skipped (True: not rejected)."""
    sqrt, log, exp = math.sqrt, math.log, math.exp
    s, cov = f.state, f.cov
    gate2, k = gate.gate2, gate.huber_k
    k2 = k * k
    scoring, loglik, scored, rejected = gate.scoring, gate.loglik, gate.scored, gate.rejected
    applied: list[bool] = []
    ph_of, update = _kernels(len(s), z_index, offset_index)
    for ax, ay, az, measured in ranges:
        dx, dy = s[X] - ax, s[Y] - ay
        dz = (height if z_index is None else s[z_index]) - az
        predicted = sqrt(dx * dx + dy * dy + dz * dz)
        if predicted < TOO_CLOSE_M:
            applied.append(True)
            continue
        direction = (dx / predicted, dy / predicted, dz / predicted)
        ph, spread = ph_of(cov, direction, z_index, offset_index)
        if offset_index is not None:  # every range is its distance plus the common offset
            predicted += s[offset_index]
        innovation = measured - predicted
        var = noise
        if learnt is not None:  # RangeNoise.observe
            var, least = learnt.var, learnt.configured
            # min() and max() written out (the same on floats and on NaN), as they are slower
            quarter = var / 4
            clip = CLIP * (spread + (quarter if quarter > least else least))
            square = innovation * innovation
            taught = var + ALPHA * ((clip if clip < square else square) - spread - var)
            if taught < _FLOOR_VAR:
                taught = _FLOOR_VAR
            elif taught > _CEILING_VAR:
                taught = _CEILING_VAR
            learnt.var = taught
        variance = spread + var  # RobustGate.noise
        z2 = innovation * innovation / variance
        if scoring:
            loglik += log(exp(-0.5 * (z2 + _LOG_2PI)) / sqrt(variance) + OUTLIER_DENSITY)
            scored += 1
        if z2 > gate2:
            rejected["gated"] += 1
            applied.append(False)
            continue
        if z2 > k2:
            rejected["downweighted"] += 1
            var = var * sqrt(z2) / k
        total = spread + var  # scalar_update
        s, cov = update(s, cov, [v / total for v in ph], ph, innovation)
        applied.append(True)
    f.state, f.cov = s, cov
    gate.loglik, gate.scored = loglik, scored
    return applied


def _kernels(
    n: int, z: int | None, o: int | None
) -> tuple[Callable[..., tuple[list[float], float]], Callable[..., tuple[list[float], Matrix]]]:
    """P Hᵀ's and the update's functions for an ``n``-state filter: unrolled for the planar
    four- to seven-state filters and the six-state 3D one, general otherwise."""
    if z is None and n == 5:
        return (_ph5 if o != 4 else _ph5_offset), updated5
    if z is None and n == 4:
        return _ph4, updated4
    if z is None and n == 6:
        return (_ph6_planar if o != 5 else _ph_drive_offset), updated6
    if z is None and n == 7 and o == 5:
        return _ph_drive_offset, updated7
    if z is not None and o is None and n == 6:
        return _ph6, updated6
    return _ph, updated


def _ph(
    cov: Matrix, h: tuple[float, float, float], z: int | None, o: int | None
) -> tuple[list[float], float]:
    """P Hᵀ and H P Hᵀ of a range with direction ``h``, z at ``z`` in the state (None:
    in the plane), and the ranges' common offset at ``o`` when there is one."""
    h0, h1, h2 = h
    if z is None:
        ph = [r[X] * h0 + r[Y] * h1 for r in cov]
        spread = h0 * ph[X] + h1 * ph[Y]
    else:
        ph = [r[X] * h0 + r[Y] * h1 + r[z] * h2 for r in cov]
        spread = h0 * ph[X] + h1 * ph[Y] + h2 * ph[z]
    return (ph, spread) if o is None else _with_offset(ph, spread, cov, o)


def _with_offset(ph: list[float], spread: float, cov: Matrix, o: int) -> tuple[list[float], float]:
    """``ph`` and ``spread`` of a range that is its distance plus the common offset at ``o``:
    H gains a 1 there."""
    column = [r[o] for r in cov]
    return [v + c for v, c in zip(ph, column, strict=True)], spread + (2 * ph[o] + column[o])


def _ph5(
    cov: Matrix, h: tuple[float, float, float], z: int | None, o: int | None
) -> tuple[list[float], float]:
    """:func:`_ph` of a planar range in a five-state filter, unrolled (the same arithmetic, term
    by term)."""
    h0, h1, _ = h
    r0, r1, r2, r3, r4 = cov
    p0 = r0[0] * h0 + r0[1] * h1
    p1 = r1[0] * h0 + r1[1] * h1
    p2 = r2[0] * h0 + r2[1] * h1
    p3 = r3[0] * h0 + r3[1] * h1
    p4 = r4[0] * h0 + r4[1] * h1
    ph = [p0, p1, p2, p3, p4]
    spread = h0 * p0 + h1 * p1
    return (ph, spread) if o is None else _with_offset(ph, spread, cov, o)


def _ph4(
    cov: Matrix, h: tuple[float, float, float], z: int | None, o: int | None
) -> tuple[list[float], float]:
    """:func:`_ph5` for a four-state filter."""
    h0, h1, _ = h
    r0, r1, r2, r3 = cov
    p0 = r0[0] * h0 + r0[1] * h1
    p1 = r1[0] * h0 + r1[1] * h1
    p2 = r2[0] * h0 + r2[1] * h1
    p3 = r3[0] * h0 + r3[1] * h1
    ph = [p0, p1, p2, p3]
    spread = h0 * p0 + h1 * p1
    return (ph, spread) if o is None else _with_offset(ph, spread, cov, o)


def _ph5_offset(
    cov: Matrix, h: tuple[float, float, float], z: int | None, o: int | None
) -> tuple[list[float], float]:
    """:func:`_ph5` and :func:`_with_offset` of a planar five-state filter with the offset last
    (the holonomic one), unrolled: the same operations in the same order."""
    h0, h1, _ = h
    r0, r1, r2, r3, r4 = cov
    p0 = r0[0] * h0 + r0[1] * h1
    p1 = r1[0] * h0 + r1[1] * h1
    p4 = r4[0] * h0 + r4[1] * h1
    c4 = r4[4]
    ph = [p0 + r0[4], p1 + r1[4], r2[0] * h0 + r2[1] * h1 + r2[4], r3[0] * h0 + r3[1] * h1 + r3[4],
          p4 + c4]  # fmt: skip
    return ph, h0 * p0 + h1 * p1 + (2 * p4 + c4)


def _ph_drive_offset(
    cov: Matrix, h: tuple[float, float, float], z: int | None, o: int | None
) -> tuple[list[float], float]:
    """:func:`_ph5_offset` for the differential-drive filter: the ranges' offset sixth, and the
    compass's last when it is a state (six or seven states)."""
    h0, h1, _ = h
    r0, r1, r2, r3, r4, r5, *compass = cov
    p0 = r0[0] * h0 + r0[1] * h1
    p1 = r1[0] * h0 + r1[1] * h1
    p5 = r5[0] * h0 + r5[1] * h1
    c5 = r5[5]
    ph = [p0 + r0[5], p1 + r1[5], r2[0] * h0 + r2[1] * h1 + r2[5], r3[0] * h0 + r3[1] * h1 + r3[5],
          r4[0] * h0 + r4[1] * h1 + r4[5], p5 + c5]  # fmt: skip
    if compass:
        (r6,) = compass
        ph.append(r6[0] * h0 + r6[1] * h1 + r6[5])
    return ph, h0 * p0 + h1 * p1 + (2 * p5 + c5)


def _ph6_planar(
    cov: Matrix, h: tuple[float, float, float], z: int | None, o: int | None
) -> tuple[list[float], float]:
    """:func:`_ph5` for a planar six-state filter whose sixth state is not the ranges' offset
    (the differential-drive one on calibrated ranges, with the compass's offset)."""
    h0, h1, _ = h
    r0, r1, r2, r3, r4, r5 = cov
    p0 = r0[0] * h0 + r0[1] * h1
    p1 = r1[0] * h0 + r1[1] * h1
    p2 = r2[0] * h0 + r2[1] * h1
    p3 = r3[0] * h0 + r3[1] * h1
    p4 = r4[0] * h0 + r4[1] * h1
    p5 = r5[0] * h0 + r5[1] * h1
    ph = [p0, p1, p2, p3, p4, p5]
    spread = h0 * p0 + h1 * p1
    return (ph, spread) if o is None else _with_offset(ph, spread, cov, o)


def _ph6(
    cov: Matrix, h: tuple[float, float, float], z: int | None, o: int | None
) -> tuple[list[float], float]:
    """:func:`_ph` of a range in a six-state filter with z at ``z`` and no offset, unrolled."""
    assert z is not None
    assert o is None
    h0, h1, h2 = h
    r0, r1, r2, r3, r4, r5 = cov
    ph = [
        r0[0] * h0 + r0[1] * h1 + r0[z] * h2,
        r1[0] * h0 + r1[1] * h1 + r1[z] * h2,
        r2[0] * h0 + r2[1] * h1 + r2[z] * h2,
        r3[0] * h0 + r3[1] * h1 + r3[z] * h2,
        r4[0] * h0 + r4[1] * h1 + r4[z] * h2,
        r5[0] * h0 + r5[1] * h1 + r5[z] * h2,
    ]
    return ph, h0 * ph[0] + h1 * ph[1] + h2 * ph[z]
