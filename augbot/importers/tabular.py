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

import logging
import math
import re
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Self

from pydantic import BeforeValidator, Field, ValidationError, field_validator, model_validator

from augbot.config import Config
from augbot.core.settings import XY, AnchorSpec, Finite, Id, PositiveFloat, Section
from augbot.errors import ConfigError, RecordingError
from augbot.geometry.angles import wrap_angle
from augbot.importers import import_metadata, load_toml
from augbot.importers.tables import (
    WHITESPACE,
    Clock,
    Column,
    Table,
    cell,
    expand,
    number,
    read_anchors_file,
)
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

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: More than this share of a stream's rows or cells left out is a WARNING naming the first.
WARN_SKIPPED_SHARE = 0.01


def _list_to_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def _one_or_many(value: Any) -> Any:
    return [value] if isinstance(value, str | int | float) else value


class TimeSpec(Section):
    """A time column: where, in what form, on what clock."""

    column: Column
    #: ``datetime`` (ISO 8601, or ``2022-08-15 9:37:27.039``), or a number in ``s``/``ms``/...
    format: Literal["datetime", "s", "ms", "us", "ns"] = "s"
    #: The clock's offset from UTC for date-times without one (``+08:00``).
    utc_offset: str = Field(default="+00:00", pattern=r"^[+-]\d{2}:\d{2}$")
    #: Added to every stamp of this stream: aligns one log's clock with another's.
    offset_s: Finite = 0.0

    def clock(self, extra_s: float = 0.0) -> Clock:
        """This column's clock, ``extra_s`` later still (one file's own offset)."""
        return Clock(self.format, self.utc_offset, self.offset_s + extra_s)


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


Triple = Annotated[tuple[Column, Column, Column], BeforeValidator(_list_to_tuple)]


class LongSpec(Section):
    """Long layout: one row per range."""

    #: The tag's column; none: each file's ``tag``, else the first of ``ranges.tags``.
    tag: Column | None = None
    #: The anchor's column; none: each file's anchor (its ``anchor``, or ``anchor_from_name``),
    #: else the anchor at ``anchor_position``.
    anchor: Column | None = None
    range: Column
    #: Columns of the anchor's x, y, z on each row: an anchor not in ``[[anchors]]`` is added at
    #: its first row's position (named ``A1``, ``A2``, ... by first appearance when no column or
    #: file names it; one within 1 cm of a listed anchor is that anchor).
    anchor_position: Triple | None = None
    #: Ranges of one tag within this many ms of the epoch's first range form one epoch.
    epoch_window_ms: PositiveFloat = 50.0


class SelectSpec(Section):
    """The rows of a mixed file that are this stream's: those whose ``column`` holds one of
    ``equals`` (the others are counted, not warned of)."""

    column: Column
    equals: Annotated[list[str], BeforeValidator(_one_or_many)] = Field(min_length=1)

    @field_validator("equals", mode="before")
    @classmethod
    def _texts(cls, value: Any) -> Any:
        return [str(v) for v in value] if isinstance(value, list) else value


class SourceFile(Section):
    """One file of a stream given as a list: its path (or a glob), and what it stands for."""

    path: str
    #: Every range in it is from this anchor (a file per anchor).
    anchor: Id | None = None
    #: Every range in it is this tag's.
    tag: Id | None = None
    #: Added to its stamps, after ``time.offset_s``: one file's clock aligned with the others'.
    offset_s: Finite = 0.0


class FileSpec(Section):
    """The files of one stream of the import and their time column."""

    #: A file, a glob (``anchor_*.csv``), or a list of either or of ``{ path, anchor, tag,
    #: offset_s }`` tables; relative to ``--data``.
    file: str | list[str | SourceFile]
    header: bool = True
    #: One character, or ``whitespace`` (any run of spaces and tabs).
    delimiter: str = Field(default=",", min_length=1)
    time: TimeSpec
    #: Only the rows of a mixed file that are this stream's.
    select: SelectSpec | None = None

    @field_validator("delimiter")
    @classmethod
    def _delimiter(cls, value: str) -> str:
        if len(value) != 1 and value != WHITESPACE:
            raise ValueError(f"one character or {WHITESPACE!r}, got {value!r}")
        return value

    def tables(self, folder: Path, what: str) -> list[tuple[Table, SourceFile]]:
        """Every file of the stream, found in ``folder``, with what the spec says of it."""
        named = [self.file] if isinstance(self.file, str) else self.file
        out: list[tuple[Table, SourceFile]] = []
        for entry in named:
            source = SourceFile(path=entry) if isinstance(entry, str) else entry
            for path in expand(folder, source.path, f"{what}.file"):
                table = Table(path, header=self.header, delimiter=self.delimiter)
                out.append((table, source))
        return out

    def rows(
        self, table: Table, report: ImportReport, stream: str
    ) -> Iterator[tuple[int, list[str]]]:
        """The stream's rows of ``table``: all, or those :attr:`select` keeps (the others
        counted as ``report.other_rows[stream]``)."""
        if self.select is None:
            yield from table.rows()
            return
        index = table.index(self.select.column, f"{stream}.select.column")
        wanted = set(self.select.equals)
        for line, row in table.rows():
            if cell(row, index) in wanted:
                yield line, row
            else:
                report.other_rows[stream] += 1


class RangesSpec(FileSpec):
    """The range log."""

    layout: Literal["wide", "long"]
    wide: WideSpec | None = None
    long: LongSpec | None = None
    unit: Literal["m", "cm", "mm"] = "m"
    #: The tag ids, as the recording will name them (wide layout); a long log names its own
    #: (given here too, a row of any other tag is left out and counted).
    tags: list[Id] = Field(default_factory=lambda: ["tag0"], min_length=1)
    #: Ranges longer than this are implausible: dropped and counted.
    max_range_m: PositiveFloat = 100.0
    #: A regular expression finding each file's anchor in its name (its first group, or the
    #: whole match): ``anchor_(\\w+)`` names ``anchor_3.csv``'s ranges anchor ``3``.
    anchor_from_name: str = ""

    @model_validator(mode="after")
    def _layout_given(self) -> Self:
        if getattr(self, self.layout) is None:
            raise ValueError(f"layout = {self.layout!r} needs a [ranges.{self.layout}] table")
        return self

    @field_validator("anchor_from_name")
    @classmethod
    def _pattern(cls, value: str) -> str:
        try:
            re.compile(value)
        except re.error as exc:
            raise ValueError(f"not a regular expression: {exc}") from None
        return value

    def file_anchor(self, table: Table, source: SourceFile) -> str | None:
        """The anchor every range of ``table`` is from, if its entry or its name says."""
        if source.anchor is not None or not self.anchor_from_name:
            return source.anchor
        found = re.search(self.anchor_from_name, table.path.name)
        if found is None:
            raise RecordingError(
                f"{table.path}: ranges.anchor_from_name {self.anchor_from_name!r} does not match "
                "its name"
            )
        return found.group(1) if found.groups() else found.group(0)


class QuaternionSpec(Section):
    """Orientation columns and the order of their components."""

    columns: Annotated[tuple[Column, Column, Column, Column], BeforeValidator(_list_to_tuple)]
    order: Literal["wxyz", "xyzw"] = "wxyz"


class TransformSpec(Section):
    """A rigid planar transform from the ground truth's frame to the anchors'."""

    translation: XY = (0.0, 0.0)
    yaw_deg: Finite = 0.0


class GroundTruthSpec(FileSpec):
    """The reference trajectory (motion capture, a total station...): its own file, or the
    range rows themselves (the same file, with the position's columns)."""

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
    #: A YAML, JSON or CSV file of anchors by id, beside or instead of ``[[anchors]]`` (see
    #: :func:`augbot.importers.tables.read_anchors_file` for the shapes it takes).
    anchors_file: str = ""
    ground_truth: GroundTruthSpec | None = None
    imu: ImuSpec | None = None
    #: Laid over the built-in defaults as the recording's config (``tag.height_m``, ...).
    config: dict[str, Any] = Field(default_factory=dict)


@dataclass
class ImportReport:
    """What an import wrote, what it read, and what it left out, by reason."""

    written: Counter[str] = field(default_factory=Counter)
    #: Cells and rows left out, by reason.
    dropped: Counter[str] = field(default_factory=Counter)
    #: The first row each reason left out: ``FILE: row N``.
    first: dict[str, str] = field(default_factory=dict)
    #: Cells and rows each stream looked at (``ranges``, ``ground_truth``, ``imu``).
    seen: Counter[str] = field(default_factory=Counter)
    #: Rows of a mixed file that ``select`` gave to no stream of this one, by stream.
    other_rows: Counter[str] = field(default_factory=Counter)
    tags: list[str] = field(default_factory=list)
    frames: Counter[str] = field(default_factory=Counter)
    ranges: Counter[str] = field(default_factory=Counter)
    truth: Counter[str] = field(default_factory=Counter)
    files: Counter[str] = field(default_factory=Counter)
    span_s: float = 0.0

    def drop(self, reason: str, where: str, count: int = 1) -> None:
        """Leave out ``count`` of something for ``reason``, first seen at ``where``."""
        self.dropped[reason] += count
        self.first.setdefault(reason, where)

    def lines(self) -> list[str]:
        """The import in a few lines: files, frames, ranges, truth, tags, span, left out."""
        out = [f"read: {', '.join(f'{n} {k} file(s)' for k, n in self.files.items())}"]
        out.append(f"frames per tag: {_listed(self.frames)}")
        out.append(f"ranges per anchor: {_listed(self.ranges)}")
        if self.truth:
            out.append(f"valid ground truth per id: {_listed(self.truth)}")
        out.append(f"tags: {', '.join(self.tags)}; {self.span_s:.1f} s")
        for stream, n in sorted(self.other_rows.items()):
            out.append(f"{stream}: {n} row(s) of other kinds passed over (select)")
        for reason, count in sorted(self.dropped.items()):
            out.append(f"left out: {count} {reason} (first: {self.first.get(reason, '?')})")
        return out


def _listed(counts: Counter[str]) -> str:
    return ", ".join(f"{key} {n}" for key, n in counts.items())


def load_spec(path: Path) -> ImportSpec:
    """The spec at ``path``; a :class:`ConfigError` naming the file and the key otherwise."""
    return load_toml(path, ImportSpec, "import spec")


# -- ranges -----------------------------------------------------------------------------------

#: Two positions of an anchor closer than this (m) are the same anchor.
SAME_ANCHOR_M = 0.01


class _Anchors:
    """The anchors by id: the spec's, and those the range rows bring with their positions."""

    def __init__(self, known: Mapping[str, Point]) -> None:
        self.positions: dict[str, Point] = dict(known)
        self._named: dict[tuple[int, int, int], str] = {}

    def at(self, p: Point) -> str:
        """The id of the anchor at ``p``: a known one within :data:`SAME_ANCHOR_M`, else a new
        ``A<n>``."""
        key = (round(p.x * 1000), round(p.y * 1000), round(p.z * 1000))
        found = self._named.get(key)
        if found is None:
            found = next(
                (a for a, q in self.positions.items()
                 if math.dist((p.x, p.y, p.z), (q.x, q.y, q.z)) < SAME_ANCHOR_M),
                None,
            )  # fmt: skip
            if found is None:
                n = len(self.positions) + 1
                while f"A{n}" in self.positions:
                    n += 1
                found = f"A{n}"
                self.positions[found] = p
            self._named[key] = found
        return found


class _Ranges:
    """Turns range cells into :class:`AnchorRange` records, counting what it refuses."""

    def __init__(self, spec: RangesSpec, anchors: _Anchors, report: ImportReport):
        self.scale = UNITS[spec.unit]
        self.max_range = spec.max_range_m
        self.anchors = anchors
        self.report = report

    def make(
        self, anchor: str, text: str, where: str, position: Point | None = None
    ) -> AnchorRange | None:
        report = self.report
        report.seen["ranges"] += 1
        position = position or self.anchors.positions.get(anchor)
        if position is None:
            report.drop("range of an anchor with no position", where)
            return None
        if not text:
            report.drop("range blank", where)
            return None
        try:
            value = float(text) * self.scale
        except ValueError:
            report.drop("range not a number", where)
            return None
        if not math.isfinite(value) or value <= 0:
            report.drop("range not a positive finite distance", where)
            return None
        if value > self.max_range:
            report.drop(f"range beyond max_range_m ({self.max_range:g} m)", where)
            return None
        return AnchorRange(anchor, position, value)


def _wide_frames(
    spec: RangesSpec,
    tables: Sequence[tuple[Table, SourceFile]],
    anchor_ids: Sequence[str],
    ranges: _Ranges,
    report: ImportReport,
) -> Iterator[UwbFrame]:
    wide = spec.wide
    assert wide is not None
    for table, source in tables:
        clock = spec.time.clock(source.offset_s)
        time_index = table.index(spec.time.column, "ranges.time.column")
        first_tag = source.tag or spec.tags[0]
        layout: dict[str, list[tuple[str, int]]] = {}
        if wide.columns:
            layout[first_tag] = [
                (anchor, table.index(column, f"ranges.wide.{anchor}"))
                for anchor, column in wide.columns.items()
            ]
        else:
            first = (wide.first_column or 1) - 1
            tags, anchors = len(spec.tags), len(anchor_ids)
            for i, anchor in enumerate(anchor_ids):
                for j, tag in enumerate(spec.tags):
                    offset = i * tags + j if wide.order == "anchor_major" else j * anchors + i
                    layout.setdefault(tag, []).append((anchor, first + offset))
        for line, row in spec.rows(table, report, "ranges"):
            stamp = clock.time_of(table, line, row, time_index)
            where = f"{table.path}: row {line}"
            for tag, columns in layout.items():
                made = (ranges.make(anchor, cell(row, index), where) for anchor, index in columns)
                kept = tuple(r for r in made if r is not None)
                if kept:
                    yield UwbFrame(stamp, tag, kept)
                else:
                    report.drop("epoch without a usable range", where)


@dataclass(frozen=True, slots=True)
class _Row:
    """One range of a long log, before it joins its epoch."""

    stamp_ns: int
    tag: str
    anchor: str
    position: Point | None
    text: str
    where: str


def _long_rows(
    spec: RangesSpec,
    tables: Sequence[tuple[Table, SourceFile]],
    anchors: _Anchors,
    report: ImportReport,
) -> list[_Row]:
    long = spec.long
    assert long is not None
    only_tags = set(spec.tags) if "tags" in spec.model_fields_set else None
    rows: list[_Row] = []
    for table, source in tables:
        clock = spec.time.clock(source.offset_s)
        time_index = table.index(spec.time.column, "ranges.time.column")
        tag_index = None if long.tag is None else table.index(long.tag, "ranges.long.tag")
        anchor_index = (
            None if long.anchor is None else table.index(long.anchor, "ranges.long.anchor")
        )
        range_index = table.index(long.range, "ranges.long.range")
        at = [table.index(c, "ranges.long.anchor_position") for c in long.anchor_position or ()]
        file_anchor = spec.file_anchor(table, source)
        if anchor_index is None and file_anchor is None and not at:
            raise ConfigError(
                f"{table.path}: which anchor are its ranges from? Give ranges.long.anchor (a "
                "column), ranges.anchor_from_name or the file's anchor, or "
                "ranges.long.anchor_position"
            )
        file_tag = source.tag or spec.tags[0]
        for line, row in spec.rows(table, report, "ranges"):
            stamp = clock.time_of(table, line, row, time_index)
            where = f"{table.path}: row {line}"
            tag = (cell(row, tag_index) if tag_index is not None else "") or file_tag
            if only_tags is not None and tag not in only_tags:
                report.seen["ranges"] += 1
                report.drop(f"range of a tag not in ranges.tags ({tag!r})", where)
                continue
            position = None
            if at:
                values = [number(row, i) for i in at]
                if not all(map(math.isfinite, values)):
                    report.seen["ranges"] += 1
                    report.drop("range whose anchor position is not a number", where)
                    continue
                position = Point(*values)
            anchor = cell(row, anchor_index) if anchor_index is not None else file_anchor
            if not anchor:
                if position is None:
                    report.seen["ranges"] += 1
                    report.drop("range without an anchor id", where)
                    continue
                anchor = anchors.at(position)
            elif position is not None:
                anchors.positions.setdefault(anchor, position)
            rows.append(_Row(stamp, tag, anchor, position, cell(row, range_index), where))
    rows.sort(key=lambda r: r.stamp_ns)  # stable: one file's rows of one stamp keep their order
    return rows


def _long_frames(spec: RangesSpec, rows: Sequence[_Row], ranges: _Ranges) -> Iterator[UwbFrame]:
    long = spec.long
    assert long is not None
    window = round(long.epoch_window_ms * 1e6)
    open_epochs: dict[str, tuple[int, dict[str, AnchorRange]]] = {}
    for row in rows:
        epoch = open_epochs.get(row.tag)
        if epoch is not None and row.stamp_ns - epoch[0] > window:
            if epoch[1]:
                yield UwbFrame(epoch[0], row.tag, tuple(epoch[1].values()))
            epoch = None
        if epoch is None:
            epoch = open_epochs[row.tag] = (row.stamp_ns, {})
        made = ranges.make(row.anchor, row.text, row.where, row.position)
        if made is not None:
            if row.anchor in epoch[1]:
                ranges.report.drop("second range of one anchor in one epoch", row.where)
            else:
                epoch[1][row.anchor] = made
    for tag, (stamp, kept) in open_epochs.items():
        if kept:
            yield UwbFrame(stamp, tag, tuple(kept.values()))


# -- ground truth -----------------------------------------------------------------------------


class _TruthColumns:
    """Where one truth file holds the position, the orientation and the validity."""

    def __init__(self, spec: GroundTruthSpec, table: Table) -> None:
        self.position = [table.index(c, "ground_truth.position") for c in spec.position]
        self.quaternion = (
            [table.index(c, "ground_truth.orientation") for c in spec.orientation.columns]
            if spec.orientation is not None
            else None
        )
        self.xyzw = spec.orientation is not None and spec.orientation.order == "xyzw"
        self.valid = (
            None if spec.valid_column is None else table.index(spec.valid_column, "ground_truth")
        )

    def pose(self, row: list[str]) -> tuple[list[float], float, bool]:
        """The row's position (x, y[, z]), the heading of the body's x axis, and whether the
        reference gave them."""
        values = [number(row, i) for i in self.position]
        valid = all(math.isfinite(v) for v in values) and any(v != 0.0 for v in values)
        heading = 0.0
        if self.quaternion is not None:
            q = [number(row, i) for i in self.quaternion]
            w, x, y, z = [q[3], q[0], q[1], q[2]] if self.xyzw else q
            norm = math.sqrt(w * w + x * x + y * y + z * z)
            if not math.isfinite(norm) or norm < 1e-6:
                valid = False
            else:
                # the heading of the body's x axis: R·(1, 0, 0) seen from above
                heading = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
        if self.valid is not None and cell(row, self.valid).lower() in ("0", "false", "no", ""):
            valid = False
        return values, heading, valid


def _truth(
    spec: GroundTruthSpec, folder: Path, tags: Sequence[str], report: ImportReport
) -> Iterator[GroundTruth]:
    """Every truth sample of every tag (and the body's), from each of the spec's files; one
    with the stamp of a row of another file already read is left out (counted)."""
    arms = {tag: spec.lever_arms.get(tag, (0.0, 0.0)) for tag in tags}
    for tag, arm in arms.items():
        if len(arm) not in (2, 3):
            raise ConfigError(f"ground_truth.lever_arms.{tag}: give x, y[, z] in metres")
    turn = math.radians(spec.transform.yaw_deg)
    cos_t, sin_t = math.cos(turn), math.sin(turn)
    tx, ty = spec.transform.translation
    offset = math.radians(spec.yaw_offset_deg)
    stamps: set[int] = set()
    for table, source in spec.tables(folder, "ground_truth"):
        report.files["ground truth"] += 1
        clock = spec.time.clock(source.offset_s)
        time_index = table.index(spec.time.column, "ground_truth.time.column")
        columns = _TruthColumns(spec, table)
        in_file: set[int] = set()
        for line, row in spec.rows(table, report, "ground_truth"):
            stamp = clock.time_of(table, line, row, time_index)
            report.seen["ground_truth"] += 1
            where = f"{table.path}: row {line}"
            if stamp in stamps and stamp not in in_file:
                report.drop("ground truth rows of a time another file gave", where)
                continue
            stamps.add(stamp)
            in_file.add(stamp)
            values, heading, valid = columns.pose(row)
            if not valid:
                report.drop("ground truth rows invalid (kept, not scored)", where)
                values = [0.0, 0.0, 0.0]
            yaw = heading + offset
            cx, cy = values[0], values[1]
            cz = values[2] if len(values) == 3 and valid else None
            if spec.body is not None:
                wx = tx + cos_t * cx - sin_t * cy
                wy = ty + sin_t * cx + cos_t * cy
                yield GroundTruth(stamp, spec.body, wx, wy, wrap_angle(yaw + turn), valid, cz)
            for tag, arm in arms.items():
                ax, ay = arm[0], arm[1]
                px = cx + math.cos(yaw) * ax - math.sin(yaw) * ay
                py = cy + math.sin(yaw) * ax + math.cos(yaw) * ay
                wx = tx + cos_t * px - sin_t * py
                wy = ty + sin_t * px + cos_t * py
                pz = None if cz is None else cz + (arm[2] if len(arm) == 3 else 0.0)
                yield GroundTruth(stamp, tag, wx, wy, wrap_angle(yaw + turn), valid, pz)


# -- IMU --------------------------------------------------------------------------------------

ACCEL_UNITS = {"m/s2": 1.0, "g": 9.80665, "mg": 0.00980665}
GYRO_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180}


def _imu(spec: ImuSpec, folder: Path, tag: str, report: ImportReport) -> Iterator[ImuSample]:
    a_scale, g_scale = ACCEL_UNITS[spec.accel_unit], GYRO_UNITS[spec.gyro_unit]
    for table, source in spec.tables(folder, "imu"):
        report.files["IMU"] += 1
        clock = spec.time.clock(source.offset_s)
        time_index = table.index(spec.time.column, "imu.time.column")
        accel = [table.index(c, "imu.accel") for c in spec.accel or ()]
        gyro = [table.index(c, "imu.gyro") for c in spec.gyro or ()]
        quaternion = (
            [table.index(c, "imu.orientation") for c in spec.orientation.columns]
            if (spec.orientation is not None)
            else []
        )
        for line, row in spec.rows(table, report, "imu"):
            stamp = clock.time_of(table, line, row, time_index)
            report.seen["imu"] += 1
            a = [number(row, i) * a_scale for i in accel] or [0.0, 0.0, 0.0]
            g = [number(row, i) * g_scale for i in gyro] or [0.0, 0.0, 0.0]
            q = [number(row, i) for i in quaternion] or [1.0, 0.0, 0.0, 0.0]
            if spec.orientation is not None and spec.orientation.order == "xyzw":
                q = [q[3], q[0], q[1], q[2]]
            if not all(math.isfinite(v) for v in (*a, *g, *q)):
                where = f"{table.path}: row {line}"
                report.drop("IMU rows with a missing or non-finite value", where)
                continue
            w, x, y, z = q
            yield ImuSample(stamp, source.tag or tag, Quaternion(x, y, z, w), Vector3(*g),
                            Vector3(*a))  # fmt: skip


# -- the import -------------------------------------------------------------------------------


def _known_anchors(spec: ImportSpec, base: Path) -> dict[str, Point]:
    found = {a.id: Point(*a.position) for a in spec.anchors}
    if spec.anchors_file:
        found.update(read_anchors_file(base / spec.anchors_file))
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


def _frames(spec: ImportSpec, base: Path, report: ImportReport) -> tuple[list[UwbFrame], _Anchors]:
    """Every UWB frame of the import, and the anchors they and the spec know; a
    :class:`RecordingError` when they cannot give a position (no frame, under 3 anchors)."""
    anchors = _Anchors(_known_anchors(spec, base))
    r = spec.ranges
    tables = r.tables(base, "ranges")
    report.files["range"] = len(tables)
    names = ", ".join(str(t.path) for t, _ in tables[:3]) + (" ..." if len(tables) > 3 else "")
    ranges = _Ranges(r, anchors, report)
    if r.layout == "wide":
        if len(anchors.positions) < 3:
            raise ConfigError("a wide log needs at least 3 anchors ([[anchors]] or anchors_file)")
        frames = list(_wide_frames(r, tables, list(anchors.positions), ranges, report))
    else:
        frames = list(_long_frames(r, _long_rows(r, tables, anchors, report), ranges))
    if not frames:
        why = "; ".join(f"{n} {reason}" for reason, n in report.dropped.most_common(3))
        raise RecordingError(f"{names}: no usable range ({why or 'no range rows'})")
    used = Counter(a.anchor_id for f in frames for a in f.ranges)
    if len(used) < 3:
        raise RecordingError(
            f"{names}: ranges from {len(used)} anchor(s) only ({', '.join(used)}): a position "
            "needs at least 3; are all the range files named (a list or a glob in "
            "ranges.file)?"
        )
    report.frames.update(f.tag_id for f in frames)
    report.ranges.update({a: used[a] for a in sorted(used)})
    return frames, anchors


def _span(items: Sequence[Message]) -> str:
    if not items:
        return "none"
    return f"{items[0].stamp_ns / 1e9:.3f}-{items[-1].stamp_ns / 1e9:.3f} s"


def read(
    spec: ImportSpec, data_dir: Path, *, start_s: float | None = None, end_s: float | None = None
) -> tuple[Config, list[tuple[str, Message]], ImportReport]:
    """Every message of the import, in time order, with its config and what was left out.

    ``start_s`` and ``end_s`` keep a window, in seconds from the first range. A stream the spec
    names that gives nothing (no frame, no valid truth sample, none in the ranges' time, no IMU
    sample) is a :class:`RecordingError` saying so, never a one-sided recording.
    """
    report = ImportReport()
    frames, anchors = _frames(spec, data_dir, report)
    tags = sorted({f.tag_id for f in frames}, key=lambda t: (t not in spec.ranges.tags, t))
    frames.sort(key=lambda f: f.stamp_ns)
    items: list[tuple[str, Message]] = [(UWB.name, f) for f in frames]
    if spec.ground_truth is not None:
        truth = list(_truth(spec.ground_truth, data_dir, tags, report))
        valid = sorted((g for g in truth if g.valid), key=lambda g: g.stamp_ns)
        if not valid:
            raise RecordingError(
                f"ground_truth: no valid sample in {spec.ground_truth.file} "
                f"({report.seen['ground_truth']} row(s) read)"
            )
        if valid[-1].stamp_ns < frames[0].stamp_ns or valid[0].stamp_ns > frames[-1].stamp_ns:
            raise RecordingError(
                f"ground_truth: its samples ({_span(valid)}) and the ranges ({_span(frames)}) do "
                "not overlap in time: align their clocks (time.utc_offset, time.offset_s)"
            )
        report.truth.update(g.tag_id for g in valid)
        items += [(GROUND_TRUTH.name, g) for g in truth]
    if spec.imu is not None:
        samples = list(_imu(spec.imu, data_dir, spec.imu.tag or spec.ranges.tags[0], report))
        if not samples:
            raise RecordingError(
                f"imu: no usable sample in {spec.imu.file} ({report.seen['imu']} row(s) read)"
            )
        items += [(IMU.name, s) for s in samples]
    items.sort(key=lambda item: item[1].stamp_ns)
    first = frames[0].stamp_ns
    lo = first + round((start_s or 0.0) * 1e9)
    hi = None if end_s is None else first + round(end_s * 1e9)
    kept = [i for i in items if i[1].stamp_ns >= lo and (hi is None or i[1].stamp_ns < hi)]
    outside = Counter(topic for topic, _ in items) - Counter(topic for topic, _ in kept)
    for topic, count in outside.items():
        where = "outside --from/--to" if start_s or end_s is not None else "before the first range"
        report.drop(f"{topic} messages {where}", "the window", count)
    items = kept
    if not any(topic == UWB.name for topic, _ in items):
        raise RecordingError(f"no UWB frame between --from and --to ({_span(frames)})")
    layout = AnchorConfig(items[0][1].stamp_ns, tuple(Anchor(a, p) for a, p in
                                                      anchors.positions.items()))  # fmt: skip
    items.insert(0, (ANCHOR_CONFIG.name, layout))
    report.tags = tags
    report.span_s = (items[-1][1].stamp_ns - items[0][1].stamp_ns) / 1e9
    _warn_of_numeric_tags(tags)
    return _config(spec, anchors.positions, tags), items, report


def _warn_of_numeric_tags(tags: Sequence[str]) -> None:
    """A tag id like ``0.0001`` is a range or a time read as an id: say so."""
    looks = [t for t in tags if "." in t and _is_number(t)]
    if looks:
        log.warning(
            "tag id(s) %s look like numbers: is ranges.long.tag the right column? (without a "
            "tag column, leave it out: the tag is the first of ranges.tags)",
            ", ".join(looks[:3]),
        )


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _warn_of_skipped(spec_path: Path, report: ImportReport) -> None:
    """More than :data:`WARN_SKIPPED_SHARE` of a stream's cells or rows left out: a WARNING
    naming the most common reason's first row; fewer, INFO."""
    seen = sum(report.seen.values())
    skipped = sum(n for r, n in report.dropped.items() if "messages" not in r)
    if not skipped:
        return
    reason, _ = next((r, n) for r, n in report.dropped.most_common() if "messages" not in r)
    share = skipped / max(seen, 1)
    level = logging.WARNING if share > WARN_SKIPPED_SHARE else logging.INFO
    log.log(level, "%s: %d of %d cells and rows left out (%.1f%%); most: %s, first at %s",
            spec_path, skipped, seen, 100 * share, reason, report.first[reason])  # fmt: skip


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
    source = f"{spec_path} ({spec.name or 'unnamed'})"
    with recording_to(out) as writer:
        writer.add_metadata(RUN_METADATA, import_metadata(config, source, "import"))
        for topic, message in items:
            writer.write(topic, message)
            report.written[topic] += 1
    _warn_of_skipped(spec_path, report)
    return report


__all__ = ["ImportReport", "ImportSpec", "import_csv", "load_spec", "read"]
