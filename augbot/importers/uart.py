"""``augbot import-uart``: a terminal capture of a DWM1001's UART output as a recording.

The live parser (:mod:`augbot.codecs.dwm1001`) reads every line, with the live source's counters:
frames, skipped prompts, echoes, log lines and banners, rejected lines (the first few logged with
their line number), ranges the module reported as absent, implausible ranges. A listener's lines
give one tag each, by the id they carry.

Time comes from the capture when its lines carry it:

* ``grabserial -t``: ``[elapsed delta] line`` (seconds since the capture began);
* a date-time prefix, ``[2024-03-01 10:00:00.123] line`` (minicom's timestamps, ``ts``), taken
  on the clock of ``--utc-offset``;
* ``ts '%.s'``: ``1709287200.123456 line`` (Unix seconds).

A capture without times (``screen``'s log, ``minicom -C`` without timestamps) is spaced at
``--rate-hz`` (the module's 10 Hz) from 0, and the import says so.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from augbot.codecs import LineError
from augbot.codecs.dwm1001 import Limits, decode
from augbot.config import Config
from augbot.errors import RecordingError
from augbot.importers import AnchorLayout, import_metadata
from augbot.messages import Counter as DiagnosticCounter
from augbot.messages import Diagnostics, UwbFrame
from augbot.recording import RUN_METADATA, recording_to
from augbot.topics import ANCHOR_CONFIG, DIAGNOSTICS, UWB

log = logging.getLogger(__name__)

_GRABSERIAL = re.compile(rb"^\[\s*(\d+\.\d+)\s+\d+\.\d+\s*\]\s?(.*)$")
_DATETIME = re.compile(rb"^\[(\d{4}-\d{2}-\d{2}[ T]\d{1,2}:\d{2}:\d{2}(?:\.\d+)?)\]\s?(.*)$")
_UNIX = re.compile(rb"^(\d{9,11}\.\d+)\s(.*)$")
#: Rejected lines logged one by one, before only the count goes on.
LOGGED_REJECTIONS = 5


@dataclass
class UartReport:
    """What the import read: the live source's counters, and the frames written by tag."""

    counts: Counter[str] = field(default_factory=Counter)
    tags: Counter[str] = field(default_factory=Counter)
    timed: str = ""


def _split(data: bytes) -> list[bytes]:
    return re.split(rb"\r\n|\r|\n", data)


def _stamp(line: bytes, tz: datetime.timezone) -> tuple[int | None, str, bytes]:
    """(stamp ns or None, how it was timed, the line without its time prefix)."""
    if (m := _GRABSERIAL.match(line)) is not None:
        return round(float(m.group(1)) * 1e9), "grabserial", m.group(2)
    if (m := _DATETIME.match(line)) is not None:
        moment = datetime.datetime.fromisoformat(m.group(1).decode().replace(" ", "T", 1))
        if moment.tzinfo is None:
            moment = moment.replace(tzinfo=tz)
        return round(moment.timestamp() * 1e6) * 1000, "date-time", m.group(2)
    if (m := _UNIX.match(line)) is not None:
        return round(float(m.group(1)) * 1e9), "unix", m.group(2)
    return None, "", line


class _Timeline:
    """Stamps for frames: the capture's own times, or epochs at a fixed rate without them."""

    def __init__(self, period_ns: int, counts: Counter[str]) -> None:
        self.period_ns = period_ns
        self.counts = counts
        self.last = 0
        self._epoch = 0  # untimed: a tag heard again starts the next epoch
        self._epoch_tags: set[str] = set()

    def place(self, frame: UwbFrame, stamp: int | None, *, timed: bool) -> UwbFrame:
        """``frame`` at ``stamp`` (its line's time), or where an untimed line falls."""
        if stamp is None:
            if frame.tag_id in self._epoch_tags:
                self._epoch += 1
                self._epoch_tags.clear()
            self._epoch_tags.add(frame.tag_id)
            stamp = self.last if timed else self._epoch * self.period_ns
        if stamp < self.last:
            self.counts["out_of_order"] += 1  # a clock that stepped back: kept in file order
        self.last = max(self.last, stamp)
        return dataclasses.replace(frame, stamp_ns=stamp)


def import_uart(
    capture: Path,
    out: Path,
    config: Config,
    *,
    rate_hz: float = 10.0,
    utc_offset_h: float = 0.0,
) -> UartReport:
    """Parse the capture at ``capture`` into the recording ``out`` (tag id and limits from
    ``config``)."""
    try:
        data = capture.read_bytes()
    except OSError as exc:
        raise RecordingError(f"{capture}: cannot read: {exc.strerror or exc}") from exc
    tz = datetime.timezone(datetime.timedelta(hours=utc_offset_h))
    uwb = config.uwb[0]
    limits = Limits(uwb.max_range_m, uwb.max_coordinate_m)
    report = UartReport()
    counts = report.counts
    anchors = AnchorLayout()
    timeline = _Timeline(round(1e9 / rate_hz), counts)
    number = 0
    with recording_to(out) as writer:
        writer.add_metadata(RUN_METADATA, import_metadata(config, str(capture), "robot"))
        for number, raw in enumerate(_split(data), start=1):
            stamp, how, line = _stamp(raw, tz)
            if stamp is not None:
                report.timed = report.timed or how
            try:
                frame = decode(line, 0, config.tag.id, counts, limits)
            except LineError as exc:
                counts["rejected"] += 1
                if counts["rejected"] <= LOGGED_REJECTIONS:
                    log.warning("%s: line %d rejected: %s: %r", capture, number, exc, line[:80])
                continue
            if frame is None:
                continue
            frame = timeline.place(frame, stamp, timed=bool(report.timed))
            layout = anchors.update(frame)
            if layout is not None:
                writer.write(ANCHOR_CONFIG.name, layout)
            writer.write(UWB.name, frame)
            report.tags[frame.tag_id] += 1
        if not report.tags:
            raise RecordingError(
                f"{capture}: no DWM1001 frame in {number} lines "
                f"({', '.join(f'{k} {v}' for k, v in sorted(counts.items())) or 'nothing read'})"
            )
        counters = tuple(DiagnosticCounter(k, v) for k, v in sorted(counts.items()))
        note = f"timed by {report.timed}" if report.timed else f"untimed: spaced at {rate_hz:g} Hz"
        component = f"import-uart {capture.name}"
        writer.write(
            DIAGNOSTICS.name, Diagnostics(timeline.last, component, "info", note, counters)
        )
    if not report.timed:
        log.warning("%s: the lines carry no time; frames spaced at %g Hz from 0", capture, rate_hz)
    return report
