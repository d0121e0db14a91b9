"""The in-process typed publish/subscribe bus that connects sources, estimators and sinks.

* Topics are typed (:class:`Topic`); a :class:`Publisher` declares the topics it owns up front.
* Each :class:`Subscription` has a bounded queue and one overflow policy:

  - ``drop_oldest``: a full queue discards its oldest message to make room; the publisher never
    waits, and every discarded message is counted in :attr:`Subscription.dropped`. Live robot
    mode uses it, so a slow sink can never stall a sensor.
  - ``block``: a full queue makes :meth:`Publisher.publish` wait until the subscriber has taken a
    message. Nothing is lost; simulation and replay use it, so every run computes the same. A
    publish cancelled while it waits (a source stopped) still delivers to every subscription,
    over its bound by one: each message reaches all of them or none.

* Patterns: exact topic names, or shell-style patterns (``*`` for everything, the logger's
  choice; ``/estimate/*`` for every estimator); one subscription may take several.
* Every subscriber sees the messages of a topic in publication order, and the messages of all the
  topics it matches in the one global order they were published in.
* End of stream: once :meth:`Bus.start` has been called, a subscription ends (its ``async for``
  stops) when its queue is empty and no open publisher owns a topic it matches. Closing the
  sources therefore drains the estimators, then the sinks, in graph order.
"""

from __future__ import annotations

import asyncio
import fnmatch
import logging
import math
from collections import deque
from collections.abc import AsyncIterator
from enum import StrEnum
from types import TracebackType
from typing import Any, Self, TypeVar

from augbot.topics import Topic

log = logging.getLogger(__name__)

M = TypeVar("M")


class Overflow(StrEnum):
    """What a full subscription queue does with the next message."""

    DROP_OLDEST = "drop_oldest"
    BLOCK = "block"


Delivery = tuple[str, Any]

# Every subscription not yet closed, across buses: the test suite's leak check reads this.
_open_subscriptions: set[Subscription] = set()


def open_subscriptions() -> list[Subscription]:
    """Subscriptions that were created and not yet closed (a leak, once a run has ended)."""
    return list(_open_subscriptions)


class Subscription:
    """A bounded queue of ``(topic_name, message)`` deliveries; iterate it with ``async for``."""

    def __init__(
        self,
        bus: Bus,
        patterns: tuple[str, ...],
        maxsize: int,
        policy: Overflow,
        name: str,
        *,
        side: tuple[str, ...] = (),
    ) -> None:
        if maxsize < 1:
            raise ValueError(f"subscription {name!r}: maxsize must be >= 1, got {maxsize}")
        if not patterns:
            raise ValueError(f"subscription {name!r}: needs at least one topic pattern")
        self.bus = bus
        self.patterns = patterns
        #: Topics received too but that keep nothing going: the subscription ends when the
        #: publishers of ``patterns`` are gone, whoever still publishes these (an estimator's
        #: settings from a viewer, which lasts as long as the estimates it shows).
        self.side = side
        self.maxsize = maxsize
        self.policy = Overflow(policy)
        self.name = name or ",".join(patterns)
        #: Messages discarded by ``drop_oldest`` because this subscriber fell behind.
        self.dropped = 0
        #: Messages delivered into this queue so far.
        self.delivered = 0
        self._queue: deque[Delivery] = deque()
        self._waiter: asyncio.Future[None] | None = None
        self._space_waiters: deque[asyncio.Future[None]] = deque()
        self._last_batch = -math.inf
        self._ended = False
        self._closed = False
        _open_subscriptions.add(self)

    def matches(self, topic_name: str) -> bool:
        """Whether this subscription receives messages published on ``topic_name``."""
        return self.kept_by(topic_name) or any(
            fnmatch.fnmatchcase(topic_name, pattern) for pattern in self.side
        )

    def kept_by(self, topic_name: str) -> bool:
        """Whether a publisher of ``topic_name`` keeps this subscription from ending."""
        return any(fnmatch.fnmatchcase(topic_name, pattern) for pattern in self.patterns)

    def __len__(self) -> int:
        return len(self._queue)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    @property
    def ended(self) -> bool:
        """True once nothing more can come: closed, or no publisher left, and its queue empty."""
        return (self._ended or self._closed) and not self._queue

    def close(self) -> None:
        """Unsubscribe; pending messages are discarded. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        _open_subscriptions.discard(self)
        self.bus._unsubscribe(self)
        self._queue.clear()
        self._wake_consumer()
        while self._space_waiters:
            waiter = self._space_waiters.popleft()
            if not waiter.done():
                waiter.set_result(None)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __aiter__(self) -> AsyncIterator[Delivery]:
        return self

    def poll(self) -> Delivery | None:
        """The next delivery if one is waiting, else None; never waits."""
        return self._take() if self._queue else None

    def _take(self) -> Delivery:
        item = self._queue.popleft()
        if self._space_waiters:
            waiter = self._space_waiters.popleft()
            if not waiter.done():
                waiter.set_result(None)
        return item

    async def next_batch(self, limit: int = 1024, *, every_s: float = 0.0) -> list[Delivery]:
        """Every delivery waiting (up to ``limit``), waiting for one if none is; [] at the end.

        For consumers that handle many small messages: one wake-up, one loop. Order as with
        ``async for``. With ``every_s``, a batch comes at most that often: what arrives
        meanwhile waits in the queue and comes with it (fewer wake-ups for a consumer that
        need not be prompt; the queue must hold ``every_s`` worth of messages).
        """
        queue = self._queue
        loop = asyncio.get_running_loop()
        while not queue:
            if self._ended or self._closed:
                return []
            self._waiter = loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        if every_s > 0:
            wait = self._last_batch + every_s - loop.time()
            if wait > 0 and not (self._ended or self._closed):
                await asyncio.sleep(wait)
            self._last_batch = loop.time()
        count = min(len(queue), limit)
        batch = [queue.popleft() for _ in range(count)]
        waiters = self._space_waiters
        while waiters:
            waiter = waiters.popleft()
            if not waiter.done():
                waiter.set_result(None)
        return batch

    async def __anext__(self) -> Delivery:
        queue = self._queue
        while not queue:
            if self._ended or self._closed:
                raise StopAsyncIteration
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        return self._take()

    # -- called by the bus ------------------------------------------------------------------

    def _end(self) -> None:
        self._ended = True
        self._wake_consumer()

    def _wake_consumer(self) -> None:
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def _deliver(self, item: Delivery) -> None:
        """``item`` delivered whatever the queue holds (once :meth:`_put` has made room, or a
        publish cut short: see :meth:`Publisher.publish`); nothing for a closed subscription."""
        if self._closed:
            return
        self._queue.append(item)
        self.delivered += 1
        self._wake_consumer()

    async def _put(self, item: Delivery) -> None:
        queue = self._queue
        while len(queue) >= self.maxsize:
            if self._closed:
                return
            if self.policy is Overflow.DROP_OLDEST:
                queue.popleft()
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 1000 == 0:
                    log.warning(
                        "subscriber %s fell behind: %d message(s) dropped so far",
                        self.name,
                        self.dropped,
                    )
                break
            waiter = asyncio.get_running_loop().create_future()
            self._space_waiters.append(waiter)
            await waiter
        self._deliver(item)


class Publisher:
    """The right to publish on a fixed set of topics; closing it may end subscriptions."""

    def __init__(self, bus: Bus, topics: frozenset[str], name: str) -> None:
        self.bus = bus
        self.topics = topics
        self.name = name
        self.published = 0
        self._closed = False

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    async def publish(self, topic: Topic[M], message: M) -> None:
        """Deliver ``message`` to every matching subscription, in order.

        Never waits on ``drop_oldest`` subscribers; waits for room only in full ``block`` ones.
        Cancelled while it waits, it delivers to the rest anyway (over their bound by one)
        before the cancellation goes on: every subscription gets the message, or none does.
        """
        name = topic.name
        if self._closed:
            raise RuntimeError(f"publisher {self.name!r} is closed; cannot publish on {name}")
        if name not in self.topics:
            raise ValueError(f"publisher {self.name!r} did not declare topic {name}")
        self.published += 1
        item = (name, message)
        for subscription in self.bus._route(name):
            queue = subscription._queue
            if len(queue) < subscription.maxsize and not subscription._closed:
                # The fast path of Subscription._put, inlined: this loop is the bus's hot path.
                queue.append(item)
                subscription.delivered += 1
                waiter = subscription._waiter
                if waiter is not None and not waiter.done():
                    waiter.set_result(None)
            else:
                try:
                    await subscription._put(item)
                except asyncio.CancelledError:
                    # stopped while this one was full: those before it have the message, so it
                    # and those after take it too, over their bound by one, and no part of the
                    # run sees a message another never does (an estimate of a frame the
                    # recording lacks: a source stopped by SIGTERM mid-publish)
                    route = self.bus._route(name)
                    for rest in route[route.index(subscription) :]:
                        rest._deliver(item)
                    raise

    def close(self) -> None:
        """Give up the topics; subscriptions left with no live publisher end. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.bus._publisher_closed(self)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class Bus:
    """Routes messages from publishers to subscriptions; see the module docstring for semantics."""

    def __init__(self) -> None:
        self._subscriptions: list[Subscription] = []
        self._publishers: list[Publisher] = []
        self._routes: dict[str, tuple[Subscription, ...]] = {}
        self._started = False

    def subscribe(
        self,
        *patterns: str,
        maxsize: int = 1024,
        policy: Overflow | str = Overflow.DROP_OLDEST,
        name: str = "",
        side: tuple[str, ...] = (),
    ) -> Subscription:
        """A new subscription, one queue for every topic matching any of ``patterns`` or
        ``side`` (topics that do not keep it going: see :attr:`Subscription.side`)."""
        subscription = Subscription(self, patterns, maxsize, Overflow(policy), name, side=side)
        self._subscriptions.append(subscription)
        self._routes.clear()
        if self._started and not self._has_publisher_for(subscription):
            subscription._end()
        return subscription

    def publisher(self, *topics: Topic[Any], name: str) -> Publisher:
        """A publisher owning ``topics``; declare every publisher before :meth:`start`."""
        publisher = Publisher(self, frozenset(topic.name for topic in topics), name)
        self._publishers.append(publisher)
        return publisher

    def start(self) -> None:
        """Declare the graph complete: from now on, subscriptions without publishers end."""
        self._started = True
        self._end_orphans()

    @property
    def subscriptions(self) -> tuple[Subscription, ...]:
        """The open subscriptions, in the order they were made."""
        return tuple(self._subscriptions)

    @property
    def publishers(self) -> tuple[Publisher, ...]:
        """The publishers still open."""
        return tuple(self._publishers)

    def _route(self, topic_name: str) -> tuple[Subscription, ...]:
        route = self._routes.get(topic_name)
        if route is None:
            route = tuple(s for s in self._subscriptions if s.matches(topic_name))
            self._routes[topic_name] = route
        return route

    def _unsubscribe(self, subscription: Subscription) -> None:
        if subscription in self._subscriptions:
            self._subscriptions.remove(subscription)
            self._routes.clear()

    def _publisher_closed(self, publisher: Publisher) -> None:
        if publisher in self._publishers:
            self._publishers.remove(publisher)
        if self._started:
            self._end_orphans()

    def _has_publisher_for(self, subscription: Subscription) -> bool:
        return any(
            subscription.kept_by(topic)
            for publisher in self._publishers
            for topic in publisher.topics
        )

    def _end_orphans(self) -> None:
        for subscription in self._subscriptions:
            if not self._has_publisher_for(subscription):
                subscription._end()
