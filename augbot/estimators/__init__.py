"""Position estimators: plain synchronous objects, state per tag id, no I/O and no asyncio.

Each estimator has a ``name`` (its topic ``/estimate/<name>`` and its config table) and an
``update(message) -> list[Estimate]`` method fed every input message in order. The runtime's
adapter connects them to the bus; batch evaluation and benchmarks call them directly.

Estimators are looked up lazily by name (:data:`ESTIMATORS`), so a run imports only the ones its
config enables.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Final, Protocol

from augbot.config import Config
from augbot.errors import ConfigError
from augbot.messages import Estimate, Message


class Estimator(Protocol):
    """What the runtime needs of an estimator."""

    name: str

    def update(self, message: Message) -> list[Estimate]:
        """The estimates this message produces (often none)."""
        ...


#: Estimator name → "module:class", imported only when enabled.
ESTIMATORS: Final[Mapping[str, str]] = {
    "decawave": "augbot.estimators.decawave:Decawave",
    "least_squares": "augbot.estimators.least_squares:LeastSquares",
    "least_squares_ma": "augbot.estimators.least_squares_ma:LeastSquaresMovingAverage",
    "dead_reckoning": "augbot.estimators.dead_reckoning:DeadReckoning",
    "dead_reckoning_sp": "augbot.estimators.dead_reckoning:DeadReckoningSp",
    "dead_reckoning_acc": "augbot.estimators.dead_reckoning:DeadReckoningAcc",
    "ekf": "augbot.estimators.ekf:Ekf",
}


def enabled_estimators(config: Config) -> list[str]:
    """Names of the estimators the config enables, in :data:`ESTIMATORS` order."""
    return [name for name in ESTIMATORS if getattr(config.estimators, name).enabled]


def create_estimator(name: str, config: Config) -> Estimator:
    """A new estimator ``name`` configured from ``config``."""
    try:
        module_name, _, class_name = ESTIMATORS[name].partition(":")
    except KeyError:
        known = ", ".join(ESTIMATORS)
        raise ConfigError(f"unknown estimator {name!r}; known: {known}") from None
    module = importlib.import_module(module_name)
    factory = getattr(module, class_name)
    estimator: Estimator = factory(config)
    return estimator
