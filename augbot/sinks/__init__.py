"""Sinks: consumers at the end of the graph (MCAP recorder, MQTT bridge, line-follow controller).

To add one: subclass :class:`Sink` in a module of its own (declare what it subscribes to and its
overflow policy, implement :meth:`Sink.run` and :meth:`Sink.for_run`), give it a config section in
:mod:`augbot.config`, and add its line to :data:`SINKS`. The runtime subscribes it, runs it and
closes it last, after every message meant for it has been handed over.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Final, Self

from augbot.core.parts import ROBOT, Entry, Part

if TYPE_CHECKING:
    from augbot.core.bus import Overflow, Publisher, Subscription
    from augbot.core.parts import RunContext
    from augbot.topics import Topic


class Sink(Part):
    """A consumer of bus messages; an async context manager whose close is idempotent."""

    #: Topic patterns it takes off the bus (``*``, ``/estimate/*``, ``/uwb``); none: it takes
    #: nothing (a controller that only drives hardware).
    subscribes: tuple[str, ...] = ()
    #: Its queue's policy when full; None: the run's (``block`` in sim and replay, so nothing is
    #: lost; ``drop_oldest`` live, so no sensor waits on it).
    overflow: Overflow | None = None
    #: Topics it publishes on the bus (the MQTT bridge's inbound anchor layouts).
    publishes: tuple[Topic[Any], ...] = ()
    #: Cancelled with the sources when the run stops, before anything drains (the drive: the
    #: motors stop first).
    stops_with_sources: ClassVar[bool] = False
    #: What stopped it while the rest of the run went on (a recorder on a full disk), if anything.
    failure: BaseException | None = None

    @classmethod
    @abstractmethod
    def for_run(cls, settings: Any, run: RunContext) -> list[Self]:
        """The sinks of this kind a run needs (none when it is not configured)."""

    @abstractmethod
    async def run(
        self, subscription: Subscription | None = None, publisher: Publisher | None = None
    ) -> None:
        """Consume ``subscription`` until it ends (or run until cancelled, taking nothing)."""


#: Sink name → registry line; the node is called ``sink:<label>``.
SINKS: Final[Mapping[str, Entry]] = {
    "line_follow": Entry("augbot.sinks.line_follow:LineFollower", "drive", ROBOT),
    "mqtt": Entry("augbot.sinks.mqtt:MqttBridge", "mqtt"),
    "recorder": Entry("augbot.sinks.recorder:Recorder", "record"),
    "live": Entry("augbot.sinks.live:LiveView", "viz", extra="live"),
}
