"""The generic adapters that connect a part to the bus: one for each role.

Each knows only its role's interface (:class:`~augbot.sources.Source`,
:class:`~augbot.estimators.Estimator`, :class:`~augbot.sinks.Sink`), never a particular part.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections import Counter as CollectionsCounter
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

from augbot.config import Config
from augbot.core.bus import Publisher, Subscription
from augbot.core.clock import MessageClock
from augbot.core.parts import Entry
from augbot.core.settings import retuned
from augbot.errors import ConfigError
from augbot.estimators import Common, Estimator
from augbot.messages import (
    Counter,
    Diagnostics,
    Estimate,
    EstimatorSettings,
    Setting,
    UwbFrame,
)
from augbot.sinks import Sink
from augbot.sources import Source
from augbot.topics import DIAGNOSTICS, ESTIMATOR_CONFIG, estimate_topic

log = logging.getLogger(__name__)

#: Estimators report their counters on /diagnostics at most this often, in message time.
DIAGNOSTICS_EVERY_NS = 10_000_000_000
#: An estimator that gives no estimate for more than this share of its UWB frames says so, once.
REFUSAL_WARN_SHARE = 0.01
#: ... judged after this many frames (or at the end of a shorter run).
REFUSAL_WARN_AFTER = 200


#: With ``--log-level debug``, each part says what it did in each second of message time.
DEBUG_EVERY_NS = 1_000_000_000


class Tally:
    """The per-second DEBUG line of one part: counts by kind, and the last of something."""

    def __init__(self, component: str) -> None:
        self.component = component
        self.counts: CollectionsCounter[str] = CollectionsCounter()
        self.last = ""
        self._next = 0

    def add(self, kind: str, stamp_ns: int, last: str = "") -> None:
        self.counts[kind] += 1
        if last:
            self.last = last
        if stamp_ns >= self._next:
            if self._next:  # not at the very first message: a second has passed
                self.flush(stamp_ns)
            self._next = stamp_ns + DEBUG_EVERY_NS

    def flush(self, stamp_ns: int) -> None:
        if self.counts:
            what = ", ".join(f"{kind} {n}" for kind, n in sorted(self.counts.items()))
            log.debug("%s at %.1f s: %s in the last second%s", self.component, stamp_ns / 1e9,
                      what, f"; last {self.last}" if self.last else "")  # fmt: skip
        self.counts.clear()


def _described(estimate: Estimate) -> str:
    p = estimate.position
    spread = ""
    if estimate.covariance is not None:
        spread = f" ±{math.sqrt(max(estimate.covariance[0] + estimate.covariance[4], 0.0)):.3f} m"
    return f"{estimate.tag_id} ({p.x:.3f}, {p.y:.3f}){spread}"


async def run_source(
    source: Source, publisher: Publisher, clock: MessageClock | None = None
) -> None:
    """Pump a source into the bus until it ends or the task is cancelled; in sim and replay,
    each message's stamp advances the run's ``clock``."""
    tally = Tally(publisher.name) if log.isEnabledFor(logging.DEBUG) else None
    saw = clock.saw if clock is not None else None
    with publisher:
        async with source:
            try:
                async for topic, message in source:
                    if saw is not None:
                        saw(message.stamp_ns)
                    await publisher.publish(topic, message)
                    if tally is not None:
                        tally.add(topic.name, message.stamp_ns)
            finally:
                # also when cancelled at a stop: its last counters reach the recording
                for topic, message in source.final():
                    with contextlib.suppress(Exception):
                        await publisher.publish(topic, message)


class Tuning:
    """One estimator's config as it stands in a run: built from it, rebuilt from it (after a
    failure), retuned by each /estimator_config message (validated as a config file is)."""

    def __init__(self, entry: Entry, config: Config) -> None:
        self.entry = entry
        self.config = config

    def create(self) -> Estimator:
        """A new estimator of the config as it stands."""
        made: Estimator = self.entry.load()(
            self.entry.settings(self.config), Common.of(self.config)
        )
        return made

    def retune(self, estimator: Estimator, message: EstimatorSettings) -> tuple[Setting, ...]:
        """The settings of ``message`` in this estimator's section, laid over the config and
        taken by the estimator. A :class:`ConfigError` for one that is not valid (one it does
        not take while running, a value out of range, a tampered recording): nothing changes."""
        prefix = f"{self.entry.section}."
        mine = tuple(s for s in message.settings if s.key.startswith(prefix))
        if not mine:
            return ()
        unknown = [s.key for s in mine if s.key.removeprefix(prefix) not in estimator.tunable]
        if unknown:
            raise ConfigError(f"{', '.join(unknown)}: not a setting it takes while running")
        self.config = retuned(self.config, {s.key: s.value for s in mine}, "settings")
        estimator.retune(self.entry.settings(self.config), Common.of(self.config))
        return mine


async def run_estimator(
    estimator: Estimator,
    subscription: Subscription,
    publisher: Publisher,
    rebuild: Callable[[], Estimator] | None = None,
    tuning: Tuning | None = None,
) -> None:
    """Feed every input to ``estimator.update`` and publish what it returns; its counters go to
    /diagnostics when they change (every 10 s of message time at most) and once at the end.

    Settings changed while running go to ``tuning`` (its config as it stands): a request on
    /estimator_config/set is taken at once, the keys of the estimator's own section (counted
    ``settings_taken``, logged, and published on /estimator_config after the last input's
    stamp); in a replay, what was taken then is taken before the first input after that stamp,
    where it was taken live. One that is not valid changes nothing (``settings_refused``,
    logged).

    UWB frames that gave no estimate are counted (``frames_in``, ``frames_without_estimate`` in
    the diagnostics); when they pass :data:`REFUSAL_WARN_SHARE` of at least
    :data:`REFUSAL_WARN_AFTER` frames, that is logged once at WARNING with the reasons.

    An estimator that raises is replaced by a fresh one from ``rebuild`` (its state reset;
    counted ``restarted``, logged with the traceback the first time), and the run goes on; an
    estimate that is not finite is dropped (``non_finite_dropped``), never published.
    """
    out = estimate_topic(estimator.name)
    component = f"estimator:{estimator.name}"
    guard = Guard(component, rebuild)
    refusals = Refusals(component, estimator, guard.carried)
    inputs = estimates = 0
    last_stamp = 0
    next_report = DIAGNOSTICS_EVERY_NS
    reported: dict[str, int] = {}
    tally = Tally(component) if log.isEnabledFor(logging.DEBUG) else None
    settings = _Settings(component, tuning, guard.carried)
    with subscription, publisher:
        while batch := await subscription.next_batch():
            for topic, message in batch:
                if isinstance(message, EstimatorSettings):
                    answer = settings.arrived(topic, message, estimator, last_stamp)
                    if answer is not None:
                        await publisher.publish(ESTIMATOR_CONFIG, answer)
                    continue
                settings.due(message.stamp_ns, estimator)
                inputs += 1
                last_stamp = message.stamp_ns
                try:
                    produced = guard.finite(estimator.update(message))
                except Exception as exc:  # noqa: BLE001 - one estimator's bug stops nothing else
                    estimator = guard.restart(estimator, exc, message)
                    refusals.estimator = estimator
                    produced = []
                if isinstance(message, UwbFrame) and not estimator.holds_back:
                    refusals.frame(answered=bool(produced))
                for estimate in produced:
                    estimates += 1
                    await publisher.publish(out, estimate)
                if tally is not None:
                    tally.add(f"{topic} in", last_stamp)
                    for estimate in produced:
                        tally.add("estimates", last_stamp, _described(estimate))
                if last_stamp >= next_report:
                    next_report = last_stamp + DIAGNOSTICS_EVERY_NS
                    if refusals.counts() != reported:
                        reported = refusals.counts()
                        await publisher.publish(
                            DIAGNOSTICS, _diagnostics(component, last_stamp, reported)
                        )
        try:
            finished = guard.finite(estimator.finish())
        except Exception as exc:  # noqa: BLE001
            guard.restart(estimator, exc, None)
            finished = []
        for estimate in finished:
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


class _Settings:
    """An estimator's settings changed while running: see :func:`run_estimator`."""

    def __init__(
        self, component: str, tuning: Tuning | None, counts: CollectionsCounter[str]
    ) -> None:
        self.component = component
        self.tuning = tuning
        self.counts = counts
        #: A replay's, each waiting for the first input after its stamp.
        self.replayed: deque[EstimatorSettings] = deque()

    def arrived(
        self, topic: str, message: EstimatorSettings, estimator: Estimator, last_stamp: int
    ) -> EstimatorSettings | None:
        """A request is taken now (what was taken is the answer); a replay's is held. The
        estimator is told of it first, whichever estimator it names."""
        estimator.settings_arrived(message)
        if topic == ESTIMATOR_CONFIG.name:
            if message.estimator == estimator.name:
                self.replayed.append(message)
            return None
        taken = self._take(estimator, message)
        return EstimatorSettings(last_stamp, taken, estimator.name) if taken else None

    def due(self, stamp: int, estimator: Estimator) -> None:
        """Before an input at ``stamp``: take the replay's settings taken before it live."""
        while self.replayed and stamp > self.replayed[0].stamp_ns:
            self._take(estimator, self.replayed.popleft())

    def _take(self, estimator: Estimator, message: EstimatorSettings) -> tuple[Setting, ...]:
        if self.tuning is None:
            return ()
        try:
            changed = self.tuning.retune(estimator, message)
        except ConfigError as exc:
            self.counts["settings_refused"] += 1
            log.warning("%s: settings not taken, nothing changed: %s", self.component, exc)
            return ()
        if changed:
            self.counts["settings_taken"] += 1
            log.info("%s: settings taken: %s", self.component,
                     ", ".join(f"{s.key} = {s.value:g}" for s in changed))  # fmt: skip
        return changed


class Guard:
    """What :func:`run_estimator` does about an estimator's failures: restarts and the
    counters the failed instances had, and non-finite estimates."""

    def __init__(self, component: str, rebuild: Callable[[], Estimator] | None) -> None:
        self.component = component
        self.rebuild = rebuild
        #: Counters of instances replaced, with ``restarted`` and ``non_finite_dropped``.
        self.carried: CollectionsCounter[str] = CollectionsCounter()

    def finite(self, estimates: list[Estimate]) -> list[Estimate]:
        """``estimates`` without any whose position or covariance is not finite (counted)."""
        if all(map(_finite, estimates)):
            return estimates
        kept = [e for e in estimates if _finite(e)]
        self.carried["non_finite_dropped"] += len(estimates) - len(kept)
        return kept

    def restart(self, estimator: Estimator, exc: Exception, message: Any) -> Estimator:
        """Log and count ``exc``; a fresh estimator (the same one when it cannot be rebuilt)."""
        self.carried["restarted"] += 1
        self.carried.update(estimator.counters)
        first = self.carried["restarted"] == 1
        log.error(
            "%s: raised %s: %s on %s; %s (restart %d)",
            self.component,
            type(exc).__name__,
            exc,
            type(message).__name__ if message is not None else "finish",
            "restarted with its state reset" if self.rebuild else "kept (cannot be rebuilt)",
            self.carried["restarted"],
            exc_info=exc if first else None,
        )
        return self.rebuild() if self.rebuild is not None else estimator


def _finite(e: Estimate) -> bool:
    p = e.position
    return math.isfinite(p.x + p.y + p.z) and (
        e.covariance is None or all(map(math.isfinite, e.covariance))
    )


class Refusals:
    """An estimator's UWB frames in and frames that gave no estimate; warns once when too many
    gave none, naming the estimator's reasons."""

    def __init__(
        self,
        component: str,
        estimator: Estimator,
        carried: CollectionsCounter[str] | None = None,
    ) -> None:
        self.component = component
        self.estimator = estimator
        #: Counters carried over from instances that were replaced (see :class:`Guard`).
        self.carried: CollectionsCounter[str] = CollectionsCounter() if carried is None else carried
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
        counts = dict(self.carried + CollectionsCounter(self.estimator.counters))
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
