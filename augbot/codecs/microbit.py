"""The BBC micro:bit IMU's JSON lines, and how they become :class:`ImuSample` records.

The micro:bit prints one JSON object per line::

    {"heading": 93, "accel_x": -12, "accel_y": 4, "accel_z": 1021, "timestamp": 81234}

``heading`` is the compass heading in degrees, 0..360 clockwise; ``accel_*`` are milli-g on the
board's axes (mounted with x forward, y left, z up); ``timestamp`` is milliseconds since boot.
The room yaw (counter-clockwise from the room's +x axis) is ``-(heading + offset)``, wrapped to
(-180°, 180°]: the configured offset turns the compass heading into the room frame, the sign
turns clockwise into counter-clockwise. The simulator produces its IMU through the same functions,
so simulated and real samples are made the same way.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from augbot.codecs import LineError
from augbot.messages import ImuSample, Quaternion, Vector3

MILLI_G = 0.00980665  # m/s² per milli-g
FIELDS = ("heading", "accel_x", "accel_y", "accel_z", "timestamp")
#: The micro:bit's accelerometer reads at most ±8 g; anything beyond twice that is not a reading.
MAX_ACCEL_MG = 16_000.0
#: Milliseconds since boot: 0 up to about 290 million years (2^53 ms, exact in a double).
MAX_TIMESTAMP_MS = 2**53


@dataclass(frozen=True, slots=True)
class MicrobitReading:
    """One parsed micro:bit line."""

    heading_deg: float
    accel_x_mg: float
    accel_y_mg: float
    accel_z_mg: float
    timestamp_ms: int


def parse_line(line: str | bytes) -> MicrobitReading:
    """Parse one JSON line; raise :class:`LineError` naming the problem."""
    if isinstance(line, bytes):
        try:
            line = line.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise LineError("not UTF-8") from exc
    if len(line) > MAX_LINE_CHARS:
        raise LineError(f"{len(line)} characters, longer than any micro:bit line")
    try:
        data = json.loads(line)
    except (ValueError, RecursionError) as exc:  # also Python's int-digits limit
        raise LineError("not JSON") from exc
    if not isinstance(data, dict):
        raise LineError("not a JSON object")
    missing = [name for name in FIELDS if name not in data]
    if missing:
        raise LineError(f"missing {', '.join(missing)}")
    values = []
    for name in FIELDS:
        value = data[name]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise LineError(f"{name} is not a number: {_short(value)}")
        try:
            number = float(value)
        except OverflowError:
            raise LineError(f"{name} is not a finite number: {_short(value)}") from None
        if not math.isfinite(number):
            raise LineError(f"{name} is not a finite number: {_short(value)}")
        values.append(number)
    heading, ax, ay, az, timestamp = values
    if not 0 <= heading <= 360:
        raise LineError(f"heading {heading!r} outside 0..360")
    for name, accel in zip(FIELDS[1:4], (ax, ay, az), strict=True):
        if abs(accel) > MAX_ACCEL_MG:
            raise LineError(f"{name} {accel:g} mg beyond ±{MAX_ACCEL_MG:g} mg")
    if not 0 <= timestamp <= MAX_TIMESTAMP_MS or timestamp != int(timestamp):
        raise LineError(f"timestamp {timestamp:g} is not a whole number of ms in 0..2^53")
    return MicrobitReading(heading, ax, ay, az, int(timestamp))


#: No micro:bit line is longer than this.
MAX_LINE_CHARS = 512


def _short(value: object) -> str:
    """``value``'s repr, cut to something a log line can hold."""
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:37]}..."


def wrap_degrees(angle: float) -> float:
    """``angle`` wrapped to (-180, 180]."""
    wrapped = math.remainder(angle, 360.0)
    return 180.0 if wrapped == -180.0 else wrapped


def yaw_from_heading(heading_deg: float, offset_deg: float) -> float:
    """Room yaw in radians (counter-clockwise from +x) of a clockwise compass heading."""
    return math.radians(wrap_degrees(-(heading_deg + offset_deg)))


def heading_for_yaw(yaw_rad: float, offset_deg: float) -> float:
    """The compass heading 0..360 that :func:`yaw_from_heading` turns into ``yaw_rad``."""
    return (-math.degrees(yaw_rad) - offset_deg) % 360.0


def to_sample(
    reading: MicrobitReading, *, stamp_ns: int, tag_id: str, heading_offset_deg: float
) -> ImuSample:
    """The :class:`ImuSample` of a reading: yaw quaternion, zero rates (no gyro), m/s²."""
    yaw = yaw_from_heading(reading.heading_deg, heading_offset_deg)
    return ImuSample(
        stamp_ns,
        tag_id,
        Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)),
        Vector3(0.0, 0.0, 0.0),  # the micro:bit has no gyroscope
        Vector3(
            reading.accel_x_mg * MILLI_G,
            reading.accel_y_mg * MILLI_G,
            reading.accel_z_mg * MILLI_G,
        ),
    )
