"""The simulator: physics, both controllers, sensor models, NLoS, control points, repeatability."""

from __future__ import annotations

import itertools
import math
from collections import Counter, defaultdict
from typing import Any

import pytest

from augbot import messages
from augbot.config import Config, load_config
from augbot.drive.control import MotorPower
from augbot.messages import Anchor, ImuSample, Point, UwbFrame, VelocityCommand
from augbot.sim.world import World, wrap_angle
from tests.conftest import CONFIGS

ROOM = CONFIGS / "sim_room.toml"
QUIET = [
    "sim.uwb.noise_std=0",
    "sim.uwb.nlos.enabled=false",
    "sim.uwb.resolution_m=0",
    "sim.imu.heading_noise_std_deg=0",
]


def run_world(config: Config, seed: int, until_s: float | None = None) -> list[tuple[str, Any]]:
    world = World(config, seed)
    out = [(topic.name, message) for topic, message in world.start()]
    while not world.finished and (until_s is None or world.time_ns < until_s * 1e9):
        out.extend((topic.name, message) for topic, message in world.step())
    return out


def true_range(r: messages.AnchorRange, x: float, y: float, z: float = 0.15) -> float:
    p = r.position
    return math.sqrt((p.x - x) ** 2 + (p.y - y) ** 2 + (p.z - z) ** 2)


@pytest.mark.parametrize("scenario", [None, ROOM], ids=["square", "room"])
def test_same_seed_same_bytes_other_seed_other_noise(scenario: Any) -> None:
    config = load_config(scenario)
    first = [(t, messages.encode(m)) for t, m in run_world(config, 7, until_s=20)]
    again = [(t, messages.encode(m)) for t, m in run_world(config, 7, until_s=20)]
    other = [(t, messages.encode(m)) for t, m in run_world(config, 8, until_s=20)]
    assert first == again
    assert {t for t, _ in first} >= {"/uwb", "/imu", "/ground_truth", "/sync_point"}
    assert first != other


def test_rates_and_topics() -> None:
    out = run_world(Config(), 1, until_s=10)
    counts = Counter(topic for topic, _ in out)
    assert counts["/ground_truth"] == 1 + 500  # the pose at t=0, then 50 Hz
    assert counts["/imu"] == 500
    assert counts["/uwb"] == 100
    assert counts["/anchor_config"] == 1
    frames = [m for t, m in out if t == "/uwb"]
    assert all(len(f.ranges) == 5 for f in frames)
    assert [f.stamp_ns for f in frames[:3]] == [100_000_000, 200_000_000, 300_000_000]


def test_square_drives_the_originals_square_and_passes_every_corner_each_lap() -> None:
    out = run_world(load_config(None, QUIET), 1)
    truth = [m for t, m in out if t == "/ground_truth"]
    for g in truth:
        off_square = min(abs(g.x), abs(g.x + 10), abs(g.y), abs(g.y + 10))
        assert off_square < 0.01, (g.x, g.y)
    speeds = [
        math.hypot(b.x - a.x, b.y - a.y) / ((b.stamp_ns - a.stamp_ns) / 1e9)
        for a, b in itertools.pairwise(truth)
    ]
    assert max(speeds) == pytest.approx(0.7, rel=1e-3)
    syncs = [m for t, m in out if t == "/sync_point"]
    # the start corner P4, then P1..P4 on each of the 5 laps
    assert [s.name for s in syncs] == ["P4"] + ["P1", "P2", "P3", "P4"] * 5
    assert [s.index for s in syncs[1:5]] == [0, 1, 2, 3]
    assert syncs[0].since_previous_s is None
    edges = [s.since_previous_s for s in syncs[2:]]
    assert max(edges) - min(edges) < 0.05  # every edge takes the same time
    assert 10 / 0.7 < min(edges) < 10 / 0.7 + 5


def test_room_line_follow_five_laps_on_the_tape_past_every_control_point() -> None:
    world = World(load_config(ROOM), 3)
    names = []
    deviation = 0.0
    world.start()
    while not world.finished:
        for topic, message in world.step():
            if topic.name == "/sync_point":
                names.append(message.name)
        deviation = max(deviation, world.lateral_deviation())
        assert world.time_ns < 1000e9, "the robot did not finish its laps"
    assert world.laps_done >= 5
    assert deviation < 0.03
    assert names == ["B", "C", "D", "A"] * 5
    lap_s = world.time_ns / 1e9 / world.laps_done
    assert world.track is not None
    assert world.track.length / lap_s == pytest.approx(0.15, abs=0.01)  # the original's speed


def test_sync_points_report_the_time_since_the_previous_one() -> None:
    out = run_world(load_config(ROOM, ["sim.laps=1"]), 2)
    syncs = [m for t, m in out if t == "/sync_point"]
    for previous, current in itertools.pairwise(syncs):
        assert current.since_previous_s == pytest.approx(
            (current.stamp_ns - previous.stamp_ns) / 1e9
        )


@pytest.mark.parametrize("scenario", [None, ROOM], ids=["square", "room"])
def test_noise_free_sensors_match_the_truth(scenario: Any) -> None:
    config = load_config(scenario, QUIET)
    out = run_world(config, 3, until_s=30)
    truth_at: dict[int, Any] = {m.stamp_ns: m for t, m in out if t == "/ground_truth"}
    frames = imus = 0
    for topic, message in out:
        if topic == "/uwb":
            assert isinstance(message, UwbFrame)
            g = truth_at[message.stamp_ns]
            for r in message.ranges:
                assert r.range_m == pytest.approx(true_range(r, g.x, g.y), abs=1e-9)
            assert message.firmware is not None
            assert message.firmware.quality == 100
            assert message.firmware.position.x == pytest.approx(g.x, abs=0.006)
            frames += 1
        elif topic == "/imu":
            assert isinstance(message, ImuSample)
            q = message.orientation
            yaw = 2 * math.atan2(q.z, q.w)
            # the micro:bit reports whole degrees
            assert (
                abs(math.degrees(wrap_angle(yaw - truth_at[message.stamp_ns].yaw_rad)))
                <= 0.5 + 1e-9
            )
            assert message.linear_acceleration.z == pytest.approx(9.80665)
            imus += 1
    assert frames == 300
    assert imus == 1500


def test_range_noise_has_the_configured_mean_spread_and_per_anchor_bias() -> None:
    config = load_config(
        None,
        ["sim.uwb.noise_mean=0.2", "sim.uwb.noise_std=0.5", "sim.uwb.anchors.A2.bias_m=0.4",
         "sim.uwb.anchors.A3.noise_std=0.05"],
    )  # fmt: skip
    out = run_world(config, 11, until_s=120)
    truth_at = {m.stamp_ns: m for t, m in out if t == "/ground_truth"}
    errors: dict[str, list[float]] = defaultdict(list)
    for topic, frame in out:
        if topic == "/uwb":
            g = truth_at[frame.stamp_ns]
            for r in frame.ranges:
                errors[r.anchor_id].append(r.range_m - true_range(r, g.x, g.y))

    def stats(values: list[float]) -> tuple[float, float]:
        mean = sum(values) / len(values)
        return mean, math.sqrt(sum((e - mean) ** 2 for e in values) / len(values))

    assert len(errors["A0"]) == 1200
    for anchor, (mean, std) in {
        "A0": (0.2, 0.5), "A1": (0.2, 0.5), "A2": (0.6, 0.5), "A3": (0.2, 0.05), "A4": (0.2, 0.5),
    }.items():  # fmt: skip
        got_mean, got_std = stats(errors[anchor])
        assert got_mean == pytest.approx(mean, abs=4 * std / math.sqrt(1200)), anchor
        assert got_std == pytest.approx(std, rel=0.1), anchor


def test_dropouts_range_limit_and_resolution() -> None:
    config = load_config(
        None,
        ["sim.uwb.anchors.A1.dropout_probability=0.5", "sim.uwb.max_range_m=11",
         "sim.uwb.resolution_m=0.01", "sim.uwb.noise_std=0"],
    )  # fmt: skip
    out = run_world(config, 5, until_s=60)
    truth_at = {m.stamp_ns: m for t, m in out if t == "/ground_truth"}
    anchors = {a.id: a.position for a in config.anchors}
    seen: Counter[str] = Counter()
    in_reach: Counter[str] = Counter()
    for topic, frame in out:
        if topic != "/uwb":
            continue
        g = truth_at[frame.stamp_ns]
        for anchor_id, (ax, ay, az) in anchors.items():
            if math.sqrt((ax - g.x) ** 2 + (ay - g.y) ** 2 + (az - 0.15) ** 2) <= 11:
                in_reach[anchor_id] += 1
        for r in frame.ranges:
            seen[r.anchor_id] += 1
            true = true_range(r, g.x, g.y)
            assert true <= 11
            assert r.range_m == pytest.approx(round(true, 2), abs=1e-9)
    assert seen["A1"] == pytest.approx(in_reach["A1"] / 2, rel=0.15)
    for anchor_id in ("A0", "A2", "A3", "A4"):
        assert seen[anchor_id] == in_reach[anchor_id]
    assert in_reach["A0"] < 600  # A0 at (-1, 2) is beyond 11 m from the far corner


def test_a_wall_biases_one_anchor_on_the_half_of_the_track_it_hides() -> None:
    # A wall along x = -5 between y = -13 and y = 3 hides A0 and A1 (x > -5) from the west half
    # of the square (x < -5), and hides A3/A4 from the east half; keep only A1 and A3 beside it
    # and check both halves.
    config = load_config(
        None,
        [*QUIET, "sim.uwb.nlos.enabled=true", "sim.uwb.nlos.distribution='constant'",
         "sim.uwb.nlos.delay_m=0.5", "sim.uwb.nlos.extra_std_m=0",
         "sim.obstacles=[{name='wall', points=[[-5.0, -8.5], [-5.0, -1.5]]}]"],
    )  # fmt: skip
    out = run_world(config, 1, until_s=200)
    truth_at = {m.stamp_ns: m for t, m in out if t == "/ground_truth"}
    biased: dict[str, set[str]] = defaultdict(set)
    clean: dict[str, set[str]] = defaultdict(set)
    for topic, frame in out:
        if topic != "/uwb":
            continue
        g = truth_at[frame.stamp_ns]
        half = "west" if g.x < -5 else "east"
        for r in frame.ranges:
            error = r.range_m - true_range(r, g.x, g.y)
            (biased if abs(error - 0.5) < 1e-9 else clean)[r.anchor_id].add(half)
            assert abs(error) < 1e-9 or abs(error - 0.5) < 1e-9
    # A1 (2, -6) sees the west half's middle only through the wall; A3 (-12, -12) the east half's
    assert "west" in biased["A1"] and "east" not in biased["A1"]
    assert "east" in biased["A3"] and "west" not in biased["A3"]
    assert clean["A1"] >= {"east"} and clean["A3"] >= {"west"}


def test_room_tables_block_some_anchors_some_of_the_time() -> None:
    world = World(load_config(ROOM, ["sim.laps=1"]), 1)
    blocked: Counter[str] = Counter()
    frames = 0
    world.start()
    while not world.finished:
        for topic, frame in world.step():
            if topic.name == "/uwb":
                frames += 1
                blocked.update(world.uwb.last_blocked)
                if world.uwb.last_blocked:
                    assert frame.firmware is None or frame.firmware.quality < 100
    assert blocked, "no NLoS at all in the room"
    assert all(count < frames for count in blocked.values())


def test_imu_offset_and_drift() -> None:
    config = load_config(
        None,
        ["sim.imu.heading_noise_std_deg=0", "sim.imu.heading_offset_deg=7",
         "sim.imu.heading_drift_deg_s=0.1"],
    )  # fmt: skip
    out = run_world(config, 1, until_s=60)
    truth_at = {m.stamp_ns: m for t, m in out if t == "/ground_truth"}
    for topic, sample in out:
        if topic == "/imu":
            q = sample.orientation
            error = math.degrees(
                wrap_angle(2 * math.atan2(q.z, q.w) - truth_at[sample.stamp_ns].yaw_rad)
            )
            assert error == pytest.approx(7 + 0.1 * sample.stamp_ns / 1e9, abs=0.5 + 1e-9)


def test_heading_noise_spread() -> None:
    out = run_world(Config(), 9, until_s=100)
    truth_at = {m.stamp_ns: m for t, m in out if t == "/ground_truth"}
    errors = []
    for topic, sample in out:
        if topic == "/imu":
            q = sample.orientation
            errors.append(
                math.degrees(
                    wrap_angle(2 * math.atan2(q.z, q.w) - truth_at[sample.stamp_ns].yaw_rad)
                )
            )
    std = math.sqrt(sum(e * e for e in errors) / len(errors))
    assert std == pytest.approx(4.0, rel=0.05)


def test_live_anchor_changes_move_add_and_remove() -> None:
    world = World(load_config(None, QUIET), 1)
    world.start()
    while world.time_ns < 5e9:
        world.step()
    layout = world.set_anchors(
        [Anchor("A0", Point(5.0, 5.0, 2.0)), Anchor("N1", Point(-3.0, -3.0, 1.0))]
    )
    assert layout.stamp_ns == world.time_ns
    assert [a.anchor_id for a in layout.anchors] == ["A0", "N1"]
    frame = None
    while frame is None:
        for topic, message in world.step():
            if topic.name == "/uwb":
                frame = message
    x, y, _ = world.robot.pose
    assert [r.anchor_id for r in frame.ranges] == ["A0", "N1"]
    for r in frame.ranges:
        assert r.range_m == pytest.approx(true_range(r, x, y), abs=1e-9)


def test_motor_power_and_velocity_commands_move_the_body() -> None:
    world = World(load_config(None, QUIET), 1)
    robot = world.robot
    robot.set_power(MotorPower(35, 35))
    for _ in range(300):
        robot.apply_wheel_forces()
        world.space.step(world.dt)
    vx, vy = robot.body.velocity
    assert math.hypot(vx, vy) == pytest.approx(0.35 * 0.7, rel=1e-3)  # steady state after 3 s
    assert robot.body.angular_velocity == pytest.approx(0, abs=1e-9)
    robot.command(VelocityCommand(0, 0.0, 1.0))
    for _ in range(300):
        robot.apply_wheel_forces()
        world.space.step(world.dt)
    assert robot.body.angular_velocity == pytest.approx(1.0, rel=1e-3)
    assert math.hypot(*robot.body.velocity) == pytest.approx(0, abs=1e-3)
    # inertia: one step after a command change the body has not caught up yet
    robot.command(VelocityCommand(0, 0.5, 0.0))
    robot.apply_wheel_forces()
    world.space.step(world.dt)
    assert 0 < math.hypot(*robot.body.velocity) < 0.25


def test_the_simulated_firmware_does_not_claim_quality_for_near_collinear_anchors() -> None:
    """Before: anchors within 7 cm of one line gave quality 100 to a fix hundreds of metres off."""
    line = [
        {"id": f"L{i}", "position": [5.0 * i, y, 2.0]}
        for i, y in enumerate((0.0, 0.05, -0.03, 0.07))
    ]
    config = Config.model_validate(
        {"anchors": line, "sim": {"uwb": {"noise_std": 0.05, "max_range_m": 100.0}}}
    )
    world = World(config, 1)
    world.start()
    qualities = []
    while len(qualities) < 50:
        for topic, message in world.step():
            if topic.name == "/uwb" and message.firmware is not None:
                qualities.append(message.firmware.quality)
    assert max(qualities) <= 40
