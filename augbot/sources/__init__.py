"""Sources: async iterators of ``(topic, message)`` that end at end of data or on stop.

Every source is an async context manager whose close is idempotent. Sources are looked up
lazily (:data:`SOURCES`), so ``--mode sim`` never imports pyserial or gpiozero.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any, Protocol

from augbot.topics import Topic


class Source(Protocol):
    """What the runtime needs of a source."""

    #: Every topic the source may publish on (declared to the bus before the run starts).
    topics: tuple[Topic[Any], ...]

    def __aiter__(self) -> AsyncIterator[tuple[Topic[Any], Any]]: ...

    async def __aenter__(self) -> Any: ...

    async def __aexit__(self, *exc: object) -> None: ...
