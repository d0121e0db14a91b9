"""The compass measurement model: the heading state itself (H = e_heading), its innovation
wrapped to (-pi, pi], the state wrapped again after the update."""

from __future__ import annotations

from augbot.estimators.kalman.update import State, scalar_update
from augbot.geometry.angles import wrap_angle


def heading_update(f: State, yaw: float, *, index: int, noise: float) -> None:
    """Apply one compass yaw (rad) with noise variance ``noise`` to the heading at ``index``."""
    ph = [r[index] for r in f.cov]
    scalar_update(f, ph, ph[index] + noise, wrap_angle(yaw - f.state[index]))
    f.state[index] = wrap_angle(f.state[index])
