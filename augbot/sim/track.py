"""A taped track: a closed polyline, with distances and progress along it."""

from __future__ import annotations

import math
from collections.abc import Sequence

XY = tuple[float, float]


class Track:
    """A closed loop through ``points`` (the last point joins the first)."""

    def __init__(self, points: Sequence[XY]) -> None:
        if len(points) < 2:
            raise ValueError("a track needs at least 2 points")
        self.points = [(float(x), float(y)) for x, y in points]
        self._segments: list[tuple[float, float, float, float, float, float]] = []
        start = 0.0
        for (ax, ay), (bx, by) in zip(self.points, self.points[1:] + self.points[:1], strict=True):
            length = math.hypot(bx - ax, by - ay)
            self._segments.append((ax, ay, bx - ax, by - ay, length, start))
            start += length
        self.length = start
        n = len(self._segments)
        #: Each segment with its index and squared length, and, for each segment found last
        #: time, the ones :meth:`nearest` searches next (it runs five times a physics step).
        self._indexed = tuple(
            (k, ax, ay, dx, dy, length * length, length, start)
            for k, (ax, ay, dx, dy, length, start) in enumerate(self._segments)
        )
        self._around = [
            tuple(self._indexed[(hint + k) % n] for k in range(-2, 4)) for hint in range(n)
        ]

    def __len__(self) -> int:
        return len(self._segments)

    def nearest(self, x: float, y: float, hint: int | None = None) -> tuple[int, float, float]:
        """(segment, distance, arc length) of the track point nearest to (x, y).

        With ``hint`` (the segment found last time), only its neighbours are searched, unless
        the point is far from all of them.
        """
        near = self._around[hint] if hint is not None and len(self._around) > 8 else None
        candidates = near or self._indexed
        index, d2, s = 0, math.inf, 0.0
        for k, ax, ay, dx, dy, squared, length, start in candidates:  # _on_segment, inlined
            t = ((x - ax) * dx + (y - ay) * dy) / squared
            t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
            px = ax + t * dx - x
            py = ay + t * dy - y
            e2 = px * px + py * py
            if e2 < d2:
                index, d2, s = k, e2, start + t * length
        if near and d2 > 0.04:
            return self.nearest(x, y, None)
        return index, math.sqrt(d2), s

    def distance(self, x: float, y: float) -> float:
        """Distance from (x, y) to the tape's centre line."""
        return self.nearest(x, y)[1]

    def point_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) of the track at arc length ``s`` (taken modulo the length)."""
        s %= self.length
        for ax, ay, dx, dy, length, start in self._segments:
            if s <= start + length:
                t = (s - start) / length
                return ax + t * dx, ay + t * dy, math.atan2(dy, dx)
        ax, ay, dx, dy, _, _ = self._segments[-1]
        return ax + dx, ay + dy, math.atan2(dy, dx)
