"""``augbot import-csv``: tabular UWB logs and their ground truth as one augbot recording.

A TOML *spec* says where everything is (see ``configs/import/lias_planar.toml`` and
docs/guide/importing.md):

* ``[ranges]``: the range file; its time column (ISO date-time, seconds or milliseconds since an
  epoch, with its UTC offset and a per-stream offset); the layout: ``wide`` (a row is one epoch:
  one column per anchor for one tag, or one per anchor–tag link, anchor-major or tag-major) or
  ``long`` (a row is one range: time, tag, anchor, range; ranges within ``epoch_window_ms`` of
  the epoch's first are one epoch); the unit; the tags.
* ``[[anchors]]``: the anchors' ids and positions (or ``anchors_file``, a CSV of id, x, y, z).
* ``[ground_truth]``: optional; its file and time; position columns; an optional orientation
  quaternion with its component order; a yaw offset; each tag's lever arm from the body's
  reference point (so each tag is scored against its own true position); a rigid transform from
  its frame to the anchors'; a validity column. Rows with a non-finite or all-zero position, or
  flagged invalid, are kept as invalid samples: nothing is interpolated across them or scored
  against them.
* ``[imu]``: optional; its file and time, the tag it rides with, ``accel`` (m/s², g or mg),
  ``gyro`` (rad/s or deg/s) and ``orientation`` columns, on the body's axes.
* ``[config]``: a config fragment recorded with the data (tag height, range noise...), which
  replay and evaluation use.

Every row is checked: a range that is blank, not a number, not positive, non-finite or beyond
``max_range_m`` is dropped and counted by reason; a row whose time cannot be read stops the
import with the file, row and column named. The recording is written in time order, to a
``.partial`` file renamed only once complete.
"""

from __future__ import annotations

import csv
import datetime
import logging
import math
import tomllib
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Self

from pydantic import BeforeValidator, Field, ValidationError, model_validator

from augbot.config import Config
from augbot.core.settings import XY, AnchorSpec, Finite, PositiveFloat, Section
from augbot.errors import ConfigError, RecordingError
from augbot.geometry.angles import wrap_angle
from augbot.messages import (
    Anchor,
    AnchorConfig,
    AnchorRange,
    GroundTruth,
    ImuSample,
    Message,
    Point,
    Quaternion,
    UwbFrame,
    Vector3,
)
from augbot.recording import RUN_METADATA, recording_to
from augbot.topics import ANCHOR_CONFIG, GROUND_TRUTH, IMU, UWB

log = logging.getLogger(__name__)

Column = int | str  # 1-based index, or a header name
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
TIME_UNITS = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}


def _list_to_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


class TimeSpec(Section):
    """A time column: where, in what form, on what clock."""

    column: Column
    #: ``datetime`` (ISO 8601, or ``2022-08-15 9:37:27.039``), or a number in ``s``/``ms``/...
    format: Literal["datetime", "s", "ms", "us", "ns"] = "s"
    #: The clock's offset from UTC for date-times without one (``+08:00``).
    utc_offset: str = Field(default="+00:00", pattern=r"^[+-]\d{2}:\d{2}$")
    #: Added to every stamp of this stream: aligns one log's clock with another's.
    offset_s: Finite = 0.0


class WideSpec(Section):
    """Wide layout: one row per epoch."""

    #: anchor → column, for a log of one tag (the first of ``tags``).
    columns: dict[str, Column] = Field(default_factory=dict)
    #: Or a block of link columns starting at this 1-based index, ...
    first_column: int | None = Field(default=None, ge=1)
    #: ... ordered anchor-major (a0-t0, a0-t1, ..., a1-t0, ...) or tag-major (t0-a0, t0-a1, ...),
    #: anchors in ``[[anchors]]`` order, tags in ``tags`` order.
    order: Literal["anchor_major", "tag_major"] = "anchor_major"

    @model_validator(mode="after")
    def _one_way(self) -> Self:
        if bool(self.columns) == (self.first_column is not None):
            raise ValueError("give either columns (one tag) or first_column (anchor–tag links)")
        return self


class LongSpec(Section):
    """Long layout: one row per range."""

    tag: Column
    anchor: Column
    range: Column
    #: Ranges of one tag within this many ms of the epoch's first range form one epoch.
    epoch_window_ms: PositiveFloat = 50.0


class FileSpec(Section):
    """A CSV file of the import and its time column."""

    file: str
    header: bool = True
    delimiter: str = Field(default=",", min_length=1, max_length=1)
    time: TimeSpec

    def table(self, folder: Path) -> Table:
        """The file, found in ``folder``."""
        return Table(folder / self.file, header=self.header, delimiter=self.delimiter)


class RangesSpec(FileSpec):
    """The range log."""

    layout: Literal["wide", "long"]
    wide: WideSpec | None = None
    long: LongSpec | None = None
    unit: Literal["m", "cm", "mm"] = "m"
    #: The tag ids, as the recording will name them (wide layout); a long log names its own.
    tags: list[str] = Field(default_factory=lambda: ["tag0"], min_length=1)
    #: Ranges longer than this are implausible: dropped and counted.
    max_range_m: PositiveFloat = 100.0

    @model_validator(mode="after")
    def _layout_given(self) -> Self:
        if getattr(self, self.layout) is None:
            raise ValueError(f"layout = {self.layout!r} needs a [ranges.{self.layout}] table")
        return self


class QuaternionSpec(Section):
    """Orientation columns and the order of their components."""

    columns: Annotated[tuple[Column, Column, Column, Column], BeforeValidator(_list_to_tuple)]
    order: Literal["wxyz", "xyzw"] = "wxyz"


class TransformSpec(Section):
    """A rigid planar transform from the ground truth's frame to the anchors'."""

    translation: XY = (0.0, 0.0)
    yaw_deg: Finite = 0.0


class GroundTruthSpec(FileSpec):
    """The reference trajectory (motion capture, a total station...)."""

    position: (
        Annotated[tuple[Column, Column], BeforeValidator(_list_to_tuple)]
        | Annotated[tuple[Column, Column, Column], BeforeValidator(_list_to_tuple)]
    )
    orientation: QuaternionSpec | None = None
    #: Added to the heading of the body's x axis (a known mounting or calibration rotation).
    yaw_offset_deg: Finite = 0.0
    #: Each tag's position in the body frame (x, y[, z], m); a tag not listed sits at the
    #: reference point.
    lever_arms: dict[str, Annotated[tuple[Finite, ...], BeforeValidator(_list_to_tuple)]] = Field(
        default_factory=dict
    )
    transform: TransformSpec = TransformSpec()
    #: A column whose 0/false/no marks a row the reference could not give.
    valid_column: Column | None = None
    #: The body's id: its own ground truth (the reference point and its heading) is written
    #: under it too, and the config's ``[body]`` gets this id and the lever arms (x, y), unless
    #: ``[config.body]`` says otherwise (so ``rigid_body`` runs on the import).
    body: str | None = None


Triple = Annotated[tuple[Column, Column, Column], BeforeValidator(_list_to_tuple)]


class ImuSpec(FileSpec):
    """IMU columns: acceleration and turn rate on the body's axes, an optional orientation."""

    #: The tag whose body carries the IMU (default: the first of ``ranges.tags``).
    tag: str = ""
    accel: Triple | None = None
    accel_unit: Literal["m/s2", "g", "mg"] = "m/s2"
    gyro: Triple | None = None
    gyro_unit: Literal["rad/s", "deg/s"] = "rad/s"
    orientation: QuaternionSpec | None = None

    @model_validator(mode="after")
    def _something(self) -> Self:
        if self.accel is None and self.gyro is None and self.orientation is None:
            raise ValueError("give accel, gyro or orientation columns")
        return self


class ImportSpec(Section):
    """A whole ``import-csv`` spec."""

    name: str = ""
    licence: str = ""
    ranges: RangesSpec
    anchors: list[AnchorSpec] = Field(default_factory=list)
    anchors_file: str = ""
    ground_truth: GroundTruthSpec | None = None
    imu: ImuSpec | None = None
    #: Laid over the built-in defaults as the recording's config (``tag.height_m``, ...).
    config: dict[str, Any] = Field(default_factory=dict)


@dataclass
class ImportReport:
    """What an import wrote and what it left out, by reason."""

    written: Counter[str] = field(default_factory=Counter)
    dropped: Counter[str] = field(default_factory=Counter)
    tags: list[str] = field(default_factory=list)
    span_s: float = 0.0


def load_spec(path: Path) -> ImportSpec:
    """The spec at ``path``; a :class:`ConfigError` naming the file and the key otherwise."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: no such import spec") from exc
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the import spec: {exc}") from exc
    try:
        return ImportSpec.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        key = ".".join(str(p) for p in first["loc"]) or "<top level>"
        raise ConfigError(f"{path}: {key}: {first['msg']}") from None


# -- reading tables ---------------------------------------------------------------------------


class Table:
    """A CSV file read row by row, its columns found by 1-based index or header name."""

    def __init__(self, path: Path, *, header: bool, delimiter: str) -> None:
        self.path = path
        try:
            self._lines = path.read_text(encoding="utf-8-sig").splitlines()
        except OSError as exc:
            raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from exc
        self._delimiter = delimiter
        self.names: list[str] = []
        self._first = 0
        if header and self._lines:
            names = next(csv.reader([self._lines[0]], delimiter=delimiter))
            self.names = [n.strip() for n in names]
            self._first = 1

    def index(self, column: Column, what: str) -> int:
        """The 0-based index of ``column``."""
        if isinstance(column, int):
            if column < 1:
                raise ConfigError(f"{what}: column numbers start at 1, got {column}")
            return column - 1
        if column not in self.names:
            known = ", ".join(repr(n) for n in self.names) or "none (no header)"
            raise ConfigError(f"{what}: {self.path} has no column {column!r}; its columns: {known}")
        return self.names.index(column)

    def rows(self) -> Iterator[tuple[int, list[str]]]:
        """(1-based line number, fields) of every non-empty data row."""
        reader = csv.reader(self._lines[self._first :], delimiter=self._delimiter)
        for offset, row in enumerate(reader):
            if row and any(cell.strip() for cell in row):
                yield self._first + offset + 1, row


def _cell(row: list[str], index: int) -> str:
    return row[index].strip() if index < len(row) else ""


class Clock:
    """Turns one stream's time cells into nanoseconds since the Unix epoch."""

    def __init__(self, spec: TimeSpec) -> None:
        self.spec = spec
        sign = -1 if spec.utc_offset.startswith("-") else 1
        hours, minutes = (int(p) for p in spec.utc_offset[1:].split(":"))
        self.tz = datetime.timezone(sign * datetime.timedelta(hours=hours, minutes=minutes))
        self.offset_ns = round(spec.offset_s * 1e9)

    def stamp(self, text: str) -> int:
        """Nanoseconds of ``text``; :class:`ValueError` with the reason when it is not a time."""
        if self.spec.format == "datetime":
            moment = _datetime(text)
            if moment.tzinfo is None:
                moment = moment.replace(tzinfo=self.tz)
            seconds = moment.timestamp()
            ns = round(seconds * 1e6) * 1000  # microseconds are all a datetime holds
        else:
            value = float(text)
            if not math.isfinite(value):
                raise ValueError(f"{text!r} is not a finite time")
            ns = round(value * TIME_UNITS[self.spec.format])
        ns += self.offset_ns
        if not 0 <= ns < 2**63:
            raise ValueError(f"{text!r} is before 1970 or past 2262 (the wrong unit?)")
        return ns


def _datetime(text: str) -> datetime.datetime:
    try:
        return datetime.datetime.fromisoformat(text)
    except ValueError:
        pass
    for pattern in ("%Y-%m-%d %H:%M:%S.%f", "%Y-%m-%d %H:%M:%S", "%Y/%m/%d %H:%M:%S.%f"):
        try:
            return datetime.datetime.strptime(text, pattern)
        except ValueError:
            continue
    raise ValueError(f"{text!r} is not a date-time")


def _time_of(clock: Clock, table: Table, line: int, row: list[str], index: int) -> int:
    text = _cell(row, index)
    try:
        return clock.stamp(text)
    except ValueError as exc:
        raise RecordingError(f"{table.path}: row {line}, time column {index + 1}: {exc}") from None


# -- ranges -----------------------------------------------------------------------------------


class _Ranges:
    """Turns range cells into :class:`AnchorRange` records, counting what it refuses."""

    def __init__(self, spec: RangesSpec, anchors: Mapping[str, Point], report: ImportReport):
        self.scale = UNITS[spec.unit]
        self.max_range = spec.max_range_m
        self.anchors = anchors
        self.dropped = report.dropped

    def make(self, anchor: str, text: str) -> AnchorRange | None:
        position = self.anchors.get(anchor)
        if position is None:
            self.dropped["range of an unknown anchor"] += 1
            return None
        if not text:
            self.dropped["range blank"] += 1
            return None
        try:
            value = float(text) * self.scale
        except ValueError:
            self.dropped["range not a number"] += 1
            return None
        if not math.isfinite(value) or value <= 0:
            self.dropped["range not a positive finite distance"] += 1
            return None
        if value > self.max_range:
            self.dropped[f"range beyond max_range_m ({self.max_range:g} m)"] += 1
            return None
        return AnchorRange(anchor, position, value)


def _wide_frames(
    spec: RangesSpec, table: Table, anchor_ids: Sequence[str], ranges: _Ranges, clock: Clock
) -> Iterator[UwbFrame]:
    wide = spec.wide
    assert wide is not None
    time_index = table.index(spec.time.column, "ranges.time.column")
    layout: dict[str, list[tuple[str, int]]] = {tag: [] for tag in spec.tags}
    if wide.columns:
        for anchor, column in wide.columns.items():
            layout[spec.tags[0]].append((anchor, table.index(column, f"ranges.wide.{anchor}")))
    else:
        first = (wide.first_column or 1) - 1
        tags, anchors = len(spec.tags), len(anchor_ids)
        for i, anchor in enumerate(anchor_ids):
            for j, tag in enumerate(spec.tags):
                offset = i * tags + j if wide.order == "anchor_major" else j * anchors + i
                layout[tag].append((anchor, first + offset))
    for line, row in table.rows():
        stamp = _time_of(clock, table, line, row, time_index)
        for tag, columns in layout.items():
            made = (ranges.make(anchor, _cell(row, index)) for anchor, index in columns)
            kept = tuple(r for r in made if r is not None)
            if kept:
                yield UwbFrame(stamp, tag, kept)
            else:
                ranges.dropped["epoch without a usable range"] += 1


def _long_frames(
    spec: RangesSpec, table: Table, ranges: _Ranges, clock: Clock
) -> Iterator[UwbFrame]:
    long = spec.long
    assert long is not None
    time_index = table.index(spec.time.column, "ranges.time.column")
    tag_index = table.index(long.tag, "ranges.long.tag")
    anchor_index = table.index(long.anchor, "ranges.long.anchor")
    range_index = table.index(long.range, "ranges.long.range")
    window = round(long.epoch_window_ms * 1e6)
    open_epochs: dict[str, tuple[int, dict[str, AnchorRange]]] = {}
    rows = []
    for line, row in table.rows():
        rows.append((_time_of(clock, table, line, row, time_index), line, row))
    rows.sort(key=lambda item: item[0])
    for stamp, _, row in rows:
        tag = _cell(row, tag_index) or "tag0"
        epoch = open_epochs.get(tag)
        if epoch is not None and stamp - epoch[0] > window:
            yield UwbFrame(epoch[0], tag, tuple(epoch[1].values()))
            epoch = None
        if epoch is None:
            epoch = open_epochs[tag] = (stamp, {})
        anchor = _cell(row, anchor_index)
        made = ranges.make(anchor, _cell(row, range_index))
        if made is not None:
            if anchor in epoch[1]:
                ranges.dropped["second range of one anchor in one epoch"] += 1
            else:
                epoch[1][anchor] = made
    for tag, (stamp, kept) in open_epochs.items():
        if kept:
            yield UwbFrame(stamp, tag, tuple(kept.values()))


# -- ground truth -----------------------------------------------------------------------------


def _truth(
    spec: GroundTruthSpec, table: Table, tags: Sequence[str], clock: Clock, report: ImportReport
) -> Iterator[GroundTruth]:
    time_index = table.index(spec.time.column, "ground_truth.time.column")
    position = [table.index(c, "ground_truth.position") for c in spec.position]
    quaternion = None
    if spec.orientation is not None:
        quaternion = [table.index(c, "ground_truth.orientation") for c in spec.orientation.columns]
    valid_index = (
        None if spec.valid_column is None else table.index(spec.valid_column, "ground_truth")
    )
    arms = {tag: spec.lever_arms.get(tag, (0.0, 0.0)) for tag in tags}
    for tag, arm in arms.items():
        if len(arm) not in (2, 3):
            raise ConfigError(f"ground_truth.lever_arms.{tag}: give x, y[, z] in metres")
    turn = math.radians(spec.transform.yaw_deg)
    cos_t, sin_t = math.cos(turn), math.sin(turn)
    tx, ty = spec.transform.translation
    offset = math.radians(spec.yaw_offset_deg)
    for line, row in table.rows():
        stamp = _time_of(clock, table, line, row, time_index)
        values = [_number(row, i) for i in position]
        valid = all(math.isfinite(v) for v in values) and any(v != 0.0 for v in values)
        heading = 0.0
        if quaternion is not None:
            q = [_number(row, i) for i in quaternion]
            if spec.orientation is not None and spec.orientation.order == "xyzw":
                q = [q[3], q[0], q[1], q[2]]
            w, x, y, z = q
            norm = math.sqrt(w * w + x * x + y * y + z * z)
            if not math.isfinite(norm) or norm < 1e-6:
                valid = False
            else:
                # the heading of the body's x axis: R·(1, 0, 0) seen from above
                heading = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
        if valid_index is not None and _cell(row, valid_index).lower() in ("0", "false", "no", ""):
            valid = False
        if not valid:
            report.dropped["ground truth rows invalid (kept, not scored)"] += 1
            values = [0.0, 0.0]
        yaw = heading + offset
        cx, cy = values[0], values[1]
        if spec.body is not None:
            wx = tx + cos_t * cx - sin_t * cy
            wy = ty + sin_t * cx + cos_t * cy
            yield GroundTruth(stamp, spec.body, wx, wy, wrap_angle(yaw + turn), valid)
        for tag, arm in arms.items():
            ax, ay = arm[0], arm[1]
            px = cx + math.cos(yaw) * ax - math.sin(yaw) * ay
            py = cy + math.sin(yaw) * ax + math.cos(yaw) * ay
            wx = tx + cos_t * px - sin_t * py
            wy = ty + sin_t * px + cos_t * py
            yield GroundTruth(stamp, tag, wx, wy, wrap_angle(yaw + turn), valid)


def _number(row: list[str], index: int) -> float:
    try:
        return float(_cell(row, index))
    except ValueError:
        return math.nan


# -- IMU --------------------------------------------------------------------------------------

ACCEL_UNITS = {"m/s2": 1.0, "g": 9.80665, "mg": 0.00980665}
GYRO_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180}


def _imu(
    spec: ImuSpec, table: Table, tag: str, clock: Clock, report: ImportReport
) -> Iterator[ImuSample]:
    time_index = table.index(spec.time.column, "imu.time.column")
    accel = [table.index(c, "imu.accel") for c in spec.accel or ()]
    gyro = [table.index(c, "imu.gyro") for c in spec.gyro or ()]
    quaternion = (
        [table.index(c, "imu.orientation") for c in spec.orientation.columns]
        if (spec.orientation is not None)
        else []
    )
    a_scale, g_scale = ACCEL_UNITS[spec.accel_unit], GYRO_UNITS[spec.gyro_unit]
    for line, row in table.rows():
        stamp = _time_of(clock, table, line, row, time_index)
        a = [_number(row, i) * a_scale for i in accel] or [0.0, 0.0, 0.0]
        g = [_number(row, i) * g_scale for i in gyro] or [0.0, 0.0, 0.0]
        q = [_number(row, i) for i in quaternion] or [1.0, 0.0, 0.0, 0.0]
        if spec.orientation is not None and spec.orientation.order == "xyzw":
            q = [q[3], q[0], q[1], q[2]]
        if not all(math.isfinite(v) for v in (*a, *g, *q)):
            report.dropped["IMU rows with a missing or non-finite value"] += 1
            continue
        w, x, y, z = q
        yield ImuSample(stamp, tag, Quaternion(x, y, z, w), Vector3(*g), Vector3(*a))


# -- the import -------------------------------------------------------------------------------


def _anchors(spec: ImportSpec, base: Path) -> dict[str, Point]:
    found = {a.id: Point(*a.position) for a in spec.anchors}
    if spec.anchors_file:
        table = Table(base / spec.anchors_file, header=True, delimiter=",")
        for line, row in table.rows():
            try:
                anchor_id = _cell(row, 0)
                x, y, z = (float(_cell(row, i)) for i in (1, 2, 3))
            except ValueError:
                raise RecordingError(
                    f"{table.path}: row {line}: expected id, x, y, z (metres)"
                ) from None
            if not anchor_id or not all(map(math.isfinite, (x, y, z))):
                raise RecordingError(f"{table.path}: row {line}: an anchor needs an id and x, y, z")
            found[anchor_id] = Point(x, y, z)
    if len(found) < 3:
        raise ConfigError("an import needs at least 3 anchors ([[anchors]] or anchors_file)")
    return found


def _config(spec: ImportSpec, anchors: Mapping[str, Point], tags: Sequence[str]) -> Config:
    data = dict(spec.config)
    data["anchors"] = [{"id": a, "position": [p.x, p.y, p.z]} for a, p in anchors.items()]
    data.setdefault("control_points", [])
    tag = dict(data.get("tag", {}))
    tag.setdefault("id", tags[0])
    data["tag"] = tag
    truth = spec.ground_truth
    if truth is not None and truth.body is not None:
        body = dict(data.get("body", {}))
        body.setdefault("id", truth.body)
        body.setdefault("lever_arms", {t: list(truth.lever_arms[t][:2]) for t in truth.lever_arms})
        data["body"] = body
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        key = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"config.{key}: {first['msg']}") from None


def read(
    spec: ImportSpec, data_dir: Path, *, start_s: float | None = None, end_s: float | None = None
) -> tuple[Config, list[tuple[str, Message]], ImportReport]:
    """Every message of the import, in time order, with its config and what was left out.

    ``start_s`` and ``end_s`` keep a window, in seconds from the first range.
    """
    report = ImportReport()
    anchors = _anchors(spec, data_dir)
    anchor_ids = list(anchors)
    ranges = _Ranges(spec.ranges, anchors, report)
    table = spec.ranges.table(data_dir)
    clock = Clock(spec.ranges.time)
    frames = (
        list(_wide_frames(spec.ranges, table, anchor_ids, ranges, clock))
        if spec.ranges.layout == "wide"
        else list(_long_frames(spec.ranges, table, ranges, clock))
    )
    if not frames:
        raise RecordingError(f"{table.path}: no usable range in the file")
    tags = sorted({f.tag_id for f in frames}, key=lambda t: (t not in spec.ranges.tags, t))
    items: list[tuple[str, Message]] = [(UWB.name, f) for f in frames]
    if spec.ground_truth is not None:
        gt = spec.ground_truth
        truth_table = gt.table(data_dir)
        items += [
            (GROUND_TRUTH.name, g) for g in _truth(gt, truth_table, tags, Clock(gt.time), report)
        ]
    if spec.imu is not None:
        imu_tag = spec.imu.tag or spec.ranges.tags[0]
        imu_table = spec.imu.table(data_dir)
        items += [
            (IMU.name, s) for s in _imu(spec.imu, imu_table, imu_tag, Clock(spec.imu.time), report)
        ]
    items.sort(key=lambda item: item[1].stamp_ns)
    first = min(f.stamp_ns for f in frames)
    lo = first + round((start_s or 0.0) * 1e9)
    hi = None if end_s is None else first + round(end_s * 1e9)
    kept = [i for i in items if i[1].stamp_ns >= lo and (hi is None or i[1].stamp_ns < hi)]
    outside = Counter(topic for topic, _ in items) - Counter(topic for topic, _ in kept)
    for topic, count in outside.items():
        where = "outside --from/--to" if start_s or end_s is not None else "before the first range"
        report.dropped[f"{topic} messages {where}"] += count
    items = kept
    if not items:
        raise RecordingError(f"{table.path}: nothing between --from and --to")
    layout = AnchorConfig(items[0][1].stamp_ns, tuple(Anchor(a, p) for a, p in anchors.items()))
    items.insert(0, (ANCHOR_CONFIG.name, layout))
    report.tags = tags
    report.span_s = (items[-1][1].stamp_ns - items[0][1].stamp_ns) / 1e9
    return _config(spec, anchors, tags), items, report


def import_csv(
    spec_path: Path,
    out: Path,
    *,
    data_dir: Path | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
) -> ImportReport:
    """Import the log ``spec_path`` describes into the recording ``out``.

    Files named in the spec are taken relative to ``data_dir`` (default: the spec's folder).
    """
    spec = load_spec(spec_path)
    base = data_dir if data_dir is not None else spec_path.parent
    try:
        config, items, report = read(spec, base, start_s=start_s, end_s=end_s)
    except ConfigError as exc:
        raise ConfigError(f"{spec_path}: {exc}") from None
    described = config.model_dump_json()
    with recording_to(out) as writer:
        writer.add_metadata(
            RUN_METADATA,
            {"mode": "import", "data_mode": "import", "config": described,
             "data_config": described,
             "source": f"{spec_path} ({spec.name or 'unnamed'})"},
        )  # fmt: skip
        for topic, message in items:
            writer.write(topic, message)
            report.written[topic] += 1
    for reason, count in sorted(report.dropped.items()):
        log.warning("%s: %d %s", spec_path, count, reason)
    return report


__all__ = ["ImportReport", "ImportSpec", "import_csv", "load_spec", "read"]
