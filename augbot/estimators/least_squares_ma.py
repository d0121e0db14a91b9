"""``least_squares_ma``: the moving average of each tag's last N least-squares fixes."""

from __future__ import annotations

from collections import Counter, deque
from typing import Any

from pydantic import Field

from augbot.core.settings import EstimatorSettings, PositiveFloat
from augbot.estimators import STEP_BACK_NS, Common, Estimator
from augbot.estimators.least_squares import NAME as LEAST_SQUARES
from augbot.estimators.least_squares import LeastSquares, LeastSquaresConfig
from augbot.messages import Estimate, Message, Point, UwbFrame
from augbot.topics import UWB, Topic, estimate_topic

NAME = "least_squares_ma"


class MovingAverageConfig(EstimatorSettings):
    """``least_squares_ma``: the mean of the last ``window`` least-squares fixes, within the last
    ``window_s`` seconds of message time."""

    #: Run the moving average of least squares.
    enabled: bool = True
    #: Estimates averaged at most (with ``window_s``).
    window: int = Field(default=10, ge=1)
    #: Fixes older than this (s, before the newest) leave the average, however few remain: at the
    #: original's 10 Hz this is its 10 fixes; at 2 Hz it is 2 fixes, not a 5 s lag.
    window_s: PositiveFloat = 1.0


class LeastSquaresMovingAverage(Estimator):
    """The mean of each tag's last ``window`` ``least_squares`` fixes within ``window_s``.

    When ``least_squares`` runs, its estimates are the input (no epoch is solved twice); when it is
    disabled, this estimator solves each epoch itself, the same way. The average lags a moving tag
    by about half the window; that is the original's estimator, and the reason the EKF exists.
    """

    settings_model = MovingAverageConfig

    name = NAME
    tunable = ("window", "window_s")

    def __init__(self, settings: MovingAverageConfig, common: Common) -> None:
        self.window = settings.window
        self.window_ns = round(settings.window_s * 1e9)
        self._solver: LeastSquares | None = None
        solver = common.section(LEAST_SQUARES, LeastSquaresConfig)
        if solver.enabled:
            self.inputs: tuple[Topic[Any], ...] = (estimate_topic(LEAST_SQUARES),)
            self.rejected: Counter[str] = Counter()
        else:
            self._solver = LeastSquares(solver, common, name=NAME)
            self.inputs = (UWB,)
            self.rejected = self._solver.rejected
        self._recent: dict[str, deque[tuple[int, Point]]] = {}

    def retune(self, settings: MovingAverageConfig, common: Common) -> None:
        """The window from now on; the fixes it holds stay (the newest, when it shrinks)."""
        self.window = settings.window
        self.window_ns = round(settings.window_s * 1e9)
        for tag, recent in self._recent.items():
            self._recent[tag] = deque(recent, maxlen=self.window)

    def update(self, message: Message) -> list[Estimate]:
        """The average after this epoch's fix; nothing when the epoch gave none."""
        if isinstance(message, Estimate) and message.estimator == LEAST_SQUARES:
            position = message.position
        elif isinstance(message, UwbFrame) and self._solver is not None:
            fix = self._solver.solve(message)
            if fix is None:
                return []
            position = Point(fix.x, fix.y, fix.z)
        else:
            return []
        recent = self._recent.get(message.tag_id)
        if recent is None:
            recent = self._recent[message.tag_id] = deque(maxlen=self.window)
        stamp = message.stamp_ns
        if recent and stamp < recent[-1][0] - STEP_BACK_NS:
            self.rejected["time_went_back"] += 1
            recent.clear()
        recent.append((stamp, position))
        while stamp - recent[0][0] >= self.window_ns:  # the newest itself always stays
            recent.popleft()
        n = len(recent)
        mean = Point(
            sum(p.x for _, p in recent) / n,
            sum(p.y for _, p in recent) / n,
            sum(p.z for _, p in recent) / n,
        )
        return [Estimate(message.stamp_ns, message.tag_id, NAME, mean)]
