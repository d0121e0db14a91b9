"""``augbot calibrate`` knows its limits: per tag–anchor link biases with their uncertainty, a
heading offset only when the compass agrees with the truth by a constant, a refusal (exit 2) when
too little was measured, and ``--json`` saying all of it."""

from __future__ import annotations

import contextlib
import io
import json
import math
import random
import tomllib
from pathlib import Path
from typing import Any

import pytest

from augbot.cli import main
from augbot.config import Config, load_config
from augbot.estimators import Common
from augbot.estimators.least_squares import LeastSquares
from augbot.messages import (
    AnchorRange,
    GroundTruth,
    ImuSample,
    Point,
    Quaternion,
    UwbFrame,
    Vector3,
)
from augbot.recording import RUN_METADATA, RecordingWriter

ANCHORS = {"A0": (0.0, 0.0), "A1": (6.0, 0.0), "A2": (6.0, 5.0), "A3": (0.0, 5.0)}
ANCHOR_Z = 1.5
#: tag → anchor → bias: the same anchor differs by 0.1 m between the two tags
LINKS = {
    "t0": {"A0": 0.10, "A1": 0.20, "A2": 0.05, "A3": 0.30},
    "t1": {"A0": 0.20, "A1": 0.10, "A2": 0.15, "A3": 0.20},
}
TAG_Z = 0.2


def write_recording(
    path: Path, seconds: float, *, heading_wobble_deg: float = 0.0, offset_deg: float = 5.0
) -> None:
    """Two tags circling at 10 Hz with per-link biased ranges (2 cm noise) and a ground truth;
    an IMU whose yaw reads ``offset_deg`` more than the truth, plus a slow wobble."""
    rng = random.Random(3)
    config = Config.model_validate({"tag": {"height_m": TAG_Z}})
    with RecordingWriter(path) as writer:
        described = config.model_dump_json()
        metadata = {"mode": "import", "data_mode": "import", "config": described}
        writer.add_metadata(RUN_METADATA, {**metadata, "data_config": described})
        for k in range(int(seconds * 10)):
            t = k / 10
            stamp = int(t * 1e9) + 1_000_000_000
            for n, (tag, biases) in enumerate(LINKS.items()):
                a = 0.3 * t + n
                x, y, yaw = 3 + 1.5 * math.cos(a), 2.5 + 1.5 * math.sin(a), a + math.pi / 2
                writer.write("/ground_truth", GroundTruth(stamp, tag, x, y, yaw))
                ranges = tuple(
                    AnchorRange(
                        anchor,
                        Point(ax, ay, ANCHOR_Z),
                        math.dist((ax, ay, ANCHOR_Z), (x, y, TAG_Z))
                        + biases[anchor]
                        + rng.gauss(0, 0.02),
                    )
                    for anchor, (ax, ay) in ANCHORS.items()
                )
                writer.write("/uwb", UwbFrame(stamp, tag, ranges))
                wobble = math.radians(heading_wobble_deg) * math.sin(0.05 * t * math.tau)
                reading = yaw + math.radians(offset_deg) + wobble
                zero = Vector3(0.0, 0.0, 0.0)
                q = Quaternion(0.0, 0.0, math.sin(reading / 2), math.cos(reading / 2))
                imu = ImuSample(stamp, tag, q, zero, zero)
                writer.write("/imu", imu)


def calibrate_json(path: Path, fragment: Path) -> dict[str, Any]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["calibrate", str(path), "--out", str(fragment), "--json"]) == 0
    result: dict[str, Any] = json.loads(out.getvalue())
    return result


def test_each_tag_anchor_link_gets_its_own_bias_with_an_uncertainty(tmp_path: Path) -> None:
    recording = tmp_path / "two_tags.mcap"
    write_recording(recording, 60)
    fragment = tmp_path / "cal.toml"
    found = calibrate_json(recording, fragment)
    assert found["reference"] == "ground_truth"
    for tag, biases in LINKS.items():
        for anchor, bias in biases.items():
            link = found["links"][tag][anchor]
            assert link["bias_m"] == pytest.approx(bias, abs=0.01), (tag, anchor)
            assert link["samples"] == 600
            assert 0 < link["uncertainty_m"] < 0.01
            assert link["spread_m"] == pytest.approx(0.02, abs=0.005)
    # the anchor's own figure pools both tags
    assert found["anchors"]["A3"]["bias_m"] == pytest.approx(0.25, abs=0.01)
    written = tomllib.loads(fragment.read_text())["estimators"]
    assert written["link_bias_m"]["t0"]["A3"] == pytest.approx(0.30, abs=0.01)
    assert written["range_bias_m"]["A3"] == pytest.approx(0.25, abs=0.01)

    # the fragment loads, and least squares then subtracts each link's own bias
    config = load_config([fragment])
    assert config.estimators.link_bias_m["t1"]["A1"] == pytest.approx(0.10, abs=0.01)
    common = Common.of(config)
    solver = LeastSquares(config.estimators.least_squares, common)
    assert common.range_bias().of("t0")["A3"] == pytest.approx(0.30, abs=0.01)
    assert common.range_bias().of("t1")["A3"] == pytest.approx(0.20, abs=0.01)
    assert common.range_bias().of("other")["A3"] == pytest.approx(0.25, abs=0.01)
    x, y = 2.0, 3.0
    for tag, biases in LINKS.items():
        ranges = tuple(
            AnchorRange(a, Point(ax, ay, ANCHOR_Z), math.dist((ax, ay, ANCHOR_Z), (x, y, 0.15)))
            for a, (ax, ay) in ANCHORS.items()
        )
        biased = tuple(
            AnchorRange(r.anchor_id, r.position, r.range_m + biases[r.anchor_id]) for r in ranges
        )
        (fix,) = solver.update(UwbFrame(1, tag, biased))
        assert math.hypot(fix.position.x - x, fix.position.y - y) < 0.03, tag


def test_a_constant_compass_offset_is_written_with_its_uncertainty(tmp_path: Path) -> None:
    recording = tmp_path / "steady.mcap"
    write_recording(recording, 60, heading_wobble_deg=2.0)
    fragment = tmp_path / "cal.toml"
    heading = calibrate_json(recording, fragment)["heading"]
    assert heading["written"] is True and heading["refused"] is None
    assert heading["offset_deg"] == pytest.approx(5.0, abs=0.5)
    assert 0 < heading["uncertainty_deg"] < 1.0
    assert heading["spread_deg"] < 2.0
    assert heading["samples"] == 1200
    written = tomllib.loads(fragment.read_text())["estimators"]
    assert written["heading_offset_deg"] == pytest.approx(-5.0, abs=0.5)


def test_a_compass_that_wanders_against_the_truth_gets_no_offset(tmp_path: Path) -> None:
    recording = tmp_path / "wandering.mcap"
    write_recording(recording, 60, heading_wobble_deg=40.0)
    fragment = tmp_path / "cal.toml"
    heading = calibrate_json(recording, fragment)["heading"]
    assert heading["written"] is False
    assert "disagrees with the truth" in heading["refused"]
    assert heading["spread_deg"] > 20
    assert "heading_offset_deg" not in tomllib.loads(fragment.read_text())["estimators"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["calibrate", str(recording), "--out", str(fragment)]) == 0
    assert "not written: the compass disagrees" in out.getvalue()


def test_too_short_a_recording_is_refused_with_the_counts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recording = tmp_path / "short.mcap"
    write_recording(recording, 1.0)  # 10 frames a tag: 10 ranges a link, 20 an anchor
    fragment = tmp_path / "cal.toml"
    assert main(["calibrate", str(recording), "--out", str(fragment)]) == 2
    err = capsys.readouterr().err
    assert "too few ranges against the ground_truth" in err
    assert "at least 30 needed" in err and "A0: 20" in err and "t0/A0: 10" in err
    assert not fragment.exists()
