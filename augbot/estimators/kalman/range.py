"""The range measurement model: the distance from the tag, at the filter's position, to an anchor.

The position is the state's first two entries, x and y; z is a third state (``z_index``) or,
in the plane, the tag's known height. H is the unit vector from the anchor to the tag on those
entries, zero elsewhere.
"""

from __future__ import annotations

import math

from augbot.estimators.kalman.noise import RangeNoise
from augbot.estimators.kalman.update import RobustGate, State, scalar_update

X, Y = 0, 1
#: Closer than this (m) to an anchor the direction to it is undefined: the range is skipped.
TOO_CLOSE_M = 1e-6


def range_update(
    f: State,
    anchor: tuple[float, float, float],
    measured: float,
    *,
    noise: float,
    gate: RobustGate,
    height: float,
    z_index: int | None = None,
    learnt: RangeNoise | None = None,
    offset_index: int | None = None,
) -> bool:
    """Apply one range (m) from ``anchor``; False when the gate rejected it. With ``learnt``,
    its noise replaces ``noise``, and the range teaches it (:mod:`.noise`)."""
    s = f.state
    ax, ay, az = anchor
    dx, dy = s[X] - ax, s[Y] - ay
    dz = (height if z_index is None else s[z_index]) - az
    predicted = math.sqrt(dx * dx + dy * dy + dz * dz)
    if predicted < TOO_CLOSE_M:
        return True
    h0, h1 = dx / predicted, dy / predicted
    if z_index is None:
        ph = [r[X] * h0 + r[Y] * h1 for r in f.cov]
        spread = h0 * ph[X] + h1 * ph[Y]
    else:
        h2 = dz / predicted
        ph = [r[X] * h0 + r[Y] * h1 + r[z_index] * h2 for r in f.cov]
        spread = h0 * ph[X] + h1 * ph[Y] + h2 * ph[z_index]
    if offset_index is not None:  # every range is its distance plus the common offset
        o = offset_index
        column = [r[o] for r in f.cov]
        spread += 2 * ph[o] + column[o]
        ph = [v + c for v, c in zip(ph, column, strict=True)]
        predicted += s[o]
    innovation = measured - predicted
    if learnt is not None:
        noise = learnt.var
        learnt.observe(innovation, spread)
    weighted = gate.noise(innovation, spread, noise)  # the noise variance, Huber-inflated
    if weighted is None:
        return False
    scalar_update(f, ph, spread + weighted, innovation)
    return True
