"""``augbot calibrate``: per-anchor range biases and the IMU heading offset, from one recording.

The reference is the ground truth when the recording has it; otherwise the surveyed control points
at each ``SyncPoint``.

* **Range bias** of an anchor: the trimmed mean (5 % cut at each end, against NLoS tails) of
  ``measured range - true range``, the true range taken from the reference position (ground truth
  interpolated at each UWB frame, or the control point at the frame nearest each pass) at the tag's
  configured height.
* **Heading offset**: the circular mean of ``IMU yaw - true yaw``. With ground truth, over every
  IMU sample; with control points, over each stretch between consecutive passes that the compass
  shows to be straight (its yaw stays within 20° of its mean, noise included), the true yaw being
  the direction from one surveyed point to the next.

The result is written as a config fragment (``[estimators] range_bias_m``, ``heading_offset_deg``)
that ``--config`` accepts after the scenario's own config.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from augbot.analysis.evaluation import RecordingData, Track, load
from augbot.errors import RecordingError
from augbot.geometry.angles import yaw_of
from augbot.messages import SyncPoint

TRIM = 0.05
#: A stretch between control points counts as straight when the compass yaw spreads less (rad).
STRAIGHT_SPREAD = math.radians(20.0)
MAX_SYNC_GAP_NS = 200_000_000


@dataclass(frozen=True, slots=True)
class Calibration:
    """What :func:`calibrate` found."""

    reference: str
    range_bias_m: dict[str, float]
    samples: dict[str, int]
    heading_offset_deg: float | None
    heading_samples: int

    def fragment(self) -> str:
        """A TOML config fragment holding the corrections."""
        biases = ", ".join(f"{_key(a)} = {b:.4f}" for a, b in sorted(self.range_bias_m.items()))
        lines = [
            f"# augbot calibrate: corrections measured against {self.reference}",
            "[estimators]",
            f"range_bias_m = {{ {biases} }}" if biases else "range_bias_m = {}",
        ]
        if self.heading_offset_deg is not None:
            lines.append(f"heading_offset_deg = {-self.heading_offset_deg:.3f}")
        return "\n".join(lines) + "\n"

    def table(self) -> str:
        """The findings, for the terminal."""
        lines = [f"reference: {self.reference}", f"{'anchor':<12}{'bias m':>10}{'ranges':>10}"]
        for anchor, bias in sorted(self.range_bias_m.items()):
            lines.append(f"{anchor:<12}{bias:>10.4f}{self.samples[anchor]:>10}")
        if self.heading_offset_deg is None:
            lines.append("heading offset: not measurable (no straight stretch, or no IMU)")
        else:
            lines.append(
                f"heading offset: IMU reads {self.heading_offset_deg:+.2f}° from the truth "
                f"({self.heading_samples} samples)"
            )
        return "\n".join(lines)


def _key(anchor_id: str) -> str:
    return anchor_id if anchor_id.replace("_", "").replace("-", "").isalnum() else f'"{anchor_id}"'


def _trimmed_mean(values: list[float]) -> float:
    data = np.sort(np.asarray(values))
    cut = int(len(data) * TRIM)
    kept = data[cut : len(data) - cut] if len(data) > 2 * cut else data
    return float(np.mean(kept))


def _circular_mean(angles: list[float]) -> float:
    return math.atan2(sum(math.sin(a) for a in angles), sum(math.cos(a) for a in angles))


def calibrate(path: Path | str, data: RecordingData | None = None) -> Calibration:
    """Measure the corrections in the recording at ``path``."""
    data = data if data is not None else load(path)
    if data.config is None:
        raise RecordingError(
            f"{path}: no config in the recording to take the tag height from; pass --config"
        )
    height = data.config.tag.height_m
    residuals: dict[str, list[float]] = defaultdict(list)
    heading: list[float] = []
    if data.truth:
        reference = "ground_truth"
        for tag, truth in data.truth.items():
            track = Track(truth)
            frames = data.frames.get(tag, [])
            xs, ys, _, covered = track.at(np.array([f.stamp_ns for f in frames], dtype=np.float64))
            for frame, x, y, ok in zip(frames, xs, ys, covered, strict=True):
                if not ok:
                    continue
                for r in frame.ranges:
                    p = r.position
                    true = math.sqrt((p.x - x) ** 2 + (p.y - y) ** 2 + (p.z - height) ** 2)
                    residuals[r.anchor_id].append(r.range_m - true)
            samples = data.imu.get(tag, [])
            _, _, yaws, covered = track.at(np.array([s.stamp_ns for s in samples], dtype=float))
            for sample, truth_yaw, ok in zip(samples, yaws, covered, strict=True):
                if ok:
                    heading.append(math.remainder(yaw_of(sample.orientation) - truth_yaw, math.tau))
    else:
        reference = "control_points"
        surveyed = data.config.control_point_positions()
        for tag, syncs in data.syncs.items():
            frames = data.frames.get(tag, [])
            stamps = [f.stamp_ns for f in frames]
            for sync in syncs:
                position = surveyed.get(sync.name)
                i = bisect.bisect_left(stamps, sync.stamp_ns)
                near = [j for j in (i - 1, i) if 0 <= j < len(frames)]
                if position is None or not near:
                    continue
                frame = min(
                    (frames[j] for j in near), key=lambda f: abs(f.stamp_ns - sync.stamp_ns)
                )
                if abs(frame.stamp_ns - sync.stamp_ns) > MAX_SYNC_GAP_NS:
                    continue
                for r in frame.ranges:
                    p = r.position
                    true = math.dist((p.x, p.y, p.z), (position[0], position[1], height))
                    residuals[r.anchor_id].append(r.range_m - true)
            heading += _straight_stretches(data, tag, syncs, surveyed)
    if not residuals:
        raise RecordingError(f"{path}: no UWB ranges with a reference position to calibrate from")
    biases = {anchor: _trimmed_mean(values) for anchor, values in residuals.items()}
    offset = math.degrees(_circular_mean(heading)) if heading else None
    return Calibration(
        reference, biases, {a: len(v) for a, v in residuals.items()}, offset, len(heading)
    )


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
        spread = max(abs(math.remainder(y - mean, math.tau)) for y in yaws)
        if spread > STRAIGHT_SPREAD:
            continue
        direction = math.atan2(by - ay, bx - ax)
        out += [math.remainder(y - direction, math.tau) for y in yaws]
    return out
