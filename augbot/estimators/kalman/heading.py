"""The compass measurement model: the heading state itself (H = e_heading), plus the compass's
own offset when that is a state (H = e_heading + e_bias), its innovation wrapped to (-pi, pi],
the heading wrapped again after the update."""

from __future__ import annotations

from augbot.estimators.kalman.update import State, scalar_update
from augbot.geometry.angles import wrap_angle


def heading_update(
    f: State, yaw: float, *, index: int, noise: float, bias: int | None = None
) -> None:
    """Apply one compass yaw (rad) with noise variance ``noise`` to the heading at ``index``
    (and to the compass offset at ``bias``, the compass reading heading plus offset)."""
    if bias is None:
        ph = [r[index] for r in f.cov]
        scalar_update(f, ph, ph[index] + noise, wrap_angle(yaw - f.state[index]))
    else:
        ph = [r[index] + r[bias] for r in f.cov]
        predicted = f.state[index] + f.state[bias]
        scalar_update(f, ph, ph[index] + ph[bias] + noise, wrap_angle(yaw - predicted))
    f.state[index] = wrap_angle(f.state[index])
