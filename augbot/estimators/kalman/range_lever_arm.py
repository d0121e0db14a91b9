"""The range measurement model of a tag at a lever arm on a body whose pose (x, y, yaw) is the
state's first three entries: the tag at ``(x, y) + R(yaw)·arm`` at the configured height, H on x,
y and yaw (the tag swings round the body's origin as the body turns)."""

from __future__ import annotations

import math
from collections.abc import Sequence

from augbot.estimators.kalman.range import TOO_CLOSE_M
from augbot.messages import Point

X, Y, YAW = 0, 1, 2


def lever_arm_rows(
    state: Sequence[float],
    arm: tuple[float, float],
    ranges: Sequence[tuple[Point, float]],
    *,
    height: float,
    size: int,
) -> tuple[list[list[float]], list[float]]:
    """Each range's Jacobian row (of ``size`` states) and innovation, for the tag at ``arm``
    (x forward, y left, m) measuring ``ranges`` (anchor position, range in m). A range from an
    anchor the tag is on gives a zero row and innovation (it says nothing of the pose)."""
    c, si = math.cos(state[YAW]), math.sin(state[YAW])
    ax, ay = arm
    tx = state[X] + c * ax - si * ay
    ty = state[Y] + si * ax + c * ay
    dtx_dyaw = -si * ax - c * ay
    dty_dyaw = c * ax - si * ay
    rows: list[list[float]] = []
    innovations: list[float] = []
    for anchor, measured in ranges:
        dx, dy, dz = tx - anchor.x, ty - anchor.y, height - anchor.z
        predicted = math.sqrt(dx * dx + dy * dy + dz * dz)
        row = [0.0] * size
        if predicted < TOO_CLOSE_M:
            rows.append(row)
            innovations.append(0.0)
            continue
        row[X], row[Y] = dx / predicted, dy / predicted
        row[YAW] = (dx * dtx_dyaw + dy * dty_dyaw) / predicted
        rows.append(row)
        innovations.append(measured - predicted)
    return rows, innovations
