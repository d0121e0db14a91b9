"""The Decawave/Qorvo DWM1001 tag's UART shell-mode lines, parsed into :class:`UwbFrame` content.

``lec``, ``les`` and ``lep`` stream one line per epoch (10 Hz). Lines (Firmware API guide)::

    les: 1151[5.00,8.00,2.25]=6.48 0CA8[0.00,8.00,2.25]=6.51 le_us=2576 est[2.57,1.98,1.68,100]
    lec: DIST,2,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,0.00,8.00,2.25,6.50,POS,2.55,2.01,1.71,98
    lep: POS,2.57,2.00,1.67,97

A listener (a node that hears every tag) prints ``POS,<index>,<tag id>,x,y,z,qf,xNN`` per tag:
each becomes a fix of the tag it names. Lines are checked against :class:`Limits`.

Prompts (``dwm>``), command echoes, ``[000045.290 INF] ...`` log lines, the reset banner and empty
lines are skipped. Anything else is rejected whole, with a reason: a frame is never half parsed.
A range of 0.00 or nan is dropped and the rest of the frame kept.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass, replace

from augbot.codecs import LineError
from augbot.messages import AnchorRange, FirmwareEstimate, Point, UwbFrame

PROMPT = "dwm>"
COMMANDS = frozenset({"lec", "les", "lep", "quit", "reset", "si", "help", "?"})
BANNER = (
    "DWM1001",
    "Copyright",
    "License",
    "Compiled",
    "Help",
    "dwm1001",
    "LEAPS",
)
_LOG = re.compile(r"^\[\d+\.\d+ +[A-Z]{3}\]")
_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)|[-+]?nan|[-+]?inf"
_LES_RANGE = re.compile(
    rf"^([0-9A-Fa-f]{{1,4}})\[({_NUMBER}),({_NUMBER}),({_NUMBER})\]=({_NUMBER})$", re.IGNORECASE
)
_LES_EST = re.compile(rf"^est\[({_NUMBER}),({_NUMBER}),({_NUMBER}),(\d{{1,3}})\]$", re.IGNORECASE)
_LE_US = re.compile(r"^le_us=(\d{1,9})$")
_ANCHOR_ID = re.compile(r"^[0-9A-Fa-f]{1,4}$")
_CHECKSUM = re.compile(r"^x[0-9A-Fa-f]{2}$")
MAX_ANCHORS = 30


@dataclass(frozen=True, slots=True)
class Skipped:
    """A line that is not data: ``kind`` says which (prompt, echo, log, banner, empty)."""

    kind: str


@dataclass(frozen=True, slots=True)
class Limits:
    """What a plausible line holds; anything beyond is refused and counted, never passed on."""

    #: Ranges longer than this are dropped (the DWM1001 reaches some 60 m at best).
    max_range_m: float = 100.0
    #: Anchor and position coordinates beyond ±this (m) are a corrupt line or a wrong set-up.
    max_coordinate_m: float = 1000.0


LIMITS = Limits()


@dataclass(frozen=True, slots=True)
class Parsed:
    """The content of one data line: the ranges kept, the firmware fix, ranges dropped.

    ``dropped`` counts the module's own "no range" (0 or nan); ``implausible`` the ranges (and a
    firmware fix) refused by :class:`Limits`. ``tag_id`` is set by a listener's line, which
    names the tag; a tag's own lines do not.
    """

    ranges: tuple[AnchorRange, ...]
    firmware: FirmwareEstimate | None
    dropped: int
    implausible: int = 0
    tag_id: str | None = None

    def frame(self, stamp_ns: int, tag_id: str) -> UwbFrame:
        """The :class:`UwbFrame` of this line (for ``tag_id``, unless the line names its tag)."""
        return UwbFrame(stamp_ns, self.tag_id or tag_id, self.ranges, self.firmware)


def _checked(parsed: Parsed, limits: Limits) -> Parsed:
    """``parsed`` within ``limits``: a line naming an anchor twice or placing one out of any room
    is refused whole; too long a range, or a fix out of the room, is dropped and counted."""
    seen: set[str] = set()
    bound = limits.max_coordinate_m
    kept = []
    implausible = 0
    for r in parsed.ranges:
        if r.anchor_id in seen:
            raise LineError(f"anchor {r.anchor_id} appears twice")
        seen.add(r.anchor_id)
        p = r.position
        if max(abs(p.x), abs(p.y), abs(p.z)) > bound:
            raise LineError(f"anchor {r.anchor_id} at ({p.x}, {p.y}, {p.z}) is beyond ±{bound:g} m")
        if r.range_m > limits.max_range_m:
            implausible += 1
        else:
            kept.append(r)
    firmware = parsed.firmware
    if firmware is not None:
        f = firmware.position
        if max(abs(f.x), abs(f.y), abs(f.z)) > bound:
            firmware = None
            implausible += 1
    if not implausible:
        return parsed
    return Parsed(tuple(kept), firmware, parsed.dropped, implausible, parsed.tag_id)


def plausible_frame(frame: UwbFrame, limits: Limits = LIMITS) -> tuple[UwbFrame | None, int]:
    """``frame`` held to ``limits`` as a line from the module is (for frames read from a
    recording or from outside): with its implausible ranges and fix dropped, and how many were;
    (None, its range count) for a frame refused whole (an anchor twice, or out of any room)."""
    try:
        checked = _checked(Parsed(frame.ranges, frame.firmware, 0), limits)
    except LineError:
        return None, max(1, len(frame.ranges))
    if not checked.implausible:
        return frame, 0
    return replace(frame, ranges=checked.ranges, firmware=checked.firmware), checked.implausible


def _float(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise LineError(f"{what} is not a number: {text!r}") from None


def _finite(text: str, what: str) -> float:
    value = _float(text, what)
    if not math.isfinite(value):
        raise LineError(f"{what} is not finite: {text!r}")
    return value


def _quality(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 100:
        raise LineError(f"quality factor is not 0..100: {text!r}")
    return int(text)


def _range(anchor: str, x: str, y: str, z: str, distance: str) -> AnchorRange | None:
    if not _ANCHOR_ID.match(anchor):
        raise LineError(f"anchor id is not 1-4 hex digits: {anchor!r}")
    position = Point(_finite(x, "anchor x"), _finite(y, "anchor y"), _finite(z, "anchor z"))
    value = _float(distance, f"range of {anchor}")
    if math.isnan(value) or value == 0.0:
        return None  # the module's "no range this epoch"
    if not math.isfinite(value) or value < 0:
        raise LineError(f"range of {anchor} is not a distance: {distance!r}")
    return AnchorRange(anchor.upper(), position, value)


def _lec(fields: list[str]) -> Parsed:
    if len(fields) < 2 or not fields[1].isdigit():
        raise LineError("DIST without an anchor count")
    count = int(fields[1])
    if count > MAX_ANCHORS:
        raise LineError(f"DIST claims {count} anchors")
    end = 2 + 6 * count
    if len(fields) < end:
        raise LineError(f"DIST,{count} holds {(len(fields) - 2) // 6} anchors")
    ranges: list[AnchorRange] = []
    dropped = 0
    for k in range(count):
        tag, anchor, x, y, z, distance = fields[2 + 6 * k : 8 + 6 * k]
        if tag != f"AN{k}":
            raise LineError(f"expected AN{k}, got {tag!r}")
        r = _range(anchor, x, y, z, distance)
        if r is None:
            dropped += 1
        else:
            ranges.append(r)
    rest = fields[end:]
    firmware = None
    if rest:
        firmware = _pos(rest)
    return Parsed(tuple(ranges), firmware, dropped)


def _pos(fields: list[str]) -> FirmwareEstimate:
    """``POS,x,y,z,qf``; ``POS,x,y,z`` (firmware that prints no quality): quality unknown."""
    if len(fields) not in (4, 5) or fields[0] != "POS":
        raise LineError("POS needs x,y,z[,quality]")
    x, y, z = (_finite(v, f"POS {axis}") for v, axis in zip(fields[1:4], "xyz", strict=True))
    quality = _quality(fields[4]) if len(fields) == 5 else None
    return FirmwareEstimate(Point(x, y, z), quality, valid=True)


def _listener(fields: list[str]) -> Parsed:
    """A listener's ``POS,<index>,<tag id>,x,y,z,qf[,xNN]``: one tag's fix, naming the tag."""
    if len(fields) > 8 or (len(fields) == 8 and not _CHECKSUM.match(fields[7])):
        raise LineError("listener POS needs index,tag id,x,y,z,quality")
    tag = fields[2]
    if not _ANCHOR_ID.match(tag):
        raise LineError(f"tag id is not 1-4 hex digits: {tag!r}")
    firmware = _pos(["POS", *fields[3:7]])
    return Parsed((), firmware, 0, tag_id=tag.upper())


def _les(tokens: list[str]) -> Parsed:
    ranges: list[AnchorRange] = []
    dropped = 0
    le_us = None
    firmware = None
    for token in tokens:
        if (m := _LES_RANGE.match(token)) is not None:
            if firmware is not None or le_us is not None:
                raise LineError(f"range after the estimate: {token!r}")
            r = _range(*m.groups())
            if r is None:
                dropped += 1
            else:
                ranges.append(r)
        elif (m := _LE_US.match(token)) is not None:
            le_us = int(m.group(1))
        elif (m := _LES_EST.match(token)) is not None:
            x, y, z, q = m.groups()
            firmware = FirmwareEstimate(
                Point(_finite(x, "est x"), _finite(y, "est y"), _finite(z, "est z")),
                _quality(q),
                valid=True,
                le_us=le_us,
            )
        else:
            raise LineError(f"unexpected token {token!r}")
    if len(ranges) + dropped > MAX_ANCHORS:
        raise LineError("too many anchors")
    if firmware is not None and le_us is not None and firmware.le_us is None:
        firmware = FirmwareEstimate(firmware.position, firmware.quality, firmware.valid, le_us)
    return Parsed(tuple(ranges), firmware, dropped)


def parse_line(line: str | bytes, limits: Limits = LIMITS) -> Parsed | Skipped:
    """One line from the module: data, or a line to skip; :class:`LineError` when corrupt."""
    parsed = _parse(line)
    return parsed if isinstance(parsed, Skipped) else _checked(parsed, limits)


def _parse(line: str | bytes) -> Parsed | Skipped:
    if isinstance(line, bytes):
        try:
            line = line.decode("ascii")
        except UnicodeDecodeError:
            raise LineError("not ASCII") from None
    text = line.strip()
    while text.startswith(PROMPT):
        text = text[len(PROMPT) :].strip()
        if not text:
            return Skipped("prompt")
    if not text:
        return Skipped("empty")
    if text in COMMANDS:
        return Skipped("echo")
    if _LOG.match(text):
        return Skipped("log")
    if text.startswith(BANNER):
        return Skipped("banner")
    if len(text) > 2000:
        raise LineError("line too long")
    if text.startswith("DIST,"):
        return _lec(text.split(","))
    if text.startswith("POS,"):
        fields = text.split(",")
        if len(fields) >= 7 and fields[1].isdigit():
            return _listener(fields)
        return Parsed((), _pos(fields), 0)
    tokens = text.split()
    if tokens and (_LES_RANGE.match(tokens[0]) or tokens[0].startswith(("le_us=", "est["))):
        return _les(tokens)
    raise LineError("not a DWM1001 line")


def decode(
    line: str | bytes, stamp_ns: int, tag_id: str, counts: Counter[str], limits: Limits = LIMITS
) -> UwbFrame | None:
    """The frame of one line, counting what became of it as a live source does: ``frames``,
    ``skipped_<kind>``, ``ranges_dropped`` (the module's own "no range") and ``implausible``
    (refused by ``limits``). A corrupt line raises :class:`LineError` (the caller counts it)."""
    parsed = parse_line(line, limits)
    if isinstance(parsed, Skipped):
        counts[f"skipped_{parsed.kind}"] += 1
        return None
    counts["frames"] += 1
    if parsed.dropped:
        counts["ranges_dropped"] += parsed.dropped
    if parsed.implausible:
        counts["implausible"] += parsed.implausible
    return parsed.frame(stamp_ns, tag_id)
