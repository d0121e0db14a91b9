"""``dimensions = "auto"``: solve the tag's height where the anchors determine it, take it as
known where they do not.

The decision is the ranges' height information against the prior's: at the anchors' centre seen
from above, at the tag's configured height (``tag.height_m``), the vertical dilution of precision
(VDOP, :func:`~augbot.geometry.multilateration.vertical_dilution`) times the range noise is the
height's standard deviation the ranges alone would give. When that is under half the prior's
(``tag.height_std_m``), the estimators solve z (3D); otherwise they keep the tag at its height
(2D) and say so in every estimate (``z_from_prior``).

Which range noise: the configured ``range_std_m``, except where the anchors' heights spread by
:data:`INSTALLED_3D_M` or more and there are :data:`SPARE_3D` or more of them. Anchors put at
different heights were put there to measure height, and the configured noise (0.5 m by default)
is the filters' margin for NLoS ranges and biased links, which they weight down and learn
(:mod:`.kalman.noise`), not what the geometry can fix; so there the ranges are taken as good as
a UWB tag's in line of sight (:data:`LOS_STD_M`), or the configured noise when that is smaller.
(Taken as configured, the default made every drone under anchors at two heights 2D: ±0.4–1.2 m
from the ranges against ±0.25 m asked.) Under anchors at about one height a range cannot tell
above their plane from below, z can only come from the ranges' size with the prior choosing the
side, and the configured noise decides.

So a drone under anchors at two heights, or well below anchors at one with ranges as precise as
configured, is 3D; a trolley whose tags ride at the anchors' own height is 2D, and so is a robot
whose tag height is known to a centimetre (``tag.height_std_m = 0.01``).

It is decided once per estimator, from the configured anchors (from the first frame's when the
configuration has none), and said once per process at INFO with the numbers behind it (every
estimator decides alike from the same anchors).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Literal

from augbot.core.once import info_once
from augbot.geometry.multilateration import vertical_dilution

log = logging.getLogger(__name__)

Dimensions = Literal[2, 3]
#: 3D when the ranges' own height sigma is under this share of the prior's.
BETTER_THAN_PRIOR = 0.5
#: Anchors whose heights spread by this much (m) or more are a 3D installation: the decision
#: takes their ranges as a line-of-sight tag's (:data:`LOS_STD_M`) at most.
INSTALLED_3D_M = 1.0
#: A UWB tag's range sigma in line of sight (m): the DW1000's ±0.1 m.
LOS_STD_M = 0.1
#: ... and only with this many anchors or more: a 3D fix from 4 has no range to spare (one
#: missing from a frame, and the frame gives none), so 4 anchors keep the configured noise.
SPARE_3D = 5


def choose(
    anchors: Sequence[tuple[float, float, float]],
    height_m: float,
    height_std_m: float,
    range_std_m: float,
) -> tuple[Dimensions, str]:
    """2 or 3, and the reason in words, for ``anchors`` and a tag at ``height_m`` (±
    ``height_std_m``) ranging with noise ``range_std_m``."""
    if len(anchors) < 4:
        return 2, f"{len(anchors)} anchors (3D needs 4)"
    cx = sum(a[0] for a in anchors) / len(anchors)
    cy = sum(a[1] for a in anchors) / len(anchors)
    vdop = vertical_dilution(anchors, (cx, cy, height_m))
    spread = max(a[2] for a in anchors) - min(a[2] for a in anchors)
    sigma, which = range_std_m, "estimators.range_std_m"
    if spread >= INSTALLED_3D_M and len(anchors) >= SPARE_3D and range_std_m > LOS_STD_M:
        sigma, which = LOS_STD_M, "a line-of-sight tag's, the anchors being a 3D installation"
    ranged = vdop * sigma
    facts = (
        f"anchors' heights spread {spread:.2f} m, vertical dilution {vdop:.1f} at the tag's "
        f"height {height_m:.2f} m: ranges of ±{sigma:.2f} m ({which}) alone give z to "
        f"±{ranged:.2f} m, the prior (tag.height_std_m) to ±{height_std_m:.2f} m"
    )
    if math.isfinite(ranged) and ranged < BETTER_THAN_PRIOR * height_std_m:
        return 3, facts
    return 2, facts


#: A 3D estimate's z counts as the prior's while its variance is above this share of the
#: prior's: the ranges have not narrowed it to half the prior's spread.
PRIOR_HELD = 0.25


def prior_held(z_var: float, prior_var: float) -> bool:
    """Whether a 3D estimate's z, of variance ``z_var``, is still the height prior's (variance
    ``prior_var``) more than the ranges' (``z_from_prior``)."""
    return z_var > PRIOR_HELD * prior_var


class Chooser:
    """One estimator's ``dimensions`` (``auto``: decided once, from ``configured`` anchors when
    there are 4 or more, else from the first frame's by :meth:`decide`)."""

    def __init__(
        self,
        setting: Literal["auto", 2, 3],
        configured: Sequence[tuple[float, float, float]],
        height_m: float,
        height_std_m: float,
        range_std_m: float,
    ) -> None:
        self.setting = setting
        self.height = (height_m, height_std_m, range_std_m)
        self.value: Dimensions | None = None if setting == "auto" else setting
        if self.value is None and len(configured) >= 4:
            self.decide(configured)

    def decide(self, anchors: Sequence[tuple[float, float, float]]) -> Dimensions:
        """The decision (made now from ``anchors`` if not yet made)."""
        if self.value is None:
            self.value, why = choose(anchors, *self.height)
            info_once(log, f"dimensions = {self.value} (auto): {why}")
        return self.value
