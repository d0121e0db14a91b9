"""import-bag on bags written here with ``rosbags``: a ROS 1 bag from a Nooploop LinkTrack system
(tag frames, the anchors' node frame, an IMU, motion capture) and ROS 2 bags (sqlite3 and MCAP
storage) with per-node ranges, anchors from a YAML file and the truth on ``/tf``. Each imports,
replays, and its least squares fixes equal a scipy solve of the same frames; a bag that cannot
give a position is exit 2 with what is missing."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from augbot.cli import main
from augbot.importers.rosbag import typestore
from augbot.recording import RecordingReader
from tests.test_import_layouts import DRONE_ANCHORS, drone_pose, fixes_and_frames, scipy_fix

T0_NS = 1_700_000_000 * 10**9
ANCHORS = {int(k): p for k, p in DRONE_ANCHORS.items()}
CONFIG_3D = "[estimators.least_squares]\ndimensions = 3\nrobust = 'none'\n"


def ranges_at(t: float) -> list[float]:
    x, y, z = drone_pose(t)
    return [math.dist(ANCHORS[k], (x, y, z)) for k in range(8)]


def _imu(store: Any, ns: int) -> Any:
    t = store.types
    header = t["std_msgs/msg/Header"](0, t["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9),
                                      "imu")  # fmt: skip
    q, v = t["geometry_msgs/msg/Quaternion"], t["geometry_msgs/msg/Vector3"]
    zero = np.zeros(9)
    return t["sensor_msgs/msg/Imu"](header, q(0.0, 0.0, 0.0, 1.0), zero, v(0.0, 0.0, 0.0), zero,
                                    v(0.0, 0.0, 9.81), zero)  # fmt: skip


def _pose(store: Any, ns: int, x: float, y: float, z: float) -> Any:
    t = store.types
    header = t["std_msgs/msg/Header"](0, t["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9),
                                      "world")  # fmt: skip
    pose = t["geometry_msgs/msg/Pose"](
        t["geometry_msgs/msg/Point"](x, y, z), t["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0)
    )
    return t["geometry_msgs/msg/PoseStamped"](header, pose)


def _odometry(store: Any, ns: int, x: float, y: float) -> Any:
    t = store.types
    stamped = _pose(store, ns, x, y, 0.0)
    covariance = np.zeros(36)
    twist = t["geometry_msgs/msg/Twist"](
        t["geometry_msgs/msg/Vector3"](0, 0, 0), t["geometry_msgs/msg/Vector3"](0, 0, 0)
    )
    return t["nav_msgs/msg/Odometry"](
        stamped.header, "base_link",
        t["geometry_msgs/msg/PoseWithCovariance"](stamped.pose, covariance),
        t["geometry_msgs/msg/TwistWithCovariance"](twist, covariance),
    )  # fmt: skip


def write_linktrack_ros1(path: Path, seconds: float = 20.0, *, anchors: bool = True) -> None:
    """LinkTrack's ROS 1 topics at their usual rates: tag frames at 10 Hz, the anchors' node
    frame at 1 Hz, the IMU at 50 Hz, motion capture at 100 Hz, and a log topic not used."""
    from rosbags.rosbag1 import Writer  # noqa: PLC0415

    store = typestore()
    t = store.types
    tagframe, nodeframe1 = (t["nlink_parser/msg/LinktrackTagframe0"],
                            t["nlink_parser/msg/LinktrackNodeframe1"])  # fmt: skip
    node1 = t["nlink_parser/msg/LinktrackNode1"]
    with Writer(path) as writer:
        tags = writer.add_connection("/nlink_linktrack_tagframe0", tagframe.__msgtype__,
                                     typestore=store)  # fmt: skip
        nodes = writer.add_connection("/nlink_linktrack_nodeframe1", nodeframe1.__msgtype__,
                                      typestore=store)  # fmt: skip
        imu = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        pose = writer.add_connection(
            "/vrpn_client_node/drone/pose", "geometry_msgs/msg/PoseStamped", typestore=store
        )
        log = writer.add_connection("/diagnostics_text", "std_msgs/msg/String", typestore=store)
        odom = writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store)
        for k in range(int(seconds * 100)):
            ns = T0_NS + k * 10_000_000
            s = k / 100
            if anchors and k % 100 == 0:
                listed = [node1(1, a, np.array(p, dtype=np.float32)) for a, p in ANCHORS.items()]
                message = nodeframe1(3, 0, 0, 0, 5.0, listed)
                writer.write(nodes, ns, store.serialize_ros1(message, nodeframe1.__msgtype__))
            if k % 10 == 5:  # the IMU and the motion capture start before the first frame
                f32 = np.float32
                message = tagframe(2, 0, k, k, 5.0, np.zeros(3, f32), np.zeros(3, f32),
                                   np.zeros(3, f32), np.array(ranges_at(s), f32),
                                   np.zeros(3, f32), np.zeros(4, f32), np.zeros(3, f32),
                                   np.zeros(3, f32))  # fmt: skip
                writer.write(tags, ns, store.serialize_ros1(message, tagframe.__msgtype__))
            if k % 2 == 0:
                writer.write(imu, ns, store.serialize_ros1(_imu(store, ns), "sensor_msgs/msg/Imu"))
            x, y, z = drone_pose(s)
            writer.write(
                pose,
                ns,
                store.serialize_ros1(_pose(store, ns, x, y, z), "geometry_msgs/msg/PoseStamped"),
            )
            if k % 10 == 0:  # a robot's own odometry: never taken as the reference unasked
                writer.write(
                    odom,
                    ns,
                    store.serialize_ros1(_odometry(store, ns, x + 1, y), "nav_msgs/msg/Odometry"),
                )
            if k % 500 == 0:
                writer.write(log, ns, store.serialize_ros1(t["std_msgs/msg/String"]("ok"),
                                                           "std_msgs/msg/String"))  # fmt: skip


def run_quietly(arguments: list[str]) -> tuple[int, str]:
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(arguments)
    return code, printed.getvalue()


def import_replay_eval(bag: Path, folder: Path, *extra: str) -> tuple[Path, str, dict]:  # type: ignore[type-arg]
    config = folder / "config.toml"
    config.write_text(CONFIG_3D)
    imported, replayed = folder / "imported.mcap", folder / "replayed.mcap"
    code, printed = run_quietly(["import-bag", str(bag), "--out", str(imported),
                                 "--config", str(config), *extra])  # fmt: skip
    assert code == 0
    assert main(["replay", str(imported), "--record", str(replayed), "--no-progress"]) == 0
    code, scored = run_quietly(["eval", str(replayed), "--json"])
    assert code == 0
    return replayed, printed, json.loads(scored)


def assert_fixes_are_scipy_s(replayed: Path, expected: int) -> None:
    fixes, frames = fixes_and_frames(replayed)
    assert len(frames) == expected
    assert len(fixes) >= expected - 5
    for fix in fixes:
        frame = frames[(fix.stamp_ns, fix.tag_id)]
        assert len(frame.ranges) == 8
        solved = scipy_fix(frame, np.array([3.0, 3.0, 1.0]))
        found = np.array([fix.position.x, fix.position.y, fix.position.z])
        assert np.linalg.norm(found - solved) < 0.001, fix.stamp_ns


def test_a_linktrack_ros1_bag_imports_with_its_anchors_imu_and_motion_capture(
    tmp_path: Path,
) -> None:
    bag = tmp_path / "linktrack.bag"
    write_linktrack_ros1(bag)
    replayed, printed, result = import_replay_eval(bag, tmp_path)
    assert "/uwb: 200" in printed and "/imu: 1000" in printed and "/ground_truth: 2000" in printed
    assert "not used: /diagnostics_text (std_msgs/msg/String): 4 messages" in printed
    assert "not used: /odom (nav_msgs/msg/Odometry): 200 messages" in printed
    assert "read /nlink_linktrack_nodeframe1 (nlink_parser/msg/LinktrackNodeframe1)" in printed
    assert_fixes_are_scipy_s(replayed, 200)
    # float32 ranges (LinkTrack's own) and 3D truth kept: a 3D score within a few millimetres
    assert result["estimators_3d"]["least_squares"]["rmse_m"] < 0.01
    assert {tag for _, tag in fixes_and_frames(replayed)[1]} == {"T0"}  # LinkTrack's tag 0
    # the samples read before the first frame are the same tag's as those after it
    items = list(RecordingReader(replayed).messages(["/imu", "/ground_truth"]))
    assert {i.message.tag_id for i in items} == {"T0"}


def test_odometry_is_the_reference_only_when_the_map_names_it(tmp_path: Path) -> None:
    from augbot.recording import RecordingReader  # noqa: PLC0415

    bag = tmp_path / "linktrack.bag"
    write_linktrack_ros1(bag, 2.0)
    (tmp_path / "map.toml").write_text('[ground_truth]\ntopic = "/odom"\n')
    out = tmp_path / "odom.mcap"
    code, printed = run_quietly(["import-bag", str(bag), "--out", str(out),
                                 "--map", str(tmp_path / "map.toml")])  # fmt: skip
    assert code == 0 and "/ground_truth: 20" in printed
    assert "not used: /vrpn_client_node/drone/pose" in printed
    truth = [i.message for i in RecordingReader(out).messages() if i.topic == "/ground_truth"]
    assert truth[3].x == pytest.approx(drone_pose(0.3)[0] + 1) and truth[3].tag_id == "T0"


def test_a_linktrack_bag_without_the_anchors_positions_is_exit_2_saying_how_to_give_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "no_anchors.bag"
    write_linktrack_ros1(bag, 2.0, anchors=False)
    out = tmp_path / "x.mcap"
    capsys.readouterr()
    assert main(["import-bag", str(bag), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no UWB frame" in err and "give the anchors' positions in the map" in err
    assert not out.exists()
    # the same bag with the anchors in the map's YAML file imports
    (tmp_path / "anchors.yaml").write_text(
        "".join(f"A{k}: [{p[0]}, {p[1]}, {p[2]}]\n" for k, p in ANCHORS.items())
    )
    (tmp_path / "map.toml").write_text('anchors_file = "anchors.yaml"\n')
    code, printed = run_quietly(["import-bag", str(bag), "--out", str(out),
                                 "--map", str(tmp_path / "map.toml")])  # fmt: skip
    assert code == 0 and "/uwb: 20" in printed


def write_ros2(path: Path, storage: str, seconds: float = 20.0) -> None:
    """A ROS 2 bag: per-node ranges (Nodeframe2) at 10 Hz, the truth on /tf at 50 Hz beside
    another frame; no anchor positions in it."""
    from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: PLC0415

    store = typestore(ros2=True)
    t = store.types
    frame2, node2 = t["nlink_parser/msg/LinktrackNodeframe2"], t["nlink_parser/msg/LinktrackNode2"]
    tf_type = "tf2_msgs/msg/TFMessage"
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        ranges = writer.add_connection("/nlink_linktrack_nodeframe2", frame2.__msgtype__,
                                       typestore=store)  # fmt: skip
        tf = writer.add_connection("/tf", tf_type, typestore=store)
        f32 = np.float32
        for k in range(int(seconds * 50)):
            ns = T0_NS + k * 20_000_000
            s = k / 50
            if k % 5 == 0:
                nodes = [node2(1, a, f32(r), f32(-80), f32(-78))
                         for a, r in enumerate(ranges_at(s))]  # fmt: skip
                message = frame2(
                    2,
                    3,
                    k,
                    k,
                    5.0,
                    *(np.zeros(3, f32) for _ in range(4)),
                    np.zeros(4, f32),
                    np.zeros(3, f32),
                    np.zeros(3, f32),
                    nodes,
                )
                writer.write(ranges, ns, store.serialize_cdr(message, frame2.__msgtype__))
            x, y, z = drone_pose(s)
            header = t["std_msgs/msg/Header"](
                t["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9), "world"
            )
            vec, quat = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Quaternion"]
            transforms = [
                t["geometry_msgs/msg/TransformStamped"](
                    header, child, t["geometry_msgs/msg/Transform"](vec(*p), quat(0, 0, 0, 1))
                )
                for child, p in (("drone", (x, y, z)), ("camera", (0.0, 0.0, 3.0)))
            ]
            writer.write(tf, ns, store.serialize_cdr(t[tf_type](transforms), tf_type))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_ros2_bag_imports_with_a_map_for_its_truth_frame_and_anchors(
    tmp_path: Path, storage: str
) -> None:
    bag = tmp_path / "ros2"
    write_ros2(bag, storage)
    (tmp_path / "anchors.yaml").write_text(
        "".join(f"A{k}: [{p[0]}, {p[1]}, {p[2]}]\n" for k, p in ANCHORS.items())
    )
    (tmp_path / "map.toml").write_text(
        'anchors_file = "anchors.yaml"\n[tags]\n"3" = "drone"\n'
        '[ground_truth]\ntopic = "/tf"\nchild_frame = "drone"\n'
    )
    mapping = str(tmp_path / "map.toml")
    replayed, printed, result = import_replay_eval(bag, tmp_path, "--map", mapping)
    assert "/uwb: 200" in printed and "/ground_truth: 1000" in printed  # the drone's frame only
    assert_fixes_are_scipy_s(replayed, 200)
    assert result["estimators_3d"]["least_squares"]["rmse_m"] < 0.01
    assert {tag for _, tag in fixes_and_frames(replayed)[1]} == {"drone"}  # the map's name


def test_a_map_naming_a_topic_the_bag_lacks_is_exit_2_listing_its_topics(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "ros2"
    write_ros2(bag, "sqlite3", 1.0)
    (tmp_path / "map.toml").write_text('[ground_truth]\ntopic = "/vicon/drone"\n')
    capsys.readouterr()
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "x.mcap"),
                 "--map", str(tmp_path / "map.toml")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "'/vicon/drone' is not in the bag" in err
    assert "/tf (tf2_msgs/msg/TFMessage)" in err and "Traceback" not in err
    # a topic of a type that is no pose: refused by name, not a crash in the middle
    (tmp_path / "map.toml").write_text('[ground_truth]\ntopic = "/nlink_linktrack_nodeframe2"\n')
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "x.mcap"),
                 "--map", str(tmp_path / "map.toml")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "is a nlink_parser/msg/LinktrackNodeframe2, not one of geometry_msgs" in err


def test_a_ros2_export_holds_every_estimate_with_its_covariance(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader  # noqa: PLC0415
    from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

    from augbot.recording import RecordingReader  # noqa: PLC0415
    from tests.conftest import CONFIGS  # noqa: PLC0415

    recording = tmp_path / "two_tags.mcap"
    assert main(["run", "--mode", "sim", "--config", str(CONFIGS / "two_tags.toml"),
                 "--duration", "3", "--record", str(recording), "--no-progress"]) == 0  # fmt: skip
    items = list(RecordingReader(recording).messages())
    estimates = [i.message for i in items if i.topic.startswith("/estimate/")]
    tags = sorted({e.tag_id for e in estimates})
    assert len(tags) > 1  # the topics carry the tag
    assert any(e.pose_covariance is not None for e in estimates)  # rigid_body's heading
    bag = tmp_path / "ros2"
    code, printed = run_quietly(["export", str(recording), "--ros2", str(bag)])
    assert code == 0 and f"{bag} /imu: " in printed
    store = get_typestore(Stores.ROS2_HUMBLE)
    read: dict[str, list[Any]] = {}
    with Reader(bag) as reader:
        for connection, _, raw in reader.messages():
            read.setdefault(connection.topic, []).append(
                store.deserialize_cdr(raw, connection.msgtype)
            )
    for e in estimates:
        read_back = read[f"/{e.tag_id}/estimate/{e.estimator}"].pop(0)
        stamp = read_back.header.stamp
        assert stamp.sec * 10**9 + stamp.nanosec == e.stamp_ns
        assert read_back.header.frame_id == "map"
        position = read_back.pose.pose.position
        assert (position.x, position.y, position.z) == (e.position.x, e.position.y, e.position.z)
        cov = np.reshape(read_back.pose.covariance, (6, 6))
        if e.covariance is not None:
            assert np.array_equal(cov[:3, :3], np.reshape(e.covariance, (3, 3)))
        else:
            assert cov[0, 0] == cov[1, 1] == 1e6
        if e.pose_covariance is not None:
            assert cov[5, 5] == e.pose_covariance[8] and cov[0, 5] == e.pose_covariance[2]
        else:
            assert cov[5, 5] == 1e6
        if e.yaw_rad is not None:
            q = read_back.pose.pose.orientation
            assert math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z) == pytest.approx(e.yaw_rad)
    assert all(not left for topic, left in read.items() if "/estimate/" in topic)
    imu = [i.message for i in items if i.topic == "/imu"]
    assert len(read["/imu"]) == len(imu) > 0
    truth = [i.message for i in items if i.topic == "/ground_truth" and i.message.valid]
    assert sum(len(v) for k, v in read.items() if k.endswith("/ground_truth")) == len(truth)
    layouts = [i.message for i in items if i.topic == "/anchor_config"]
    assert [[m.text for m in a.markers] for a in read["/anchors"]] == [
        [a.anchor_id for a in layout.anchors] for layout in layouts
    ]


#: The ROS 2 port's node frame: a header and a Unix stamp before the ROS 1 package's fields.
NODEFRAME2_ROS2 = (
    "std_msgs/Header header\nint64 unix_timestamp\nuint8 role\nuint8 id\nuint32 local_time\n"
    "uint32 system_time\nfloat32 voltage\nfloat32[3] pos_3d\nfloat32[3] eop_3d\n"
    "float32[3] vel_3d\nfloat32[3] angle_3d\nfloat32[4] quaternion\nfloat32[3] imu_gyro_3d\n"
    "float32[3] imu_acc_3d\nLinktrackNode2[] nodes\n"
)


def write_ros2_port_bag(path: Path, seconds: float = 5.0) -> None:
    """A sqlite3 bag of the ROS 2 port's node frames that does not embed their definitions."""
    from rosbags.rosbag2 import Writer  # noqa: PLC0415
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: PLC0415

    store = get_typestore(Stores.ROS2_HUMBLE)
    kind = "nlink_parser/msg/LinktrackNodeframe2"
    types = get_types_from_msg(NODEFRAME2_ROS2, kind)
    types.update(get_types_from_msg(
        "uint8 role\nuint8 id\nfloat32 dis\nfloat32 fp_rssi\nfloat32 rx_rssi\n",
        "nlink_parser/msg/LinktrackNode2",
    ))  # fmt: skip
    store.register(types)
    t = store.types
    f32 = np.float32
    with Writer(path, version=8) as writer:
        ranges = writer.add_connection("/nlink_linktrack_nodeframe2", kind, msgdef="",
                                       rihs01="RIHS01_" + "0" * 64)  # fmt: skip
        for k in range(int(seconds * 10)):
            ns = T0_NS + k * 100_000_000
            header = t["std_msgs/msg/Header"](
                t["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9), "uwb"
            )
            nodes = [t["nlink_parser/msg/LinktrackNode2"](1, a, f32(r), f32(-80), f32(-78))
                     for a, r in enumerate(ranges_at(k / 10))]  # fmt: skip
            message = t[kind](header, ns // 10**6, 2, 0, k, k, 5.0,
                              *(np.zeros(3, f32) for _ in range(4)), np.zeros(4, f32),
                              np.zeros(3, f32), np.zeros(3, f32), nodes)  # fmt: skip
            writer.write(ranges, ns + 5_000_000, store.serialize_cdr(message, kind))


def test_a_msg_file_in_the_map_reads_a_variant_the_bag_does_not_define(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bag = tmp_path / "port"
    write_ros2_port_bag(bag)
    (tmp_path / "anchors.yaml").write_text(
        "".join(f"A{k}: [{p[0]}, {p[1]}, {p[2]}]\n" for k, p in ANCHORS.items())
    )
    (tmp_path / "plain.toml").write_text('anchors_file = "anchors.yaml"\n')
    capsys.readouterr()
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "x.mcap"),
                 "--map", str(tmp_path / "plain.toml")]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "50 messages that do not decode" in err and "msg = [...]" in err
    msgs = tmp_path / "msgs" / "nlink_parser" / "msg"
    msgs.mkdir(parents=True)
    (msgs / "LinktrackNodeframe2.msg").write_text(NODEFRAME2_ROS2)
    (tmp_path / "map.toml").write_text(
        'anchors_file = "anchors.yaml"\nmsg = ["msgs/nlink_parser/msg/LinktrackNodeframe2.msg"]\n'
    )
    out = tmp_path / "port.mcap"
    code, printed = run_quietly(["import-bag", str(bag), "--out", str(out),
                                 "--map", str(tmp_path / "map.toml")])  # fmt: skip
    assert code == 0 and "/uwb: 50" in printed
    from augbot.recording import RecordingReader  # noqa: PLC0415

    frames = [i.message for i in RecordingReader(out).messages() if i.topic == "/uwb"]
    # each frame at its header's stamp, not the bag's receive time 5 ms later
    assert [f.stamp_ns for f in frames] == [T0_NS + k * 100_000_000 for k in range(50)]
    assert [r.range_m for r in frames[7].ranges] == pytest.approx(ranges_at(0.7), abs=1e-5)
