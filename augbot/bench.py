"""``augbot bench``: performance figures, each measured next to its baseline in the same run.

Each figure is a plain JSON key. Baselines are named ``*_baseline_*`` and measured by the same
harness on the same machine at the same time, so a figure and its baseline share the noise.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import tempfile
import time
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any

from augbot.bus import Bus, Overflow, Topic
from augbot.messages import Point

BUS_SUBSCRIBERS = 4
BUS_MESSAGES = 100_000
BUS_QUEUE = 1024

_BENCH_TOPIC = Topic("/bench", Point)


async def _bus_fanout(messages: int) -> float:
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
        with subscriptions[index]:
            async for _ in subscriptions[index]:
                received[index] += 1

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


async def _queue_fanout(messages: int) -> float:
    """The baseline: the same fan-out over one ``asyncio.Queue`` per subscriber."""
    queues: list[asyncio.Queue[Point | None]] = [
        asyncio.Queue(BUS_QUEUE) for _ in range(BUS_SUBSCRIBERS)
    ]
    received = [0] * BUS_SUBSCRIBERS

    async def consume(index: int) -> None:
        queue = queues[index]
        while await queue.get() is not None:
            received[index] += 1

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
    return sum(received) / (time.perf_counter() - start)


def _best_of(runs: int, bench: Callable[[], Coroutine[Any, Any, float]]) -> float:
    return max(asyncio.run(bench()) for _ in range(runs))


SIM_SECONDS = 120.0


def _sim_x_realtime(seconds: float) -> float:
    """Simulated seconds per wall second: the square, every estimator, recording to MCAP."""
    from augbot import runtime  # noqa: PLC0415 - the simulator is heavy; import it when asked
    from augbot.config import Config  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as folder, _quiet():
        options = runtime.Options(
            mode="sim",
            record=Path(folder) / "bench.mcap",
            duration_s=seconds,
            speed=math.inf,
            progress=False,
        )
        start = time.perf_counter()
        code = asyncio.run(runtime.run(Config(), options))
        elapsed = time.perf_counter() - start
    if code != 0:
        raise RuntimeError(f"sim benchmark run failed with exit code {code}")
    return seconds / elapsed


def _world_x_realtime(seconds: float) -> float:
    """The baseline: the same world stepped alone, with no bus, estimators or recording."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    world = World(Config(), 0)
    end = round(seconds * 1e9)
    start = time.perf_counter()
    world.start()
    while world.time_ns < end and not world.finished:
        world.step()
    return seconds / (time.perf_counter() - start)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    logger = logging.getLogger("augbot")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


def run_benchmarks() -> dict[str, float]:
    """Every figure, in a stable key order."""
    return {
        "bus_msgs_per_s": _best_of(3, lambda: _bus_fanout(BUS_MESSAGES)),
        "bus_baseline_asyncio_queue_msgs_per_s": _best_of(3, lambda: _queue_fanout(BUS_MESSAGES)),
        "sim_x_realtime": max(_sim_x_realtime(SIM_SECONDS) for _ in range(2)),
        "sim_baseline_world_only_x_realtime": max(_world_x_realtime(SIM_SECONDS) for _ in range(2)),
    }
