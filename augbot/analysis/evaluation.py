"""Evaluation of a recording: each estimator's error against the reference, in one table.

The reference is ``/ground_truth`` (simulation), linearly interpolated at each estimate's stamp;
estimates outside the ground truth's time span are not scored. Errors are planar distances (m).
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from augbot.config import Config
from augbot.errors import RecordingError
from augbot.geometry.angles import wrap_angle
from augbot.messages import (
    MAX_TRUTH_GAP_NS,
    AnchorConfig,
    Estimate,
    GroundTruth,
    ImuSample,
    SyncPoint,
    UwbFrame,
)
from augbot.recording import RUN_METADATA, RecordingReader
from augbot.topics import (
    ANCHOR_CONFIG,
    DIAGNOSTICS,
    ESTIMATE_PREFIX,
    GROUND_TRUTH,
    IMU,
    SYNC_POINT,
    UWB,
)

log = logging.getLogger(__name__)

#: An estimate further than this from a control point pass in time is not compared with it.
MAX_SYNC_GAP_NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Summary of one estimator's errors."""

    n: int
    rmse_m: float
    mean_m: float
    p95_m: float
    max_m: float
    median_m: float = math.nan

    @classmethod
    def of(cls, errors: np.ndarray[Any, np.dtype[np.float64]]) -> ErrorStats:
        """The statistics of a non-empty array of errors."""
        return cls(
            n=int(errors.size),
            rmse_m=float(np.sqrt(np.mean(errors**2))),
            mean_m=float(np.mean(errors)),
            p95_m=float(np.percentile(errors, 95)),
            max_m=float(np.max(errors)),
            median_m=float(np.median(errors)),
        )


@dataclass(frozen=True, slots=True)
class Evaluation:
    """The result of :func:`evaluate`, in the shape ``augbot eval --json`` prints."""

    reference: str
    crlb_rmse_m: float | None
    estimators: dict[str, ErrorStats]
    truncated: bool = False
    #: Against control points: the statistics of each lap, and every pass.
    laps: dict[int, dict[str, ErrorStats]] = field(default_factory=dict)
    passes: list[PointError] = field(default_factory=list)
    #: With several tags: each tag's statistics, against its own true position.
    tags: dict[str, dict[str, ErrorStats]] = field(default_factory=dict)
    #: Why there is no Cramér–Rao bound, when there is none.
    crlb_note: str = ""
    #: Where the bound's range noise came from (:data:`CRLB_NOISE`), "" without a bound.
    crlb_noise: str = ""
    #: When the reference gives the tag's height: each estimator's 3D error (z included).
    estimators_3d: dict[str, ErrorStats] = field(default_factory=dict)
    #: Estimator → what it refused: ``frames_in``, ``frames_without_estimate`` and its reasons,
    #: from its last /diagnostics record.
    refused: dict[str, dict[str, int]] = field(default_factory=dict)
    #: What was scored, when not everything: ``from_s``/``to_s`` (seconds after the
    #: recording's first message) and ``tag``.
    selection: dict[str, Any] = field(default_factory=dict)
    #: Against ground truth, each estimator that gives a heading: its absolute heading errors'
    #: statistics, in degrees (the fields named ``_m`` hold degrees here).
    heading: dict[str, ErrorStats] = field(default_factory=dict)
    #: With several tags giving headings: each tag's heading statistics (degrees), on its own.
    tags_heading: dict[str, dict[str, ErrorStats]] = field(default_factory=dict)
    #: The multiple-model estimators' (``ekf`` with ``motion_model = "auto"``): each model's
    #: share of the estimates in which it was the more probable.
    motion_models: dict[str, dict[str, float]] = field(default_factory=dict)
    #: Estimator → the share of its estimates whose z is the tag-height prior's, not measured
    #: (``z_from_prior``): its 3D figures score that prior, not the estimator.
    z_from_prior: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The documented JSON object (with ``laps`` when scored against control points)."""
        out: dict[str, Any] = {
            "reference": self.reference,
            "crlb_rmse_m": self.crlb_rmse_m,
            "estimators": _stats_json(self.estimators),
        }
        if self.selection:
            out["selection"] = self.selection
        if self.estimators_3d:
            out["estimators_3d"] = {
                name: {**fields, "z_from_prior": self.z_from_prior.get(name, 0.0)}
                for name, fields in _stats_json(self.estimators_3d).items()
            }
        if self.motion_models:
            out["motion_models"] = self.motion_models
        if self.crlb_noise:
            out["crlb_noise"] = self.crlb_noise
        if self.refused:
            out["refused"] = {
                name: dict(sorted(counts.items())) for name, counts in sorted(self.refused.items())
            }
        if self.laps:
            out["laps"] = [
                {"lap": lap, "estimators": _stats_json(stats)}
                for lap, stats in sorted(self.laps.items())
            ]
        if self.tags:
            out["tags"] = {tag: _stats_json(stats) for tag, stats in sorted(self.tags.items())}
        if self.heading:
            out["heading_deg"] = _degrees_json(self.heading)
        if self.tags_heading:
            out["tags_heading_deg"] = {
                tag: _degrees_json(by_name) for tag, by_name in sorted(self.tags_heading.items())
            }
        return out

    def table(self) -> str:
        """A fixed-width table for the terminal."""
        bound = (
            f"   CRLB RMSE: {self.crlb_rmse_m:.3f} m (range noise: {self.crlb_noise})"
            if self.crlb_rmse_m is not None
            else f"   CRLB: n/a ({self.crlb_note})"
            if self.crlb_note
            else ""
        )
        scored = ""
        if self.selection:
            scored = "   scored: " + ", ".join(
                f"{k.removesuffix('_s')} {v}{' s' if k.endswith('_s') else ''}"
                for k, v in self.selection.items()
            )
        lines = [f"reference: {self.reference}{bound}{scored}", _HEADER]
        for name, s in sorted(self.estimators.items()):
            lines.append(_row(name, s))
        if not self.estimators:
            lines.append("(no estimates in the recording)")
        for lap, stats in sorted(self.laps.items()):
            summary = ", ".join(f"{name} {st.rmse_m:.3f}" for name, st in sorted(stats.items()))
            lines.append(f"lap {lap}: rmse m: {summary}")
        for tag, stats in sorted(self.tags.items()):
            summary = ", ".join(f"{name} {st.rmse_m:.3f}" for name, st in sorted(stats.items()))
            lines.append(f"tag {tag}: rmse m: {summary}")
        for name, s in sorted(self.estimators_3d.items()):
            share = self.z_from_prior.get(name, 0.0)
            prior = f"   z from the height prior in {100 * share:.0f}%" if share else ""
            lines.append(_row(name + " (3D)", s) + prior)
        for name, shares in sorted(self.motion_models.items()):
            summary = ", ".join(f"{m} {100 * v:.1f}%" for m, v in sorted(shares.items()))
            lines.append(f"{name}: motion model (share of estimates): {summary}")
        if self.heading:
            lines.append(_HEADING_HEADER)
        for name, s in sorted(self.heading.items()):
            lines.append(_row(name, s, digits=1))
        for tag, stats in sorted(self.tags_heading.items()):
            summary = ", ".join(f"{name} {st.rmse_m:.1f}" for name, st in sorted(stats.items()))
            lines.append(f"tag {tag}: heading rmse °: {summary}")
        for name, counts in sorted(self.refused.items()):
            frames, refused = counts.get("frames_in", 0), counts.get("frames_without_estimate", 0)
            if frames and refused:
                reasons = ", ".join(
                    f"{k} {v}" for k, v in sorted(counts.items()) if not k.startswith("frames_")
                )
                lines.append(
                    f"{name}: no estimate for {refused} of {frames} UWB frames "
                    f"({100 * refused / frames:.1f}%): {reasons or 'no reason counted'}"
                )
        return "\n".join(lines)


def _header(first: str, unit: str) -> str:
    columns = "".join(f"{f'{c} {unit}':>10}" for c in ("rmse", "median", "mean", "p95", "max"))
    return f"{first:<22}{'n':>8}{columns}"


_HEADER = _header("estimator", "m")
#: The heading errors' own block: degrees, not metres, to a tenth.
_HEADING_HEADER = _header("heading", "°")


def _row(name: str, s: ErrorStats, digits: int = 3) -> str:
    values = (s.rmse_m, s.median_m, s.mean_m, s.p95_m, s.max_m)
    return f"{name:<22}{s.n:>8}" + "".join(f"{v:>10.{digits}f}" for v in values)


def _stats_json(stats: dict[str, ErrorStats]) -> dict[str, dict[str, float | int]]:
    return {
        name: {"n": s.n, "rmse_m": s.rmse_m, "median_m": s.median_m, "mean_m": s.mean_m,
               "p95_m": s.p95_m, "max_m": s.max_m}
        for name, s in sorted(stats.items())
    }  # fmt: skip


def _degrees_json(stats: dict[str, ErrorStats]) -> dict[str, dict[str, float | int]]:
    """:func:`_stats_json` of heading errors: the fields that hold degrees named so."""
    return {
        name: {key.replace("_m", "_deg"): value for key, value in fields.items()}
        for name, fields in _stats_json(stats).items()
    }


#: Where the Cramér–Rao bound takes its range noise from: the simulator's true noise for simulated
#: data; for real data, the spread of each anchor's ranges about their per-link mean error against
#: the ground truth; without ground truth, the configured ``estimators.range_std_m``.
CRLB_NOISE = ("sim.uwb.noise_std", "measured_residuals", "estimators.range_std_m")

FloatArray = np.ndarray[Any, np.dtype[np.float64]]
BoolArray = np.ndarray[Any, np.dtype[np.bool_]]


class Track:
    """One tag's ground truth as arrays, for interpolation between valid samples."""

    def __init__(self, samples: list[GroundTruth]) -> None:
        samples.sort(key=lambda g: g.stamp_ns)
        self.t = np.array([g.stamp_ns for g in samples], dtype=np.float64)
        self.x = np.array([g.x for g in samples])
        self.y = np.array([g.y for g in samples])
        self.yaw = np.unwrap(np.array([g.yaw_rad for g in samples])) if samples else self.x
        self.valid = np.array([g.valid for g in samples], dtype=bool)
        #: The tag's true height where the reference gives it (NaN elsewhere).
        self.z = np.array([np.nan if g.z is None else g.z for g in samples], dtype=np.float64)
        self.has_z = bool(samples) and not np.isnan(self.z).all()

    def at(self, stamps: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray]:
        """x, y, yaw interpolated at ``stamps``, and which of them the truth covers: inside its
        span, between two valid samples no more than :data:`MAX_TRUTH_GAP_NS` apart."""
        t = self.t
        if t.size == 0:
            empty = np.zeros(stamps.size)
            return empty, empty, empty, np.zeros(stamps.size, dtype=bool)
        after = np.clip(np.searchsorted(t, stamps, side="left"), 0, t.size - 1)
        before = np.clip(after - 1, 0, t.size - 1)
        exact = t[after] == stamps
        before = np.where(exact, after, before)
        covered = (
            (stamps >= t[0])
            & (stamps <= t[-1])
            & self.valid[before]
            & self.valid[after]
            & (t[after] - t[before] <= MAX_TRUTH_GAP_NS)
        )
        x = np.interp(stamps, t, self.x)
        y = np.interp(stamps, t, self.y)
        yaw = np.interp(stamps, t, self.yaw)
        return x, y, yaw, covered

    def errors_3d(self, estimates: list[Estimate]) -> FloatArray:
        """3D error of each estimate the truth covers, its z against the true height."""
        t = np.array([e.stamp_ns for e in estimates], dtype=np.float64)
        gx, gy, _, covered = self.at(t)
        gz = np.interp(t, self.t, self.z)
        e = np.array([(p.x, p.y, p.z) for p in (e.position for e in estimates)]).reshape(-1, 3)
        keep = covered & np.isfinite(gz)
        d: FloatArray = np.sqrt(
            (e[keep, 0] - gx[keep]) ** 2
            + (e[keep, 1] - gy[keep]) ** 2
            + (e[keep, 2] - gz[keep]) ** 2
        )
        return d

    def heading_errors(self, estimates: list[Estimate]) -> FloatArray:
        """Heading error (degrees, wrapped to ±180) of each estimate with a yaw that the truth
        covers."""
        with_yaw = [e for e in estimates if e.yaw_rad is not None]
        t = np.array([e.stamp_ns for e in with_yaw], dtype=np.float64)
        _, _, yaw, covered = self.at(t)
        got = np.array([e.yaw_rad for e in with_yaw], dtype=np.float64)
        wrapped: FloatArray = np.degrees(
            np.fromiter(map(wrap_angle, got[covered] - yaw[covered]), float)
        )
        return wrapped

    def errors(self, estimates: list[Estimate]) -> FloatArray:
        """Planar error of each estimate the truth covers (the others are left out)."""
        t = np.array([e.stamp_ns for e in estimates], dtype=np.float64)
        ex = np.array([e.position.x for e in estimates])
        ey = np.array([e.position.y for e in estimates])
        gx, gy, _, covered = self.at(t)
        distance: FloatArray = np.hypot(ex[covered] - gx[covered], ey[covered] - gy[covered])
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
            if not g.valid:
                continue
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


@dataclass
class RecordingData:
    """What evaluation, calibration and reports need from a recording, per tag id."""

    path: Path
    truth: dict[str, list[GroundTruth]]
    frames: dict[str, list[UwbFrame]]
    imu: dict[str, list[ImuSample]]
    syncs: dict[str, list[SyncPoint]]
    #: estimator → tag → estimates, in recorded order
    estimates: dict[str, dict[str, list[Estimate]]]
    anchors: list[AnchorConfig]
    #: The config that produced the sensor data (from the recording, or given), if known.
    config: Config | None
    truncated: bool
    #: Where the sensor data came from: ``sim``, ``robot``, ``import``; "" when not recorded.
    data_mode: str = ""
    #: Component → its last /diagnostics counters (estimators: ``estimator:<name>``).
    diagnostics: dict[str, dict[str, int]] = field(default_factory=dict)
    #: The run that wrote the recording: ``sim``, ``robot``, ``replay``, ``import``; "" unknown.
    mode: str = ""


def load(path: Path | str, config: Config | None = None) -> RecordingData:
    """Read every message of a recording that evaluation may need."""
    reader = RecordingReader(path)
    data = RecordingData(
        Path(path), defaultdict(list), defaultdict(list), defaultdict(list), defaultdict(list),
        defaultdict(lambda: defaultdict(list)), [], None, False,
    )  # fmt: skip
    for item in reader.messages():
        message = item.message
        topic = item.topic
        if topic == GROUND_TRUTH.name:
            data.truth[message.tag_id].append(message)
        elif topic == UWB.name:
            data.frames[message.tag_id].append(message)
        elif topic == IMU.name:
            data.imu[message.tag_id].append(message)
        elif topic == SYNC_POINT.name:
            data.syncs[message.tag_id].append(message)
        elif topic == ANCHOR_CONFIG.name:
            data.anchors.append(message)
        elif topic.startswith(ESTIMATE_PREFIX):
            name = topic.removeprefix(ESTIMATE_PREFIX)
            data.estimates[name][message.tag_id].append(message)
        elif topic == DIAGNOSTICS.name:
            data.diagnostics[message.component] = {c.name: c.value for c in message.counters}
    data.truncated = reader.truncated
    data.config = config if config is not None else _data_config(reader)
    run = reader.metadata.get(RUN_METADATA, {})
    data.mode = run.get("mode", "")
    data.data_mode = run.get("data_mode", "") or (
        run.get("mode", "") if run.get("mode") in ("sim", "robot", "import") else ""
    )
    return data


@dataclass(frozen=True, slots=True)
class PointError:
    """One estimator's error at one pass of a control point."""

    lap: int
    name: str
    stamp_ns: int
    errors: dict[str, float]


def control_point_passes(data: RecordingData) -> list[PointError]:
    """At each ``SyncPoint``, every estimator's estimate nearest in time against the surveyed
    position of that control point. A lap starts at each pass of the first point passed."""
    if data.config is None:
        raise RecordingError(
            f"{data.path}: no /ground_truth, and no config to take the control points' surveyed "
            "positions from; pass --config"
        )
    surveyed = data.config.control_point_positions()
    out: list[PointError] = []
    for tag, syncs in data.syncs.items():
        lookup = {
            name: ([e.stamp_ns for e in per_tag[tag]], per_tag[tag])
            for name, per_tag in data.estimates.items()
            if per_tag.get(tag)
        }
        first = syncs[0].name if syncs else None
        lap = 0
        for sync in syncs:
            if sync.name == first:
                lap += 1
            position = surveyed.get(sync.name)
            if position is None:
                log.warning(
                    "%s: control point %r is not in the config; skipped", data.path, sync.name
                )
                continue
            errors = {}
            for name, (stamps, items) in lookup.items():
                nearest = _nearest(stamps, sync.stamp_ns)
                if nearest is None:
                    continue
                estimate = items[nearest]
                if abs(estimate.stamp_ns - sync.stamp_ns) > MAX_SYNC_GAP_NS:
                    continue
                errors[name] = math.hypot(
                    estimate.position.x - position[0], estimate.position.y - position[1]
                )
            out.append(PointError(lap, sync.name, sync.stamp_ns, errors))
    return out


def _nearest(stamps: list[int], stamp: int) -> int | None:
    if not stamps:
        return None
    i = bisect.bisect_left(stamps, stamp)
    if i == 0:
        return 0
    if i == len(stamps):
        return len(stamps) - 1
    return i if stamps[i] - stamp < stamp - stamps[i - 1] else i - 1


def _stats_by_estimator(passes: list[PointError]) -> dict[str, ErrorStats]:
    collected: dict[str, list[float]] = defaultdict(list)
    for p in passes:
        for name, error in p.errors.items():
            collected[name].append(error)
    return {name: ErrorStats.of(np.array(values)) for name, values in collected.items() if values}


def error_series(
    data: RecordingData, passes: list[PointError] | None = None
) -> dict[str, tuple[FloatArray, FloatArray]]:
    """Estimator → (seconds after the first message, planar error in m) of every estimate
    scored, all tags together in time order: against the ground truth when there is one, at
    the control-point passes otherwise (``passes``, when they are already known: an
    :class:`Evaluation`'s). The figures and ``compare`` draw from these."""
    first = _first_stamp(data)
    out: dict[str, tuple[FloatArray, FloatArray]] = {}
    if data.truth:
        tracks = {tag: Track(list(samples)) for tag, samples in data.truth.items()}
        for name, per_tag in data.estimates.items():
            stamps: list[FloatArray] = []
            errors: list[FloatArray] = []
            for tag, items in per_tag.items():
                if tag not in tracks:
                    continue
                t = np.array([e.stamp_ns for e in items], dtype=np.float64)
                _, _, _, covered = tracks[tag].at(t)
                stamps.append(t[covered])
                errors.append(tracks[tag].errors(items))
            if stamps:
                t_all, e_all = np.concatenate(stamps), np.concatenate(errors)
                keep = np.isfinite(e_all)
                order = np.argsort(t_all[keep], kind="stable")
                out[name] = ((t_all[keep][order] - first) / 1e9, e_all[keep][order])
        return out
    if passes is None:
        passes = control_point_passes(data)
    for name in sorted({n for p in passes for n in p.errors}):
        points = [(p.stamp_ns, p.errors[name]) for p in passes if name in p.errors]
        out[name] = (
            (np.array([t for t, _ in points], dtype=np.float64) - first) / 1e9,
            np.array([e for _, e in points], dtype=np.float64),
        )
    return out


def nothing_to_score(data: RecordingData) -> str:
    """Why a recording without estimates cannot be scored, and what to do about it."""
    sensors = sum(len(v) for held in (data.frames, data.imu, data.syncs, data.truth)
                  for v in held.values())  # fmt: skip
    ran = {c.removeprefix("estimator:"): counts for c, counts in data.diagnostics.items()
           if c.startswith("estimator:")}  # fmt: skip
    if ran:  # a run's whole recording (a sensors-only one has no estimator's counters)
        why = "; ".join(f"{name}: {_why_nothing(counts)}" for name, counts in sorted(ran.items()))
        return (
            f"{data.path}: holds no /estimate/* topic to score, though it is the recording of a "
            f"{data.mode or 'run'} whose estimators ran (replaying it again gives the same); "
            f"they gave nothing: {why}"
        )
    if sensors:
        return (
            f"{data.path}: holds no /estimate/* topic to score, only sensor data ({sensors} "
            f"messages): replay it to compute the estimates (augbot replay {data.path} "
            "--record OUT.mcap) and score OUT.mcap"
        )
    cut = " (it is cut short)" if data.truncated else ""
    return f"{data.path}: holds no messages{cut}: nothing to score"


def _why_nothing(counts: Mapping[str, int]) -> str:
    """An estimator's counters as the reasons it gave no estimate."""
    frames = counts.get("frames_in", 0)
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(counts.items())
                        if not k.startswith("frames_") and v)  # fmt: skip
    seen = f"{frames} UWB frame(s) in" if frames else "no UWB frame in"
    return f"{seen}, {reasons or 'no reason counted'}"


def evaluate(
    path: Path | str,
    config: Config | None = None,
    *,
    start_s: float | None = None,
    end_s: float | None = None,
    tag: str | None = None,
) -> Evaluation:
    """Score every ``/estimate/*`` topic of a recording: against ground truth when it has some,
    against the control points otherwise; only from ``start_s`` to ``end_s`` (seconds after
    its first message) and only ``tag``, when given."""
    data = load(path, config)
    if start_s is None and end_s is None and tag is None:
        return evaluate_data(data)
    result = evaluate_data(select(data, start_s=start_s, end_s=end_s, tag=tag))
    chosen = {"from_s": start_s, "to_s": end_s, "tag": tag}
    return replace(result, selection={k: v for k, v in chosen.items() if v is not None})


def select(
    data: RecordingData,
    *,
    start_s: float | None = None,
    end_s: float | None = None,
    tag: str | None = None,
) -> RecordingData:
    """``data`` with only the estimates, frames and control-point passes of one window (seconds
    after the first message) and one tag; the ground truth is kept whole, to interpolate at
    the window's edges. A window or tag that leaves nothing is an error naming what there is."""
    held = _tags(data)
    if tag is not None and tag not in held:
        raise RecordingError(
            f"{data.path}: no tag {tag!r}; it holds {', '.join(sorted(held)) or 'none'}"
        )
    first = _first_stamp(data)
    low = -math.inf if start_s is None else first + start_s * 1e9
    high = math.inf if end_s is None else first + end_s * 1e9
    if low >= high:
        raise RecordingError(f"--from {start_s} is not before --to {end_s}")

    def keep(per_tag: dict[str, list[Any]], *, window: bool = True) -> dict[str, list[Any]]:
        out: dict[str, list[Any]] = defaultdict(list)
        for name, items in per_tag.items():
            if tag is None or name == tag:
                out[name] = [m for m in items if not window or low <= m.stamp_ns <= high]
        return out

    estimates: dict[str, dict[str, list[Estimate]]] = defaultdict(lambda: defaultdict(list))
    for name, per_tag in data.estimates.items():
        kept = {t: items for t, items in keep(per_tag).items() if items}
        if kept:
            estimates[name].update(kept)
    if not estimates:
        span = (_last_stamp(data) - first) / 1e9
        raise RecordingError(
            f"{data.path}: no estimate from {start_s or 0:g} s to "
            f"{'the end' if end_s is None else f'{end_s:g} s'}"
            f"{f' for tag {tag}' if tag else ''}; the recording spans {span:.1f} s"
        )
    return RecordingData(
        data.path, keep(data.truth, window=False), keep(data.frames), keep(data.imu),
        keep(data.syncs), estimates, data.anchors, data.config, data.truncated, data.data_mode,
        data.diagnostics,
    )  # fmt: skip


def _tags(data: RecordingData) -> set[str]:
    held = set(data.truth) | set(data.frames) | set(data.syncs)
    for per_tag in data.estimates.values():
        held |= set(per_tag)
    return held


def _all_stamps(data: RecordingData) -> Iterator[int]:
    held: list[dict[str, list[Any]]] = [data.truth, data.frames, data.imu, data.syncs]
    held += list(data.estimates.values())
    for per_tag in held:
        for items in per_tag.values():
            if items:
                yield items[0].stamp_ns
                yield items[-1].stamp_ns


def _first_stamp(data: RecordingData) -> int:
    return min(_all_stamps(data), default=0)


def _last_stamp(data: RecordingData) -> int:
    return max(_all_stamps(data), default=0)


def evaluate_data(data: RecordingData) -> Evaluation:
    """:func:`evaluate` on loaded data."""
    if not data.estimates:
        raise RecordingError(nothing_to_score(data))
    sigma, noise, note = _range_noise(data)
    height = data.config.tag.height_m if data.config is not None else 0.0
    refused = {
        component.removeprefix("estimator:"): counts
        for component, counts in data.diagnostics.items()
        if component.startswith("estimator:")
    }
    if not data.truth:
        passes = control_point_passes(data)
        if not passes:
            raise RecordingError(
                f"{data.path}: no /ground_truth and no /sync_point to evaluate against"
            )
        laps = sorted({p.lap for p in passes})
        per_lap = {lap: _stats_by_estimator([p for p in passes if p.lap == lap]) for lap in laps}
        bound = None
        if sigma is not None and data.config is not None:
            surveyed = data.config.control_point_positions()
            points = {
                tag: [
                    GroundTruth(s.stamp_ns, tag, *surveyed[s.name], 0.0)
                    for s in syncs
                    if s.name in surveyed
                ]
                for tag, syncs in data.syncs.items()
            }
            bound = crlb_rmse(points, data.frames, sigma, height)
        return Evaluation(
            "control_points",
            bound,
            _stats_by_estimator(passes),
            data.truncated,
            per_lap,
            passes,
            crlb_note=note,
            crlb_noise=noise if bound is not None else "",
            refused=refused,
        )
    tracks = {tag: Track(samples) for tag, samples in data.truth.items()}
    results: dict[str, ErrorStats] = {}
    by_tag: dict[str, dict[str, ErrorStats]] = defaultdict(dict)
    for name, per_tag in data.estimates.items():
        errors = {tag: tracks[tag].errors(items) for tag, items in per_tag.items() if tag in tracks}
        for tag, tag_errors in errors.items():
            finite = tag_errors[np.isfinite(tag_errors)]
            if finite.size:
                by_tag[tag][name] = ErrorStats.of(finite)
        joined = np.concatenate(list(errors.values())) if errors else np.empty(0)
        joined = joined[np.isfinite(joined)]
        if joined.size:
            results[name] = ErrorStats.of(joined)
    bound = crlb_rmse(data.truth, data.frames, sigma, height) if sigma is not None else None
    tags = dict(by_tag) if len(by_tag) > 1 else {}
    in_3d: dict[str, ErrorStats] = {}
    if any(track.has_z for track in tracks.values()):
        for name, per_tag in data.estimates.items():
            parts = [
                tracks[tag].errors_3d(items)
                for tag, items in per_tag.items()
                if tag in tracks and tracks[tag].has_z
            ]
            joined = np.concatenate(parts) if parts else np.empty(0)
            joined = joined[np.isfinite(joined)]
            if joined.size:
                in_3d[name] = ErrorStats.of(joined)
    heading: dict[str, ErrorStats] = {}
    heading_by_tag: dict[str, dict[str, ErrorStats]] = defaultdict(dict)
    for name, per_tag in data.estimates.items():
        headings: dict[str, FloatArray] = {
            tag: np.abs(tracks[tag].heading_errors(found))
            for tag, found in per_tag.items()
            if tag in tracks
        }
        for tag, part in headings.items():
            if part.size:
                heading_by_tag[tag][name] = ErrorStats.of(part)
        joined = np.concatenate(list(headings.values())) if headings else np.empty(0)
        if joined.size:
            heading[name] = ErrorStats.of(joined)
    return Evaluation(
        "ground_truth",
        bound,
        results,
        data.truncated,
        tags=tags,
        crlb_note=note,
        crlb_noise=noise if bound is not None else "",
        estimators_3d=in_3d,
        refused=refused,
        heading=heading,
        tags_heading=dict(heading_by_tag) if len(heading_by_tag) > 1 else {},
        motion_models=motion_model_shares(data),
        z_from_prior={name: prior_share(per_tag) for name, per_tag in data.estimates.items()
                      if name in in_3d},
    )  # fmt: skip


def motion_model_shares(data: RecordingData) -> dict[str, dict[str, float]]:
    """Each multiple-model estimator's models: the share of its estimates in which each was the
    more probable (``model_probabilities``)."""
    out: dict[str, dict[str, float]] = {}
    for name, per_tag in data.estimates.items():
        leads: Counter[str] = Counter()
        for items in per_tag.values():
            for e in items:
                if e.model_probabilities:
                    leads[max(e.model_probabilities, key=e.model_probabilities.__getitem__)] += 1
                    for model in e.model_probabilities:
                        leads[model] += 0
        total = sum(leads.values())
        if total:
            out[name] = {m: round(v / total, 4) for m, v in sorted(leads.items())}
    return out


def prior_share(per_tag: Mapping[str, list[Estimate]]) -> float:
    """The share of the estimates whose z is the height prior's (``z_from_prior``)."""
    n = sum(len(items) for items in per_tag.values())
    held = sum(e.z_from_prior for items in per_tag.values() for e in items)
    return round(held / n, 4) if n else 0.0


def _range_noise(data: RecordingData) -> tuple[Callable[[str], float] | None, str, str]:
    """The range noise for the bound: (anchor → sigma, its :data:`CRLB_NOISE` name, a note)."""
    config = data.config
    if config is None:
        return None, "", "no config recorded"
    if data.data_mode in ("sim", ""):
        return range_sigmas(config), CRLB_NOISE[0], ""
    if data.truth:
        measured = measured_range_spread(data)
        if measured:
            fallback = config.estimators.range_std_m
            return (lambda anchor: measured.get(anchor, fallback)), CRLB_NOISE[1], ""
    std = config.estimators.range_std_m
    return (lambda _anchor: std), CRLB_NOISE[2], ""


def measured_range_spread(data: RecordingData) -> dict[str, float]:
    """Each anchor's range noise in ``data``: the RMS over tags of the standard deviation of
    ``measured - true range`` about its per-link mean (the bias a calibration removes), with the
    5 % tails at each end cut (NLoS outliers)."""
    if data.config is None:
        return {}
    tracks = {tag: Track(samples) for tag, samples in data.truth.items()}
    variances: dict[str, list[float]] = defaultdict(list)
    for by_anchor in range_residuals(data.frames, tracks, data.config.tag.height_m).values():
        for anchor, values in by_anchor.items():
            if len(values) >= 10:
                v = np.sort(np.asarray(values))
                cut = len(v) // 20
                variances[anchor].append(float(np.var(v[cut : len(v) - cut])))
    return {anchor: math.sqrt(sum(vs) / len(vs)) for anchor, vs in variances.items()}


def range_residuals(
    frames: dict[str, list[UwbFrame]], tracks: dict[str, Track], height: float
) -> dict[str, dict[str, list[float]]]:
    """Tag → anchor → ``measured - true range`` of each range the truth covers, in time order,
    the true range from the tag's interpolated position at ``height``."""
    residuals: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for tag, track in tracks.items():
        tag_frames = frames.get(tag, [])
        stamps = np.array([f.stamp_ns for f in tag_frames], dtype=np.float64)
        xs, ys, _, covered = track.at(stamps)
        for frame, x, y, ok in zip(tag_frames, xs, ys, covered, strict=True):
            if ok:
                for r in frame.ranges:
                    p = r.position
                    true = math.sqrt((p.x - x) ** 2 + (p.y - y) ** 2 + (p.z - height) ** 2)
                    residuals[tag][r.anchor_id].append(r.range_m - true)
    return residuals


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
