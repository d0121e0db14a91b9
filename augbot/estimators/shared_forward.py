"""One forward filter for ``ekf`` and ``ekf_smoothed`` in a run.

``ekf_smoothed`` runs a forward ``ekf`` of the same settings and traces it
(:mod:`~augbot.estimators.smoother`); run beside ``ekf``, that is the same filter computed twice,
a fifth of a simulation's time. In a run whose two nodes read the same inputs in the same order
(simulation and replay: the bus blocks, never drops, and one source publishes them), one traced
filter serves both: whichever node comes to an input first computes it — its forward estimates
and the smoothed ones it releases — and queues the result for the other. Each node publishes
what it would have computed alone, to the bit (tested against the two run apart).

Where the EKF's settings may change while running (a replayed ``/estimator_config`` that
names ``ekf`` settings, which comes from the inputs' own source, so at the same place in each
node's input), the smoother's filter keeps its settings, as when run apart: at the first such
message either node meets, the EKF takes a copy of the filter as it stands there, untraced, and
goes on alone. The runtime does not share at all where such a message could come from anywhere
else (a viewer or MQTT in a simulation: the other publisher's messages may fall at different
places in the two nodes' inputs), nor where the bus may drop (robot mode has no smoother anyway).

If the inputs the two nodes see ever differ, or the filter raises, each node meets the failure
at that input, raises, and the runtime rebuilds it on its own (counted ``restarted``); a node
rebuilt so is no longer waited for.
"""

from __future__ import annotations

import copy
import logging
import weakref
from collections import deque
from collections.abc import Mapping
from typing import Any

from augbot.errors import ConfigError
from augbot.estimators import Common, Estimator
from augbot.estimators.ekf import NAME as EKF
from augbot.estimators.ekf import Ekf, EkfConfig
from augbot.estimators.multiple_model import MultipleModelFilters
from augbot.estimators.smoother import NAME as SMOOTHED
from augbot.estimators.smoother import EkfSmoothed, SmootherConfig
from augbot.messages import Estimate, EstimatorSettings, Message

log = logging.getLogger(__name__)

#: A node: ``ekf`` or ``ekf_smoothed``.
Port = str
Result = tuple[list[Estimate], list[Estimate]]
#: A node this many inputs behind the other is let go (it raises at its next input and is
#: rebuilt on its own): the bus's queue bounds the lead far below this; nothing else should.
MAX_LEAD = 20_000
_EKF_KEYS = f"estimators.{EKF}."


class SharingError(RuntimeError):
    """The two nodes' inputs differed, or the shared filter raised: each goes on alone."""


def names_ekf_settings(message: EstimatorSettings) -> bool:
    """Whether ``message`` may change the ``ekf``'s settings."""
    return message.estimator == EKF or any(s.key.startswith(_EKF_KEYS) for s in message.settings)


class SharedForward:
    """The traced filter of one ``ekf_smoothed`` (:attr:`engine`), and what it computed for each
    node that has not come to it yet; see the module docstring."""

    def __init__(self, engine: EkfSmoothed) -> None:
        self.engine = engine
        #: Each node's results computed by the other, oldest first: ``("step", input, result)``,
        #: ``("split", None, the EKF's own filter or None)``, ``("error", input, exception)``.
        self._waiting: dict[Port, deque[tuple[str, Any, Any]]] = {EKF: deque(), SMOOTHED: deque()}
        self._ports: dict[Port, weakref.ref[Any]] = {}
        #: The EKF went on alone: nothing is queued for it any more.
        self._split = False

    def ports(self) -> tuple[EkfPort, SmootherPort]:
        """The two nodes' estimators."""
        ekf, smoother = EkfPort(self), SmootherPort(self)
        self._ports = {EKF: weakref.ref(ekf), SMOOTHED: weakref.ref(smoother)}
        return ekf, smoother

    def step(self, port: Port, message: Message) -> Result:
        """``message``'s forward and smoothed estimates, computed now or taken from the queue."""
        queue = self._waiting[port]
        if queue:
            kind, seen, result = queue.popleft()
            if kind == "error":
                raise SharingError(f"the shared filter raised on this input: {result!r}")
            if kind != "step" or seen is not message:
                raise SharingError(f"{port}: its inputs differ from the other node's")
            out: Result = result
            return out
        other: Port = SMOOTHED if port == EKF else EKF
        try:
            result = self.engine.step(message)
        except Exception as exc:
            self._give(other, ("error", message, exc))
            raise
        self._give(other, ("step", message, result))
        return result

    def split(self, port: Port) -> Ekf | None:
        """``port`` came to a message that may change the EKF's settings: from here the EKF
        goes on alone. The EKF's own filter (None for the smoother, or when already split)."""
        queue = self._waiting[port]
        if queue:  # the other node came here first and split here
            kind, _, own = queue.popleft()
            if kind != "split":
                raise SharingError(f"{port}: its inputs differ from the other node's")
            result: Ekf | None = own
            return result
        if self._split:
            return None
        self._split = True
        own = untraced_copy(self.engine.forward)
        if port == EKF:
            self._give(SMOOTHED, ("split", None, None))
            return own
        self._give(EKF, ("split", None, own))
        return None

    def _give(self, port: Port, item: tuple[str, Any, Any]) -> None:
        alive = self._ports.get(port)
        if alive is None or alive() is None or (port == EKF and self._split and item[0] != "split"):
            return  # rebuilt on its own, or gone alone: nobody waits for it
        queue = self._waiting[port]
        if len(queue) >= MAX_LEAD:
            log.error("%s: %d inputs behind the other node; it goes on alone", port, len(queue))
            self.let_go(port)
            queue.append(("error", None, "too far behind"))
            return
        queue.append(item)

    def let_go(self, port: Port) -> None:
        """``port`` raised (the runtime rebuilds it on its own): nothing is queued for it."""
        self._waiting[port].clear()
        self._ports.pop(port, None)


def untraced_copy(ekf: Ekf) -> Ekf:
    """A copy of ``ekf``'s filters as they stand, without the smoother's traces."""
    bank = ekf.bank
    banks = list(bank.models.values()) if isinstance(bank, MultipleModelFilters) else [bank]
    memo: dict[int, Any] = {}
    for each in banks:  # every live filter's trace is among its bank's (see FilterBank._start)
        for segments in (each.traces or {}).values():
            memo.update((id(trace), None) for trace in segments)
        if each.traces is not None:
            memo[id(each.traces)] = None
    copied: Ekf = copy.deepcopy(ekf, memo)
    return copied


class _Port(Estimator):
    """What both nodes' estimators do with the shared filter: a node that raised (or whose
    inputs parted from the other's) is let go, and raises at its next input, where the runtime
    rebuilds it on its own."""

    port: Port

    def __init__(self, shared: SharedForward) -> None:
        self.shared = shared
        #: Why the next input raises, if it must.
        self.broken: SharingError | None = None

    def _step(self, message: Message) -> Result:
        if self.broken is not None:
            raise self.broken
        try:
            return self.shared.step(self.port, message)
        except BaseException:
            self.shared.let_go(self.port)
            raise

    def _split(self, message: EstimatorSettings) -> Ekf | None:
        """At settings that may change the EKF's: :meth:`SharedForward.split` (the EKF's own
        filter, or None)."""
        if self.broken is not None or not names_ekf_settings(message):
            return None
        try:
            return self.shared.split(self.port)
        except SharingError as exc:
            self.shared.let_go(self.port)
            self.broken = exc  # raised at the next input, where the runtime takes it
            return None


class EkfPort(_Port):
    """The ``ekf`` node's estimator when it shares its filter with ``ekf_smoothed``."""

    name = port = EKF
    settings_model = EkfConfig
    inputs = Ekf.inputs
    tunable = Ekf.tunable

    def __init__(self, shared: SharedForward) -> None:
        super().__init__(shared)
        #: Its own filter, once it went on alone (:meth:`SharedForward.split`).
        self.alone: Ekf | None = None

    @property
    def counters(self) -> Mapping[str, int]:
        """The filter's counters (:attr:`Ekf.counters`)."""
        return (self.alone or self.shared.engine.forward).counters

    @property
    def rejected(self) -> Any:  # type: ignore[override]
        """The filter's own reasons."""
        return (self.alone or self.shared.engine.forward).rejected

    def update(self, message: Message) -> list[Estimate]:
        """The ``ekf``'s estimates of ``message``."""
        if self.alone is not None:
            return self.alone.update(message)
        return self._step(message)[0]

    def settings_arrived(self, message: EstimatorSettings) -> None:
        """Settings that may change the EKF's: it goes on alone from here."""
        if self.alone is None:
            self.alone = self._split(message)

    def retune(self, settings: EkfConfig, common: Common) -> None:
        """As :meth:`Ekf.retune`, on its own filter (split off at the message that carries the
        settings, which :meth:`settings_arrived` saw first)."""
        if self.alone is None:  # cannot happen: refused (counted) rather than applied to both
            raise ConfigError("the ekf shares its filter with ekf_smoothed here")
        self.alone.retune(settings, common)


class SmootherPort(_Port):
    """The ``ekf_smoothed`` node's estimator when it shares its filter with ``ekf``."""

    name = port = SMOOTHED
    settings_model = SmootherConfig
    inputs = EkfSmoothed.inputs
    holds_back = True

    @property
    def counters(self) -> Mapping[str, int]:
        """:attr:`EkfSmoothed.counters`."""
        return self.shared.engine.counters

    @property
    def rejected(self) -> Any:  # type: ignore[override]
        """The smoother's own reasons (``unsmoothed``)."""
        return self.shared.engine.rejected

    def update(self, message: Message) -> list[Estimate]:
        """The smoothed estimates ``message`` releases."""
        return self._step(message)[1]

    def settings_arrived(self, message: EstimatorSettings) -> None:
        """Settings that may change the EKF's: the EKF goes on alone from here."""
        self._split(message)

    def finish(self) -> list[Estimate]:
        """What the traces still hold, smoothed."""
        return self.shared.engine.finish()
