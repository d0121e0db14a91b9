"""Sources: async iterators of ``(topic, message)`` that end at end of data or on stop.

To add one: subclass :class:`Source` in a module of its own (declare :attr:`Source.topics`,
implement ``__anext__``, :meth:`Source.aclose` and :meth:`Source.for_run`), give it a config
section in :mod:`augbot.config`, and add its line to :data:`SOURCES`. The runtime does the rest:
it declares the topics to the bus, runs the iteration and closes the source.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Final, Self

from augbot.core.parts import ROBOT, Entry, Part
from augbot.topics import Topic

if TYPE_CHECKING:
    from augbot.core.bus import Subscription
    from augbot.core.parts import RunContext


class Source(Part):
    """A producer of bus messages: an async iterator and an async context manager.

    Iteration ends at the end of the data or after :meth:`aclose`, which is idempotent.
    """

    #: Every topic the source may publish on (declared to the bus before the run starts).
    topics: ClassVar[tuple[Topic[Any], ...]] = ()
    #: Topics it takes requests from while it runs (the simulator: anchor changes). Requests are
    #: few and must hold no one up: their queue is small and drops the oldest.
    inputs: ClassVar[tuple[Topic[Any], ...]] = ()

    @classmethod
    @abstractmethod
    def for_run(cls, settings: Any, run: RunContext) -> list[Self]:
        """The sources of this kind a run needs (often one, none when it has nothing to read)."""

    def take_inputs(self, requests: Subscription) -> None:
        """The subscription to :attr:`inputs`, made for it by the runtime."""
        raise NotImplementedError(f"{type(self).__name__} declares inputs but takes none")

    def __aiter__(self) -> Self:
        return self

    @abstractmethod
    async def __anext__(self) -> tuple[Topic[Any], Any]:
        """The next ``(topic, message)``; :class:`StopAsyncIteration` at the end."""

    def final(self) -> list[tuple[Topic[Any], Any]]:
        """What it says when it ends, however it ends (its last counters); nothing by default."""
        return []


#: Source name → registry line; the node is called ``source:<name>``.
SOURCES: Final[Mapping[str, Entry]] = {
    "sim": Entry("augbot.sources.sim:SimSource", "sim", frozenset({"sim"})),
    "replay": Entry("augbot.sources.replay:ReplaySource", None, frozenset({"replay"})),
    "uwb": Entry("augbot.sources.dwm1001:Dwm1001Source", "uwb", ROBOT),
    "imu": Entry("augbot.sources.microbit:MicrobitSource", "imu", ROBOT),
    "control_points": Entry("augbot.sources.control_points:ControlPointSource", "drive", ROBOT),
}
