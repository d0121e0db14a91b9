"""What the runtime knows of a part: a registry line, and the run it is built for.

Every source, estimator and sink is found through a registry of :class:`Entry` lines (python-can's
``BACKENDS``): a name, the ``module:Class`` that implements it, the config section it is given and
the modes it runs in. A class is imported only when its entry is used, so ``--mode sim`` never
imports pyserial or gpiozero; an import that fails names the extra to install.

A part is built from its own config section and a :class:`RunContext`: the few values a run shares
(mode, robot and tag, control points, the command line's options) and the hardware parts share.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal, Self, TypeVar

from augbot.core.clock import MessageClock, now_ns
from augbot.core.settings import BaseConfig
from augbot.errors import ConfigError

Mode = Literal["sim", "robot", "replay"]
ALL_MODES: Final = frozenset({"sim", "robot", "replay"})
ROBOT: Final = frozenset({"robot"})

T = TypeVar("T")


class Part(ABC):
    """What sources and sinks share: an async context manager whose close is idempotent, a node
    label, and counters for diagnostics."""

    #: The node's name after its role (default: its registry name).
    label: str = ""

    @property
    def counters(self) -> Mapping[str, int]:
        """What it did so far, by name (lines, frames, published, dropped...)."""
        return {}

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    @abstractmethod
    async def aclose(self) -> None:
        """Stop, flush and release what it holds. Idempotent."""


@dataclass(frozen=True, slots=True)
class Entry:
    """One registry line."""

    #: ``module:Class``, imported on first use.
    target: str
    #: Dotted path of the part's own config section (``uwb``, ``estimators.ekf``); None: none.
    section: str | None = None
    #: The modes whose runs include it.
    modes: frozenset[str] = ALL_MODES
    #: The pip extra that brings what the module imports, named when the import fails.
    extra: str | None = None
    #: Dotted path of a config value the part needs (non-empty) to run at all, whatever its own
    #: section says (``body.lever_arms`` for the estimator of a body's several tags).
    needs: str | None = None

    def load(self) -> type[Any]:
        """The class, imported now; a missing dependency is a :class:`ConfigError`."""
        module_name, _, class_name = self.target.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            hint = f"pip install 'augbot[{self.extra}]'" if self.extra else "pip install augbot"
            raise ConfigError(f"{self.target} cannot be imported ({exc}); {hint}") from exc
        kind: type[Any] = getattr(module, class_name)
        return kind

    def settings(self, config: BaseConfig) -> Any:
        """The part's config section (None for a part without one)."""
        return _at(config, self.section) if self.section else None

    def possible(self, config: BaseConfig) -> bool:
        """Whether ``config`` gives the part what it :attr:`needs`."""
        return self.needs is None or bool(_at(config, self.needs))


def _at(config: BaseConfig, path: str) -> Any:
    node: Any = config
    for key in path.split("."):
        node = getattr(node, key)
    return node


def lookup(registry: Mapping[str, Entry], name: str, role: str) -> Entry:
    """The entry called ``name``; a :class:`ConfigError` listing the known ones otherwise."""
    try:
        return registry[name]
    except KeyError:
        known = ", ".join(registry)
        raise ConfigError(f"unknown {role} {name!r}; known: {known}") from None


@dataclass
class Options:
    """What the command line asked for, beyond the config."""

    mode: Mode
    record: Path | None = None
    #: A second recording with the sensor topics only (the original's second bag).
    record_sensors: Path | None = None
    duration_s: float | None = None
    speed: float = 1.0
    seed: int = 0
    replay: Path | None = None
    progress: bool = True
    #: gpiozero pin factory for the AlphaBot2 (None: gpiozero's default, the real pins).
    pin_factory: Any = None
    #: SIGINT/SIGTERM stop the run cleanly, exit 0 (a command's own run). False for one replay
    #: of many (a study's case, ``replay --out-dir``): the signal interrupts it, and the part
    #: written is not taken for the whole.
    stop_on_signals: bool = True


@dataclass
class RunContext:
    """What one run gives its parts besides their own config section."""

    options: Options
    robot_id: str
    tag_id: str
    tag_height_m: float
    #: Control points by name, in their configured order (x, y).
    control_points: Mapping[str, tuple[float, float]]
    #: The whole configuration: only the simulator (its world is the whole scenario) and the
    #: recorder (which stores it as provenance) read it.
    config: BaseConfig
    #: Closed after every node has finished (hardware left safe: the motors off).
    closers: list[Callable[[], None]] = field(default_factory=list)
    #: The run's time, for what arrives from outside (an MQTT layout, a viewer's setting): live
    #: time on the robot; the messages' time in sim and replay (the sources advance it).
    clock: Callable[[], int] = now_ns
    _shared: dict[str, Any] = field(default_factory=dict)

    @property
    def mode(self) -> Mode:
        """``sim``, ``robot`` or ``replay``."""
        return self.options.mode

    @property
    def live(self) -> bool:
        """True on real devices: queues drop the oldest rather than stall a sensor."""
        return self.options.mode == "robot"

    @classmethod
    def of(cls, config: BaseConfig, options: Options) -> RunContext:
        """The context of a run of ``config`` as ``options`` ask."""
        return cls(
            options,
            config.robot_id,
            config.tag.id,
            config.tag.height_m,
            config.control_point_positions(),
            config,
            clock=now_ns if options.mode == "robot" else MessageClock(),
        )

    @property
    def message_clock(self) -> MessageClock | None:
        """The clock its sources advance (None on the robot, whose time is live)."""
        return self.clock if isinstance(self.clock, MessageClock) else None

    def shared(self, key: str, factory: Callable[[], T], close: Callable[[T], None]) -> T:
        """One object for every part that asks for ``key`` (the robot's hardware, say)."""
        if key not in self._shared:
            made = self._shared[key] = factory()
            self.closers.append(lambda: close(made))
        result: T = self._shared[key]
        return result
