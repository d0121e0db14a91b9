"""``augbot export --csv``: one CSV file per topic, flat columns, units in the headers.

Nested fields are joined with ``.`` (``position.x [m]``); a field whose name already ends in a
unit (``range_m``, ``stamp_ns``, ``yaw_rad``) keeps it. Records that hold lists get one row per
element: a UWB frame one row per range (with the frame's firmware fix repeated), an anchor layout
one row per anchor, a diagnostics record one row per counter.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import Any

from augbot.errors import ConfigError, RecordingError
from augbot.messages import (
    AnchorConfig,
    Diagnostics,
    EstimatorSettings,
    FirmwareEstimate,
    Point,
    UwbFrame,
)
from augbot.recording import RecordingReader

#: Unit of a leaf field, by the name of the field that holds it (or its own name).
UNITS = {
    "position": "m",
    "orientation": "",
    "angular_velocity": "rad/s",
    "linear_acceleration": "m/s²",
    "covariance": "m²",
    "quality": "%",
}
UNIT_SUFFIXES = ("_m", "_s", "_ns", "_us", "_rad", "_deg", "_m_s", "_rad_s")
COVARIANCE = ("xx", "xy", "xz", "yx", "yy", "yz", "zx", "zy", "zz")
#: ``pose_covariance`` is over (x, y, yaw): its columns, each with its unit.
POSE_COVARIANCE = (
    ("xx", "m²"), ("xy", "m²"), ("x_yaw", "m·rad"),
    ("yx", "m²"), ("yy", "m²"), ("y_yaw", "m·rad"),
    ("yaw_x", "m·rad"), ("yaw_y", "m·rad"), ("yaw_yaw", "rad²"),
)  # fmt: skip
_NO_FIRMWARE = FirmwareEstimate(Point(0.0, 0.0, 0.0), 0, valid=False, le_us=None)


def _flatten(value: Any, prefix: str, unit: str, out: dict[str, Any]) -> None:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            name = f"{prefix}.{f.name}" if prefix else f.name
            if f.name in UNITS:
                own = UNITS[f.name]
            elif not prefix and f.name in {"x", "y", "z"}:
                own = "m"  # a pose's own coordinates (ground truth)
            else:
                own = unit  # a vector's components share its unit
            _flatten(getattr(value, f.name), name, own, out)
        return
    if prefix.endswith("covariance"):
        # always nine columns, empty when the estimator has no covariance
        items = value if isinstance(value, tuple) else (None,) * 9
        labels = (
            POSE_COVARIANCE
            if prefix.endswith("pose_covariance")
            else [(label, "m²") for label in COVARIANCE]
        )
        for (label, its_unit), item in zip(labels, items, strict=True):
            out[_header(f"{prefix}.{label}", its_unit)] = item
        return
    if isinstance(value, tuple):  # anchor ids
        value = " ".join(map(str, value))
    out[_header(prefix, unit)] = value


def _header(name: str, unit: str) -> str:
    leaf = name.rsplit(".", 1)[-1]
    if not unit or leaf.endswith(UNIT_SUFFIXES) or leaf in {"tag_id", "anchor_id", "estimator"}:
        return name
    return f"{name} [{unit}]"


def rows_of(message: Any) -> list[dict[str, Any]]:
    """The flat rows of one message."""
    if isinstance(message, UwbFrame):
        base: dict[str, Any] = {"stamp_ns": message.stamp_ns, "tag_id": message.tag_id}
        firmware: dict[str, Any] = {}
        _flatten(message.firmware or _NO_FIRMWARE, "firmware", "", firmware)
        if message.firmware is None:
            firmware = dict.fromkeys(firmware)
        rows = []
        for r in message.ranges or (None,):
            ranged = dict(base)
            if r is not None:
                _flatten(r, "", "", ranged)
            rows.append({**ranged, **firmware})
        return rows
    if isinstance(message, AnchorConfig):
        out = []
        for anchor in message.anchors:
            entry: dict[str, Any] = {"stamp_ns": message.stamp_ns}
            _flatten(anchor, "", "", entry)
            out.append(entry)
        return out
    if isinstance(message, Diagnostics):
        head = {
            "stamp_ns": message.stamp_ns,
            "component": message.component,
            "level": message.level,
            "message": message.message,
        }
        return [{**head, "counter": c.name, "value": c.value} for c in message.counters] or [head]
    if isinstance(message, EstimatorSettings):
        head = {"stamp_ns": message.stamp_ns, "estimator": message.estimator}
        return [{**head, "key": s.key, "value": s.value} for s in message.settings] or [head]
    flat: dict[str, Any] = {}
    _flatten(message, "", "", flat)
    return [flat]


def export_csv(recording: Path | str, folder: Path | str) -> dict[Path, int]:
    """Write one CSV per topic into ``folder``; the number of rows written, by file."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--csv {folder}: cannot create the folder: {exc}") from exc
    writers: dict[str, tuple[Any, csv.DictWriter[str], Path]] = {}
    counts: dict[Path, int] = {}
    try:
        for item in RecordingReader(recording).messages():
            for row in rows_of(item.message):
                entry = writers.get(item.topic)
                if entry is None:
                    path = folder / (item.topic.strip("/").replace("/", "_") + ".csv")
                    stream = path.open("w", newline="", encoding="utf-8")
                    writer = csv.DictWriter(stream, fieldnames=list(row), extrasaction="ignore")
                    writer.writeheader()
                    entry = writers[item.topic] = (stream, writer, path)
                    counts[path] = 0
                entry[1].writerow(row)
                counts[entry[2]] += 1
    finally:
        for stream, _, _ in writers.values():
            stream.close()
    if not counts:
        raise RecordingError(f"{recording}: holds no messages: nothing to export")
    return counts
