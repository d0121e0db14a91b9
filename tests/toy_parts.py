"""A toy source, sink and estimator, added to a run through the registries alone
(test_architecture)."""

from __future__ import annotations

from collections import Counter
from typing import Any, Self

from pydantic import Field

from augbot.core.bus import Publisher, Subscription
from augbot.core.parts import RunContext
from augbot.core.settings import EstimatorSettings, Finite, PositiveFloat
from augbot.estimators import Common, Estimator
from augbot.messages import Diagnostics, Estimate, Message, Point, UwbFrame
from augbot.sinks import Sink
from augbot.sources import Source
from augbot.topics import DIAGNOSTICS, UWB, Topic

TOY_MESSAGES = 5


class ToySource(Source):
    """Five diagnostics, one per simulated second, then the end."""

    topics = (DIAGNOSTICS,)

    @classmethod
    def for_run(cls, settings: None, run: RunContext) -> list[Self]:
        return [cls()]

    def __init__(self) -> None:
        self.sent = 0
        self.closes = 0

    async def __anext__(self) -> tuple[Topic[Any], Any]:
        if self.sent >= TOY_MESSAGES:
            raise StopAsyncIteration
        self.sent += 1
        stamp = self.sent * 1_000_000_000
        return DIAGNOSTICS, Diagnostics(stamp, "toy", "info", f"toy {self.sent}", ())

    async def aclose(self) -> None:
        self.closes += 1


class ToySink(Sink):
    """Keeps what it is given: the toy's diagnostics, every UWB frame and LS estimate."""

    subscribes = ("/diagnostics", "/uwb", "/estimate/least_squares", "/estimate/toy")
    instances: list[ToySink] = []  # noqa: RUF012 - the test reads the run's instance here

    @classmethod
    def for_run(cls, settings: None, run: RunContext) -> list[Self]:
        sink = cls()
        ToySink.instances.append(sink)
        return [sink]

    def __init__(self) -> None:
        self.got: list[tuple[str, Any]] = []
        self.closes = 0
        self.label = "toy"

    async def run(
        self, subscription: Subscription | None = None, publisher: Publisher | None = None
    ) -> None:
        assert subscription is not None
        while batch := await subscription.next_batch():
            self.got.extend(batch)

    @property
    def counters(self) -> dict[str, int]:
        return {"messages": len(self.got)}

    async def aclose(self) -> None:
        self.closes += 1


class ToySettings(EstimatorSettings):
    """``toy``: each frame's range count, scaled, as a position."""

    #: What each range counts for (m).
    scale: PositiveFloat = 1.0
    #: Where the toy's y sits (m).
    offset_m: Finite = Field(default=0.0, ge=-10, le=10)


class ToyEstimator(Estimator):
    """An estimate at (ranges × ``scale``, ``offset_m``) per UWB frame."""

    name = "toy"
    settings_model = ToySettings
    inputs = (UWB,)

    def __init__(self, settings: ToySettings, common: Common) -> None:
        self.scale = settings.scale
        self.offset = settings.offset_m
        self.height = common.tag_height_m
        self.rejected: Counter[str] = Counter()

    def update(self, message: Message) -> list[Estimate]:
        if not isinstance(message, UwbFrame):
            return []
        x = len(message.ranges) * self.scale
        position = Point(x, self.offset, self.height)
        return [Estimate(message.stamp_ns, message.tag_id, self.name, position, (0.0,) * 9)]
