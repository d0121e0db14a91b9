"""The message set: immutable typed records, each stamped with integer nanoseconds.

Records are frozen, slotted dataclasses, so building one on a hot path costs what a tuple costs.
Validation happens at the edges (serial, MQTT, MCAP, config) through :func:`decode`, which checks
types and rejects NaN and infinity; :func:`encode` and :func:`json_schema` come from the same
definitions, so the JSON on the wire, in recordings and in the schemas cannot drift apart.

``stamp_ns`` is always the time the measurement refers to (sensor, simulation or recorded time),
never the time a message was handled: estimators read time only from messages.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, TypeVar

from pydantic import ConfigDict, TypeAdapter, ValidationError

from augbot.errors import AugbotError

# Every record refuses NaN/inf and unknown fields when decoded from outside.
_EDGE = ConfigDict(allow_inf_nan=False, extra="forbid", strict=False)


@dataclass(frozen=True, slots=True)
class Point:
    """A position in the room frame, metres (x east, y north, z up)."""

    x: float
    y: float
    z: float = 0.0

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class Vector3:
    """A 3-vector in the body frame (angular velocity rad/s, acceleration m/s²)."""

    x: float
    y: float
    z: float

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class Quaternion:
    """An orientation as a unit quaternion (x, y, z, w), as in ``sensor_msgs/Imu``."""

    x: float
    y: float
    z: float
    w: float

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class AnchorRange:
    """One anchor's range to the tag, with where the tag believes that anchor is."""

    anchor_id: str
    position: Point
    range_m: float
    quality: int | None = None

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class FirmwareEstimate:
    """The DWM1001 firmware's own position solution for one epoch.

    ``quality`` is the firmware's quality factor, 0..100; None when the line carried none (some
    firmware versions print ``POS,x,y,z`` alone).
    """

    position: Point
    quality: int | None
    valid: bool
    le_us: int | None = None

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class UwbFrame:
    """One UWB epoch of one tag: every range it measured and the firmware's estimate, if any."""

    stamp_ns: int
    tag_id: str
    ranges: tuple[AnchorRange, ...]
    firmware: FirmwareEstimate | None = None

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU sample of the unit carried with ``tag_id`` (orientation from the compass heading)."""

    stamp_ns: int
    tag_id: str
    orientation: Quaternion
    angular_velocity: Vector3
    linear_acceleration: Vector3

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class SyncPoint:
    """The tag passed a surveyed control point; ``since_previous_s`` is None for the first one."""

    stamp_ns: int
    tag_id: str
    index: int
    name: str
    since_previous_s: float | None = None

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class Anchor:
    """A UWB anchor: its id and surveyed position."""

    anchor_id: str
    position: Point

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class AnchorConfig:
    """The complete set of anchors in the room, replacing any earlier set."""

    stamp_ns: int
    anchors: tuple[Anchor, ...]

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class Estimate:
    """A position estimate for one tag from one estimator.

    ``stamp_ns`` is the stamp of the input message the estimate answers. ``covariance`` is the
    row-major 3×3 position covariance (m²) when the estimator has one. ``yaw_rad`` is set by
    estimators that track heading. ``anchors``, ``gdop``, ``z_from_prior`` and
    ``model_probabilities`` say what the estimate rests on.
    """

    stamp_ns: int
    tag_id: str
    estimator: str
    position: Point
    covariance: tuple[float, ...] | None = None
    yaw_rad: float | None = None
    #: The anchors whose ranges the estimate used (after gates and checks); () when it used none
    #: or cannot say.
    anchors: tuple[str, ...] = ()
    #: Their geometry at the estimate: the dilution of precision ``sqrt(trace((HᵀH)⁻¹))`` (HDOP
    #: in 2D, PDOP in 3D; 1 is ideal, above about 5 poor); None when not computed.
    gdop: float | None = None
    #: The row-major 3×3 covariance of (x, y, yaw) (m², m·rad, rad²) from an estimator that
    #: tracks heading with its uncertainty (``rigid_body``); None otherwise.
    pose_covariance: tuple[float, ...] | None = None
    #: True when the estimate's z is the tag-height prior (``tag.height_m``), not measured: a 2D
    #: estimate, or a 3D one whose anchors could not tell its height.
    z_from_prior: bool = False
    #: The multiple-model EKF's (``motion_model = "auto"``) probability of each motion model at
    #: this estimate, by model name; None from every other estimator.
    model_probabilities: dict[str, float] | None = None

    __pydantic_config__ = _EDGE


#: Ground truth is interpolated between two valid samples at most this far apart; an estimate in
#: a longer gap (a motion-capture dropout) is not scored.
MAX_TRUTH_GAP_NS: Final = 500_000_000


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """The true planar pose of ``tag_id`` (the simulator's, or an imported motion capture's).

    ``valid`` is False for a sample the reference could not give (a motion-capture dropout): it
    is kept, so that nothing is interpolated across it, and nothing is scored against it.
    """

    stamp_ns: int
    tag_id: str
    x: float
    y: float
    yaw_rad: float
    valid: bool = True
    #: The tag's height (m) when the reference knows it (a simulated drone); None: not given.
    z: float | None = None

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class VelocityCommand:
    """A body velocity command, as the original's ``geometry_msgs/Twist``."""

    stamp_ns: int
    linear_m_s: float
    angular_rad_s: float

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class Counter:
    """One named count inside a :class:`Diagnostics` record."""

    name: str
    value: int

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class Diagnostics:
    """A component's health: its counters (rejected lines, dropped messages, ...) and a note."""

    stamp_ns: int
    component: str
    level: str
    message: str
    counters: tuple[Counter, ...] = ()

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class Setting:
    """One config key and its new value (``estimators.ekf.gate_sigma``, 4.0)."""

    key: str
    value: float

    __pydantic_config__ = _EDGE


@dataclass(frozen=True, slots=True)
class EstimatorSettings:
    """Estimator settings changed while running, validated as a config file is.

    On ``/estimator_config/set`` a request (from the live view; ``estimator`` empty): each
    estimator takes the keys of its own section, keeping its state. On ``/estimator_config``
    what one ``estimator`` took, after its input stamped ``stamp_ns``: recorded, and replayed
    at the same point, so a replay reproduces the run.
    """

    stamp_ns: int
    settings: tuple[Setting, ...]
    estimator: str = ""

    __pydantic_config__ = _EDGE


Message = (
    UwbFrame
    | ImuSample
    | SyncPoint
    | AnchorConfig
    | Estimate
    | GroundTruth
    | VelocityCommand
    | Diagnostics
    | EstimatorSettings
)

#: Every top-level record type, in the order the schemas are documented.
MESSAGE_TYPES: Final[tuple[type[Any], ...]] = (
    UwbFrame,
    ImuSample,
    SyncPoint,
    AnchorConfig,
    Estimate,
    GroundTruth,
    VelocityCommand,
    Diagnostics,
    EstimatorSettings,
)

SCHEMA_PREFIX: Final = "augbot."

M = TypeVar("M")


class DecodeError(AugbotError, ValueError):
    """A payload is not valid JSON for the message type it was read as."""


_adapters: dict[type[Any], TypeAdapter[Any]] = {}


def _adapter(kind: type[M]) -> TypeAdapter[M]:
    adapter = _adapters.get(kind)
    if adapter is None:
        adapter = _adapters[kind] = TypeAdapter(kind)
    return adapter


def encode(message: Any) -> bytes:
    """The message as compact JSON bytes (floats written so that they read back exactly)."""
    return _adapter(type(message)).dump_json(message)


def encoder(kind: type[Any]) -> Callable[[Any], bytes]:
    """:func:`encode` for one record type, with the look-ups done once (for hot loops)."""
    to_json: Callable[[Any], bytes] = _adapter(kind).serializer.to_json
    return to_json


def decode(kind: type[M], payload: bytes | str) -> M:
    """Parse and validate ``payload`` as a ``kind``; raise :class:`DecodeError` naming the field."""
    return decoder(kind)(payload)


def decoder(kind: type[M]) -> Callable[[bytes | str], M]:
    """:func:`decode` for one record type, with the look-ups done once (for a recording's
    reader, which decodes every message of a channel with it)."""
    validate: Callable[[bytes | str], M] = _adapter(kind).validator.validate_json

    def decode_one(payload: bytes | str) -> M:
        try:
            return validate(payload)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(part) for part in first["loc"]) or "<root>"
            raise DecodeError(f"{kind.__name__}.{where}: {first['msg']}") from exc

    return decode_one


def schema_name(kind: type[Any]) -> str:
    """The schema name a record type is stored under in recordings (``augbot.UwbFrame``).

    A type with a ``SCHEMA`` class attribute (the Foxglove records) is stored under that name.
    """
    own: str | None = getattr(kind, "SCHEMA", None)
    return own if own is not None else SCHEMA_PREFIX + kind.__name__


def json_schema(kind: type[Any]) -> dict[str, Any]:
    """The JSON Schema of a record type, generated from its definition.

    A pre-encoded record (a ``bytes`` subclass with ``ENCODES``) has the schema of the record
    type it encodes.
    """
    kind = getattr(kind, "ENCODES", kind)
    schema = _adapter(kind).json_schema()
    schema["title"] = schema_name(kind)
    return schema


def json_schema_bytes(kind: type[Any]) -> bytes:
    """:func:`json_schema` as canonical UTF-8 JSON bytes, as stored in MCAP schema records."""
    return json.dumps(json_schema(kind), sort_keys=True, separators=(",", ":")).encode()


def type_for_schema(name: str) -> type[Any] | None:
    """The record type stored under schema ``name``, or None for a schema augbot does not own."""
    for kind in MESSAGE_TYPES:
        if schema_name(kind) == name:
            return kind
    return None
