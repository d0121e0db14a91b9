"""``least_squares_ma``: the moving average of each tag's last N least-squares fixes."""

from __future__ import annotations

from collections import deque

from augbot import bus
from augbot.config import Config
from augbot.estimators.least_squares import LeastSquares
from augbot.messages import Estimate, Message, Point, UwbFrame

NAME = "least_squares_ma"


class LeastSquaresMovingAverage:
    """Solves each epoch as ``least_squares`` does, and publishes the mean of the last ``window``.

    The average lags a moving tag by about half the window; that is the original's estimator, and
    the reason the EKF exists.
    """

    name = NAME
    inputs = (bus.UWB,)

    def __init__(self, config: Config) -> None:
        self.window = config.estimators.least_squares_ma.window
        self._solver = LeastSquares(config, name=NAME)
        self.rejected = self._solver.rejected
        self._recent: dict[str, deque[Point]] = {}

    def update(self, message: Message) -> list[Estimate]:
        """The average after this frame's fix; nothing when the frame gives none."""
        if not isinstance(message, UwbFrame):
            return []
        fix = self._solver.solve(message)
        if fix is None:
            return []
        recent = self._recent.get(message.tag_id)
        if recent is None:
            recent = self._recent[message.tag_id] = deque(maxlen=self.window)
        recent.append(Point(fix.x, fix.y, fix.z))
        n = len(recent)
        mean = Point(
            sum(p.x for p in recent) / n, sum(p.y for p in recent) / n, sum(p.z for p in recent) / n
        )
        return [Estimate(message.stamp_ns, message.tag_id, NAME, mean)]
