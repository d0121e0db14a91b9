"""Estimators right on platforms other than the AlphaBot2: a tag carried by a person looking about
as they walk (``sim_handheld.toml``), a drone climbing and spinning under anchors at one height
(``sim_drone.toml``); the simulator's holonomic body behind both."""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from augbot.cli import main
from augbot.config import load_config
from augbot.estimators.ekf import Ekf
from augbot.messages import AnchorRange, Point, UwbFrame
from augbot.sim.world import World
from augbot.topics import GROUND_TRUTH, IMU
from tests.conftest import CONFIGS, only_estimators

HANDHELD = CONFIGS / "sim_handheld.toml"
DRONE = CONFIGS / "sim_drone.toml"
#: sim_drone.toml's drone under anchors at two heights, nothing of its height or noise said.
DRONE_TWO_HEIGHTS = CONFIGS / "sim_drone_two_heights.toml"


def simulate_and_eval(config: Path, seed: int, folder: Path, *extra: str) -> dict[str, Any]:
    path = folder / f"{config.stem}_{seed}.mcap"
    assert main(["run", "--mode", "sim", "--config", str(config), "--seed", str(seed), "--speed",
                 "max", "--record", str(path), "--no-progress", *extra]) == 0  # fmt: skip
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["eval", str(path), "--json"]) == 0
    result: dict[str, Any] = json.loads(out.getvalue())
    return result


def test_the_walker_looks_about_and_the_drone_spins_and_climbs() -> None:
    walker = World(load_config(HANDHELD), 1)
    truths, headings, travels = [], [], []
    last = None
    for _ in range(30 * walker.config.sim.physics_hz):
        for topic, message in walker.step():
            if topic is GROUND_TRUTH:
                if last is not None and math.dist((message.x, message.y), last) > 0.01:
                    travel = math.atan2(message.y - last[1], message.x - last[0])
                    headings.append(message.yaw_rad)
                    travels.append(travel)
                last = (message.x, message.y)
                truths.append(message)
    off = [abs(math.remainder(h - t, math.tau)) for h, t in zip(headings, travels, strict=True)]
    assert max(off) > math.radians(60)  # it looks 70° away from where it walks
    assert np.mean(off) > math.radians(30)
    speeds = [math.dist((a.x, a.y), (b.x, b.y)) * 50 for a, b in itertools.pairwise(truths)]
    assert max(speeds) == pytest.approx(1.2, abs=0.1)
    assert all(t.z is None for t in truths)  # a fixed tag height: not given

    drone = World(load_config(DRONE), 1)
    yaws, heights, compass = [], [], []
    for _ in range(40 * drone.config.sim.physics_hz):
        for topic, message in drone.step():
            if topic is GROUND_TRUTH:
                yaws.append(message.yaw_rad)
                heights.append(message.z)
            elif topic is IMU:
                compass.append(message)
    assert np.unwrap(yaws)[-1] - yaws[0] > 2 * math.tau  # full circles, 0.5 rad/s for 40 s
    assert min(heights) == pytest.approx(0.3, abs=0.01)
    assert max(heights) == pytest.approx(2.0, abs=0.01)
    assert len(compass) == 40 * 50


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_handheld_the_holonomic_ekf_beats_least_squares(seed: int, tmp_path: Path) -> None:
    result = simulate_and_eval(HANDHELD, seed, tmp_path)
    stats = result["estimators"]
    assert stats["ekf"]["n"] == stats["least_squares"]["n"] > 1000
    assert stats["ekf"]["rmse_m"] <= 0.6 * stats["least_squares"]["rmse_m"]
    assert stats["ekf_smoothed"]["rmse_m"] <= 0.8 * stats["ekf"]["rmse_m"]
    assert "dead_reckoning" not in stats  # nobody configured its speed and start here
    # no motion model configured: the multiple-model EKF finds the walker holonomic
    assert result["motion_models"]["ekf"]["holonomic"] > 0.95


def test_handheld_the_differential_drive_model_stops_trusting_the_compass(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Before: heading = compass = direction of travel, fused throughout: 0.71 m against least
    squares' 0.26 m. The compass looks about; the walker does not walk where it looks."""
    with caplog.at_level(logging.WARNING):
        result = simulate_and_eval(
            HANDHELD, 1, tmp_path, "--set", "estimators.ekf.motion_model='differential_drive'",
            # the wrong model's innovations are its own error, not the ranges' noise: learnt,
            # they would loosen it further (0.31 m)
            "--set", "estimators.ekf.learn_noise=false",
        )  # fmt: skip
    warned = [r.getMessage() for r in caplog.records if "the compass disagrees" in r.getMessage()]
    assert len(warned) == 1  # once: the ekf and its smoother share one forward filter
    assert warned[0].startswith("ekf: tag person0")
    counts = result["refused"]["ekf"]
    assert counts["compass_disagrees"] == 1
    # nearly all of the run's compass samples: 4 stretches of 2.1 m disagree within the first
    # 15-21 s of 147 (where the stretches start follows the filter's track: 86% of the samples
    # since the ranges' common offset is a state of this model too, more than 90% before)
    assert counts["compass_unused"] > 0.85 * 50 * 147
    # the wrong model without its wrong compass: once it is dropped (from 30 s), better than
    # least squares (measured 0.17 against 0.26 m); over the whole run, with the 15-21 s of the
    # wrong compass before the check is sure (0.52-0.72 m), 1.0-1.3 times, not 2.7
    stats = result["estimators"]
    assert stats["ekf"]["rmse_m"] < 1.4 * stats["least_squares"]["rmse_m"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["eval", str(tmp_path / f"{HANDHELD.stem}_1.mcap"), "--from", "30",
                     "--json"]) == 0  # fmt: skip
    later = json.loads(out.getvalue())["estimators"]
    assert later["ekf"]["rmse_m"] < 0.8 * later["least_squares"]["rmse_m"]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_drone_a_fused_3d_estimate_beats_3d_least_squares(seed: int, tmp_path: Path) -> None:
    result = simulate_and_eval(DRONE, seed, tmp_path)
    in_3d = result["estimators_3d"]
    assert in_3d["ekf"]["n"] > 1500
    assert in_3d["ekf"]["rmse_m"] <= 0.8 * in_3d["least_squares"]["rmse_m"]
    assert in_3d["ekf_smoothed"]["rmse_m"] < in_3d["ekf"]["rmse_m"]
    # nothing configured but the anchors: 3D (z measured, not the prior's), and holonomic
    assert in_3d["ekf"]["z_from_prior"] < 0.05 and in_3d["least_squares"]["z_from_prior"] < 0.05
    assert result["motion_models"]["ekf"]["holonomic"] > 0.95
    # anchors at one height: least squares holds z by the prior, and says so
    refused = result["refused"]
    assert refused["least_squares"]["z_prior"] == refused["least_squares"]["frames_in"]
    for name, counts in refused.items():
        if "frames_in" in counts:
            assert counts["frames_without_estimate"] <= 0.01 * counts["frames_in"], name
    assert "estimators_3d" in result and "crlb_noise" in result


def test_drone_under_anchors_at_two_heights_is_3d_with_the_default_range_noise(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Before: the default range_std_m (0.5 m) made z look unmeasurable (±0.67 m against ±0.25
    asked), so every estimator stayed 2D: 3D errors of 1.16 m, the prior's height."""
    config = DRONE_TWO_HEIGHTS
    assert {a.position[2] for a in load_config(config).anchors} == {0.0, 2.2}
    with caplog.at_level(logging.INFO, logger="augbot.estimators.dimensions"):
        result = simulate_and_eval(config, 1, tmp_path, "--duration", "80",
                                   *only_estimators("least_squares", "ekf"))  # fmt: skip
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("dimensions")]
    assert said == [said[0]] and said[0].startswith("dimensions = 3 (auto)")
    assert "a line-of-sight tag's, the anchors being a 3D installation" in said[0]
    in_3d = result["estimators_3d"]
    assert in_3d["ekf"]["z_from_prior"] < 0.05 and in_3d["least_squares"]["z_from_prior"] < 0.05
    assert in_3d["least_squares"]["rmse_m"] < 0.25
    assert in_3d["ekf"]["rmse_m"] <= 0.8 * in_3d["least_squares"]["rmse_m"]
    assert result["estimators"]["ekf"]["rmse_m"] < result["estimators"]["least_squares"]["rmse_m"]


def test_a_3d_filter_that_drifts_above_level_anchors_is_reflected_back() -> None:
    config = load_config(DRONE, ["estimators.ekf.motion_model='holonomic'"])
    ekf = Ekf.from_config(config)
    anchors = [(a.id, a.position) for a in config.anchors]

    def frame(stamp: int, z: float) -> UwbFrame:
        x, y = 4.0, 3.0
        ranges = tuple(AnchorRange(i, Point(*p), math.dist(p, (x, y, z))) for i, p in anchors)
        return UwbFrame(stamp, "d", ranges)

    [first] = ekf.update(frame(1, 1.0))
    assert first.position.z == pytest.approx(1.0, abs=0.15)
    filters = ekf.bank.current("d")
    assert filters is not None
    filters.state[4] = 4.2  # the mirror of 1.0 across the anchors' plane (about 2.6 m)
    [after] = ekf.update(frame(100_000_000, 1.0))
    assert ekf.rejected["mirror_side"] == 1
    assert after.position.z < 2.0
