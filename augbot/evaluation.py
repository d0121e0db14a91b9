"""Evaluation of a recording: each estimator's error against the reference, in one table.

The reference is ``/ground_truth`` (simulation), linearly interpolated at each estimate's stamp;
estimates outside the ground truth's time span are not scored. Errors are planar distances (m).
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from augbot import bus
from augbot.config import Config
from augbot.errors import RecordingError
from augbot.messages import Estimate, GroundTruth, UwbFrame
from augbot.recording import RUN_METADATA, RecordingReader

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Summary of one estimator's errors."""

    n: int
    rmse_m: float
    mean_m: float
    p95_m: float
    max_m: float

    @classmethod
    def of(cls, errors: np.ndarray[Any, np.dtype[np.float64]]) -> ErrorStats:
        """The statistics of a non-empty array of errors."""
        return cls(
            n=int(errors.size),
            rmse_m=float(np.sqrt(np.mean(errors**2))),
            mean_m=float(np.mean(errors)),
            p95_m=float(np.percentile(errors, 95)),
            max_m=float(np.max(errors)),
        )


@dataclass(frozen=True, slots=True)
class Evaluation:
    """The result of :func:`evaluate`, in the shape ``augbot eval --json`` prints."""

    reference: str
    crlb_rmse_m: float | None
    estimators: dict[str, ErrorStats]
    truncated: bool = False

    def to_json(self) -> dict[str, Any]:
        """The documented JSON object."""
        return {
            "reference": self.reference,
            "crlb_rmse_m": self.crlb_rmse_m,
            "estimators": {
                name: {
                    "n": s.n,
                    "rmse_m": s.rmse_m,
                    "mean_m": s.mean_m,
                    "p95_m": s.p95_m,
                    "max_m": s.max_m,
                }
                for name, s in sorted(self.estimators.items())
            },
        }

    def table(self) -> str:
        """A fixed-width table for the terminal."""
        lines = [
            f"reference: {self.reference}"
            + ("" if self.crlb_rmse_m is None else f"   CRLB RMSE: {self.crlb_rmse_m:.3f} m"),
            f"{'estimator':<22}{'n':>8}{'rmse m':>10}{'mean m':>10}{'p95 m':>10}{'max m':>10}",
        ]
        for name, s in sorted(self.estimators.items()):
            lines.append(
                f"{name:<22}{s.n:>8}{s.rmse_m:>10.3f}{s.mean_m:>10.3f}{s.p95_m:>10.3f}{s.max_m:>10.3f}"
            )
        if not self.estimators:
            lines.append("(no estimates in the recording)")
        return "\n".join(lines)


class _Track:
    """One tag's ground truth as arrays, for interpolation."""

    def __init__(self, samples: list[GroundTruth]) -> None:
        samples.sort(key=lambda g: g.stamp_ns)
        self.t = np.array([g.stamp_ns for g in samples], dtype=np.float64)
        self.x = np.array([g.x for g in samples])
        self.y = np.array([g.y for g in samples])

    def errors(self, estimates: list[Estimate]) -> np.ndarray[Any, np.dtype[np.float64]]:
        t = np.array([e.stamp_ns for e in estimates], dtype=np.float64)
        ex = np.array([e.position.x for e in estimates])
        ey = np.array([e.position.y for e in estimates])
        inside = (t >= self.t[0]) & (t <= self.t[-1])
        gx = np.interp(t[inside], self.t, self.x)
        gy = np.interp(t[inside], self.t, self.y)
        distance: np.ndarray[Any, np.dtype[np.float64]] = np.hypot(ex[inside] - gx, ey[inside] - gy)
        return distance


def range_sigmas(config: Config) -> Callable[[str], float]:
    """The true range noise of each anchor in a simulation with ``config``."""
    uwb = config.sim.uwb

    def sigma(anchor_id: str) -> float:
        own = uwb.anchors.get(anchor_id)
        return uwb.noise_std if own is None or own.noise_std is None else own.noise_std

    return sigma


def crlb_rmse(
    truth: dict[str, list[GroundTruth]],
    frames: dict[str, list[UwbFrame]],
    sigma: Callable[[str], float],
    tag_height: float,
) -> float | None:
    """RMS over the ground-truth points of the Cramér–Rao bound on a 2D position fix.

    At each point the anchors in view are those of the tag's latest UWB frame; the bound is
    ``sqrt(trace(J⁻¹))`` with ``J = Σ gᵢgᵢᵀ/σᵢ²``, ``gᵢ`` the gradient of anchor i's range with
    respect to (x, y). Points with fewer than 3 anchors in view, or singular geometry, are left out.
    """
    total = 0.0
    count = 0
    for tag, samples in truth.items():
        tag_frames = frames.get(tag, [])
        stamps = [f.stamp_ns for f in tag_frames]
        for g in samples:
            index = bisect.bisect_right(stamps, g.stamp_ns) - 1
            if index < 0 or len(tag_frames[index].ranges) < 3:
                continue
            j11 = j12 = j22 = 0.0
            for r in tag_frames[index].ranges:
                p = r.position
                dx, dy, dz = g.x - p.x, g.y - p.y, tag_height - p.z
                d2 = dx * dx + dy * dy + dz * dz
                if d2 <= 0:
                    continue
                w = 1.0 / (max(sigma(r.anchor_id), 1e-9) ** 2 * d2)
                j11 += w * dx * dx
                j12 += w * dx * dy
                j22 += w * dy * dy
            det = j11 * j22 - j12 * j12
            if det <= 1e-12 * (j11 + j22) ** 2:
                continue
            total += (j11 + j22) / det
            count += 1
    return math.sqrt(total / count) if count else None


def evaluate(path: Path | str) -> Evaluation:
    """Score every ``/estimate/*`` topic of the recording at ``path``."""
    reader = RecordingReader(path)
    truth: dict[str, list[GroundTruth]] = defaultdict(list)
    frames: dict[str, list[UwbFrame]] = defaultdict(list)
    estimates: dict[str, dict[str, list[Estimate]]] = defaultdict(lambda: defaultdict(list))
    for item in reader.messages():
        message = item.message
        if item.topic == bus.GROUND_TRUTH.name:
            truth[message.tag_id].append(message)
        elif item.topic == bus.UWB.name:
            frames[message.tag_id].append(message)
        elif item.topic.startswith(bus.ESTIMATE_PREFIX):
            estimates[item.topic.removeprefix(bus.ESTIMATE_PREFIX)][message.tag_id].append(message)
    if not truth:
        raise RecordingError(
            f"{path}: no /ground_truth to evaluate against (evaluation against control points "
            "is not available yet)"
        )
    tracks = {tag: _Track(samples) for tag, samples in truth.items()}
    results: dict[str, ErrorStats] = {}
    for name, per_tag in estimates.items():
        errors = [tracks[tag].errors(items) for tag, items in per_tag.items() if tag in tracks]
        joined = np.concatenate(errors) if errors else np.empty(0)
        joined = joined[np.isfinite(joined)]
        if joined.size:
            results[name] = ErrorStats.of(joined)
    data_config = _data_config(reader)
    bound = None
    if data_config is not None:
        bound = crlb_rmse(truth, frames, range_sigmas(data_config), data_config.tag.height_m)
    return Evaluation("ground_truth", bound, results, truncated=reader.truncated)


def _data_config(reader: RecordingReader) -> Config | None:
    """The config that produced the recording's sensor data, when the recording says."""
    text = reader.metadata.get(RUN_METADATA, {}).get("data_config", "")
    if not text:
        return None
    try:
        return Config.model_validate_json(text)
    except ValidationError:
        log.warning("%s: the recorded config does not fit this augbot; no CRLB", reader.path)
        return None
