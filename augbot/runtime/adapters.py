"""The generic adapters that connect a part to the bus: one for each role.

Each knows only its role's interface (:class:`~augbot.sources.Source`,
:class:`~augbot.estimators.Estimator`, :class:`~augbot.sinks.Sink`), never a particular part.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

from augbot.estimators import Estimator
from augbot.messages import Counter, Diagnostics, UwbFrame
from augbot.runtime.bus import Publisher, Subscription
from augbot.sinks import Sink
from augbot.sources import Source
from augbot.topics import DIAGNOSTICS, estimate_topic

log = logging.getLogger(__name__)

#: Estimators report their counters on /diagnostics at most this often, in message time.
DIAGNOSTICS_EVERY_NS = 10_000_000_000
#: An estimator that gives no estimate for more than this share of its UWB frames says so, once.
REFUSAL_WARN_SHARE = 0.01
#: ... judged after this many frames (or at the end of a shorter run).
REFUSAL_WARN_AFTER = 200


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
    /diagnostics when they change (every 10 s of message time at most) and once at the end.

    UWB frames that gave no estimate are counted (``frames_in``, ``frames_without_estimate`` in
    the diagnostics); when they pass :data:`REFUSAL_WARN_SHARE` of at least
    :data:`REFUSAL_WARN_AFTER` frames, that is logged once at WARNING with the reasons.
    """
    out = estimate_topic(estimator.name)
    component = f"estimator:{estimator.name}"
    refusals = Refusals(component, estimator)
    inputs = estimates = 0
    last_stamp = 0
    next_report = DIAGNOSTICS_EVERY_NS
    reported: dict[str, int] = {}
    with subscription, publisher:
        while batch := await subscription.next_batch():
            for _, message in batch:
                inputs += 1
                last_stamp = message.stamp_ns
                produced = estimator.update(message)
                if isinstance(message, UwbFrame) and not estimator.holds_back:
                    refusals.frame(answered=bool(produced))
                for estimate in produced:
                    estimates += 1
                    await publisher.publish(out, estimate)
                if last_stamp >= next_report:
                    next_report = last_stamp + DIAGNOSTICS_EVERY_NS
                    if refusals.counts() != reported:
                        reported = refusals.counts()
                        await publisher.publish(
                            DIAGNOSTICS, _diagnostics(component, last_stamp, reported)
                        )
        for estimate in estimator.finish():
            estimates += 1
            await publisher.publish(out, estimate)
        refusals.finish()
        if refusals.counts():
            await publisher.publish(
                DIAGNOSTICS, _diagnostics(component, last_stamp, refusals.counts())
            )
    log.info(
        "%s: %d estimates from %d inputs%s",
        component,
        estimates,
        inputs,
        f"; counters {dict(estimator.counters)}" if estimator.counters else "",
    )


class Refusals:
    """An estimator's UWB frames in and frames that gave no estimate; warns once when too many
    gave none, naming the estimator's reasons."""

    def __init__(self, component: str, estimator: Estimator) -> None:
        self.component = component
        self.estimator = estimator
        self.frames = self.refused = 0
        self.warned = False

    def frame(self, *, answered: bool) -> None:
        """Count one UWB frame; warn when the refused share passes the limit."""
        self.frames += 1
        if not answered:
            self.refused += 1
            if not self.warned and self.frames >= REFUSAL_WARN_AFTER:
                self._check()

    def finish(self) -> None:
        """At the end: warn for a short run too, if it refused too much."""
        if not self.warned and self.frames:
            self._check()

    def _check(self) -> None:
        if self.refused > REFUSAL_WARN_SHARE * self.frames:
            self.warned = True
            log.warning(
                "%s: %d of %d UWB frames (%.1f%%) gave no estimate so far; its counters: %s",
                self.component,
                self.refused,
                self.frames,
                100.0 * self.refused / self.frames,
                dict(self.estimator.counters) or "(no reason counted)",
            )

    def counts(self) -> dict[str, int]:
        """The estimator's counters with ``frames_in`` and ``frames_without_estimate``."""
        counts = dict(self.estimator.counters)
        if self.frames:
            counts["frames_in"] = self.frames
            counts["frames_without_estimate"] = self.refused
        return counts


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
