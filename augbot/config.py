"""Configuration: pydantic models, read from TOML, with ``--set section.key=value`` overrides.

The model defaults are the original AugBot's simulation numbers (``configs/sim.toml`` spells them
out); ``configs/robot.toml`` holds the original robot set-up. Unknown keys and wrong types are
errors that name the file (or the ``--set`` flag), the dotted key and what was expected, so
nothing starts on a bad configuration.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, Self

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from augbot.errors import ConfigError


def _list_to_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


# TOML has arrays, not tuples: take an array of the right length, then check each number strictly.
XY = Annotated[tuple[float, float], BeforeValidator(_list_to_tuple)]
XYZ = Annotated[tuple[float, float, float], BeforeValidator(_list_to_tuple)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class Section(BaseModel):
    """A config table: unknown keys and wrong types are errors; TOML types are taken as given."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class AnchorSpec(Section):
    """A surveyed UWB anchor."""

    id: str
    position: XYZ


class ControlPointSpec(Section):
    """A surveyed control point (the cardboard boxes of the original experiment)."""

    name: str
    position: XY


class TagConfig(Section):
    """The tag carried by the robot."""

    id: str = "tag0"
    #: Height of the tag's antenna above the floor; 2D estimators take it as known.
    height_m: Finite = 0.15


class SimUwbConfig(Section):
    """Simulated UWB ranging."""

    rate_hz: int = Field(default=10, gt=0)
    noise_mean: Finite = 0.0
    noise_std: NonNegative = 0.5


class SimImuConfig(Section):
    """Simulated micro:bit IMU."""

    rate_hz: int = Field(default=50, gt=0)
    heading_noise_std_deg: NonNegative = 4.0
    accel_noise_std: NonNegative = 0.0


class SimConfig(Section):
    """The simulated world: the original's 10 m square, driven at 0.7 m/s for 5 laps."""

    physics_hz: int = Field(default=100, gt=0)
    ground_truth_hz: int = Field(default=50, gt=0)
    speed_m_s: PositiveFloat = 0.7
    turn_rate_rad_s: PositiveFloat = 1.0
    start: XY = (0.0, 0.0)
    #: Corners driven in order from ``start``; the last one closes the lap.
    path: list[XY] = Field(
        default_factory=lambda: [(0.0, -10.0), (-10.0, -10.0), (-10.0, 0.0), (0.0, 0.0)],
        min_length=1,
    )
    laps: int = Field(default=5, ge=1)
    #: Distance at which the robot's IR sensor sees a control point box (10 cm on the AlphaBot2).
    control_point_reach_m: PositiveFloat = 0.1
    uwb: SimUwbConfig = SimUwbConfig()
    imu: SimImuConfig = SimImuConfig()

    @model_validator(mode="after")
    def _rates_divide_physics(self) -> Self:
        for key, rate in (
            ("ground_truth_hz", self.ground_truth_hz),
            ("uwb.rate_hz", self.uwb.rate_hz),
            ("imu.rate_hz", self.imu.rate_hz),
        ):
            if rate > self.physics_hz or self.physics_hz % rate:
                raise ValueError(
                    f"sim.{key}={rate} must divide sim.physics_hz={self.physics_hz} "
                    "(sensors sample on physics steps)"
                )
        return self


class LeastSquaresConfig(Section):
    """Per-epoch multilateration."""

    enabled: bool = True
    #: Range standard deviation assumed for the published covariance.
    range_std_m: PositiveFloat = 0.5
    max_iterations: int = Field(default=20, ge=1)


class EstimatorsConfig(Section):
    """Which estimators run, and their settings."""

    least_squares: LeastSquaresConfig = LeastSquaresConfig()


class BusConfig(Section):
    """Bus queues. Sim and replay block when full (nothing lost); robot mode drops the oldest."""

    queue_size: int = Field(default=4096, ge=1)


class UwbSerialConfig(Section):
    """The DWM1001 tag on USB serial (robot mode)."""

    port: str = "/dev/ttyACM1"
    baud: int = Field(default=115200, gt=0)
    stream: Literal["lec", "les"] = "lec"


class ImuSerialConfig(Section):
    """The micro:bit IMU on USB serial (robot mode)."""

    port: str = "/dev/ttyACM0"
    baud: int = Field(default=115200, gt=0)
    heading_offset_deg: Finite = 10.0


class DriveConfig(Section):
    """The AlphaBot2's line-follow PID (robot mode); gains as in the original."""

    enabled: bool = True
    kp: Finite = 0.6
    ki: Finite = 0.00005
    kd: Finite = 0.0
    max_power: Annotated[float, Field(ge=0, le=100)] = 35.0
    loop_ms: PositiveFloat = 10.0


def _square_control_points() -> list[ControlPointSpec]:
    corners = [
        ("P1", (0.0, -10.0)),
        ("P2", (-10.0, -10.0)),
        ("P3", (-10.0, 0.0)),
        ("P4", (0.0, 0.0)),
    ]
    return [ControlPointSpec(name=name, position=pos) for name, pos in corners]


def _square_anchors() -> list[AnchorSpec]:
    positions = [
        (-1.0, 2.0, 2.0),
        (2.0, -6.0, 2.0),
        (-2.0, -12.0, 2.0),
        (-12.0, -12.0, 2.0),
        (-12.0, -2.0, 2.0),
    ]
    return [AnchorSpec(id=f"A{i}", position=pos) for i, pos in enumerate(positions)]


class Config(Section):
    """The whole configuration of one augbot process."""

    robot_id: str = Field("augbot", pattern=r"^[A-Za-z0-9_-]{1,64}$")
    tag: TagConfig = TagConfig()
    anchors: list[AnchorSpec] = Field(default_factory=_square_anchors)
    control_points: list[ControlPointSpec] = Field(default_factory=_square_control_points)
    sim: SimConfig = SimConfig()
    estimators: EstimatorsConfig = EstimatorsConfig()
    bus: BusConfig = BusConfig()
    uwb: UwbSerialConfig = UwbSerialConfig()
    imu: ImuSerialConfig = ImuSerialConfig()
    drive: DriveConfig = DriveConfig()

    @model_validator(mode="after")
    def _unique_names(self) -> Self:
        for key, names in (
            ("anchors", [a.id for a in self.anchors]),
            ("control_points", [c.name for c in self.control_points]),
        ):
            if len(set(names)) != len(names):
                raise ValueError(f"{key}: ids must be unique, got {names}")
        return self


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``section.key=value`` into its key path and a TOML-typed value (bare text = string)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    path = key.split(".")
    if any(not part for part in path):
        raise ConfigError(f"--set {text!r}: empty part in key {key!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"--set {key}: {raw!r} is not a finite number")
    return path, value


def _apply(data: dict[str, Any], path: list[str], value: Any, origin: str) -> None:
    node = data
    for depth, part in enumerate(path[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            where = ".".join(path[: depth + 1])
            raise ConfigError(f"{origin}: {where} is a value, not a section")
        node = child
    node[path[-1]] = value


def _describe(error: Mapping[str, Any]) -> str:
    key = ".".join(str(part) for part in error["loc"]) or "<top level>"
    if error["type"] == "extra_forbidden":
        return f"unknown key {key!r}"
    got = error.get("input")
    shown = "" if isinstance(got, dict) else f" (got {got!r})"
    return f"{key}: {error['msg']}{shown}"


def _validate(data: Mapping[str, Any], origin: str) -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(_describe(e) for e in exc.errors())
        raise ConfigError(f"{origin}: {problems}") from exc


def load_config(path: Path | str | None = None, overrides: Iterable[str] = ()) -> Config:
    """The configuration from ``path`` (built-in defaults when None) with ``overrides`` applied."""
    data: dict[str, Any] = {}
    origin = "built-in defaults"
    if path is not None:
        origin = str(path)
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ConfigError(f"{origin}: no such config file") from exc
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{origin}: cannot read: {exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{origin}: invalid TOML: {exc}") from exc
        _validate(data, origin)
    parsed = [(text, *parse_override(text)) for text in overrides]
    for text, key_path, value in parsed:
        _apply(data, key_path, value, f"--set {text}")
    if not parsed:
        return _validate(data, origin)
    flags = " ".join(f"--set {text}" for text, _, _ in parsed)
    return _validate(data, f"{origin} with {flags}")


def config_keys(model: type[BaseModel] = Config, prefix: str = "") -> Sequence[str]:
    """Every dotted key the configuration accepts (for help text and error hints)."""
    keys: list[str] = []
    for name, field in model.model_fields.items():
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, Section):
            keys.extend(config_keys(annotation, f"{prefix}{name}."))
        else:
            keys.append(prefix + name)
    return keys
