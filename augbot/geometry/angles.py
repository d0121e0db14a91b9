"""Angles: wrapping, and the yaw of an orientation quaternion."""

from __future__ import annotations

import math

from augbot.messages import Quaternion


def wrap_angle(angle: float) -> float:
    """``angle`` wrapped to (-pi, pi]."""
    wrapped = math.remainder(angle, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def yaw_of(q: Quaternion) -> float:
    """The rotation about +z of an orientation quaternion (rad)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
