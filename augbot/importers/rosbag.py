"""``augbot import-rosbag``: the original AugBot's ROS1 bags as augbot recordings.

The original's topics and message definitions (package ``Augbot``)::

    position:   float64 x, y, z
    anchor:     float64 timestamp, string ID, position position, float64 range
    estimate:   float64 timestamp, int32 le_us, int32 accuracy, bool valid, position position
    tagFull:    float64 timestamp, anchor[] anchors, uint8 nAnchors, estimate estimate
    synchPoint: float64 timestamp, float64 diff   (diff: milliseconds since the previous point)

Stamps, as the original's code writes them: ``tagFull``, ``anchor`` and ``estimate`` carry
``std::time(nullptr)``, whole seconds (``src/localization_improved_publisher.cpp``), so a frame
takes the time the bag received it, which is as close and finer; ``synchPoint.timestamp`` and
``diff`` are milliseconds (``round(time.time() * 1000)`` in ``scripts/AlphaBot2_Control.py``);
``sensor_msgs/Imu`` has its header stamp. A stamp that is missing, zero or more than a day from
the bag's own time is replaced by the bag's time and counted.

``/UWB`` (tagFull) becomes ``/uwb``, ``/imu`` (``sensor_msgs/Imu``) ``/imu``, ``/synchPoints``
``/sync_point``, and every ``Augbot/position`` topic ``/estimate/<topic name>``. A synchPoint
does not say which control point it was: passes are taken to follow the configured control
points in order, starting with the first (A, B, C, D in the original room). A ``position`` has no
stamp; the time the bag recorded it is used. Ranges of 0 or NaN are dropped, as the live source
drops them. The bag's tag has no id: the configured ``tag.id`` is used.

Needs the ``rosbags`` library, the ``rosbag`` extra (``pip install 'augbot[rosbag]'``).
"""

from __future__ import annotations

import importlib
import logging
import math
from collections import Counter
from pathlib import Path
from typing import Any

from augbot.config import Config
from augbot.core.settings import ControlPointSpec
from augbot.errors import AugbotError, RecordingError
from augbot.importers import AnchorLayout
from augbot.messages import (
    AnchorRange,
    Estimate,
    FirmwareEstimate,
    ImuSample,
    Point,
    Quaternion,
    SyncPoint,
    UwbFrame,
    Vector3,
)
from augbot.recording import RUN_METADATA, RecordingWriter, recording_to
from augbot.topics import ANCHOR_CONFIG, IMU, SYNC_POINT, UWB, estimate_topic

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
UWB_TYPE = "Augbot/msg/tagFull"
SYNC_TYPE = "Augbot/msg/synchPoint"
POSITION_TYPE = "Augbot/msg/position"
IMU_TYPE = "sensor_msgs/msg/Imu"

#: The original room's control points, used when no config is given.
ORIGINAL_CONTROL_POINTS = (
    ("A", (0.0, -1.5)),
    ("B", (0.0, -3.5)),
    ("C", (-4.0, -3.25)),
    ("D", (-4.0, -1.75)),
)


def _rosbags() -> tuple[Any, Any]:
    try:
        rosbag1 = importlib.import_module("rosbags.rosbag1")
        typesys = importlib.import_module("rosbags.typesys")
    except ImportError as exc:
        raise AugbotError(
            "augbot import-rosbag needs rosbags: pip install 'augbot[rosbag]' (or ./install.sh)"
        ) from exc
    return rosbag1, typesys


def typestore() -> Any:
    """A ROS1 Noetic typestore that also knows the original's ``Augbot`` messages."""
    _, typesys = _rosbags()
    store = typesys.get_typestore(typesys.Stores.ROS1_NOETIC)
    types: dict[str, Any] = {}
    for name, text in MSG_DEFINITIONS.items():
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


def import_bag(bag: Path | str, out: Path | str, config: Config | None = None) -> Counter[str]:
    """Convert ``bag`` into the recording ``out``; messages written per topic."""
    rosbag1, _ = _rosbags()
    config = config if config is not None else default_config()
    store = typestore()
    counts: Counter[str] = Counter()
    skipped: Counter[str] = Counter()
    try:
        with rosbag1.Reader(Path(bag)) as reader, recording_to(out) as writer:
            _convert(
                reader, writer, store=store, config=config, bag=bag, counts=counts, skipped=skipped
            )
    except rosbag1.ReaderError as exc:
        raise RecordingError(f"{bag}: cannot read the bag: {exc}") from exc
    for reason, count in sorted(skipped.items()):
        log.warning("%s: skipped %d message(s): %s", bag, count, reason)
    return counts


def _convert(
    reader: Any,
    writer: RecordingWriter,
    *,
    store: Any,
    config: Config,
    bag: Path | str,
    counts: Counter[str],
    skipped: Counter[str],
) -> None:
    """Every message of an open bag into an open recording."""
    points = [c.name for c in config.control_points]
    tag = config.tag.id
    passes = 0
    anchors = AnchorLayout()
    described = config.model_dump_json()
    writer.add_metadata(
        RUN_METADATA,
        {
            "mode": "import",
            "data_mode": "robot",
            "config": described,
            "data_config": described,
            "source": str(bag),
        },
    )
    for connection, bag_ns, raw in reader.messages():
        kind = connection.msgtype
        try:
            message = store.deserialize_ros1(raw, kind)
        except Exception as exc:  # noqa: BLE001 - a corrupt message is counted, not fatal
            skipped[f"{connection.topic}: {type(exc).__name__}"] += 1
            continue
        if kind == UWB_TYPE:
            frame = _frame(message, bag_ns, tag)  # whole-second stamps: the bag's time
            layout = anchors.update(frame)
            if layout is not None:
                writer.write(ANCHOR_CONFIG.name, layout)
                counts[ANCHOR_CONFIG.name] += 1
            writer.write(UWB.name, frame)
            counts[UWB.name] += 1
        elif kind == IMU_TYPE:
            writer.write(IMU.name, _imu(message, bag_ns, tag, skipped))
            counts[IMU.name] += 1
        elif kind == SYNC_TYPE:
            if not points:
                skipped["synchPoint: no control points configured"] += 1
                continue
            index = passes % len(points)
            since = message.diff / 1000.0 if passes and math.isfinite(message.diff) else None
            stamp = _stamp(message.timestamp, NS_PER_MS, bag_ns, skipped, "synchPoint")
            sync = SyncPoint(stamp, tag, index, points[index], since)
            passes += 1
            writer.write(SYNC_POINT.name, sync)
            counts[SYNC_POINT.name] += 1
        elif kind == POSITION_TYPE:
            name = connection.topic.strip("/").replace("/", "_").lower() or "unnamed"
            estimate = Estimate(bag_ns, tag, name, Point(message.x, message.y, message.z))
            topic = estimate_topic(name).name
            writer.write(topic, estimate)
            counts[topic] += 1
        else:
            skipped[f"{connection.topic} ({kind}): not an AugBot topic"] += 1


def _frame(message: Any, bag_ns: int, tag: str) -> UwbFrame:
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
    stamp = message.header.stamp
    ns = stamp.sec * 1_000_000_000 + stamp.nanosec
    q, w, a = message.orientation, message.angular_velocity, message.linear_acceleration
    return ImuSample(
        _stamp(ns, 1, bag_ns, skipped, "imu header"),
        tag,
        Quaternion(q.x, q.y, q.z, q.w),
        Vector3(w.x, w.y, w.z),
        Vector3(a.x, a.y, a.z),
    )
