"""Recordings you can trust: crash safety, sensors-only files, Foxglove topics, control-point
evaluation, calibration, CSV export, reports and the original's ROS1 bags."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import signal
import subprocess
import tomllib
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from augbot import messages
from augbot.analysis.evaluation import evaluate
from augbot.cli import main
from augbot.config import load_config
from augbot.recording import RecordingReader
from augbot.sim.world import World
from tests.conftest import CONFIGS, augbot_process, copy_recording, estimates_by_topic

ROOM = str(CONFIGS / "sim_room.toml")


def run(*argv: str) -> int:
    return main(["run", "--mode", "sim", "--speed", "max", "--no-progress", *argv])


def json_of(argv: list[str]) -> Any:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(argv) == 0
    return json.loads(out.getvalue())


def without_ground_truth(source: Path, target: Path) -> None:
    """A copy of a recording as the real robot would have made it: no ground truth."""
    copy_recording(source, target, lambda topic, m: None if topic == "/ground_truth" else m)


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("room")
    path = folder / "room.mcap"
    assert run("--config", ROOM, "--set", "sim.laps=2", "--seed", "3", "--record", str(path)) == 0
    robot = folder / "robot.mcap"
    without_ground_truth(path, robot)
    return path, robot


# -- crash safety -----------------------------------------------------------------------------


def test_sigkill_loses_at_most_the_last_second(tmp_path: Path) -> None:
    record = tmp_path / "killed.mcap"
    process = augbot_process(
        *("run", "--mode", "sim", "--speed", "1", "--duration", "20", "--record", str(record)),
        stderr=subprocess.PIPE,
    )
    seen = 0.0
    with process:
        try:
            assert process.stderr is not None
            for line in process.stderr:  # progress every 2 simulated seconds, at real time
                if "sim: " in line and " s of data" in line:
                    seen = float(line.split("(")[1].split(" s of data")[0])
                    if seen >= 4.0:
                        break
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=30)
        finally:
            process.kill()
    assert seen >= 4.0
    reader = RecordingReader(record)
    stamps = [item.message.stamp_ns for item in reader.messages()]
    assert reader.truncated
    # the simulation had reached `seen` seconds; everything up to a second before is on disk
    assert max(stamps) / 1e9 >= seen - 1.0 - 0.05
    assert min(stamps) == 0  # the file reads from its start
    # the mcap package cannot read it (no summary); recovered, it can, and it holds the same
    recovered = tmp_path / "killed.recovered.mcap"
    assert main(["recover", str(record)]) == 0
    with recovered.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics is not None
    again = RecordingReader(recovered)
    assert [i.message.stamp_ns for i in again.messages()] == stamps
    assert not again.truncated
    assert again.run_metadata() == reader.run_metadata()
    assert summary.statistics.message_count >= len(stamps)  # Foxglove's records too
    assert main(["recover", str(record)]) == 2  # never over an existing file


def test_a_disk_that_fills_up_stops_the_recorder_not_the_run(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sensors = tmp_path / "sensors.mcap"
    code = run("--duration", "20", "--record", "/dev/full", "--record-sensors", str(sensors))
    assert code == 1  # the run finished, and says the full recording failed
    assert "/dev/full: write failed" in caplog.text
    assert "No space left on device" in caplog.text
    counts = RecordingReader(sensors).topic_counts()
    assert counts["/uwb"] == 200 and counts["/imu"] == 1000


def test_an_unwritable_recording_path_is_refused_before_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run("--record", str(tmp_path / "missing" / "x.mcap")) == 2
    assert "does not exist" in capsys.readouterr().err
    assert run("--record", str(tmp_path)) == 2
    assert "is a folder" in capsys.readouterr().err


def test_eval_of_a_truncated_file_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "whole.mcap"
    assert run("--duration", "20", "--record", str(path)) == 0
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    capsys.readouterr()
    assert main(["eval", str(cut), "--json"]) == 0
    captured = capsys.readouterr()
    assert "truncated" in captured.err
    assert json.loads(captured.out)["estimators"]["least_squares"]["n"] > 50


# -- sensors-only, replay, Foxglove ------------------------------------------------------------


def test_sensors_only_recording_replays_to_the_same_estimates(tmp_path: Path) -> None:
    full, sensors, again = (
        tmp_path / "full.mcap",
        tmp_path / "sensors.mcap",
        tmp_path / "again.mcap",
    )
    assert (
        run(
            "--duration",
            "30",
            "--seed",
            "9",
            "--record",
            str(full),
            "--record-sensors",
            str(sensors),
        )
        == 0
    )
    topics = set(RecordingReader(sensors).topic_counts())
    assert topics == {"/uwb", "/imu", "/sync_point", "/ground_truth", "/anchor_config"}
    with sensors.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    assert not any(c.topic.startswith("/foxglove") for c in summary.channels.values())
    assert main(["replay", str(sensors), "--record", str(again)]) == 0

    assert estimates_by_topic(again) == estimates_by_topic(full)


@pytest.mark.parametrize("speed", ["max", "3"])
def test_replay_reproduces_every_estimator_at_any_speed(tmp_path: Path, speed: str) -> None:
    live, out = tmp_path / "live.mcap", tmp_path / "out.mcap"
    assert run("--duration", "3", "--seed", "2", "--record", str(live)) == 0
    assert main(["replay", str(live), "--speed", speed, "--record", str(out), "--no-progress"]) == 0

    def grouped(path: Path) -> dict[str, list[Any]]:
        out: dict[str, list[Any]] = {}
        for item in RecordingReader(path).messages():
            if item.topic.startswith("/estimate/"):
                out.setdefault(item.topic, []).append(item.message)
        return out

    got, want = grouped(out), grouped(live)
    assert set(want) == {f"/estimate/{n}" for n in ("decawave", "least_squares", "least_squares_ma",
        "dead_reckoning", "dead_reckoning_sp", "dead_reckoning_acc", "ekf",
        "ekf_smoothed")}  # fmt: skip
    assert got == want


def test_foxglove_topics_follow_the_documented_schemas(tmp_path: Path) -> None:
    path = tmp_path / "fox.mcap"
    assert run("--duration", "5", "--record", str(path)) == 0
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert names["/foxglove/anchors"] == "foxglove.SceneUpdate"
        assert names["/foxglove/tf"] == "foxglove.FrameTransform"
        assert names["/foxglove/pose/ekf"] == "foxglove.PoseInFrame"
        assert names["/foxglove/pose/ground_truth"] == "foxglove.PoseInFrame"
        seen: dict[str, Any] = {}
        for schema, channel, message in reader.iter_messages():
            if channel.topic.startswith("/foxglove") and channel.topic not in seen:
                payload = json.loads(message.data)
                jsonschema.validate(payload, json.loads(schema.data))
                seen[channel.topic] = payload
    tf = seen["/foxglove/tf"]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "room")
    pose = seen["/foxglove/pose/least_squares"]
    assert pose["frame_id"] == "room" and set(pose["pose"]) == {"position", "orientation"}
    assert set(pose["timestamp"]) == {"sec", "nsec"}
    anchors = seen["/foxglove/anchors"]["entities"]
    spheres = {e["id"]: e["spheres"][0]["pose"]["position"] for e in anchors if e["spheres"]}
    assert spheres["anchor/A1"] == {"x": 2.0, "y": -6.0, "z": 2.0}
    assert {e["id"] for e in anchors} >= {"control_point/P1", "control_point/P4"}


# -- control points -------------------------------------------------------------------------


def test_eval_uses_control_points_without_ground_truth(room: tuple[Path, Path]) -> None:
    with_truth, robot = room
    result = json_of(["eval", str(robot), "--json"])
    assert result["reference"] == "control_points"
    assert result["crlb_rmse_m"] is not None
    ekf = result["estimators"]["ekf"]
    assert ekf["n"] == 8  # B, C, D, A on each of 2 laps
    assert ekf["rmse_m"] < 0.15
    assert [lap["lap"] for lap in result["laps"]] == [1, 2]
    assert result["laps"][0]["estimators"]["ekf"]["n"] == 4
    assert json_of(["eval", str(with_truth), "--json"])["reference"] == "ground_truth"


def test_control_point_errors_are_measured_against_the_surveyed_positions(
    room: tuple[Path, Path], tmp_path: Path
) -> None:
    _, robot = room
    # move control point B by 1 m in the config used for the evaluation: its errors grow by ~1 m
    moved = tmp_path / "moved.toml"
    text = (
        Path(ROOM)
        .read_text()
        .replace('name = "B"\nposition = [0.0, -3.5]', 'name = "B"\nposition = [1.0, -3.5]')
    )
    moved.write_text(text)
    normal = evaluate(robot)
    shifted = evaluate(robot, load_config(moved))
    for a, b in zip(normal.passes, shifted.passes, strict=True):
        if a.name == "B":
            assert b.errors["ekf"] == pytest.approx(math.hypot(1.0, 0.0), abs=0.2)
        else:
            assert b.errors == a.errors


# -- calibration -----------------------------------------------------------------------------


def test_calibrate_recovers_biases_and_heading_offset_and_helps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    biased = tmp_path / "biased.mcap"
    injected = {"A0": 0.25, "A1": -0.15, "A2": 0.0, "A3": 0.4, "A4": 0.1}
    sets = [f"--set=sim.uwb.anchors.{a}.bias_m={b}" for a, b in injected.items()]
    noise = ["--set", "sim.uwb.noise_std=0.2", "--set", "sim.imu.heading_offset_deg=6"]
    # what calibration is checked with: least squares and dead reckoning; the EKFs left out
    light = ["--set", "estimators.ekf_smoothed.enabled=false", "--set",
             "estimators.ekf.enabled=false"]  # fmt: skip
    # two laps of the square (1,357 frames), not sim.toml's five (two and a half times the
    # CPU): each bias within 5 mm of the injected one (within 12 mm with seeds 5 and 6), and
    # the heading offset within 0.03 degrees
    laps = ["--set", "sim.laps=2"]
    assert run("--seed", "4", *noise, *sets, *light, *laps, "--record", str(biased)) == 0
    fragment = tmp_path / "cal.toml"
    capsys.readouterr()
    assert main(["calibrate", str(biased), "--out", str(fragment)]) == 0
    assert "heading offset" in capsys.readouterr().out
    found = tomllib.loads(fragment.read_text())["estimators"]
    for anchor, bias in injected.items():
        assert found["range_bias_m"][anchor] == pytest.approx(bias, abs=0.02), anchor
    assert found["heading_offset_deg"] == pytest.approx(-6.0, abs=1.0)

    replayed = tmp_path / "corrected.mcap"
    scenario = tmp_path / "scenario.toml"
    scenario.write_text("[estimators]\nrange_std_m = 0.2\n")
    assert main(["replay", str(biased), "--config", str(scenario), "--config", str(fragment),
                 *light, "--record", str(replayed)]) == 0  # fmt: skip
    plain = tmp_path / "plain.mcap"
    assert main(["replay", str(biased), "--config", str(scenario), *light,
                 "--record", str(plain)]) == 0  # fmt: skip
    before = evaluate(plain).estimators
    after = evaluate(replayed).estimators
    assert after["least_squares"].rmse_m < 0.8 * before["least_squares"].rmse_m
    assert after["dead_reckoning"].rmse_m < before["dead_reckoning"].rmse_m


def test_calibrate_from_control_points(room: tuple[Path, Path], tmp_path: Path) -> None:
    _, robot = room
    fragment = tmp_path / "cal.toml"
    assert main(["calibrate", str(robot), "--out", str(fragment)]) == 0
    found = tomllib.loads(fragment.read_text())["estimators"]
    assert set(found["range_bias_m"]) == {"A0", "A1", "A2", "A3", "A4"}
    # no bias was injected: what remains is noise, NLoS and the detection geometry (a few cm)
    assert all(abs(b) < 0.25 for b in found["range_bias_m"].values())
    assert found["heading_offset_deg"] == pytest.approx(0.0, abs=2.0)


# -- export, report ----------------------------------------------------------------------------


def test_export_writes_one_flat_csv_per_topic_with_units(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    assert run("--duration", "3", "--record", str(path)) == 0
    folder = tmp_path / "csv"
    assert main(["export", str(path), "--csv", str(folder)]) == 0
    files = {p.name for p in folder.iterdir()}
    assert {
        "uwb.csv",
        "imu.csv",
        "ground_truth.csv",
        "estimate_ekf.csv",
        "anchor_config.csv",
    } <= files
    with (folder / "uwb.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == 30 * 5  # a row per range
    assert {"stamp_ns", "anchor_id", "position.x [m]", "range_m", "firmware.quality [%]"} <= set(
        rows[0]
    )
    frames = [i.message for i in RecordingReader(path).messages() if i.topic == "/uwb"]
    assert float(rows[7]["range_m"]) == frames[1].ranges[2].range_m
    with (folder / "imu.csv").open() as stream:
        header = next(csv.reader(stream))
    assert "linear_acceleration.x [m/s²]" in header and "orientation.w" in header
    with (folder / "estimate_least_squares.csv").open() as stream:
        first = next(csv.DictReader(stream))
    assert "covariance.xx [m²]" in first and float(first["covariance.xx [m²]"]) > 0


@pytest.mark.parametrize("which", ["ground_truth", "control_points"])
def test_report_writes_the_figures_and_a_summary(
    room: tuple[Path, Path], tmp_path: Path, which: str
) -> None:
    recording = room[0] if which == "ground_truth" else room[1]
    out = tmp_path / "report"
    assert main(["report", str(recording), "--out", str(out)]) == 0
    for name in ("trajectories", "error_over_time", "error_cdf", "control_points"):
        data = (out / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
        assert (out / f"{name}.svg").read_text().lstrip().startswith("<?xml")
    summary = (out / "summary.md").read_text()
    assert f"reference: {which}" in summary
    assert "| ekf |" in summary
    assert ("RMSE per lap" in summary) == (which == "control_points")


# -- the original's ROS1 bags ----------------------------------------------------------------


def write_original_bag(path: Path, seconds: float) -> list[Any]:
    """A bag in the original AugBot's format, from a simulated room run; the messages written."""
    from rosbags.rosbag1 import Writer  # noqa: PLC0415

    from augbot.importers.rosbag import typestore  # noqa: PLC0415

    store = typestore()
    types = store.types
    Position, Anchor, Estimate, TagFull, Synch = (
        store.types[n] for n in ("Augbot/msg/position", "Augbot/msg/anchor", "Augbot/msg/estimate",
                                 "Augbot/msg/tagFull", "Augbot/msg/synchPoint")
    )  # fmt: skip
    Imu, Header = types["sensor_msgs/msg/Imu"], types["std_msgs/msg/Header"]
    Time, Quat, Vec = (
        types["builtin_interfaces/msg/Time"],
        types["geometry_msgs/msg/Quaternion"],
        types["geometry_msgs/msg/Vector3"],
    )
    # start half a metre before A, as the original robot did, so the first pass is A
    world = World(load_config(ROOM, ["sim.track.start_m=12.0"]), 5)
    world.start()
    written: list[Any] = []
    with Writer(path) as writer:
        uwb = writer.add_connection("/UWB", "Augbot/msg/tagFull", typestore=store)
        imu = writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        sync = writer.add_connection("/synchPoints", "Augbot/msg/synchPoint", typestore=store)
        est = writer.add_connection("/least_squares", "Augbot/msg/position", typestore=store)
        while world.time_ns < seconds * 1e9:
            for topic, m in world.step():
                t = 1_700_000_000 + m.stamp_ns / 1e9  # the original stamped with the wall clock
                ns = round(t * 1e9)
                whole_s = float(int(t))  # tagFull, anchor, estimate: std::time(nullptr)
                if topic.name == "/uwb":
                    anchors = [
                        Anchor(
                            whole_s,
                            r.anchor_id,
                            Position(r.position.x, r.position.y, r.position.z),
                            r.range_m,
                        )
                        for r in m.ranges
                    ]
                    fw = m.firmware
                    e = Estimate(
                        whole_s,
                        fw.le_us,
                        fw.quality,
                        fw.valid,
                        Position(fw.position.x, fw.position.y, fw.position.z),
                    )
                    writer.write(
                        uwb,
                        ns,
                        store.serialize_ros1(
                            TagFull(whole_s, anchors, len(anchors), e), "Augbot/msg/tagFull"
                        ),
                    )
                    p = m.ranges[0]
                    writer.write(
                        est,
                        ns + 1000,
                        store.serialize_ros1(
                            Position(p.position.x, 0.5, 0.0), "Augbot/msg/position"
                        ),
                    )
                elif topic.name == "/imu":
                    q, w, a = m.orientation, m.angular_velocity, m.linear_acceleration
                    header = Header(0, Time(ns // 1_000_000_000, ns % 1_000_000_000), "imu")
                    zero = np.zeros(9)
                    msg = Imu(
                        header,
                        Quat(q.x, q.y, q.z, q.w),
                        zero,
                        Vec(w.x, w.y, w.z),
                        zero,
                        Vec(a.x, a.y, a.z),
                        zero,
                    )
                    writer.write(imu, ns, store.serialize_ros1(msg, "sensor_msgs/msg/Imu"))
                elif topic.name == "/sync_point":
                    # AlphaBot2_Control.py: t = round(time.time() * 1000), diff in ms too
                    ms = float(round(t * 1000))
                    diff = 0.0 if m.since_previous_s is None else m.since_previous_s * 1000
                    writer.write(
                        sync, ns, store.serialize_ros1(Synch(ms, diff), "Augbot/msg/synchPoint")
                    )
                else:
                    continue
                written.append((topic.name, m))
    return written


def test_an_original_bag_imports_replays_and_evaluates(tmp_path: Path) -> None:
    bag = tmp_path / "original.bag"
    written = write_original_bag(bag, 100.0)
    out = tmp_path / "imported.mcap"
    assert main(["import-rosbag", str(bag), "--out", str(out)]) == 0
    items = list(RecordingReader(out).messages())
    frames = [i.message for i in items if i.topic == "/uwb"]
    sims = [m for t, m in written if t == "/uwb"]
    assert len(frames) == len(sims) == 1000
    offset = 1_700_000_000 * 10**9
    for got, want in zip(frames, sims, strict=True):
        assert abs(got.stamp_ns - (offset + want.stamp_ns)) <= 1000  # float seconds in the bag
        assert [r.range_m for r in got.ranges] == [r.range_m for r in want.ranges]
        assert [r.anchor_id for r in got.ranges] == [r.anchor_id for r in want.ranges]
        assert got.firmware is not None and got.firmware.position == want.firmware.position
    imus = [i.message for i in items if i.topic == "/imu"]
    assert len(imus) == 5000
    assert imus[10].orientation == [m for t, m in written if t == "/imu"][10].orientation
    syncs = [i.message for i in items if i.topic == "/sync_point"]
    assert [s.name for s in syncs] == [m.name for t, m in written if t == "/sync_point"]
    for got, want in zip(syncs, [m for t, m in written if t == "/sync_point"], strict=True):
        assert abs(got.stamp_ns - (offset + want.stamp_ns)) <= 1_000_000  # milliseconds
    assert [s.name for s in syncs][:5] == ["A", "B", "C", "D", "A"]
    assert syncs[1].since_previous_s == pytest.approx(
        [m for t, m in written if t == "/sync_point"][1].since_previous_s
    )
    assert {i.topic for i in items} >= {"/estimate/least_squares", "/anchor_config"}

    replayed = tmp_path / "replayed.mcap"
    config = tmp_path / "room_estimators.toml"
    config.write_text(Path(ROOM).read_text())
    assert main(["replay", str(out), "--config", str(config), "--record", str(replayed)]) == 0
    result = evaluate(replayed)
    assert result.reference == "control_points"
    assert result.estimators["ekf"].n == len(syncs)
    assert result.estimators["ekf"].rmse_m < 0.3


def test_a_broken_bag_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "broken.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 64)
    assert main(["import-rosbag", str(bag), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "broken.bag" in capsys.readouterr().err
    assert (
        main(["import-rosbag", str(tmp_path / "none.bag"), "--out", str(tmp_path / "y.mcap")]) == 2
    )


def test_schema_of_each_message_is_in_every_recording(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    assert run("--duration", "2", "--record", str(path)) == 0
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    stored = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    for kind in (messages.UwbFrame, messages.ImuSample, messages.Estimate, messages.GroundTruth):
        assert stored[messages.schema_name(kind)] == messages.json_schema(kind)


@pytest.mark.parametrize("yaw", [0.0, 1.0, -3.1, 2e-9])
def test_the_fast_pose_encoding_is_the_records_encoding(yaw: float) -> None:
    from augbot.recording.foxglove import (  # noqa: PLC0415
        FRAME,
        Pose,
        PoseInFrame,
        Quaternion,
        Time,
        Vector3,
        pose_json,
    )  # fmt: skip

    record = PoseInFrame(
        Time.of(12_345_678_901), FRAME, Pose(Vector3(1.5, -2.25e-7, 0.15), Quaternion.yaw(yaw))
    )
    fast = pose_json(12_345_678_901, 1.5, -2.25e-7, 0.15, yaw)
    assert fast is not None
    assert json.loads(fast) == json.loads(messages.encode(record))
    assert pose_json(1, float("nan"), 0.0, 0.0, 0.0) is None


# -- rotation ----------------------------------------------------------------------------------


def test_long_runs_rotate_into_complete_files_that_lose_nothing(tmp_path: Path) -> None:
    """Before: one file per run, its indexes held in memory for as long as the run lasted."""
    whole, rotated = tmp_path / "whole.mcap", tmp_path / "part.mcap"
    # 100 s cut every 20 s (the smoother off: the files' rotation is checked, not estimates)
    light = ["--duration", "100", "--set", "estimators.ekf_smoothed.enabled=false"]
    assert run("--seed", "5", *light, "--record", str(whole)) == 0
    assert run("--seed", "5", *light, "--record", str(rotated),
               "--set", "record.max_duration_s=20") == 0  # fmt: skip
    parts = sorted(tmp_path.glob("part*.mcap"))
    assert [p.name for p in parts][:3] == ["part-0001.mcap", "part-0002.mcap", "part-0003.mcap"]
    assert rotated in parts and len(parts) >= 5
    totals: dict[str, int] = {}
    for part in parts:
        with part.open("rb") as stream:
            summary = make_reader(stream).get_summary()  # the mcap package reads each, indexed
        assert summary is not None and summary.statistics is not None
        reader = RecordingReader(part)
        counts = reader.topic_counts()
        assert counts["/anchor_config"] >= 1  # each file holds the layout in force
        assert reader.run_metadata()["config"]  # and replays on its own
        stamps = [i.message.stamp_ns for i in reader.messages() if i.topic == "/uwb"]
        assert stamps and stamps[-1] - stamps[0] < 20 * 10**9
        for topic, n in counts.items():
            totals[topic] = totals.get(topic, 0) + n
    reference = RecordingReader(whole).topic_counts()
    for topic in ("/uwb", "/imu", "/ground_truth", "/estimate/ekf", "/estimate/least_squares",
                  "/sync_point"):  # fmt: skip
        assert totals[topic] == reference[topic], topic  # nothing lost, nothing twice

    sized = tmp_path / "sized" / "s.mcap"
    sized.parent.mkdir()
    assert run("--seed", "5", "--duration", "120", "--record", str(sized),
               "--set", "record.max_size_mb=0.5") == 0  # fmt: skip
    files = sorted(sized.parent.glob("*.mcap"))
    assert len(files) >= 3
    assert all(f.stat().st_size < 0.5e6 + 1.2e6 for f in files)  # the limit, plus a chunk or so


def test_export_gives_each_setting_changed_while_running_a_row(tmp_path: Path) -> None:
    """Before: one cell holding the settings' Python repr."""
    from augbot.messages import EstimatorSettings, Setting  # noqa: PLC0415
    from augbot.recording import RecordingWriter  # noqa: PLC0415

    path = tmp_path / "settings.mcap"
    taken = EstimatorSettings(
        5, (Setting("estimators.ekf.gate_sigma", 5.0), Setting("estimators.ekf.accel_noise", 1.0)),
        "ekf",
    )  # fmt: skip
    with RecordingWriter(path) as writer:
        writer.write("/estimator_config", taken)
    assert main(["export", str(path), "--csv", str(tmp_path / "csv")]) == 0
    with (tmp_path / "csv" / "estimator_config.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    assert rows == [
        {"stamp_ns": "5", "estimator": "ekf", "key": "estimators.ekf.gate_sigma", "value": "5.0"},
        {"stamp_ns": "5", "estimator": "ekf", "key": "estimators.ekf.accel_noise", "value": "1.0"},
    ]
