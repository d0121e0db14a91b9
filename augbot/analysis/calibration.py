"""``augbot calibrate``: range biases per tag–anchor link and the IMU heading offset, from one
recording, each with its uncertainty; what cannot be measured well enough is not written.

The reference is the ground truth when the recording has it; otherwise the surveyed control points
at each ``SyncPoint``.

* **Range bias** of a tag–anchor link: the trimmed mean (5 % cut at each end, against NLoS tails)
  of ``measured range - true range``, the true range taken from the reference position (ground
  truth interpolated at each UWB frame, or the control point at the frame nearest each pass) at the
  tag's configured height. Each anchor's bias over all tags is written too (for tags not
  calibrated). A link's **uncertainty** is the standard error of the mean over
  :data:`BLOCKS` consecutive blocks of its samples: ranges minutes apart are not independent
  (the bias moves with the tag's position and the body's shadow), so the spread of block means
  says more than ``std / sqrt(n)``. A link with fewer than :data:`MIN_LINK_SAMPLES` ranges (30 along
  a ground truth, 5 control-point passes) is not written; with no anchor reaching it, calibration
  is refused.
* **Heading offset**: the circular mean of ``IMU yaw - true yaw``. With ground truth, over every
  IMU sample; with control points, over each stretch between consecutive passes that the compass
  shows to be straight (its yaw stays within 20° of its mean, noise included), the true yaw being
  the direction from one surveyed point to the next. It is written only from at least
  :data:`MIN_HEADING_SAMPLES` samples whose circular spread is under :data:`MAX_HEADING_SPREAD`:
  a compass that disagrees with the truth by different amounts at different times (a holonomic
  platform, a magnetised frame) has no offset to correct, and writing one makes things worse.

The result is written as a config fragment (``[estimators] range_bias_m``, ``heading_offset_deg``,
``[estimators.link_bias_m.<tag>]``) that ``--config`` accepts after the scenario's own config;
``calibrate --json`` prints everything found, written or not, with its sample counts.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from augbot.analysis.evaluation import RecordingData, Track, load, range_residuals
from augbot.config import Config
from augbot.errors import RecordingError
from augbot.geometry.angles import wrap_angle, yaw_of
from augbot.messages import SyncPoint

TRIM = 0.05
#: A stretch between control points counts as straight when the compass yaw spreads less (rad).
STRAIGHT_SPREAD = math.radians(20.0)
MAX_SYNC_GAP_NS = 200_000_000
#: A link (or an anchor) with fewer ranges than this against the reference is not calibrated:
#: ranges along a ground-truth track, or ranges at control-point passes (one per pass).
MIN_LINK_SAMPLES = {"ground_truth": 30, "control_points": 5}
#: The heading offset needs this many samples ...
MIN_HEADING_SAMPLES = 30
#: ... whose circular standard deviation about their mean is under this (deg).
MAX_HEADING_SPREAD = 10.0
#: The samples of a link are cut into this many consecutive blocks for its uncertainty.
BLOCKS = 10


@dataclass(frozen=True, slots=True)
class Bias:
    """One range bias estimate (m) and how well it is known."""

    bias_m: float
    #: Standard error of the bias: the spread of its block means over sqrt(blocks).
    uncertainty_m: float
    #: Standard deviation of the residuals about the bias (the link's range noise).
    spread_m: float
    samples: int

    def to_json(self) -> dict[str, Any]:
        """The JSON object ``calibrate --json`` prints for it."""
        return {
            "bias_m": round(self.bias_m, 5),
            "uncertainty_m": round(self.uncertainty_m, 5),
            "spread_m": round(self.spread_m, 5),
            "samples": self.samples,
        }


@dataclass(frozen=True, slots=True)
class Heading:
    """The compass offset found, and whether it is trusted enough to write."""

    #: IMU yaw minus true yaw (deg), the circular mean.
    offset_deg: float
    #: Circular standard deviation of the differences (deg).
    spread_deg: float
    #: Standard error of the offset over consecutive blocks (deg).
    uncertainty_deg: float
    samples: int
    #: Why it is not written, or "" when it is.
    refused: str

    def to_json(self) -> dict[str, Any]:
        """The JSON object ``calibrate --json`` prints for it."""
        return {
            "offset_deg": round(self.offset_deg, 3),
            "spread_deg": round(self.spread_deg, 3),
            "uncertainty_deg": round(self.uncertainty_deg, 3),
            "samples": self.samples,
            "written": not self.refused,
            "refused": self.refused or None,
        }


@dataclass(frozen=True, slots=True)
class Calibration:
    """What :func:`calibrate` found."""

    reference: str
    #: Anchor id → its bias over every tag.
    anchors: dict[str, Bias]
    #: Tag id → anchor id → the link's bias.
    links: dict[str, dict[str, Bias]]
    #: Links and anchors left out for too few samples ("tag/anchor" or "anchor" → samples).
    too_few: dict[str, int]
    heading: Heading | None
    #: The fewest ranges a link needed to be calibrated.
    minimum: int = 0

    @property
    def range_bias_m(self) -> dict[str, float]:
        """Anchor id → bias (m), as the fragment writes it."""
        return {a: b.bias_m for a, b in self.anchors.items()}

    @property
    def heading_offset_deg(self) -> float | None:
        """The offset to correct (IMU minus truth, deg), None when not measurable or refused."""
        h = self.heading
        return h.offset_deg if h is not None and not h.refused else None

    def fragment(self) -> str:
        """A TOML config fragment holding the corrections."""
        lines = [
            f"# augbot calibrate: corrections measured against {self.reference}",
            "[estimators]",
            f"range_bias_m = {_inline(self.range_bias_m)}",
        ]
        if self.heading_offset_deg is not None:
            lines.append(f"heading_offset_deg = {-self.heading_offset_deg:.3f}")
        if self.links:
            lines.append("[estimators.link_bias_m]")
            for tag, biases in sorted(self.links.items()):
                lines.append(f"{_key(tag)} = {_inline({a: b.bias_m for a, b in biases.items()})}")
        return "\n".join(lines) + "\n"

    def table(self) -> str:
        """The findings, for the terminal."""
        lines = [
            f"reference: {self.reference}",
            f"{'tag':<10}{'anchor':<10}{'bias m':>9}{'± m':>8}{'spread m':>10}{'ranges':>9}",
        ]
        for anchor, b in sorted(self.anchors.items()):
            lines.append(f"{'(all)':<10}{_row(anchor, b)}")
        for tag, biases in sorted(self.links.items()):
            for anchor, b in sorted(biases.items()):
                lines.append(f"{tag:<10}{_row(anchor, b)}")
        for name, n in sorted(self.too_few.items()):
            lines.append(f"{name}: not calibrated, {n} ranges (fewer than {self.minimum})")
        h = self.heading
        if h is None:
            lines.append("heading offset: not measurable (no straight stretch, or no IMU)")
        else:
            found = (
                f"IMU reads {h.offset_deg:+.2f}° ± {h.uncertainty_deg:.2f}° from the truth, "
                f"spread {h.spread_deg:.1f}° ({h.samples} samples)"
            )
            lines.append(
                f"heading offset: {found}" + (f"; not written: {h.refused}" if h.refused else "")
            )
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        """Everything found, written or not, for ``calibrate --json``."""
        return {
            "reference": self.reference,
            "anchors": {a: b.to_json() for a, b in sorted(self.anchors.items())},
            "links": {
                tag: {a: b.to_json() for a, b in sorted(biases.items())}
                for tag, biases in sorted(self.links.items())
            },
            "too_few_samples": dict(sorted(self.too_few.items())),
            "minimum_samples": self.minimum,
            "heading": None if self.heading is None else self.heading.to_json(),
        }


def _row(anchor: str, b: Bias) -> str:
    return f"{anchor:<10}{b.bias_m:>9.4f}{b.uncertainty_m:>8.4f}{b.spread_m:>10.4f}{b.samples:>9}"


def _inline(values: dict[str, float]) -> str:
    items = ", ".join(f"{_key(k)} = {v:.4f}" for k, v in sorted(values.items()))
    return f"{{ {items} }}" if items else "{}"


def _key(name: str) -> str:
    return name if name.replace("_", "").replace("-", "").isalnum() else f'"{name}"'


def _trimmed(values: list[float]) -> np.ndarray[Any, np.dtype[np.float64]]:
    data = np.sort(np.asarray(values, dtype=np.float64))
    cut = int(len(data) * TRIM)
    return data[cut : len(data) - cut] if len(data) > 2 * cut else data


def _bias(values: list[float]) -> Bias:
    """The trimmed mean of ``values`` (in time order), with its block uncertainty."""
    kept = _trimmed(values)
    blocks = [float(np.mean(_trimmed(list(b)))) for b in np.array_split(values, BLOCKS) if len(b)]
    uncertainty = float(np.std(blocks, ddof=1) / math.sqrt(len(blocks))) if len(blocks) > 1 else 0.0
    return Bias(float(np.mean(kept)), uncertainty, float(np.std(kept)), len(values))


def _circular_mean(angles: list[float]) -> float:
    return math.atan2(sum(math.sin(a) for a in angles), sum(math.cos(a) for a in angles))


def _circular_std(angles: list[float]) -> float:
    n = len(angles)
    r = math.hypot(sum(math.sin(a) for a in angles), sum(math.cos(a) for a in angles)) / n
    return math.sqrt(-2.0 * math.log(r)) if r > 0 else math.inf


def _heading(errors: list[float]) -> Heading | None:
    """The heading offset from IMU-minus-truth yaw differences (rad, in time order)."""
    if not errors:
        return None
    mean = _circular_mean(errors)
    spread = math.degrees(_circular_std(errors))
    blocks = [_circular_mean(list(b)) for b in np.array_split(errors, BLOCKS) if len(b)]
    deviations = [math.degrees(wrap_angle(b - mean)) for b in blocks]
    uncertainty = (
        float(np.std(deviations, ddof=1) / math.sqrt(len(blocks))) if len(blocks) > 1 else 0.0
    )
    refused = ""
    if len(errors) < MIN_HEADING_SAMPLES:
        refused = f"{len(errors)} samples, fewer than {MIN_HEADING_SAMPLES}"
    elif spread > MAX_HEADING_SPREAD:
        refused = (
            f"the compass disagrees with the truth by {spread:.1f}° (circular std), more than "
            f"{MAX_HEADING_SPREAD:.0f}°: no constant offset explains it"
        )
    return Heading(math.degrees(mean), spread, uncertainty, len(errors), refused)


Residuals = dict[str, dict[str, list[float]]]


def calibrate(path: Path | str, data: RecordingData | None = None) -> Calibration:
    """Measure the corrections in the recording at ``path``; refused (RecordingError) when no
    anchor has :data:`MIN_LINK_SAMPLES` ranges against the reference."""
    data = data if data is not None else load(path)
    if data.config is None:
        raise RecordingError(
            f"{path}: no config in the recording to take the tag height from; pass --config"
        )
    residuals: Residuals = defaultdict(lambda: defaultdict(list))
    if data.truth:
        reference = "ground_truth"
        heading = _against_truth(data, data.config.tag.height_m, residuals)
    else:
        reference = "control_points"
        heading = _against_control_points(data, data.config, residuals)
    if not residuals:
        raise RecordingError(f"{path}: no UWB ranges with a reference position to calibrate from")
    least = MIN_LINK_SAMPLES[reference]
    too_few: dict[str, int] = {}
    links: dict[str, dict[str, Bias]] = {}
    pooled: dict[str, list[float]] = defaultdict(list)
    for tag, by_anchor in residuals.items():
        for anchor, values in by_anchor.items():
            pooled[anchor] += values
            if len(values) < least:
                too_few[f"{tag}/{anchor}"] = len(values)
            else:
                links.setdefault(tag, {})[anchor] = _bias(values)
    anchors: dict[str, Bias] = {}
    for anchor, values in pooled.items():
        if len(values) < least:
            too_few[anchor] = len(values)
        else:
            anchors[anchor] = _bias(values)
    if not anchors:
        counts = ", ".join(f"{k}: {n}" for k, n in sorted(too_few.items()))
        raise RecordingError(
            f"{path}: too few ranges against the {reference} to calibrate any anchor "
            f"(at least {least} needed; {counts})"
        )
    return Calibration(reference, anchors, links, too_few, _heading(heading), least)


def _against_truth(data: RecordingData, height: float, residuals: Residuals) -> list[float]:
    """Range residuals against the ground truth; the IMU-minus-true yaw of every IMU sample."""
    tracks = {tag: Track(truth) for tag, truth in data.truth.items()}
    for tag, by_anchor in range_residuals(data.frames, tracks, height).items():
        for anchor, values in by_anchor.items():
            residuals[tag][anchor] += values
    heading: list[float] = []
    for tag, track in tracks.items():
        samples = data.imu.get(tag, [])
        _, _, yaws, covered = track.at(np.array([s.stamp_ns for s in samples], dtype=float))
        for sample, truth_yaw, ok in zip(samples, yaws, covered, strict=True):
            if ok:
                heading.append(wrap_angle(yaw_of(sample.orientation) - truth_yaw))
    return heading


def _against_control_points(
    data: RecordingData, config: Config, residuals: Residuals
) -> list[float]:
    """Range residuals at each control-point pass; yaw errors on the straight stretches."""
    height = config.tag.height_m
    surveyed = config.control_point_positions()
    heading: list[float] = []
    for tag, syncs in data.syncs.items():
        frames = data.frames.get(tag, [])
        stamps = [f.stamp_ns for f in frames]
        for sync in syncs:
            position = surveyed.get(sync.name)
            i = bisect.bisect_left(stamps, sync.stamp_ns)
            near = [j for j in (i - 1, i) if 0 <= j < len(frames)]
            if position is None or not near:
                continue
            frame = min((frames[j] for j in near), key=lambda f: abs(f.stamp_ns - sync.stamp_ns))
            if abs(frame.stamp_ns - sync.stamp_ns) > MAX_SYNC_GAP_NS:
                continue
            for r in frame.ranges:
                p = r.position
                true = math.dist((p.x, p.y, p.z), (position[0], position[1], height))
                residuals[tag][r.anchor_id].append(r.range_m - true)
        heading += _straight_stretches(data, tag, syncs, surveyed)
    return heading


def _straight_stretches(
    data: RecordingData, tag: str, syncs: list[SyncPoint], surveyed: dict[str, tuple[float, float]]
) -> list[float]:
    """Heading errors on the stretches between consecutive passes that were driven straight."""
    samples = data.imu.get(tag, [])
    stamps = [s.stamp_ns for s in samples]
    out: list[float] = []
    for a, b in itertools.pairwise(syncs):
        if a.name not in surveyed or b.name not in surveyed:
            continue
        (ax, ay), (bx, by) = surveyed[a.name], surveyed[b.name]
        if math.hypot(bx - ax, by - ay) < 0.5:
            continue
        lo = bisect.bisect_left(stamps, a.stamp_ns)
        hi = bisect.bisect_right(stamps, b.stamp_ns)
        yaws = [yaw_of(s.orientation) for s in samples[lo:hi]]
        if len(yaws) < 10:
            continue
        mean = _circular_mean(yaws)
        spread = max(abs(wrap_angle(y - mean)) for y in yaws)
        if spread > STRAIGHT_SPREAD:
            continue
        direction = math.atan2(by - ay, bx - ax)
        out += [wrap_angle(y - direction) for y in yaws]
    return out
