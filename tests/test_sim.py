"""The first simulator: the original's square, its sensors and control points, repeatable."""

from __future__ import annotations

import itertools
import math
from collections import Counter, defaultdict
from typing import Any

import pytest

from augbot import messages
from augbot.config import Config, load_config
from augbot.messages import ImuSample, UwbFrame
from augbot.sim.world import World, wrap_angle


def run_world(config: Config, seed: int, until_s: float | None = None) -> list[tuple[str, Any]]:
    world = World(config, seed)
    out = [(topic.name, message) for topic, message in world.start()]
    while not world.finished and (until_s is None or world.time_ns < until_s * 1e9):
        out.extend((topic.name, message) for topic, message in world.step())
    return out


def test_same_seed_same_bytes_other_seed_other_noise() -> None:
    config = Config()
    first = [(t, messages.encode(m)) for t, m in run_world(config, 7, until_s=20)]
    again = [(t, messages.encode(m)) for t, m in run_world(config, 7, until_s=20)]
    other = [(t, messages.encode(m)) for t, m in run_world(config, 8, until_s=20)]
    assert first == again
    assert [t for t, _ in first] == [t for t, _ in other]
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


def test_drives_the_square_and_passes_every_corner_each_lap() -> None:
    config = load_config(None, ["sim.uwb.noise_std=0", "sim.imu.heading_noise_std_deg=0"])
    out = run_world(config, 1)
    truth = [m for t, m in out if t == "/ground_truth"]
    # on the square's edges at all times
    for g in truth:
        on_x_edge = min(abs(g.x), abs(g.x + 10)) < 1e-6
        on_y_edge = min(abs(g.y), abs(g.y + 10)) < 1e-6
        assert on_x_edge or on_y_edge, (g.x, g.y)
        assert -10 - 1e-6 <= g.x <= 1e-6 and -10 - 1e-6 <= g.y <= 1e-6
    # top speed 0.7 m/s
    speeds = [
        math.hypot(b.x - a.x, b.y - a.y) / ((b.stamp_ns - a.stamp_ns) / 1e9)
        for a, b in itertools.pairwise(truth)
    ]
    assert max(speeds) == pytest.approx(0.7, rel=1e-6)
    syncs = [m for t, m in out if t == "/sync_point"]
    # the start corner P4, then P1..P4 on each of the 5 laps
    assert [s.name for s in syncs] == ["P4"] + ["P1", "P2", "P3", "P4"] * 5
    assert syncs[0].since_previous_s is None
    edge_time = 10 / 0.7 + (math.pi / 2) / 1.0
    for sync in syncs[2:]:
        assert sync.since_previous_s == pytest.approx(edge_time, abs=0.05)


def test_noise_free_sensors_match_the_truth() -> None:
    config = load_config(None, ["sim.uwb.noise_std=0", "sim.imu.heading_noise_std_deg=0"])
    out = run_world(config, 3, until_s=30)
    truth_at: dict[int, Any] = {m.stamp_ns: m for t, m in out if t == "/ground_truth"}
    for topic, message in out:
        if topic == "/uwb":
            assert isinstance(message, UwbFrame)
            g = truth_at[message.stamp_ns]
            for r in message.ranges:
                p = r.position
                expected = math.sqrt((p.x - g.x) ** 2 + (p.y - g.y) ** 2 + (p.z - 0.15) ** 2)
                assert r.range_m == pytest.approx(expected, abs=1e-9)
        elif topic == "/imu":
            assert isinstance(message, ImuSample)
            q = message.orientation
            yaw = 2 * math.atan2(q.z, q.w)
            assert wrap_angle(yaw - truth_at[message.stamp_ns].yaw_rad) == pytest.approx(
                0, abs=1e-9
            )
            assert message.linear_acceleration.z == pytest.approx(9.80665)


def test_range_noise_has_the_configured_mean_and_spread() -> None:
    config = load_config(None, ["sim.uwb.noise_mean=0.2", "sim.uwb.noise_std=0.5"])
    out = run_world(config, 11, until_s=120)
    truth_at = {m.stamp_ns: m for t, m in out if t == "/ground_truth"}
    errors: dict[str, list[float]] = defaultdict(list)
    for topic, frame in out:
        if topic != "/uwb":
            continue
        g = truth_at[frame.stamp_ns]
        for r in frame.ranges:
            p = r.position
            true = math.sqrt((p.x - g.x) ** 2 + (p.y - g.y) ** 2 + (p.z - 0.15) ** 2)
            errors[r.anchor_id].append(r.range_m - true)
    everything = [e for per_anchor in errors.values() for e in per_anchor]
    mean = sum(everything) / len(everything)
    std = math.sqrt(sum((e - mean) ** 2 for e in everything) / len(everything))
    assert len(everything) == 6000
    assert mean == pytest.approx(0.2, abs=0.03)
    assert std == pytest.approx(0.5, abs=0.03)
