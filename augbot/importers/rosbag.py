"""``augbot import-bag`` (and its old name ``import-rosbag``): ROS 1 bags and ROS 2 bags (sqlite3
or MCAP storage), read through ``rosbags``, as augbot recordings.

What is read, by message type (any topic name):

* The original AugBot's own (package ``Augbot``)::

      position:   float64 x, y, z
      anchor:     float64 timestamp, string ID, position position, float64 range
      estimate:   float64 timestamp, int32 le_us, int32 accuracy, bool valid, position position
      tagFull:    float64 timestamp, anchor[] anchors, uint8 nAnchors, estimate estimate
      synchPoint: float64 timestamp, float64 diff   (diff: milliseconds since the previous point)

  ``tagFull`` becomes ``/uwb`` (tag ``tag.id``), ``synchPoint`` ``/sync_point`` (passes taken to
  follow the configured control points in order), every ``position`` topic
  ``/estimate/<topic name>``. Their ``timestamp`` is ``std::time(nullptr)``, whole seconds, so a
  frame takes the bag's receive time, which is finer.
* Nooploop LinkTrack (package ``nlink_parser``, definitions public): ``LinktrackTagframe0``
  (``dis_arr``: the range to anchor ``A<k>`` in slot k, 0 for none), ``LinktrackNodeframe2`` and
  ``LinktrackNodeframe3`` (each node a range with its id); tags are ``T<id>``. The anchors'
  positions come from ``LinktrackNodeframe1`` (its anchor nodes' ``pos_3d``) when the bag has it,
  else from the map (``[[anchors]]`` or ``anchors_file``).
* ``sensor_msgs/Imu`` to ``/imu``, with its header stamp.
* Ground truth from ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``,
  ``TransformStamped``, ``nav_msgs/Odometry`` or ``tf2_msgs/TFMessage`` (``/tf``, the map's
  ``child_frame``), with z kept: used when the map names its topic, or when the bag has exactly
  one such topic (said at INFO).

A *map* (``--map MAP.toml``, :class:`BagMap`) names what the types cannot: the ground truth's
topic and frame, which IMU topic, tag ids for LinkTrack's numbers, the anchors, and ``.msg``
files for types a ROS 2 bag does not embed. A stamp that is missing, zero or more than a day from
the bag's own time is replaced by the bag's time and counted. Every topic not used is listed with
its type and count; an import that gives no UWB frame, or nothing from a topic the map names, is
a :class:`RecordingError` (exit 2) saying which topics the bag has.

Needs the ``rosbags`` library, the ``rosbag`` extra (``pip install 'augbot[rosbag]'``).
"""

from __future__ import annotations

import importlib
import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pydantic import Field

from augbot.config import Config
from augbot.core.settings import AnchorSpec, ControlPointSpec, Id, Section
from augbot.errors import AugbotError, ConfigError, RecordingError
from augbot.geometry.angles import wrap_angle
from augbot.importers import AnchorLayout, import_metadata, load_toml
from augbot.importers.tables import read_anchors_file
from augbot.messages import (
    Anchor,
    AnchorRange,
    Estimate,
    FirmwareEstimate,
    GroundTruth,
    ImuSample,
    Message,
    Point,
    Quaternion,
    SyncPoint,
    UwbFrame,
    Vector3,
)
from augbot.recording import RUN_METADATA, recording_to
from augbot.topics import ANCHOR_CONFIG, GROUND_TRUTH, IMU, SYNC_POINT, UWB, estimate_topic

log = logging.getLogger(__name__)

MSG_DEFINITIONS = {
    "Augbot/msg/position": "float64 x\nfloat64 y\nfloat64 z\n",
    "Augbot/msg/anchor": "float64 timestamp\nstring ID\nposition position\nfloat64 range\n",
    "Augbot/msg/estimate": (
        "float64 timestamp\nint32 le_us\nint32 accuracy\nbool valid\nposition position\n"
    ),
    "Augbot/msg/tagFull": (
        "float64 timestamp\nanchor[] anchors\nuint8 nAnchors\nestimate estimate\n"
    ),
    "Augbot/msg/synchPoint": "float64 timestamp\nfloat64 diff\n",
}
#: nlink_parser's definitions, for bags that do not embed them (a ROS 2 sqlite3 bag); a bag's own
#: definitions win (the package's field names changed over its versions: both are read).
NLINK_DEFINITIONS = {
    "nlink_parser/msg/LinktrackNode1": "uint8 role\nuint8 id\nfloat32[3] pos_3d\n",
    "nlink_parser/msg/LinktrackNode2": (
        "uint8 role\nuint8 id\nfloat32 dis\nfloat32 fp_rssi\nfloat32 rx_rssi\n"
    ),
    "nlink_parser/msg/LinktrackTagframe0": (
        "uint8 role\nuint8 id\nuint32 local_time\nuint32 system_time\nfloat32 voltage\n"
        "float32[3] pos_3d\nfloat32[3] eop_3d\nfloat32[3] vel_3d\nfloat32[8] dis_arr\n"
        "float32[3] angle_3d\nfloat32[4] quaternion\nfloat32[3] imu_gyro_3d\n"
        "float32[3] imu_acc_3d\n"
    ),
    "nlink_parser/msg/LinktrackNodeframe1": (
        "uint8 role\nuint8 id\nuint32 local_time\nuint32 system_time\nfloat32 voltage\n"
        "LinktrackNode1[] nodes\n"
    ),
    "nlink_parser/msg/LinktrackNodeframe2": (
        "uint8 role\nuint8 id\nuint32 local_time\nuint32 system_time\nfloat32 voltage\n"
        "float32[3] pos_3d\nfloat32[3] eop_3d\nfloat32[3] vel_3d\nfloat32[3] angle_3d\n"
        "float32[4] quaternion\nfloat32[3] imu_gyro_3d\nfloat32[3] imu_acc_3d\n"
        "LinktrackNode2[] nodes\n"
    ),
    "nlink_parser/msg/LinktrackNodeframe3": (
        "uint8 role\nuint8 id\nuint32 local_time\nuint32 system_time\nfloat32 voltage\n"
        "LinktrackNode2[] nodes\n"
    ),
}
UWB_TYPE = "Augbot/msg/tagFull"
SYNC_TYPE = "Augbot/msg/synchPoint"
POSITION_TYPE = "Augbot/msg/position"
IMU_TYPE = "sensor_msgs/msg/Imu"
TAGFRAME0 = "nlink_parser/msg/LinktrackTagframe0"
NODEFRAME1 = "nlink_parser/msg/LinktrackNodeframe1"
NODE_RANGES = ("nlink_parser/msg/LinktrackNodeframe2", "nlink_parser/msg/LinktrackNodeframe3")
POSE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
    "nav_msgs/msg/Odometry",
    "tf2_msgs/msg/TFMessage",
)
#: Pose types taken as the ground truth when the bag has one topic of them and the map names
#: none (what motion capture publishes); odometry, ``/tf`` and a pose with covariance (often a
#: localiser's own estimate) are taken only when the map names them.
AUTO_TRUTH_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped")
#: The tag of an IMU sample or a truth sample until every frame is read (then the only tag's).
UNTAGGED = ""
#: How a message that does not decode is counted.
DECODE = "messages that do not decode:"
#: LinkTrack's node role of an anchor.
LINKTRACK_ANCHOR = 1

#: The original room's control points, used when no config is given.
ORIGINAL_CONTROL_POINTS = (
    ("A", (0.0, -1.5)),
    ("B", (0.0, -3.5)),
    ("C", (-4.0, -3.25)),
    ("D", (-4.0, -1.75)),
)


class TopicChoice(Section):
    """A topic the map names, and the tag its data belongs to."""

    topic: str
    #: The tag (or body) its data is; default: the bag's only tag.
    tag: Id | None = None
    #: ``/tf`` only: the child frame that is the tracked body.
    child_frame: str = ""


class BagMap(Section):
    """What a bag's types do not say (``--map MAP.toml``)."""

    ground_truth: TopicChoice | None = None
    imu: TopicChoice | None = None
    #: LinkTrack's tag numbers (as text) → the tag ids to record (default ``T<number>``).
    tags: dict[str, Id] = Field(default_factory=dict)
    anchors: list[AnchorSpec] = Field(default_factory=list)
    #: A YAML, JSON or CSV file of anchors by id (relative to the map).
    anchors_file: str = ""
    #: ``.msg`` files of types the bag does not embed, each named by its path's last three
    #: parts (``nlink_parser/msg/LinktrackTagframe0.msg``), relative to the map.
    msg: list[str] = Field(default_factory=list)


def load_map(path: Path) -> tuple[BagMap, Path]:
    """The map at ``path`` and the folder its files are relative to; a :class:`ConfigError`
    naming the file and the key otherwise."""
    return load_toml(path, BagMap, "bag map"), path.parent


def _rosbags() -> Any:
    try:
        return importlib.import_module("rosbags.typesys")
    except ImportError as exc:
        raise AugbotError(
            "augbot import-bag needs rosbags: pip install 'augbot[rosbag]' (or ./install.sh)"
        ) from exc


def typestore(ros2: bool = False, extra: dict[str, str] | None = None) -> Any:
    """A ROS 1 Noetic (or ROS 2 Humble) typestore that also knows the original's ``Augbot``
    messages, LinkTrack's and ``extra`` (type name → ``.msg`` text)."""
    typesys = _rosbags()
    stores = typesys.Stores
    store = typesys.get_typestore(stores.ROS2_HUMBLE if ros2 else stores.ROS1_NOETIC)
    types: dict[str, Any] = {}
    for name, text in {**MSG_DEFINITIONS, **NLINK_DEFINITIONS, **(extra or {})}.items():
        types.update(typesys.get_types_from_msg(text, name))
    store.register(types)
    return store


def default_config() -> Config:
    """The original robot's set-up: control points A–D, no anchors listed."""
    points = [ControlPointSpec(name=n, position=p) for n, p in ORIGINAL_CONTROL_POINTS]
    return Config(control_points=points, anchors=[])


#: A message stamp this far from the bag's receive time is not trusted (a unit or clock error).
PLAUSIBLE_NS = 86_400 * 10**9
NS_PER_MS = 1_000_000


def _stamp(value: float, unit_ns: int, bag_ns: int, skipped: Counter[str], what: str) -> int:
    """``value`` in units of ``unit_ns`` as nanoseconds; the bag's time when it is implausible."""
    if math.isfinite(value) and value > 0:
        ns = round(value * unit_ns)
        if abs(ns - bag_ns) <= PLAUSIBLE_NS:
            return ns
    skipped[f"{what}: stamp {value!r} unusable, the bag's receive time used"] += 1
    return bag_ns


def _header_ns(message: Any, bag_ns: int, skipped: Counter[str], what: str) -> int:
    header = getattr(message, "header", None)
    if header is None:
        return bag_ns
    stamp = header.stamp
    return _stamp(stamp.sec * 1_000_000_000 + stamp.nanosec, 1, bag_ns, skipped, what)


def _field(message: Any, *names: str) -> Any:
    """The first of ``names`` that ``message`` has (LinkTrack renamed its fields over time)."""
    for name in names:
        if hasattr(message, name):
            return getattr(message, name)
    raise AttributeError(f"none of {', '.join(names)}")


@dataclass
class BagReport:
    """What an import wrote, from which topics, and what it left out."""

    written: Counter[str] = field(default_factory=Counter)
    skipped: Counter[str] = field(default_factory=Counter)
    #: topic → (type, messages): topics read into the recording, and those passed over.
    used: dict[str, tuple[str, int]] = field(default_factory=dict)
    unused: dict[str, tuple[str, int]] = field(default_factory=dict)

    def lines(self) -> list[str]:
        """The import in a few lines."""
        out = [f"{topic}: {count}" for topic, count in sorted(self.written.items())]
        out += [f"read {t} ({kind}): {n} messages" for t, (kind, n) in sorted(self.used.items())]
        out += [f"not used: {t} ({kind}): {n} messages"
                for t, (kind, n) in sorted(self.unused.items())]  # fmt: skip
        out += [f"left out: {n} {reason}" for reason, n in sorted(self.skipped.items())]
        return out


class _Conversion:
    """One bag's messages into augbot's, in the bag's order."""

    def __init__(self, config: Config, mapping: BagMap, anchors: dict[str, Point]) -> None:
        self.config = config
        self.mapping = mapping
        self.anchors = anchors
        self.report = BagReport()
        self.skipped = self.report.skipped
        self.points = [c.name for c in config.control_points]
        self.passes = 0
        self.layout = AnchorLayout()
        self.truth_topic = ""
        self.imu_topic = ""
        self.tags: set[str] = set()

    # -- choosing topics ---------------------------------------------------------------------

    def choose(self, topics: dict[str, str]) -> None:
        """The ground truth's and the IMU's topics: the map's, or the only one of its kind."""
        m = self.mapping
        for choice, kinds, allowed, what in (
            (m.ground_truth, AUTO_TRUTH_TYPES, POSE_TYPES, "ground truth"),
            (m.imu, (IMU_TYPE,), (IMU_TYPE,), "IMU"),
        ):
            if choice is not None:
                if choice.topic not in topics:
                    raise RecordingError(
                        f"the map's {what} topic {choice.topic!r} is not in the bag; its topics: "
                        + _listed(topics)
                    )
                if topics[choice.topic] not in allowed:
                    raise RecordingError(
                        f"the map's {what} topic {choice.topic!r} is a {topics[choice.topic]}, "
                        f"not one of {', '.join(allowed)}"
                    )
                chosen = choice.topic
            else:
                found = [t for t, kind in topics.items() if kind in kinds]
                chosen = found[0] if len(found) == 1 else ""
                if chosen:
                    log.info("bag: %s from %s, its only %s topic", what, chosen, topics[chosen])
                elif found:
                    log.warning("bag: %d possible %s topics (%s); name one in the map to use it",
                                len(found), what, ", ".join(found))  # fmt: skip
            if what == "IMU":
                self.imu_topic = chosen
            else:
                self.truth_topic = chosen

    def tag_of(self, number: int) -> str:
        return self.mapping.tags.get(str(number), f"T{number}")

    # -- converting --------------------------------------------------------------------------

    def convert(
        self, topic: str, kind: str, bag_ns: int, message: Any
    ) -> list[tuple[str, Message]]:
        """The recording's messages for one of the bag's."""
        if kind == UWB_TYPE:
            return self._framed(_augbot_frame(message, bag_ns, self.config.tag.id))
        if kind == TAGFRAME0:
            return self._framed(self._tagframe0(message, bag_ns))
        if kind in NODE_RANGES:
            return self._framed(self._nodeframe(message, bag_ns))
        if kind == IMU_TYPE and topic == self.imu_topic:
            tag = (self.mapping.imu and self.mapping.imu.tag) or UNTAGGED
            return [(IMU.name, _imu(message, bag_ns, tag, self.skipped))]
        if topic == self.truth_topic:
            return self._truth(kind, message, bag_ns)
        if kind == SYNC_TYPE:
            return self._sync(message, bag_ns)
        if kind == POSITION_TYPE:
            name = topic.strip("/").replace("/", "_").lower() or "unnamed"
            estimate = Estimate(bag_ns, self.config.tag.id, name,
                                Point(message.x, message.y, message.z))  # fmt: skip
            return [(estimate_topic(name).name, estimate)]
        return []

    def only_tag(self) -> str:
        """The tag of IMU samples and truth the map gives none: the bag's only tag (known once
        every frame is read), else ``tag.id``."""
        return next(iter(self.tags)) if len(self.tags) == 1 else self.config.tag.id

    def tagged(self, items: list[tuple[str, Message]]) -> list[tuple[str, Message]]:
        """``items`` with every :data:`UNTAGGED` message given :meth:`only_tag`: the same tag
        for a sample read before the first frame as for one read after it."""
        tag = self.only_tag()
        out: list[tuple[str, Message]] = []
        for topic, message in items:
            if isinstance(message, ImuSample | GroundTruth) and message.tag_id == UNTAGGED:
                out.append((topic, replace(message, tag_id=tag)))
            else:
                out.append((topic, message))
        return out

    def _framed(self, frame: UwbFrame | None) -> list[tuple[str, Message]]:
        if frame is None:
            return []
        self.tags.add(frame.tag_id)
        out: list[tuple[str, Message]] = []
        layout = self.layout.update(frame)
        if layout is not None:
            out.append((ANCHOR_CONFIG.name, layout))
        out.append((UWB.name, frame))
        return out

    def _range(self, anchor: str, distance: float) -> AnchorRange | None:
        if not (math.isfinite(distance) and distance > 0):
            return None  # an empty slot: that anchor did not answer
        position = self.anchors.get(anchor)
        if position is None:
            self.skipped[f"ranges of anchor {anchor}, whose position is not known"] += 1
            return None
        return AnchorRange(anchor, position, float(distance))

    def _tagframe0(self, message: Any, bag_ns: int) -> UwbFrame | None:
        ranges = [self._range(f"A{k}", float(d)) for k, d in enumerate(message.dis_arr)]
        kept = tuple(r for r in ranges if r is not None)
        if not kept:
            self.skipped["LinkTrack frames without a usable range"] += 1
            return None
        return UwbFrame(bag_ns, self.tag_of(int(message.id)), kept)

    def _nodeframe(self, message: Any, bag_ns: int) -> UwbFrame | None:
        stamp = _header_ns(message, bag_ns, self.skipped, "LinkTrack node frame")
        nodes = _field(message, "nodes", "node")
        ranges = [self._range(f"A{int(n.id)}", float(n.dis)) for n in nodes]
        kept = tuple(r for r in ranges if r is not None)
        if not kept:
            self.skipped["LinkTrack frames without a usable range"] += 1
            return None
        return UwbFrame(stamp, self.tag_of(int(message.id)), kept)

    def _sync(self, message: Any, bag_ns: int) -> list[tuple[str, Message]]:
        if not self.points:
            self.skipped["synchPoint: no control points configured"] += 1
            return []
        index = self.passes % len(self.points)
        since = message.diff / 1000.0 if self.passes and math.isfinite(message.diff) else None
        stamp = _stamp(message.timestamp, NS_PER_MS, bag_ns, self.skipped, "synchPoint")
        self.passes += 1
        tag = self.config.tag.id
        return [(SYNC_POINT.name, SyncPoint(stamp, tag, index, self.points[index], since))]

    def _truth(self, kind: str, message: Any, bag_ns: int) -> list[tuple[str, Message]]:
        choice = self.mapping.ground_truth
        tag = (choice and choice.tag) or UNTAGGED
        poses: list[tuple[int, Any, Any]] = []
        if kind == "tf2_msgs/msg/TFMessage":
            frame = choice.child_frame if choice else ""
            for t in message.transforms:
                if not frame or t.child_frame_id == frame:
                    stamp = _header_ns(t, bag_ns, self.skipped, "ground truth")
                    poses.append((stamp, t.transform.translation, t.transform.rotation))
        elif kind == "geometry_msgs/msg/TransformStamped":
            stamp = _header_ns(message, bag_ns, self.skipped, "ground truth")
            poses.append((stamp, message.transform.translation, message.transform.rotation))
        else:
            pose = message.pose.pose if kind != "geometry_msgs/msg/PoseStamped" else message.pose
            stamp = _header_ns(message, bag_ns, self.skipped, "ground truth")
            poses.append((stamp, pose.position, pose.orientation))
        out: list[tuple[str, Message]] = []
        for stamp, p, q in poses:
            yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
            valid = all(map(math.isfinite, (p.x, p.y, p.z, yaw)))
            out.append((GROUND_TRUTH.name, GroundTruth(stamp, tag, float(p.x), float(p.y),
                        wrap_angle(yaw) if valid else 0.0, valid, float(p.z))))  # fmt: skip
        return out


def _listed(topics: dict[str, str]) -> str:
    return ", ".join(f"{t} ({kind})" for t, kind in sorted(topics.items())) or "none"


def _augbot_frame(message: Any, bag_ns: int, tag: str) -> UwbFrame:
    ranges = []
    for a in message.anchors:
        if a.range > 0 and math.isfinite(a.range):
            p = a.position
            ranges.append(AnchorRange(str(a.ID), Point(p.x, p.y, p.z), float(a.range)))
    e = message.estimate
    firmware = None
    if e.valid or e.accuracy:
        p = e.position
        firmware = FirmwareEstimate(
            Point(p.x, p.y, p.z), int(e.accuracy), bool(e.valid), int(e.le_us)
        )
    return UwbFrame(bag_ns, tag, tuple(ranges), firmware)


def _imu(message: Any, bag_ns: int, tag: str, skipped: Counter[str]) -> ImuSample:
    q, w, a = message.orientation, message.angular_velocity, message.linear_acceleration
    return ImuSample(
        _header_ns(message, bag_ns, skipped, "imu header"),
        tag,
        Quaternion(q.x, q.y, q.z, q.w),
        Vector3(w.x, w.y, w.z),
        Vector3(a.x, a.y, a.z),
    )


def _bag_path(bag: Path) -> Path:
    """What ``rosbags`` opens: a ROS 1 ``.bag`` file, or a ROS 2 bag's folder (given itself or
    one of its files)."""
    if bag.is_file() and bag.suffix != ".bag" and (bag.parent / "metadata.yaml").is_file():
        return bag.parent
    if not bag.exists():
        raise RecordingError(f"{bag}: no such bag")
    if bag.is_file() and bag.suffix != ".bag":
        raise RecordingError(f"{bag}: not a ROS 1 .bag, nor a file of a ROS 2 bag's folder "
                             "(no metadata.yaml beside it)")  # fmt: skip
    return bag


def _extra_types(mapping: BagMap, base: Path) -> dict[str, str]:
    types = {}
    for name in mapping.msg:
        path = base / name
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"msg {name}: cannot read: {exc.strerror or exc}") from exc
        parts = path.with_suffix("").parts[-3:]
        if len(parts) != 3 or parts[1] != "msg":
            raise ConfigError(f"msg {name}: name it <package>/msg/<Type>.msg")
        types["/".join(parts)] = text
    return types


def _anchors(mapping: BagMap, base: Path) -> dict[str, Point]:
    found = {a.id: Point(*a.position) for a in mapping.anchors}
    if mapping.anchors_file:
        found.update(read_anchors_file(base / mapping.anchors_file))
    return found


def import_bag(
    bag: Path | str,
    out: Path | str,
    config: Config | None = None,
    mapping: BagMap | None = None,
    map_folder: Path | None = None,
) -> BagReport:
    """Convert ``bag`` into the recording ``out``; what was written and read, per topic."""
    bag = Path(bag)
    _rosbags()
    config = config if config is not None else default_config()
    mapping = mapping if mapping is not None else BagMap()
    base = map_folder or Path.cwd()
    path = _bag_path(bag)
    ros2 = path.suffix != ".bag"
    default = typestore(ros2, _extra_types(mapping, base))
    bags = importlib.import_module("rosbags.rosbag2" if ros2 else "rosbags.rosbag1")
    try:
        with bags.Reader(path) as reader:
            store = _merged(_own_types(reader), default)
            deserialize = store.deserialize_cdr if ros2 else store.deserialize_ros1
            anchors = _anchors(mapping, base)
            report = _convert_all(reader, deserialize, config=config, mapping=mapping,
                                  anchors=anchors, bag=bag, out=out)  # fmt: skip
    except bags.ReaderError as exc:
        raise RecordingError(f"{bag}: cannot read the bag: {exc}") from exc
    for reason, count in sorted(report.skipped.items()):
        log.warning("%s: left out %d: %s", bag, count, reason)
    return report


def _own_types(reader: Any) -> dict[str, Any]:
    """The definitions the bag embeds; one that does not parse is left to the defaults."""
    typesys = _rosbags()
    types: dict[str, Any] = {}
    separator = "=" * 80 + "\n"
    for c in reader.connections:
        text = c.msgdef.data or ""
        try:
            if c.msgdef.format.name == "MSG" and text:
                if text.startswith("MSG: "):  # a writer that named the first type too
                    text = text.split("\n", 1)[1]
                types.update(typesys.get_types_from_msg(text, c.msgtype))
            elif c.msgdef.format.name == "IDL" and text:
                parts = text.split(separator)[1:] if text.startswith(separator) else [text]
                for part in parts:
                    idl = part.split("\n", 1)[1] if part.startswith("IDL: ") else part
                    types.update(typesys.get_types_from_idl(idl))
        except Exception as exc:  # noqa: BLE001 - the defaults may know it
            log.info("bag: %s (%s): its embedded definition does not parse (%s); using "
                     "augbot's own", c.topic, c.msgtype, exc)  # fmt: skip
    return types


def _merged(own: dict[str, Any], default: Any) -> Any:
    """The bag's own definitions, and the defaults for every type it does not define."""
    typesys = _rosbags()
    types = dict(own)
    for name, definition in default.fielddefs.items():
        types.setdefault(name, definition)
    store = typesys.get_typestore(typesys.Stores.EMPTY)
    store.register(types)
    return store


def _convert_all(
    reader: Any,
    deserialize: Callable[[bytes, str], Any],
    *,
    config: Config,
    mapping: BagMap,
    anchors: dict[str, Point],
    bag: Path,
    out: Path | str,
) -> BagReport:
    topics = {c.topic: c.msgtype for c in reader.connections}
    counts: Counter[str] = Counter()
    for c in reader.connections:
        counts[c.topic] += c.msgcount
    # LinkTrack's anchors say where they are in node frame 1: read those first
    layout = [c for c in reader.connections if c.msgtype == NODEFRAME1]
    for _, _, raw in reader.messages(connections=layout):
        try:
            nodes = _field(deserialize(raw, NODEFRAME1), "nodes", "node")
        except Exception:  # noqa: BLE001, S112 - counted with the others in the main pass
            continue
        for node in nodes:
            if int(node.role) == LINKTRACK_ANCHOR:
                p = _field(node, "pos_3d", "pos")
                anchors[f"A{int(node.id)}"] = Point(float(p[0]), float(p[1]), float(p[2]))
    work = _Conversion(config, mapping, anchors)
    work.choose(topics)
    produced: Counter[str] = Counter()
    items: list[tuple[str, Message]] = []
    for connection, bag_ns, raw in reader.messages():
        try:
            message = deserialize(raw, connection.msgtype)
        except Exception as exc:  # noqa: BLE001 - a corrupt message is counted, not fatal
            work.skipped[f"{DECODE} {connection.topic} ({type(exc).__name__}: {exc})"] += 1
            continue
        made = work.convert(connection.topic, connection.msgtype, bag_ns, message)
        if made or connection.msgtype == NODEFRAME1:
            produced[connection.topic] += 1
        items += made
    items = work.tagged(items)
    report = work.report
    for topic, kind in topics.items():
        target = report.used if produced[topic] else report.unused
        target[topic] = (kind, counts[topic])
    _check(work, items, topics, produced, bag)
    if not config.anchors and work.layout.seen:
        config = _with_anchors(config, work.layout.seen)
    _write(items, config, bag, out, report)
    return report


def _with_anchors(config: Config, anchors: dict[str, Anchor]) -> Config:
    """``config`` with the anchors the frames used, so that the recording's config lists them."""
    data = config.model_dump()
    data["anchors"] = [{"id": a, "position": [p.position.x, p.position.y, p.position.z]}
                       for a, p in anchors.items()]  # fmt: skip
    return Config.model_validate(data)


def _check(
    work: _Conversion,
    items: list[tuple[str, Message]],
    topics: dict[str, str],
    produced: Counter[str],
    bag: Path,
) -> None:
    """No UWB frame, or nothing from a topic the map named: a :class:`RecordingError`."""
    if not any(topic == UWB.name for topic, _ in items):
        hint = ""
        if any("position is not known" in r for r in work.skipped):
            hint = "; give the anchors' positions in the map ([[anchors]] or anchors_file)"
        elif any(r.startswith(DECODE) for r in work.skipped):
            hint = (
                "; a message that does not decode is a definition that does not fit: give the "
                "bag's .msg files in the map (msg = [...])"
            )
        why = "; ".join(f"{n} {r}" for r, n in work.skipped.most_common(2))
        raise RecordingError(
            f"{bag}: no UWB frame: none of its topics gave ranges ({_listed(topics)})"
            + (f"; left out: {why}" if why else "")
            + hint
        )
    for choice, what in ((work.mapping.ground_truth, "ground truth"), (work.mapping.imu, "IMU")):
        if choice is not None and not produced[choice.topic]:
            frame = f" for child frame {choice.child_frame!r}" if choice.child_frame else ""
            raise RecordingError(
                f"{bag}: the map's {what} topic {choice.topic} ({topics[choice.topic]}) gave "
                f"nothing{frame}"
            )


def _write(
    items: list[tuple[str, Message]], config: Config, bag: Path, out: Path | str, report: BagReport
) -> None:
    items.sort(key=lambda item: item[1].stamp_ns)  # stable: a layout stays before its frame
    with recording_to(out) as writer:
        writer.add_metadata(RUN_METADATA, import_metadata(config, str(bag), "robot"))
        for topic, message in items:
            writer.write(topic, message)
            report.written[topic] += 1
