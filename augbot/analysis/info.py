"""``augbot info``: what a recording holds, before anyone trusts a score computed from it.

Topics with their counts and rates, the tags, the duration, the time gaps in each tag's UWB
stream, whether the file was cut short or had unreadable parts, and the stored config's summary
(where the data came from, the anchors, the estimators).
"""

from __future__ import annotations

import itertools
import json
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from augbot.config import Config
from augbot.estimators import enabled_estimators
from augbot.recording import RUN_METADATA, RecordingReader
from augbot.topics import UWB

#: A gap in a tag's UWB stream longer than this many median periods is listed.
GAP_PERIODS = 10
MAX_GAPS_LISTED = 10


@dataclass
class TopicInfo:
    """One topic's count and time span."""

    count: int = 0
    first_ns: int | None = None
    last_ns: int = 0

    @property
    def rate_hz(self) -> float | None:
        """Messages per second over the topic's span (None for fewer than two)."""
        if self.first_ns is None or self.count < 2 or self.last_ns <= self.first_ns:
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) / 1e9)


@dataclass
class Info:
    """The result of :func:`info`."""

    path: Path
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    tags: Counter[str] = field(default_factory=Counter)
    #: (tag, start s from the recording's first message, length s) of long UWB gaps.
    gaps: list[tuple[str, float, float]] = field(default_factory=list)
    first_ns: int | None = None
    last_ns: int = 0
    truncated: bool = False
    corrupt_chunks: int = 0
    #: Bytes passed over unread (records over the size ceiling, garbage between records).
    skipped_bytes: int = 0
    #: Ranges and fixes beyond the DWM1001's limits, dropped as they were read, by topic.
    implausible: dict[str, int] = field(default_factory=dict)
    bad_messages: dict[str, int] = field(default_factory=dict)
    run: dict[str, str] = field(default_factory=dict)
    config: Config | None = None

    @property
    def duration_s(self) -> float:
        """Seconds from the first message to the last."""
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / 1e9

    def _run_mode(self) -> str | None:
        """The mode of the run that wrote the file (its estimators' mode), when it was a run."""
        mode = self.run.get("mode", "")
        return mode if mode in ("sim", "robot", "replay") else None

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready summary."""
        config = self.config
        return {
            "path": str(self.path),
            "duration_s": self.duration_s,
            "truncated": self.truncated,
            "corrupt_chunks": self.corrupt_chunks,
            "skipped_bytes": self.skipped_bytes,
            "implausible": self.implausible,
            "bad_messages": self.bad_messages,
            "topics": {
                name: {"count": t.count, "rate_hz": t.rate_hz}
                for name, t in sorted(self.topics.items())
            },
            "tags": dict(sorted(self.tags.items())),
            "uwb_gaps": [{"tag": t, "start_s": s, "length_s": n} for t, s, n in self.gaps],
            "mode": self.run.get("mode", ""),
            "data_mode": self.run.get("data_mode", ""),
            "source": self.run.get("source", ""),
            "augbot_version": self.run.get("augbot_version", ""),
            "config": None
            if config is None
            else {
                "tag": {"id": config.tag.id, "height_m": config.tag.height_m},
                "anchors": {a.id: list(a.position) for a in config.anchors},
                "estimators": enabled_estimators(config, self._run_mode()),
                "body": {
                    "id": config.body.id,
                    "lever_arms": {t: list(a) for t, a in config.body.lever_arms.items()},
                }
                if config.body.lever_arms
                else None,
            },
        }

    def table(self) -> str:
        """For the terminal."""
        data = self.to_json()
        lines = [
            f"{self.path}: {self.duration_s:.1f} s"
            + (", TRUNCATED (cut short: read up to the cut)" if self.truncated else "")
            + (
                f", {self.corrupt_chunks} unreadable chunk(s) skipped"
                if self.corrupt_chunks
                else ""
            )
            + (f", {self.skipped_bytes} bytes skipped unread" if self.skipped_bytes else "")
            + (
                f", {sum(self.implausible.values())} implausible range(s) dropped"
                if self.implausible
                else ""
            )
        ]
        origin = data["data_mode"] or data["mode"] or "unknown"
        lines.append(f"data from: {origin}" + (f" ({data['source']})" if data["source"] else ""))
        lines.append(f"{'topic':<36}{'count':>10}{'rate Hz':>10}  (all tags together)")
        for name, topic in data["topics"].items():
            rate = "" if topic["rate_hz"] is None else f"{topic['rate_hz']:.1f}"
            lines.append(f"{name:<36}{topic['count']:>10}{rate:>10}")
        lines.append("tags: " + (", ".join(f"{t} ({n})" for t, n in self.tags.items()) or "none"))
        for tag, start, length in self.gaps:
            lines.append(f"UWB gap: tag {tag}, {length:.2f} s from {start:.2f} s")
        for topic, count in self.bad_messages.items():
            lines.append(f"undecodable messages on {topic}: {count}")
        summary = data["config"]
        if summary is None:
            lines.append("stored config: none")
        else:
            anchors = ", ".join(
                f"{a} ({x:g}, {y:g}, {z:g})" for a, (x, y, z) in summary["anchors"].items()
            )
            lines.append(f"anchors: {anchors or 'none'}")
            lines.append(f"estimators: {', '.join(summary['estimators'])}")
            tag = summary["tag"]
            lines.append(f"tag: {tag['id']} at {tag['height_m']:g} m")
            body = summary["body"]
            if body is not None:
                arms = ", ".join(f"{t} ({x:g}, {y:g})" for t, (x, y) in body["lever_arms"].items())
                lines.append(f"body: {body['id']}, its tags at {arms} (x forward, y left, m)")
        return "\n".join(lines)


def info(path: Path | str) -> Info:
    """Read the whole recording at ``path`` and summarise it."""
    reader = RecordingReader(path)
    result = Info(Path(path))
    uwb_stamps: dict[str, list[int]] = defaultdict(list)
    for item in reader.messages():
        message = item.message
        stamp = message.stamp_ns
        topic = result.topics.setdefault(item.topic, TopicInfo())
        topic.count += 1
        topic.first_ns = stamp if topic.first_ns is None else min(topic.first_ns, stamp)
        topic.last_ns = max(topic.last_ns, stamp)
        result.first_ns = stamp if result.first_ns is None else min(result.first_ns, stamp)
        result.last_ns = max(result.last_ns, stamp)
        tag = getattr(message, "tag_id", None)
        if tag is not None:
            result.tags[tag] += 1
        if item.topic == UWB.name:
            uwb_stamps[message.tag_id].append(stamp)
    result.truncated = reader.truncated
    result.corrupt_chunks = reader.corrupt_chunks
    result.skipped_bytes = reader.skipped_bytes
    result.implausible = dict(reader.implausible)
    result.bad_messages = dict(reader.bad_messages)
    result.run = reader.metadata.get(RUN_METADATA, {})
    text = result.run.get("data_config") or result.run.get("config", "")
    if text:
        try:
            result.config = Config.model_validate(json.loads(text))
        except (ValidationError, ValueError):
            result.config = None
    result.gaps = _gaps(uwb_stamps, result.first_ns or 0)
    return result


def _gaps(stamps: dict[str, list[int]], origin: int) -> list[tuple[str, float, float]]:
    gaps = []
    for tag, times in stamps.items():
        times.sort()
        steps = [b - a for a, b in itertools.pairwise(times)]
        if not steps:
            continue
        median = sorted(steps)[len(steps) // 2]
        for start, step in zip(times, steps, strict=False):
            if median > 0 and step > GAP_PERIODS * median:
                gaps.append((tag, (start - origin) / 1e9, step / 1e9))
    gaps.sort(key=lambda g: -g[2])
    return gaps[:MAX_GAPS_LISTED]
