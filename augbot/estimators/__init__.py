"""Position estimators: plain synchronous objects, state per tag id, no I/O and no asyncio.

Each estimator has a ``name`` (its topic ``/estimate/<name>`` and its config table ``[estimators.
<name>]``), the topics it reads (:attr:`Estimator.inputs`), its counters of inputs that gave no
estimate (:attr:`Estimator.rejected`), and an ``update(message) -> list[Estimate]`` method fed
every input message in order. The runtime's adapter connects them to the bus; batch evaluation and
benchmarks call them directly.

To add one: subclass :class:`Estimator` in a module of its own, with its settings model (an
:class:`~augbot.core.settings.EstimatorSettings`, its ``#:`` comments the reference's text) in
that module as its :attr:`Estimator.settings_model`, and add its line to :data:`ESTIMATORS`.
:mod:`augbot.config` gathers every registered estimator's settings into ``[estimators]``
(:func:`settings_models`), so nothing else changes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, Literal, Self, TypeVar

from augbot.core.parts import ALL_MODES, Entry, lookup
from augbot.core.settings import BaseConfig, EstimatorSettings
from augbot.errors import ConfigError
from augbot.estimators.dimensions import Chooser
from augbot.geometry.multilateration import RangeBias
from augbot.messages import Estimate, Message
from augbot.messages import EstimatorSettings as SettingsMessage
from augbot.topics import Topic

S = TypeVar("S", bound=EstimatorSettings)

#: A stamp this far (ns) before a tag's last one is a clock stepped back, not a late message.
STEP_BACK_NS = 1_000_000_000


def time_break(last_ns: int | None, stamp_ns: int, max_gap_ns: int) -> str:
    """``time_went_back``, ``time_gap`` or "" for an input at ``stamp_ns`` after one at
    ``last_ns``: whether a tag's estimate must start afresh rather than go on."""
    if last_ns is None:
        return ""
    if stamp_ns < last_ns - STEP_BACK_NS:
        return "time_went_back"
    if stamp_ns - last_ns > max_gap_ns:
        return "time_gap"
    return ""


@dataclass(frozen=True, slots=True)
class Common:
    """What estimators share beside their own section: ``[estimators]``'s first keys, the tag."""

    #: Standard deviation of a UWB range (m).
    range_std_m: float = 0.5
    #: Per-anchor range bias (m), subtracted from every range before it is used.
    range_bias_m: Mapping[str, float] = field(default_factory=dict)
    #: Per tag–anchor link range bias (m): tag id → anchor id → bias, before ``range_bias_m``.
    link_bias_m: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    #: Added to the IMU yaw by the heading-using estimators.
    heading_offset_deg: float = 0.0
    #: The tag antenna's height; 2D estimators take it as known.
    tag_height_m: float = 0.15
    #: How well it is known: the 3D estimators' z prior with anchors near one plane.
    tag_height_std_m: float = 0.5
    #: Surveyed control points by name (x, y), in their configured order.
    control_points: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    #: Longer than this between a tag's inputs, an estimator starts the tag afresh (ns).
    max_gap_ns: int = 5_000_000_000
    #: Every estimator's own section, by name: an estimator that runs another's model reads its
    #: settings here (the EKF's start and the moving average read ``least_squares``'s, the
    #: smoother the ``ekf``'s), through :meth:`section`.
    sections: Mapping[str, EstimatorSettings] = field(default_factory=dict)
    #: The body carrying several tags: its id, and each tag's (x, y) on it (``[body]``).
    body_id: str = "body"
    lever_arms: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    #: The configured anchors' positions (``dimensions = "auto"`` decides from them).
    anchors: tuple[tuple[float, float, float], ...] = ()

    @property
    def on_body(self) -> frozenset[str]:
        """The ids an IMU sample of the body may carry: the body's and its tags' (none without a
        body of tags): one IMU turns every tag on it."""
        return frozenset((*self.lever_arms, self.body_id)) if self.lever_arms else frozenset()

    def section(self, name: str, kind: type[S]) -> S:
        """Estimator ``name``'s section, a ``kind`` (its defaults when the config has none)."""
        found = self.sections.get(name)
        if found is None:
            return kind()
        if not isinstance(found, kind):
            raise TypeError(f"estimators.{name} is a {type(found).__name__}, not a {kind.__name__}")
        return found

    @property
    def calibrated(self) -> bool:
        """Whether range biases are configured (``range_bias_m`` or ``link_bias_m``)."""
        return bool(self.range_bias_m) or any(self.link_bias_m.values())

    def dimensions(self, setting: Literal["auto", 2, 3]) -> Chooser:
        """An estimator's ``dimensions`` setting, ``auto`` decided from the anchors
        (:mod:`augbot.estimators.dimensions`)."""
        return Chooser(
            setting, self.anchors, self.tag_height_m, self.tag_height_std_m, self.range_std_m
        )

    def range_bias(self) -> RangeBias:
        """The biases to subtract from each tag's ranges."""
        return RangeBias(self.range_bias_m, self.link_bias_m)

    @classmethod
    def of(cls, config: BaseConfig) -> Common:
        """The shared values of ``config``."""
        estimators = config.estimators
        return cls(
            estimators.range_std_m,
            dict(estimators.range_bias_m),
            {tag: dict(table) for tag, table in estimators.link_bias_m.items()},
            estimators.heading_offset_deg,
            config.tag.height_m,
            config.tag.height_std_m,
            config.control_point_positions(),
            round(estimators.max_gap_s * 1e9),
            estimators.sections(),
            config.body.id,
            dict(config.body.lever_arms),
            tuple((a.position[0], a.position[1], a.position[2]) for a in config.anchors),
        )


class Estimator(ABC):
    """What the runtime needs of an estimator; see the module docstring."""

    #: Its name: topic ``/estimate/<name>``, config table, registry key.
    name: str = ""
    #: Its section's model (``[estimators.<name>]``), defined beside it; :mod:`augbot.config`
    #: gathers them from the registry.
    settings_model: ClassVar[type[EstimatorSettings]]
    #: The topics it reads (never ground truth, which only evaluation may see).
    inputs: tuple[Topic[Any], ...] = ()
    #: Inputs that gave no estimate, or ranges it did not use, by reason.
    rejected: Counter[str]
    #: True for an offline smoother: it publishes everything from :meth:`finish`.
    holds_back: bool = False
    #: Keys of its config section it takes while running (:meth:`retune`): the live view's
    #: parameters ``estimators.<name>.<key>``.
    tunable: ClassVar[tuple[str, ...]] = ()

    @abstractmethod
    def __init__(self, settings: Any, common: Common) -> None:
        """Built from its own config section and the shared values."""

    @abstractmethod
    def update(self, message: Message) -> list[Estimate]:
        """The estimates this message produces (often none)."""

    def retune(self, settings: Any, common: Common) -> None:
        """Take new values of the :attr:`tunable` keys from ``settings``, keeping its state
        (each estimator with tunable keys has its own)."""
        raise NotImplementedError(f"{self.name} has no settings it takes while running")

    def finish(self) -> list[Estimate]:
        """The estimates it holds back until its input ends (an offline smoother's); none."""
        return []

    def settings_arrived(self, message: SettingsMessage) -> None:  # noqa: B027 - a hook
        """Settings for any estimator came in its input here, before they are taken (by the
        estimator they name, through :meth:`retune`) or not; most ignore it (the ``ekf`` and
        ``ekf_smoothed`` sharing one filter part there: :mod:`.shared_forward`)."""

    @property
    def counters(self) -> Mapping[str, int]:
        """:attr:`rejected`, for the runtime's diagnostics."""
        return self.rejected

    @classmethod
    def from_config(cls, config: BaseConfig) -> Self:
        """This estimator configured from a whole configuration (tests, analysis, benchmarks)."""
        return cls(lookup(ESTIMATORS, cls.name, "estimator").settings(config), Common.of(config))


#: Estimators that need the whole input before they publish: sim and replay only.
OFFLINE = frozenset({"sim", "replay"})

#: Estimators that run only where the config gives them what they need (a body of several tags).
NEEDS = {"rigid_body": "body.lever_arms"}

#: Estimator name → registry line (section ``estimators.<name>``), imported only when enabled.
ESTIMATORS: Final[Mapping[str, Entry]] = {
    name: Entry(
        target,
        f"estimators.{name}",
        OFFLINE if name == "ekf_smoothed" else ALL_MODES,
        needs=NEEDS.get(name),
    )
    for name, target in {
        "decawave": "augbot.estimators.decawave:Decawave",
        "least_squares": "augbot.estimators.least_squares:LeastSquares",
        "least_squares_ma": "augbot.estimators.least_squares_ma:LeastSquaresMovingAverage",
        "dead_reckoning": "augbot.estimators.dead_reckoning:DeadReckoning",
        "dead_reckoning_sp": "augbot.estimators.dead_reckoning:DeadReckoningSp",
        "dead_reckoning_acc": "augbot.estimators.dead_reckoning:DeadReckoningAcc",
        "ekf": "augbot.estimators.ekf:Ekf",
        "ekf_smoothed": "augbot.estimators.smoother:EkfSmoothed",
        "rigid_body": "augbot.estimators.rigid_body:RigidBody",
    }.items()
}


def enabled_estimators(config: BaseConfig, mode: str | None = None) -> list[str]:
    """Names of the estimators the config enables (for ``mode``'s runs, when given), in
    :data:`ESTIMATORS` order."""
    return [
        name
        for name, entry in ESTIMATORS.items()
        if entry.possible(config)
        and _on(entry.settings(config))
        and (mode is None or mode in entry.modes)
    ]


def _on(settings: Any) -> bool:
    """A section's ``active`` (on when fully configured), else its ``enabled``."""
    return bool(getattr(settings, "active", settings.enabled))


def tunable_values(config: BaseConfig, mode: str | None = None) -> dict[str, float | int]:
    """Every setting the estimators ``config`` enables take while running, by its config key
    (``estimators.ekf.gate_sigma``), with its value in ``config``."""
    values: dict[str, float | int] = {}
    for name in enabled_estimators(config, mode):
        entry = ESTIMATORS[name]
        section = entry.settings(config)
        for key in entry.load().tunable:
            values[f"{entry.section}.{key}"] = getattr(section, key)
    return values


def create_estimator(name: str, config: BaseConfig) -> Estimator:
    """A new estimator ``name`` configured from ``config``."""
    entry = lookup(ESTIMATORS, name, "estimator")
    estimator: Estimator = entry.load()(entry.settings(config), Common.of(config))
    return estimator


def settings_models(
    registry: Mapping[str, Entry] = ESTIMATORS,
) -> dict[str, type[EstimatorSettings]]:
    """Each registered estimator's settings model, by name: what :mod:`augbot.config` gathers
    into ``[estimators]``. Imports every estimator's module (each imports only what it needs)."""
    models: dict[str, type[EstimatorSettings]] = {}
    for name, entry in registry.items():
        if entry.section != f"estimators.{name}":
            raise ConfigError(f"estimator {name!r}: its section must be estimators.{name}")
        model = getattr(entry.load(), "settings_model", None)
        if not (isinstance(model, type) and issubclass(model, EstimatorSettings)):
            raise ConfigError(
                f"estimator {name!r} ({entry.target}) has no settings_model (an EstimatorSettings)"
            )
        models[name] = model
    return models
