"""The bus: deliveries per second, 1 publisher to 4 subscribers, beside ``asyncio.Queue``
consumed one ``get()`` at a time and, the fairer comparison, drained in batches."""

from __future__ import annotations

import asyncio
import time

from augbot.core.bus import Bus, Overflow
from augbot.messages import Point
from augbot.topics import Topic

BUS_SUBSCRIBERS = 4
BUS_MESSAGES = 100_000
BUS_QUEUE = 1024

_BENCH_TOPIC = Topic("/bench", Point)


async def bus_fanout(messages: int) -> float:
    """Deliveries per second through :class:`~augbot.bus.Bus`, 1 publisher → 4 subscribers."""
    bus = Bus()
    publisher = bus.publisher(_BENCH_TOPIC, name="bench")
    subscriptions = [
        bus.subscribe(_BENCH_TOPIC.name, maxsize=BUS_QUEUE, policy=Overflow.BLOCK, name=f"s{i}")
        for i in range(BUS_SUBSCRIBERS)
    ]
    bus.start()
    received = [0] * BUS_SUBSCRIBERS

    async def consume(index: int) -> None:
        subscription = subscriptions[index]
        with subscription:  # as augbot's estimators and recorder consume: a batch per wake-up
            while batch := await subscription.next_batch():
                received[index] += len(batch)

    async def produce() -> None:
        message = Point(1.0, 2.0, 3.0)
        with publisher:
            for _ in range(messages):
                await publisher.publish(_BENCH_TOPIC, message)

    start = time.perf_counter()
    async with asyncio.TaskGroup() as group:
        for index in range(BUS_SUBSCRIBERS):
            group.create_task(consume(index))
        group.create_task(produce())
    elapsed = time.perf_counter() - start
    if received != [messages] * BUS_SUBSCRIBERS:
        raise RuntimeError(f"bus benchmark lost messages: {received}")
    return sum(received) / elapsed


async def queue_fanout(messages: int, *, batched: bool = False) -> float:
    """The baseline: the same fan-out over one ``asyncio.Queue`` per subscriber, each consumer
    awaiting ``get()`` once per message or, ``batched``, awaiting one and then taking whatever
    else waits (``get_nowait`` until empty), as augbot's consumers take their batches."""
    queues: list[asyncio.Queue[Point | None]] = [
        asyncio.Queue(BUS_QUEUE) for _ in range(BUS_SUBSCRIBERS)
    ]
    received = [0] * BUS_SUBSCRIBERS

    async def consume(index: int) -> None:
        queue = queues[index]
        if not batched:
            while await queue.get() is not None:
                received[index] += 1
            return
        while True:
            batch = [await queue.get()]
            while not queue.empty():
                batch.append(queue.get_nowait())
            if batch[-1] is None:
                received[index] += len(batch) - 1
                return
            received[index] += len(batch)

    async def produce() -> None:
        message = Point(1.0, 2.0, 3.0)
        for _ in range(messages):
            for queue in queues:
                await queue.put(message)
        for queue in queues:
            await queue.put(None)

    start = time.perf_counter()
    async with asyncio.TaskGroup() as group:
        for index in range(BUS_SUBSCRIBERS):
            group.create_task(consume(index))
        group.create_task(produce())
    elapsed = time.perf_counter() - start
    if received != [messages] * BUS_SUBSCRIBERS:
        raise RuntimeError(f"queue benchmark lost messages: {received}")
    return sum(received) / elapsed
