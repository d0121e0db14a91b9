"""``augbot export --ros2 DIR``: a recording as a ROS 2 bag (sqlite3 storage, written by
``rosbags``) that plays into ``robot_localization``, rviz2 or Foxglove.

What it holds, every message stamped with its recorded stamp, in the anchors' frame (``map``):

* every estimator's estimates as ``geometry_msgs/PoseWithCovarianceStamped`` on
  ``/estimate/<name>`` (``/<tag>/estimate/<name>`` when the recording has several tags): the
  position block of the covariance from the estimate's, the yaw's from its pose covariance
  (``rigid_body``), and :data:`UNKNOWN_VARIANCE` on the diagonal of what the estimate does not
  give (roll and pitch always; yaw without a heading; the position without a covariance, whose
  off-diagonal terms are then 0); the orientation is the yaw about z (identity without one);
* the IMU as ``sensor_msgs/Imu`` on ``/imu`` (covariances all 0: unknown, as ROS has it);
* the valid ground truth as ``geometry_msgs/PoseStamped`` on ``/ground_truth`` (or
  ``/<tag>/ground_truth``), at the tag's height when the truth has no z;
* each anchor layout as ``visualization_msgs/MarkerArray`` on ``/anchors``: a sphere per anchor,
  its id as the marker's text.
"""

from __future__ import annotations

import importlib
import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

from augbot.config import Config
from augbot.errors import AugbotError, ConfigError, RecordingError
from augbot.messages import AnchorConfig, Estimate, GroundTruth, ImuSample
from augbot.recording import RUN_METADATA, RecordingReader
from augbot.topics import ANCHOR_CONFIG, ESTIMATE_PREFIX, GROUND_TRUTH, IMU

FRAME = "map"
#: The variance written for what an estimate does not say (m², rad²): large enough that a
#: fusing filter gives it no weight.
UNKNOWN_VARIANCE = 1e6
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"


def _modules() -> tuple[Any, Any]:
    try:
        rosbag2 = importlib.import_module("rosbags.rosbag2")
        typesys = importlib.import_module("rosbags.typesys")
    except ImportError as exc:
        raise AugbotError(
            "augbot export --ros2 needs rosbags: pip install 'augbot[rosbag]' (or ./install.sh)"
        ) from exc
    return rosbag2, typesys


class _Ros2:
    """Builds ROS 2 messages from augbot's."""

    def __init__(self, store: Any, tag_height_m: float) -> None:
        self.t = store.types
        self.height = tag_height_m

    def header(self, stamp_ns: int) -> Any:
        time = self.t["builtin_interfaces/msg/Time"](stamp_ns // 10**9, stamp_ns % 10**9)
        return self.t["std_msgs/msg/Header"](time, FRAME)

    def quaternion(self, yaw: float | None) -> Any:
        half = (yaw or 0.0) / 2
        return self.t["geometry_msgs/msg/Quaternion"](0.0, 0.0, math.sin(half), math.cos(half))

    def pose(self, x: float, y: float, z: float, yaw: float | None) -> Any:
        point = self.t["geometry_msgs/msg/Point"](x, y, z)
        return self.t["geometry_msgs/msg/Pose"](point, self.quaternion(yaw))

    def estimate(self, e: Estimate) -> Any:
        import numpy as np  # noqa: PLC0415 - rosbags' arrays

        cov = np.zeros((6, 6))
        cov[3, 3] = cov[4, 4] = UNKNOWN_VARIANCE
        cov[5, 5] = UNKNOWN_VARIANCE
        if e.covariance is not None:
            cov[:3, :3] = np.reshape(e.covariance, (3, 3))
        else:
            cov[0, 0] = cov[1, 1] = cov[2, 2] = UNKNOWN_VARIANCE
        if e.pose_covariance is not None:  # (x, y, yaw): the yaw's row and column
            pose = np.reshape(e.pose_covariance, (3, 3))
            cov[5, 5] = pose[2, 2]
            cov[0, 5] = cov[5, 0] = pose[0, 2]
            cov[1, 5] = cov[5, 1] = pose[1, 2]
        p = e.position
        with_cov = self.t["geometry_msgs/msg/PoseWithCovariance"](
            self.pose(p.x, p.y, p.z, e.yaw_rad), cov.reshape(36)
        )
        return self.t[POSE](self.header(e.stamp_ns), with_cov)

    def imu(self, s: ImuSample) -> Any:
        import numpy as np  # noqa: PLC0415

        q, w, a = s.orientation, s.angular_velocity, s.linear_acceleration
        vec = self.t["geometry_msgs/msg/Vector3"]
        zero = np.zeros(9)
        return self.t["sensor_msgs/msg/Imu"](
            self.header(s.stamp_ns),
            self.t["geometry_msgs/msg/Quaternion"](q.x, q.y, q.z, q.w),
            zero, vec(w.x, w.y, w.z), zero, vec(a.x, a.y, a.z), zero,
        )  # fmt: skip

    def truth(self, g: GroundTruth) -> Any:
        z = self.height if g.z is None else g.z
        return self.t["geometry_msgs/msg/PoseStamped"](
            self.header(g.stamp_ns), self.pose(g.x, g.y, z, g.yaw_rad)
        )

    def anchors(self, layout: AnchorConfig) -> Any:
        t = self.t
        scale, color = t["geometry_msgs/msg/Vector3"], t["std_msgs/msg/ColorRGBA"]
        duration = t["builtin_interfaces/msg/Duration"](0, 0)
        markers = [
            t["visualization_msgs/msg/Marker"](
                header=self.header(layout.stamp_ns), ns="anchors", id=k,
                type=2, action=0,  # a sphere, added
                pose=self.pose(a.position.x, a.position.y, a.position.z, None),
                scale=scale(0.2, 0.2, 0.2), color=color(0.9, 0.4, 0.1, 1.0),
                lifetime=duration, frame_locked=False, points=[], colors=[],
                texture_resource="", texture=t["sensor_msgs/msg/CompressedImage"](
                    self.header(layout.stamp_ns), "", np_empty()),
                uv_coordinates=[], text=a.anchor_id, mesh_resource="",
                mesh_file=t["visualization_msgs/msg/MeshFile"]("", np_empty()),
                mesh_use_embedded_materials=False,
            )
            for k, a in enumerate(layout.anchors)
        ]  # fmt: skip
        return t["visualization_msgs/msg/MarkerArray"](markers)


def np_empty() -> Any:
    import numpy as np  # noqa: PLC0415

    return np.zeros(0, dtype=np.uint8)


def _tag_height(reader: RecordingReader) -> float:
    """The recorded config's tag height (the built-in default's when it has none)."""
    text = reader.metadata.get(RUN_METADATA, {}).get("config", "")
    try:
        return float(json.loads(text)["tag"]["height_m"])
    except (ValueError, KeyError, TypeError):
        return Config().tag.height_m


def export_ros2(recording: Path | str, folder: Path | str) -> Counter[str]:
    """Write ``recording`` as the ROS 2 bag ``folder`` (which must not exist); messages written
    per ROS topic."""
    rosbag2, typesys = _modules()
    folder = Path(folder)
    if folder.exists():
        raise ConfigError(f"--ros2 {folder}: exists; a ROS 2 bag is written to a new folder")
    reader = RecordingReader(recording)
    items = list(reader.messages())
    if not items:
        raise RecordingError(f"{recording}: holds no messages: nothing to export")
    store = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
    build = _Ros2(store, _tag_height(reader))
    tags = {i.message.tag_id for i in items if i.topic.startswith(ESTIMATE_PREFIX)}
    tags |= {i.message.tag_id for i in items if i.topic == GROUND_TRUTH.name}

    def per_tag(tag: str, name: str) -> str:
        return f"/{name}" if len(tags) <= 1 else f"/{tag}/{name}"

    counts: Counter[str] = Counter()
    connections: dict[str, Any] = {}
    with rosbag2.Writer(folder, version=8) as writer:

        def write(topic: str, kind: str, message: Any, stamp_ns: int) -> None:
            connection = connections.get(topic)
            if connection is None:
                connection = connections[topic] = writer.add_connection(
                    topic, kind, typestore=store
                )
            writer.write(connection, stamp_ns, store.serialize_cdr(message, kind))
            counts[topic] += 1

        for item in items:
            m = item.message
            if item.topic.startswith(ESTIMATE_PREFIX):
                name = item.topic.removeprefix(ESTIMATE_PREFIX)
                write(per_tag(m.tag_id, f"estimate/{name}"), POSE, build.estimate(m), m.stamp_ns)
            elif item.topic == IMU.name:
                write("/imu", "sensor_msgs/msg/Imu", build.imu(m), m.stamp_ns)
            elif item.topic == GROUND_TRUTH.name and m.valid:
                write(per_tag(m.tag_id, "ground_truth"), "geometry_msgs/msg/PoseStamped",
                      build.truth(m), m.stamp_ns)  # fmt: skip
            elif item.topic == ANCHOR_CONFIG.name:
                write("/anchors", "visualization_msgs/msg/MarkerArray", build.anchors(m),
                      m.stamp_ns)  # fmt: skip
    return counts
