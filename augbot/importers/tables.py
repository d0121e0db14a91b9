"""The text tables an import reads: files named one by one or by a glob, rows split at a
delimiter or at runs of whitespace, columns found by 1-based number or header name, time cells
turned into nanoseconds, and anchors from a YAML, JSON or CSV file with named fields."""

from __future__ import annotations

import csv
import datetime
import json
import math
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from augbot.errors import ConfigError, RecordingError
from augbot.messages import Point

Column = int | str  # 1-based index, or a header name
TIME_UNITS = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}
#: ``delimiter = "whitespace"``: fields are separated by any run of spaces or tabs.
WHITESPACE = "whitespace"
GLOB = frozenset("*?[")


def expand(folder: Path, name: str, what: str) -> list[Path]:
    """The files ``name`` means in ``folder``: itself, or every match of a glob, sorted; a glob
    that matches nothing is a :class:`RecordingError` naming it and the folder."""
    if not GLOB & set(name):
        return [folder / name]
    found = sorted(p for p in folder.glob(name) if p.is_file())
    if not found:
        raise RecordingError(f"{what}: {name!r} matches no file in {folder}")
    return found


class Table:
    """A text table read row by row, its columns found by 1-based index or header name."""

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
            self.names = [n.strip() for n in next(self._split([self._lines[0]]))]
            self._first = 1

    def _split(self, lines: Sequence[str]) -> Iterator[list[str]]:
        if self._delimiter == WHITESPACE:
            return (line.split() for line in lines)
        return csv.reader(lines, delimiter=self._delimiter)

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
        for offset, row in enumerate(self._split(self._lines[self._first :])):
            if row and any(cell.strip() for cell in row):
                yield self._first + offset + 1, row


def cell(row: list[str], index: int) -> str:
    """The stripped text at ``index`` ("" past the end of the row)."""
    return row[index].strip() if index < len(row) else ""


def number(row: list[str], index: int) -> float:
    """The number at ``index``; NaN when it is blank or not one."""
    try:
        return float(cell(row, index))
    except ValueError:
        return math.nan


class Clock:
    """Turns one stream's time cells into nanoseconds since the Unix epoch."""

    def __init__(self, format_: str, utc_offset: str, offset_s: float) -> None:
        self.format = format_
        sign = -1 if utc_offset.startswith("-") else 1
        hours, minutes = (int(p) for p in utc_offset[1:].split(":"))
        self.tz = datetime.timezone(sign * datetime.timedelta(hours=hours, minutes=minutes))
        self.offset_ns = round(offset_s * 1e9)

    def stamp(self, text: str) -> int:
        """Nanoseconds of ``text``; :class:`ValueError` with the reason when it is not a time."""
        if self.format == "datetime":
            moment = _datetime(text)
            if moment.tzinfo is None:
                moment = moment.replace(tzinfo=self.tz)
            ns = round(moment.timestamp() * 1e6) * 1000  # microseconds are all a datetime holds
        else:
            value = float(text)
            if not math.isfinite(value):
                raise ValueError(f"{text!r} is not a finite time")
            ns = round(value * TIME_UNITS[self.format])
        ns += self.offset_ns
        if not 0 <= ns < 2**63:
            raise ValueError(f"{text!r} is before 1970 or past 2262 (the wrong unit?)")
        return ns

    def time_of(self, table: Table, line: int, row: list[str], index: int) -> int:
        """The stamp of ``row``; a :class:`RecordingError` naming the file, row and column."""
        text = cell(row, index)
        try:
            return self.stamp(text)
        except ValueError as exc:
            raise RecordingError(
                f"{table.path}: row {line}, time column {index + 1}: {exc}"
            ) from None


#: ``%Y-%m-%d %H:%M:%S`` with an optional ``.%f``, as ``strptime`` reads them (1- or 2-digit
#: fields past the year, 1 to 6 digits of fraction): a log's usual date-time that ISO 8601 is
#: not (``9:37:27.039``), parsed without ``strptime``'s locale and regular-expression work per
#: call (a fifth of a large import's time).
_PLAIN_DATETIME = re.compile(
    r"([0-9]{4})-([0-9]{1,2})-([0-9]{1,2}) "
    r"([0-9]{1,2}):([0-9]{1,2}):([0-9]{1,2})(?:\.([0-9]{1,6}))?"
)


def _datetime(text: str) -> datetime.datetime:
    try:
        return datetime.datetime.fromisoformat(text)
    except ValueError:
        pass
    plain = _PLAIN_DATETIME.fullmatch(text)
    if plain is not None:
        year, month, day, hour, minute, second, fraction = plain.groups()
        try:
            return datetime.datetime(
                int(year), int(month), int(day), int(hour), int(minute), int(second),
                int(fraction.ljust(6, "0")) if fraction else 0,
            )  # fmt: skip
        except ValueError:
            pass  # out of range (month 13, second 60): strptime says why, below
    for pattern in ("%Y-%m-%d %H:%M:%S.%f", "%Y-%m-%d %H:%M:%S", "%Y/%m/%d %H:%M:%S.%f"):
        try:
            return datetime.datetime.strptime(text, pattern)
        except ValueError:
            continue
    raise ValueError(f"{text!r} is not a date-time")


# -- anchors files ----------------------------------------------------------------------------

#: The names an anchors file may give an anchor's id, and its position as one list.
ID_FIELDS = ("id", "name", "anchor", "anchor_id", "label")
POSITION_FIELDS = ("position", "pos", "xyz", "coordinates")
#: Wrapping keys of a YAML or JSON file whose anchors sit one level down.
WRAPPERS = ("anchors", "anchor", "nodes")


def read_anchors_file(path: Path) -> dict[str, Point]:
    """The anchors of ``path``, by id: YAML (``.yaml``/``.yml``), JSON (``.json``) or CSV.

    YAML and JSON: a mapping of id to ``[x, y, z]`` or to ``{x, y, z}``, or a list of mappings
    each with an id (``id``, ``name``, ``anchor``, ``anchor_id`` or ``label``) and ``x, y, z``
    or a ``position`` list, optionally under one ``anchors`` (or ``nodes``) key. CSV: a header
    naming an id column and ``x``, ``y``, ``z`` (any case), or no header and id, x, y, z.
    Anything else is a :class:`RecordingError` naming the file and the anchor at fault.
    """
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml", ".json"):
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from exc
        try:
            if suffix == ".json":
                data = json.loads(text)
            else:
                import yaml  # noqa: PLC0415 - only for YAML anchors files

                data = yaml.safe_load(text)
        except Exception as exc:  # noqa: BLE001 - yaml and json each raise their own
            raise RecordingError(f"{path}: not valid {suffix[1:].upper()}: {exc}") from None
        return _structured_anchors(path, data)
    return _csv_anchors(path)


def _structured_anchors(path: Path, data: Any) -> dict[str, Point]:
    if isinstance(data, dict) and len(data) == 1:
        ((key, inner),) = data.items()
        if str(key).lower() in WRAPPERS and isinstance(inner, dict | list):
            data = inner
    entries: list[tuple[str, Any]]
    if isinstance(data, dict):
        entries = [(str(k), v) for k, v in data.items()]
    elif isinstance(data, list):
        entries = []
        for k, item in enumerate(data):
            name = next((item[f] for f in ID_FIELDS if isinstance(item, dict) and f in item), None)
            if name is None:
                raise RecordingError(
                    f"{path}: anchor {k + 1}: no id (give one of {', '.join(ID_FIELDS)})"
                )
            entries.append((str(name), item))
    else:
        raise RecordingError(f"{path}: expected anchors as a mapping of id to position or a list")
    return {anchor: _position(path, anchor, value) for anchor, value in entries}


def _position(path: Path, anchor: str, value: Any) -> Point:
    if isinstance(value, dict):
        lowered = {str(k).lower(): v for k, v in value.items()}
        listed = next((lowered[f] for f in POSITION_FIELDS if f in lowered), None)
        value = listed if listed is not None else [lowered.get(a) for a in "xyz"]
    try:
        x, y, z = (float(v) for v in value)
    except (TypeError, ValueError):
        raise RecordingError(
            f"{path}: anchor {anchor}: expected its x, y, z in metres, got {value!r}"
        ) from None
    if not all(map(math.isfinite, (x, y, z))):
        raise RecordingError(f"{path}: anchor {anchor}: x, y, z must be finite, got {value!r}")
    return Point(x, y, z)


def _csv_anchors(path: Path) -> dict[str, Point]:
    probe = Table(path, header=False, delimiter=",")
    rows = list(probe.rows())
    if not rows:
        raise RecordingError(f"{path}: no anchors in the file")
    first = [c.strip().lower() for c in rows[0][1]]
    columns = (0, 1, 2, 3)
    if not _numeric(first[1:2]):  # a header: find its columns by name
        names = {name: k for k, name in enumerate(first)}
        id_column = next((names[f] for f in ID_FIELDS if f in names), None)
        if id_column is None or not all(a in names for a in "xyz"):
            raise RecordingError(
                f"{path}: its header needs an id column ({', '.join(ID_FIELDS)}) and x, y, z; "
                f"it has {', '.join(first)}"
            )
        columns = (id_column, names["x"], names["y"], names["z"])
        rows = rows[1:]
    found: dict[str, Point] = {}
    for line, row in rows:
        anchor = cell(row, columns[0])
        values = [number(row, i) for i in columns[1:]]
        if not anchor or not all(map(math.isfinite, values)):
            raise RecordingError(f"{path}: row {line}: an anchor needs an id and x, y, z (metres)")
        found[anchor] = Point(*values)
    return found


def _numeric(cells: Sequence[str]) -> bool:
    try:
        return all(math.isfinite(float(c)) for c in cells) and bool(cells)
    except ValueError:
        return False
