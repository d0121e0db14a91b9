"""The generic adapters that connect a part to the bus: one for each role.

Each knows only its role's interface (:class:`~augbot.sources.Source`,
:class:`~augbot.estimators.Estimator`, :class:`~augbot.sinks.Sink`), never a particular part.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

from augbot.estimators import Estimator
from augbot.messages import Counter, Diagnostics
from augbot.runtime.bus import Publisher, Subscription
from augbot.sinks import Sink
from augbot.sources import Source
from augbot.topics import DIAGNOSTICS, estimate_topic

log = logging.getLogger(__name__)

#: Estimators report their counters on /diagnostics at most this often, in message time.
DIAGNOSTICS_EVERY_NS = 10_000_000_000


async def run_source(source: Source, publisher: Publisher) -> None:
    """Pump a source into the bus until it ends or the task is cancelled."""
    with publisher:
        async with source:
            async for topic, message in source:
                await publisher.publish(topic, message)


async def run_estimator(
    estimator: Estimator, subscription: Subscription, publisher: Publisher
) -> None:
    """Feed every input to ``estimator.update`` and publish what it returns; its counters go to
    /diagnostics when they change (every 10 s of message time at most) and once at the end."""
    out = estimate_topic(estimator.name)
    component = f"estimator:{estimator.name}"
    counters = estimator.counters
    inputs = estimates = 0
    last_stamp = 0
    next_report = DIAGNOSTICS_EVERY_NS
    reported: dict[str, int] = {}
    with subscription, publisher:
        while batch := await subscription.next_batch():
            for _, message in batch:
                inputs += 1
                last_stamp = message.stamp_ns
                for estimate in estimator.update(message):
                    estimates += 1
                    await publisher.publish(out, estimate)
                if last_stamp >= next_report:
                    next_report = last_stamp + DIAGNOSTICS_EVERY_NS
                    if dict(counters) != reported:
                        reported = dict(counters)
                        await publisher.publish(
                            DIAGNOSTICS, _diagnostics(component, last_stamp, reported)
                        )
        if counters:
            await publisher.publish(
                DIAGNOSTICS, _diagnostics(component, last_stamp, dict(counters))
            )
    log.info(
        "%s: %d estimates from %d inputs%s",
        component,
        estimates,
        inputs,
        f"; no estimate for {dict(counters)}" if counters else "",
    )


async def run_sink(
    sink: Sink, subscription: Subscription | None, publisher: Publisher | None
) -> None:
    """Open the sink, let it consume its subscription, close it (idempotently) however it ends."""
    try:
        async with sink:
            await sink.run(subscription, publisher)
    finally:
        if subscription is not None:
            subscription.close()
        if publisher is not None:
            publisher.close()


def _diagnostics(component: str, stamp_ns: int, counts: Mapping[str, int]) -> Diagnostics:
    counters = tuple(Counter(name, value) for name, value in sorted(counts.items()))
    return Diagnostics(stamp_ns, component, "info", "inputs without an estimate", counters)
