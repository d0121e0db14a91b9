"""Foxglove well-known schemas, so that a recording opens in Foxglove's 3D panel with no set-up.

The records here carry the field names Foxglove documents for ``foxglove.PoseInFrame``,
``foxglove.SceneUpdate`` and ``foxglove.FrameTransform`` (JSON encoding), and their JSON Schemas
are generated from these definitions like augbot's own. :class:`FoxgloveView` derives them from
augbot's messages as the recorder writes: the anchors and control points as a scene, each
estimator's and the ground truth's pose, and the ``world`` → ``room`` transform they hang from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

from augbot.messages import AnchorConfig, Estimate, GroundTruth
from augbot.topics import ANCHOR_CONFIG

FRAME = "room"
ROOT_FRAME = "world"
ANCHORS_TOPIC = "/foxglove/anchors"
POSE_PREFIX = "/foxglove/pose/"
TRANSFORM_TOPIC = "/foxglove/tf"


@dataclass(frozen=True, slots=True)
class Time:
    """Seconds and nanoseconds."""

    sec: int
    nsec: int

    @classmethod
    def of(cls, stamp_ns: int) -> Time:
        """The time of a nanosecond stamp."""
        sec, nsec = divmod(max(stamp_ns, 0), 1_000_000_000)
        return cls(sec, nsec)


@dataclass(frozen=True, slots=True)
class Vector3:
    """foxglove.Vector3."""

    x: float
    y: float
    z: float


@dataclass(frozen=True, slots=True)
class Quaternion:
    """foxglove.Quaternion."""

    x: float
    y: float
    z: float
    w: float

    @classmethod
    def yaw(cls, angle: float) -> Quaternion:
        """A rotation about +z."""
        return cls(0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2))


IDENTITY = Quaternion(0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True, slots=True)
class Pose:
    """foxglove.Pose."""

    position: Vector3
    orientation: Quaternion


@dataclass(frozen=True, slots=True)
class Color:
    """foxglove.Color, components 0..1."""

    r: float
    g: float
    b: float
    a: float


@dataclass(frozen=True, slots=True)
class PoseInFrame:
    """foxglove.PoseInFrame: a timestamped pose in a named frame."""

    SCHEMA: ClassVar[str] = "foxglove.PoseInFrame"
    timestamp: Time
    frame_id: str
    pose: Pose


@dataclass(frozen=True, slots=True)
class FrameTransform:
    """foxglove.FrameTransform: where a child frame sits in its parent."""

    SCHEMA: ClassVar[str] = "foxglove.FrameTransform"
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


@dataclass(frozen=True, slots=True)
class SpherePrimitive:
    """foxglove.SpherePrimitive."""

    pose: Pose
    size: Vector3
    color: Color


@dataclass(frozen=True, slots=True)
class CubePrimitive:
    """foxglove.CubePrimitive."""

    pose: Pose
    size: Vector3
    color: Color


@dataclass(frozen=True, slots=True)
class TextPrimitive:
    """foxglove.TextPrimitive."""

    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


@dataclass(frozen=True, slots=True)
class Duration:
    """A span of seconds and nanoseconds; zero means forever."""

    sec: int = 0
    nsec: int = 0


@dataclass(frozen=True, slots=True)
class SceneEntity:
    """foxglove.SceneEntity: one visual element built from primitives."""

    timestamp: Time
    frame_id: str
    id: str
    lifetime: Duration = Duration()
    frame_locked: bool = False
    metadata: tuple[dict[str, str], ...] = ()
    arrows: tuple[dict[str, Any], ...] = ()
    cubes: tuple[CubePrimitive, ...] = ()
    spheres: tuple[SpherePrimitive, ...] = ()
    cylinders: tuple[dict[str, Any], ...] = ()
    lines: tuple[dict[str, Any], ...] = ()
    triangles: tuple[dict[str, Any], ...] = ()
    texts: tuple[TextPrimitive, ...] = ()
    models: tuple[dict[str, Any], ...] = ()


@dataclass(frozen=True, slots=True)
class SceneEntityDeletion:
    """foxglove.SceneEntityDeletion (type 1: every entity on the topic)."""

    timestamp: Time
    type: int
    id: str


@dataclass(frozen=True, slots=True)
class SceneUpdate:
    """foxglove.SceneUpdate: entities to show and deletions."""

    SCHEMA: ClassVar[str] = "foxglove.SceneUpdate"
    deletions: tuple[SceneEntityDeletion, ...] = ()
    entities: tuple[SceneEntity, ...] = field(default=())


ANCHOR_COLOR = Color(1.0, 0.55, 0.0, 1.0)
POINT_COLOR = Color(0.2, 0.6, 1.0, 0.8)
TEXT_COLOR = Color(1.0, 1.0, 1.0, 1.0)


_SHOWN = frozenset({Estimate, GroundTruth, AnchorConfig})
_NOTHING: list[tuple[str, Any, int]] = []


class FoxgloveView:
    """Turns augbot messages into Foxglove records: ``(topic, record, stamp_ns)``."""

    def __init__(
        self, control_points: list[tuple[str, tuple[float, float]]], ground_truth_hz: float
    ) -> None:
        self.control_points = control_points
        self._truth_period_ns = round(1e9 / ground_truth_hz)
        self._next_truth_ns: dict[str, int] = {}
        self._started = False

    def restart(self) -> None:
        """For a new file: its frame transform and poses start again."""
        self._started = False
        self._next_truth_ns.clear()

    def convert(self, topic: str, message: Any) -> list[tuple[str, Any, int]]:
        """The Foxglove records that show ``message`` (often none)."""
        kind = type(message)
        if self._started and kind not in _SHOWN:
            return _NOTHING
        out: list[tuple[str, Any, int]] = []
        stamp = message.stamp_ns
        if not self._started:
            self._started = True
            transform = FrameTransform(
                Time.of(stamp), ROOT_FRAME, FRAME, Vector3(0.0, 0.0, 0.0), IDENTITY
            )
            out.append((TRANSFORM_TOPIC, transform, stamp))
        if kind is Estimate:
            p = message.position
            yaw = message.yaw_rad
            encoded = pose_json(stamp, p.x, p.y, p.z, 0.0 if yaw is None else yaw)
            if encoded is not None:
                out.append((POSE_PREFIX + message.estimator, encoded, stamp))
        elif kind is GroundTruth:
            due = self._next_truth_ns.get(message.tag_id, stamp)
            if stamp >= due:
                period = self._truth_period_ns
                self._next_truth_ns[message.tag_id] = stamp - stamp % period + period
                z = 0.0 if message.z is None else message.z
                encoded = pose_json(stamp, message.x, message.y, z, message.yaw_rad)
                if encoded is not None:
                    out.append((POSE_PREFIX + "ground_truth", encoded, stamp))
        elif isinstance(message, AnchorConfig) and topic == ANCHOR_CONFIG.name:
            out.append((ANCHORS_TOPIC, self._scene(message), stamp))
        return out

    def _scene(self, layout: AnchorConfig) -> SceneUpdate:
        t = Time.of(layout.stamp_ns)
        entities = [
            SceneEntity(
                t,
                FRAME,
                f"anchor/{a.anchor_id}",
                spheres=(
                    SpherePrimitive(
                        Pose(Vector3(a.position.x, a.position.y, a.position.z), IDENTITY),
                        Vector3(0.25, 0.25, 0.25),
                        ANCHOR_COLOR,
                    ),
                ),
                texts=(_label(a.position.x, a.position.y, a.position.z + 0.3, a.anchor_id),),
            )
            for a in layout.anchors
        ]
        entities += [
            SceneEntity(
                t,
                FRAME,
                f"control_point/{name}",
                cubes=(
                    CubePrimitive(
                        Pose(Vector3(x, y, 0.05), IDENTITY), Vector3(0.1, 0.1, 0.1), POINT_COLOR
                    ),
                ),
                texts=(_label(x, y, 0.3, name),),
            )
            for name, (x, y) in self.control_points
        ]
        # a new layout replaces the old one: delete everything first
        return SceneUpdate((SceneEntityDeletion(t, 1, ""),), tuple(entities))


class EncodedPose(bytes):
    """A ``foxglove.PoseInFrame`` already encoded as JSON (the recorder's hot path)."""

    SCHEMA: ClassVar[str] = PoseInFrame.SCHEMA
    ENCODES: ClassVar[type[PoseInFrame]] = PoseInFrame


def pose_json(stamp: int, x: float, y: float, z: float, yaw: float) -> EncodedPose | None:
    """The JSON of a :class:`PoseInFrame` in the room frame, without building the records:
    the same bytes the records would encode to. None for a pose that is not finite."""
    if not math.isfinite(x + y + z + yaw):  # any inf or nan (or an overflow: no pose to draw)
        return None
    sec, nsec = divmod(max(stamp, 0), 1_000_000_000)
    half = yaw / 2
    return EncodedPose(
        (
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":"{FRAME}","pose":'
            f'{{"position":{{"x":{float(x)!r},"y":{float(y)!r},"z":{float(z)!r}}},'
            f'"orientation":{{"x":0.0,"y":0.0,"z":{math.sin(half)!r},"w":{math.cos(half)!r}}}}}}}'
        ).encode()
    )


def _label(x: float, y: float, z: float, text: str) -> TextPrimitive:
    return TextPrimitive(Pose(Vector3(x, y, z), IDENTITY), True, 14.0, True, TEXT_COLOR, text)
