"""micro:bit lines: parsing, and the heading → yaw convention the simulator shares."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from augbot.codecs import LineError, microbit
from augbot.codecs.microbit import parse_line, to_sample


def test_parses_a_line_into_si_units() -> None:
    reading = parse_line(
        b'{"heading": 90, "accel_x": 1000, "accel_y": -500, "accel_z": 1024, "timestamp": 81234}'
    )
    sample = to_sample(reading, stamp_ns=5, tag_id="t", heading_offset_deg=10.0)
    assert sample.stamp_ns == 5
    assert sample.linear_acceleration.x == pytest.approx(9.80665)
    assert sample.linear_acceleration.y == pytest.approx(-4.903325)
    assert sample.linear_acceleration.z == pytest.approx(1.024 * 9.80665)
    yaw = 2 * math.atan2(sample.orientation.z, sample.orientation.w)
    assert math.degrees(yaw) == pytest.approx(-100.0)  # clockwise 90 + 10 offset → -100° CCW


@pytest.mark.parametrize(
    ("line", "why"),
    [
        (b"\xff\xfe", "not UTF-8"),
        ("dwm> ", "not JSON"),
        ("[1, 2]", "not a JSON object"),
        ('{"heading": 1}', "missing accel_x"),
        (
            '{"heading": "n", "accel_x": 0, "accel_y": 0, "accel_z": 0, "timestamp": 0}',
            "heading is not",
        ),
        (
            '{"heading": 400, "accel_x": 0, "accel_y": 0, "accel_z": 0, "timestamp": 0}',
            "outside 0..360",
        ),
        (
            '{"heading": 1, "accel_x": true, "accel_y": 0, "accel_z": 0, "timestamp": 0}',
            "accel_x is not",
        ),
        (
            '{"heading": 1, "accel_x": NaN, "accel_y": 0, "accel_z": 0, "timestamp": 0}',
            "accel_x is not",
        ),
        ("[" * 100000, "longer than any micro:bit line"),
        ("[" * 500, "not JSON"),
        # before: an uncaught OverflowError (the float of a 400-digit integer), exit 1
        (
            '{"heading": 1, "accel_x": 1' + "0" * 400 + ', "accel_y": 0, "accel_z": 0, '
            '"timestamp": 0}',
            "accel_x is not a finite number",
        ),
        (
            '{"heading": 1, "accel_x": 1e308, "accel_y": 0, "accel_z": 0, "timestamp": 0}',
            r"accel_x 1e\+308 mg beyond",
        ),
        (
            '{"heading": 1, "accel_x": 0, "accel_y": 0, "accel_z": 0, "timestamp": -5}',
            "timestamp -5 is not a whole number",
        ),
        (
            '{"heading": 1, "accel_x": 0, "accel_y": 0, "accel_z": 0, "timestamp": 1.5}',
            "timestamp 1.5 is not a whole number",
        ),
    ],
)
def test_bad_lines_say_why(line: str | bytes, why: str) -> None:
    with pytest.raises(LineError, match=why):
        parse_line(line)


@given(st.floats(-math.pi, math.pi), st.floats(-360, 360))
def test_heading_for_yaw_inverts_yaw_from_heading(yaw: float, offset: float) -> None:
    heading = microbit.heading_for_yaw(yaw, offset)
    assert 0 <= heading <= 360
    back = microbit.yaw_from_heading(heading, offset)
    assert math.remainder(back - yaw, math.tau) == pytest.approx(0, abs=1e-9)
