"""The tag-height prior as a measurement: z itself (H = e_z), measured at the configured height
with the configured spread, for a 3D filter whose ranges stopped telling z."""

from __future__ import annotations

from augbot.estimators.kalman.update import State, scalar_update


def height_update(f: State, height: float, *, index: int, noise: float) -> None:
    """Apply the prior ``height`` (m) with variance ``noise`` to the z at ``index``."""
    ph = [r[index] for r in f.cov]
    scalar_update(f, ph, ph[index] + noise, height - f.state[index])
