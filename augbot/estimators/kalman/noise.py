"""Each tag's range noise, learnt from the filter's own innovations.

The configured ``estimators.range_std_m`` is a guess; real ranges differ from it, and an
uncalibrated tag's links carry biases of their own (0.1–0.3 m on the shared trolley, several
sigmas of the spread about them). A filter that assumes too small a noise gates the biased ranges
away one by one (the trolley's tag 0: 14,800 ranges, 0.28 m against least squares' 0.18 m). So
each tag's range noise variance is estimated online (Sage–Husa): for a range applied with
predicted variance ``H P Hᵀ`` and innovation ``ν``, ``E[ν²] = H P Hᵀ + R + b²``, so an
exponentially weighted mean of ``ν² − H P Hᵀ`` over the tag's last :data:`MEMORY` ranges is the
variance its ranges really have about the filter, biases included; biased ranges are then weighted
down with the rest, not gated away.

It is one estimate per tag, pooled over its anchors, not one per link: learnt per link, the links
that happen to agree with the filter's position are trusted more, which pulls the filter towards
them, which makes them agree more (measured on the trolley: 0.29 m per link, 0.18 m pooled).
Each squared innovation is clipped first, at :data:`CLIP` times ``H P Hᵀ`` plus the larger of
the configured variance and a quarter of the learnt one, so that one NLoS range (metres off)
barely moves the estimate. (Clipped at 3 σ of the learnt variance itself, a share of 1 in 9 late
ranges ratchets it up without end: each rise lets the next outliers count more. Measured on
``sim_room.toml``, whose table shadows one anchor: 0.149 m learnt for 0.05 m ranges.) The
estimate stays between :data:`FLOOR_M`² and :data:`CEILING_M`² and starts at the configured
noise.
"""

from __future__ import annotations

from dataclasses import dataclass

#: The estimate's memory: about this many of the tag's ranges.
MEMORY = 50
ALPHA = 1.0 / MEMORY
#: A squared innovation counts at most this many times its clip's scale (3 sigmas).
CLIP = 9.0
#: The estimate's bounds (m): no UWB tag ranges better than about 2 cm.
FLOOR_M = 0.02
CEILING_M = 2.0


@dataclass(slots=True)
class RangeNoise:
    """One tag's range noise variance (m²), learnt; see the module docstring."""

    var: float
    #: The configured variance (the clip's least scale).
    configured: float

    def observe(self, innovation: float, spread: float) -> None:
        """A range with ``innovation`` and predicted variance ``spread`` (= H P Hᵀ)."""
        square = min(innovation * innovation, CLIP * (spread + max(self.configured, self.var / 4)))
        var = self.var + ALPHA * (square - spread - self.var)
        self.var = min(max(var, FLOOR_M * FLOOR_M), CEILING_M * CEILING_M)


class RangeNoises:
    """Every tag's :class:`RangeNoise`, each started at ``var``."""

    def __init__(self, var: float) -> None:
        self.var = var
        self._tags: dict[str, RangeNoise] = {}

    def of(self, tag_id: str) -> RangeNoise:
        """The tag's noise (a new one at the configured variance when first heard)."""
        noise = self._tags.get(tag_id)
        if noise is None:
            noise = self._tags[tag_id] = RangeNoise(self.var, self.var)
        return noise

    def snapshot(self) -> dict[str, float]:
        """Every tag's present standard deviation (m)."""
        return {tag: noise.var**0.5 for tag, noise in self._tags.items()}
