"""Foxglove well-known schemas, so that a recording opens in Foxglove's 3D panel with no set-up.

The records here carry the field names Foxglove documents for ``foxglove.PoseInFrame``,
``foxglove.SceneUpdate`` and ``foxglove.FrameTransform`` (JSON encoding), and their JSON Schemas
are generated from these definitions like augbot's own (a test holds their fields to the
SDK's). :class:`FoxgloveView` derives them from augbot's messages, for the recorder and the live
view alike: the room as a scene (anchors, control points, walls, tables, the taped track), each
estimator's and the ground truth's pose, each estimator's trail and covariance ellipse, the
latest ranges as circles, each estimate's error against ground truth, and the ``world`` →
``room`` transform they hang from.
"""

from __future__ import annotations

import bisect
import importlib
import json
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

from augbot import messages
from augbot.errors import ConfigError
from augbot.messages import MAX_TRUTH_GAP_NS, AnchorConfig, Estimate, GroundTruth, UwbFrame
from augbot.topics import ANCHOR_CONFIG

if TYPE_CHECKING:
    from augbot.core.settings import BaseConfig

FRAME = "room"
ROOT_FRAME = "world"
ANCHORS_TOPIC = "/foxglove/anchors"
POSE_PREFIX = "/foxglove/pose/"
TRANSFORM_TOPIC = "/foxglove/tf"
ROOM_TOPIC = "/foxglove/room"
RANGES_TOPIC = "/foxglove/ranges"
SCENE_PREFIX = "/foxglove/estimate/"
ERROR_PREFIX = "/foxglove/error/"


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
#: An estimate's heading, drawn from its position: shaft length and diameter, head length and
#: diameter (m).
HEADING_ARROW = (0.3, 0.03, 0.1, 0.08)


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
class ArrowPrimitive:
    """foxglove.ArrowPrimitive: along the pose's +x."""

    pose: Pose
    shaft_length: float
    shaft_diameter: float
    head_length: float
    head_diameter: float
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
class Point3:
    """foxglove.Point3."""

    x: float
    y: float
    z: float


@dataclass(frozen=True, slots=True)
class LinePrimitive:
    """foxglove.LinePrimitive: ``type`` 0 a strip, 1 a loop, 2 a list of segments."""

    type: int
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: tuple[Point3, ...]
    color: Color
    colors: tuple[Color, ...] = ()
    indices: tuple[int, ...] = ()


@dataclass(frozen=True, slots=True)
class TriangleListPrimitive:
    """foxglove.TriangleListPrimitive: every three points a triangle."""

    pose: Pose
    points: tuple[Point3, ...]
    color: Color
    colors: tuple[Color, ...] = ()
    indices: tuple[int, ...] = ()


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
    arrows: tuple[ArrowPrimitive, ...] = ()
    cubes: tuple[CubePrimitive, ...] = ()
    spheres: tuple[SpherePrimitive, ...] = ()
    cylinders: tuple[dict[str, Any], ...] = ()
    lines: tuple[LinePrimitive, ...] = ()
    triangles: tuple[TriangleListPrimitive, ...] = ()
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


@dataclass(frozen=True, slots=True)
class EstimateError:
    """An estimate's planar distance from the ground truth at its stamp (for a plot)."""

    SCHEMA: ClassVar[str] = "augbot.foxglove.EstimateError"
    timestamp: Time
    tag_id: str
    error_m: float


ANCHOR_COLOR = Color(1.0, 0.55, 0.0, 1.0)
POINT_COLOR = Color(0.2, 0.6, 1.0, 0.8)
TEXT_COLOR = Color(1.0, 1.0, 1.0, 1.0)
WALL_COLOR = Color(0.55, 0.55, 0.55, 1.0)
TABLE_COLOR = Color(0.55, 0.55, 0.6, 0.6)
OPEN_COLOR = Color(0.7, 0.6, 0.4, 0.35)  # an obstacle the signal passes (cardboard)
TRACK_COLOR = Color(0.1, 0.1, 0.1, 0.8)
RANGE_COLOR = Color(1.0, 0.55, 0.0, 0.7)

#: Each estimator's colour in the scene; one not named here gets one of them by its name.
PALETTE: dict[str, Color] = {
    "ekf": Color(0.12, 0.47, 0.71, 1.0),
    "ekf_smoothed": Color(0.17, 0.63, 0.17, 1.0),
    "least_squares": Color(0.84, 0.15, 0.16, 1.0),
    "least_squares_ma": Color(1.0, 0.5, 0.05, 1.0),
    "decawave": Color(0.58, 0.4, 0.74, 1.0),
    "dead_reckoning": Color(0.55, 0.34, 0.29, 1.0),
    "dead_reckoning_sp": Color(0.89, 0.47, 0.76, 1.0),
    "dead_reckoning_acc": Color(0.5, 0.5, 0.5, 1.0),
    "ground_truth": Color(1.0, 1.0, 1.0, 1.0),
}

#: The 2D Gaussian's ellipse drawn around each estimate holds 95 % of it: k² = χ²₂(0.95).
ELLIPSE_K = math.sqrt(5.991464547107979)
#: Points on each range circle.
CIRCLE_POINTS = 24
_CIRCLE = tuple(
    (math.cos(2 * math.pi * k / CIRCLE_POINTS), math.sin(2 * math.pi * k / CIRCLE_POINTS))
    for k in range(CIRCLE_POINTS)
)


def color_of(name: str) -> Color:
    """The scene colour of estimator ``name``."""
    known = PALETTE.get(name)
    if known is not None:
        return known
    colors = list(PALETTE.values())[:-1]
    return colors[sum(name.encode()) % len(colors)]


_SHOWN = frozenset({Estimate, GroundTruth, AnchorConfig, UwbFrame})
_NOTHING: list[tuple[str, Any, int]] = []
ORIGIN = Pose(Vector3(0.0, 0.0, 0.0), IDENTITY)


def _range_templates() -> tuple[tuple[str, str], tuple[str, str, str, str]]:
    """The JSON of a range circle around its points, and of the ranges' entity around its
    time, its id and its circles: cut from the records' own encoding."""
    line = messages.encode(LinePrimitive(1, ORIGIN, 0.02, False, (), RANGE_COLOR)).decode()
    before, points, after = line.partition('"points":[]')
    assert points, line
    update = SceneUpdate((), (SceneEntity(Time(0, 0), FRAME, "@", lines=()),))
    text = messages.encode(update).decode()
    head, time, rest = text.partition('{"sec":0,"nsec":0}')
    mid, ident, rest = rest.partition('"@"')
    pre, lines, tail = rest.partition('"lines":[]')
    assert time, text
    assert ident, text
    assert lines, text
    return (before + '"points":[', "]" + after), (head, mid, pre + '"lines":[', "]" + tail)


_RANGE_LINE, _RANGES_ENTITY = _range_templates()


@dataclass(frozen=True, slots=True)
class Room:
    """What the scene shows besides the data, from a run's config: the control points, the
    walls and tables, the taped track, and the tag's height (the range circles are cut there)."""

    control_points: tuple[tuple[str, tuple[float, float]], ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    track: tuple[tuple[float, float], ...] = ()
    tag_height_m: float = 0.0
    #: Ground truth kept this long to score late estimates against (ns): the smoother's lag,
    #: and the estimators' lag behind the simulator at full speed (their queues, a minute).
    truth_window_ns: int = 70_000_000_000

    @classmethod
    def of(cls, config: BaseConfig) -> Room:
        """The room of ``config``."""
        sections = config.estimators.sections().values()
        held_back_s = max((section.held_back_s for section in sections), default=0.0)
        obstacles = tuple(
            Obstacle(o.name, tuple(o.points), o.blocks_uwb, o.thickness_m)
            for o in config.sim.obstacles
        )
        return cls(
            tuple(config.control_point_positions().items()),
            obstacles,
            tuple(config.sim.track.points),
            config.tag.height_m,
            round((held_back_s + 60.0) * 1e9),
        )


class Obstacle(NamedTuple):
    """A wall, table or box as the scene draws it (``sim.obstacles``' fields, no more: the
    recorder's own process draws it without importing the config)."""

    name: str
    points: tuple[tuple[float, float], ...]
    blocks_uwb: bool
    thickness_m: float


@dataclass(slots=True)
class _Trail:
    """One estimator's recent positions for one tag, and when it was last drawn."""

    points: deque[Point3]
    next_ns: int = -(2**63)


class FoxgloveView:
    """Turns augbot messages into Foxglove records: ``(topic, record, stamp_ns)``.

    The scene, on its own topics: the ``world`` → ``room`` frame (:data:`TRANSFORM_TOPIC`); the
    anchors and control points, again on each new layout (:data:`ANCHORS_TOPIC`); the walls,
    tables and taped track, once (:data:`ROOM_TOPIC`); each estimator's pose, and ground
    truth's at ``ground_truth_hz`` (:data:`POSE_PREFIX`); at ``scene_hz``, each estimator's
    trail over the last ``trail_s`` and its 95 % covariance ellipse (:data:`SCENE_PREFIX`) and
    each tag's latest ranges as circles around their anchors (:data:`RANGES_TOPIC`); and with
    ground truth, each estimate's error (:data:`ERROR_PREFIX`), for a plot. Rates are of
    message time, so a simulation's records are the same however fast it runs.
    """

    def __init__(
        self,
        room: Room,
        ground_truth_hz: float,
        scene_hz: float = 2.0,
        trail_s: float = 5.0,
    ) -> None:
        self.room = room
        self._truth_period_ns = round(1e9 / ground_truth_hz)
        self._scene_period_ns = round(1e9 / scene_hz)
        self._trail_len = max(2, math.ceil(trail_s * scene_hz) + 1)
        self._next_truth_ns: dict[str, int] = {}
        self._next_ranges_ns: dict[str, int] = {}
        self._trails: dict[tuple[str, str], _Trail] = {}
        self._truth: dict[str, list[GroundTruth]] = {}
        #: Each tag's truth's stamps, beside it (bisected without a key: at C speed).
        self._truth_ns: dict[str, list[int]] = {}
        #: Each tag's JSON string, and its range circles' entity's id as JSON.
        self._tag_json: dict[str, tuple[str, str]] = {}
        self._started = False

    @classmethod
    def of(cls, config: BaseConfig, ground_truth_hz: float) -> FoxgloveView:
        """The view of a run of ``config`` (its room, and ``viz``'s scene rate and trail)."""
        return cls(Room.of(config), ground_truth_hz, config.viz.scene_hz, config.viz.trail_s)

    def restart(self) -> None:
        """For a new file: its frame transform, room and poses start again."""
        self._started = False
        self._next_truth_ns.clear()
        self._next_ranges_ns.clear()
        for trail in self._trails.values():
            trail.next_ns = -(2**63)

    @property
    def started(self) -> bool:
        """Whether it has drawn the frame and room yet (the first message of a file does)."""
        return self._started

    @staticmethod
    def shows(kind: type[Any]) -> bool:
        """Whether messages of ``kind`` are drawn (the first message of a file always is)."""
        return kind in _SHOWN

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
            room = self._room_scene(stamp)
            if room.entities:
                out.append((ROOM_TOPIC, room, stamp))
        if kind is Estimate:
            self._estimate(message, stamp, out)
        elif kind is UwbFrame:
            due = self._next_ranges_ns.get(message.tag_id, stamp)
            if stamp >= due and message.ranges:
                self._next_ranges_ns[message.tag_id] = stamp + self._scene_period_ns
                out.append((RANGES_TOPIC, self._ranges(message), stamp))
        elif kind is GroundTruth:
            self._keep_truth(message)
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

    def _estimate(self, message: Estimate, stamp: int, out: list[tuple[str, Any, int]]) -> None:
        p = message.position
        yaw = message.yaw_rad
        encoded = pose_json(stamp, p.x, p.y, p.z, 0.0 if yaw is None else yaw)
        if encoded is None:
            return  # nothing finite to draw or score
        name = message.estimator
        out.append((POSE_PREFIX + name, encoded, stamp))
        trail = self._trails.get((name, message.tag_id))
        if trail is None:
            trail = self._trails[name, message.tag_id] = _Trail(deque(maxlen=self._trail_len))
        if stamp >= trail.next_ns:
            trail.next_ns = stamp + self._scene_period_ns
            trail.points.append(Point3(round(p.x, 3), round(p.y, 3), round(p.z, 3)))
            out.append((SCENE_PREFIX + name, self._estimate_scene(message, trail), stamp))
        if self._truth:
            error = self._error(message)
            if error is not None:
                out.append((ERROR_PREFIX + name, error, stamp))

    def _estimate_scene(self, estimate: Estimate, trail: _Trail) -> SceneUpdate:
        t = Time.of(estimate.stamp_ns)
        color = color_of(estimate.estimator)
        lines: tuple[LinePrimitive, ...] = ()
        if len(trail.points) >= 2:
            faded = Color(color.r, color.g, color.b, 0.7)
            lines = (LinePrimitive(0, ORIGIN, 0.03, False, tuple(trail.points), faded),)
        spheres: tuple[SpherePrimitive, ...] = ()
        ellipse = covariance_ellipse(estimate.covariance)
        if ellipse is not None:
            a, b, angle = ellipse
            p = estimate.position
            shade = Color(color.r, color.g, color.b, 0.25)
            pose = Pose(Vector3(p.x, p.y, p.z), Quaternion.yaw(angle))
            spheres = (SpherePrimitive(pose, Vector3(2 * a, 2 * b, 0.01), shade),)
        arrows: tuple[ArrowPrimitive, ...] = ()
        if estimate.yaw_rad is not None and math.isfinite(estimate.yaw_rad):
            p = estimate.position
            pose = Pose(Vector3(p.x, p.y, p.z), Quaternion.yaw(estimate.yaw_rad))
            arrows = (ArrowPrimitive(pose, *HEADING_ARROW, color),)
        entity = SceneEntity(
            t, FRAME, f"{estimate.estimator}/{estimate.tag_id}", lines=lines, spheres=spheres,
            arrows=arrows,
        )  # fmt: skip
        return SceneUpdate((), (entity,))

    def _ranges(self, frame: UwbFrame) -> bytes | SceneUpdate:
        """The frame's ranges, each a circle about its anchor where it meets the tag's height:
        the JSON its :class:`SceneUpdate` encodes to, written out (the records themselves where
        a number would take an exponent, which Python and the records' encoder write apart)."""
        z = _plain(self.room.tag_height_m)
        circles = []
        for x, y, radius in self._circles(frame):
            if z is None or not abs(x) + abs(y) + radius < _PLAIN_MAX:
                return self._ranges_records(frame)
            points = ",".join(  # to the mm: a third of the bytes
                f'{{"x":{round(x + radius * c, 3)!r},"y":{round(y + radius * s, 3)!r},"z":{z}}}'
                for c, s in _CIRCLE
            )
            circles.append(f"{_RANGE_LINE[0]}{points}{_RANGE_LINE[1]}")
        sec, nsec = divmod(max(frame.stamp_ns, 0), 1_000_000_000)
        ident = self._tag(frame.tag_id)[1]
        return EncodedScene(
            f'{_RANGES_ENTITY[0]}{{"sec":{sec},"nsec":{nsec}}}{_RANGES_ENTITY[1]}{ident}'
            f"{_RANGES_ENTITY[2]}{','.join(circles)}{_RANGES_ENTITY[3]}".encode()
        )

    def _ranges_records(self, frame: UwbFrame) -> SceneUpdate:
        """What :meth:`_ranges` writes out, as records."""
        h = self.room.tag_height_m
        circles = tuple(
            LinePrimitive(1, ORIGIN, 0.02, False, tuple(  # to the mm: a third of the bytes
                Point3(round(x + radius * c, 3), round(y + radius * s, 3), h) for c, s in _CIRCLE
            ), RANGE_COLOR)
            for x, y, radius in self._circles(frame)
        )  # fmt: skip
        ident = f"ranges/{frame.tag_id}"
        entity = SceneEntity(Time.of(frame.stamp_ns), FRAME, ident, lines=circles)
        return SceneUpdate((), (entity,))

    def _circles(self, frame: UwbFrame) -> Iterator[tuple[float, float, float]]:
        """Each range's circle where it meets the tag's height, those that are finite: its
        anchor's x and y, and its radius (a numpy float made a float: its repr is not JSON)."""
        h = self.room.tag_height_m
        for r in frame.ranges:
            a = r.position
            dz = a.z - h
            radius = math.sqrt(r.range_m * r.range_m - dz * dz) if r.range_m > abs(dz) else 0.0
            if math.isfinite(radius):
                yield float(a.x), float(a.y), radius

    def _keep_truth(self, truth: GroundTruth) -> None:
        samples = self._truth.get(truth.tag_id)
        if samples is None:
            samples = self._truth[truth.tag_id] = []
            self._truth_ns[truth.tag_id] = []
        stamps = self._truth_ns[truth.tag_id]
        if stamps and truth.stamp_ns < stamps[-1]:
            samples.clear()  # the clock went back: the history is of another time
            stamps.clear()
        samples.append(truth)
        stamps.append(truth.stamp_ns)
        cut = truth.stamp_ns - self.room.truth_window_ns
        if stamps[0] < cut and len(samples) > 64:
            k = bisect.bisect_left(stamps, cut)
            del samples[:k]
            del stamps[:k]

    def _error(self, estimate: Estimate) -> bytes | EstimateError | None:
        """The estimate's planar error against the truth interpolated at its stamp; None when
        the truth does not cover it (outside what is kept, a dropout, another tag)."""
        samples = self._truth.get(estimate.tag_id)
        if not samples:
            return None
        t = estimate.stamp_ns
        k = bisect.bisect_left(self._truth_ns[estimate.tag_id], t)
        if k < len(samples) and samples[k].stamp_ns == t:
            before = after = samples[k]
        elif 0 < k < len(samples):
            before, after = samples[k - 1], samples[k]
        else:
            return None
        span = after.stamp_ns - before.stamp_ns
        if not (before.valid and after.valid) or span > MAX_TRUTH_GAP_NS:
            return None
        w = (t - before.stamp_ns) / span if span else 0.0
        x = before.x + w * (after.x - before.x)
        y = before.y + w * (after.y - before.y)
        p = estimate.position
        error = math.hypot(p.x - x, p.y - y)
        written = _plain(error)
        if written is None:
            return EstimateError(Time.of(t), estimate.tag_id, error)  # an exponent: as records
        sec, nsec = divmod(max(t, 0), 1_000_000_000)
        tag = self._tag(estimate.tag_id)[0]
        return EncodedError(
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"tag_id":{tag},"error_m":{written}}}'
            .encode()
        )  # fmt: skip

    def _tag(self, tag_id: str) -> tuple[str, str]:
        """The tag's id as a JSON string, and its range circles' entity's."""
        known = self._tag_json.get(tag_id)
        if known is None:
            known = self._tag_json[tag_id] = (_string(tag_id), _string(f"ranges/{tag_id}"))
        return known

    def _room_scene(self, stamp: int) -> SceneUpdate:
        t = Time.of(stamp)
        entities = []
        for k, obstacle in enumerate(self.room.obstacles):
            ident = f"obstacle/{k}/{obstacle.name}"
            outline = tuple(Point3(x, y, 0.0) for x, y in obstacle.points)
            if len(outline) == 2:  # a wall given as a segment
                wall = LinePrimitive(0, ORIGIN, obstacle.thickness_m, False, outline, WALL_COLOR)
                entities.append(SceneEntity(t, FRAME, ident, lines=(wall,)))
                continue
            color = TABLE_COLOR if obstacle.blocks_uwb else OPEN_COLOR
            corner = outline[0]  # a convex polygon as a fan of triangles
            fan = tuple(p for i in range(1, len(outline) - 1)
                        for p in (corner, outline[i], outline[i + 1]))  # fmt: skip
            edge = LinePrimitive(1, ORIGIN, 0.02, False, outline, WALL_COLOR)
            entities.append(
                SceneEntity(t, FRAME, ident, lines=(edge,),
                            triangles=(TriangleListPrimitive(ORIGIN, fan, color),))
            )  # fmt: skip
        if self.room.track:
            tape = tuple(Point3(x, y, 0.0) for x, y in self.room.track)
            entities.append(
                SceneEntity(t, FRAME, "track", lines=(LinePrimitive(1, ORIGIN, 0.02, False, tape,
                                                                    TRACK_COLOR),))
            )  # fmt: skip
        return SceneUpdate((SceneEntityDeletion(t, 1, ""),), tuple(entities))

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
            for name, (x, y) in self.room.control_points
        ]
        # a new layout replaces the old one: delete everything first
        return SceneUpdate((SceneEntityDeletion(t, 1, ""),), tuple(entities))


def covariance_ellipse(covariance: tuple[float, ...] | None) -> tuple[float, float, float] | None:
    """The 95 % ellipse of a row-major 3×3 position covariance's x, y block: its semi-axes
    (m) and the angle of the first (rad); None without a finite, positive one."""
    if covariance is None or len(covariance) != 9:
        return None
    xx, xy, yy = covariance[0], covariance[1], covariance[4]
    if not math.isfinite(xx + xy + yy):
        return None
    mean, half = (xx + yy) / 2, math.hypot((xx - yy) / 2, xy)
    major, minor = mean + half, mean - half
    if minor <= 0.0:
        return None
    angle = 0.5 * math.atan2(2 * xy, xx - yy)
    return ELLIPSE_K * math.sqrt(major), ELLIPSE_K * math.sqrt(minor), angle


class EncodedScene(bytes):
    """A ``foxglove.SceneUpdate`` already encoded as JSON (the range circles, drawn often)."""

    SCHEMA: ClassVar[str] = SceneUpdate.SCHEMA
    ENCODES: ClassVar[type[SceneUpdate]] = SceneUpdate


class EncodedError(bytes):
    """An :class:`EstimateError` already encoded as JSON (one for each estimate)."""

    SCHEMA: ClassVar[str] = EstimateError.SCHEMA
    ENCODES: ClassVar[type[EstimateError]] = EstimateError


#: Floats that Python and the records' encoder both write without an exponent, the same.
_PLAIN_MIN, _PLAIN_MAX = 1e-4, 1e15


def _plain(value: float) -> str | None:
    """``value`` as JSON, where it needs no exponent; None where it would."""
    value = float(value)
    return repr(value) if _PLAIN_MIN <= abs(value) < _PLAIN_MAX or value == 0.0 else None


def _string(text: str) -> str:
    """``text`` as a JSON string, as the records' encoder writes it (UTF-8, not escaped)."""
    return json.dumps(text, ensure_ascii=False)


class EncodedPose(bytes):
    """A ``foxglove.PoseInFrame`` already encoded as JSON (the recorder's hot path)."""

    SCHEMA: ClassVar[str] = PoseInFrame.SCHEMA
    ENCODES: ClassVar[type[PoseInFrame]] = PoseInFrame


def sdk_module(name: str, needed_by: str) -> Any:
    """A module of Foxglove's SDK (``foxglove-sdk``, the ``live`` extra), or an error naming
    what needs it and the extra that installs it."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise ConfigError(
            f"{needed_by} needs the Foxglove SDK: pip install 'augbot[live]' "
            "(./install.sh installs it)"
        ) from exc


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
