"""``augbot report``: the original's figures as PNG, and a Markdown summary.

* ``trajectory.png``: every estimator's track over the anchors and the control points (and the
  ground truth when there is one); the axes are fitted to the room, so an estimator that runs
  away leaves the frame rather than shrinking everything else.
* ``error_over_time.png``: each estimator's error against the reference over time.
* ``control_points.png``: each estimator's error at every control-point pass, lap by lap.
* ``summary.md``: what the recording holds and the evaluation table.

matplotlib is the ``report`` extra (``pip install 'augbot[report]'``, part of the dev install).
"""

from __future__ import annotations

import importlib
import math
from pathlib import Path
from typing import Any

import numpy as np

from augbot.analysis.evaluation import (
    RecordingData,
    Track,
    control_point_passes,
    evaluate_data,
    load,
)
from augbot.config import Config
from augbot.errors import AugbotError, ConfigError

FIGSIZE = (9.0, 6.0)


def _pyplot() -> Any:
    try:
        matplotlib = importlib.import_module("matplotlib")
    except ImportError as exc:
        raise AugbotError(
            "augbot report needs matplotlib: pip install 'augbot[report]' (or ./install.sh)"
        ) from exc
    matplotlib.use("Agg")
    return importlib.import_module("matplotlib.pyplot")


def write_report(
    recording: Path | str, out: Path | str, config: Config | None = None
) -> list[Path]:
    """Write the figures and the summary for ``recording`` into ``out``; the files written."""
    folder = Path(out)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {folder}: cannot create the folder: {exc}") from exc
    plt = _pyplot()
    data = load(recording, config)
    evaluation = evaluate_data(data)
    passes = control_point_passes(data) if data.config is not None and data.syncs else []
    written = [
        _trajectory(plt, data, folder / "trajectory.png"),
        _errors_over_time(plt, data, evaluation.reference, passes, folder / "error_over_time.png"),
        _control_points(plt, passes, folder / "control_points.png"),
    ]
    summary = folder / "summary.md"
    summary.write_text(_summary(data, evaluation, written), encoding="utf-8")
    return [*written, summary]


def _room_limits(data: RecordingData) -> tuple[tuple[float, float], tuple[float, float]]:
    xs: list[float] = []
    ys: list[float] = []
    for layout in data.anchors[:1]:
        xs += [a.position.x for a in layout.anchors]
        ys += [a.position.y for a in layout.anchors]
    if data.config is not None:
        xs += [c.position[0] for c in data.config.control_points]
        ys += [c.position[1] for c in data.config.control_points]
    for truth in data.truth.values():
        xs += [g.x for g in truth if g.valid]
        ys += [g.y for g in truth if g.valid]
    if not xs:
        for per_tag in data.estimates.values():
            for items in per_tag.values():
                xs += [e.position.x for e in items]
                ys += [e.position.y for e in items]
    if not xs:
        return (-1.0, 1.0), (-1.0, 1.0)
    margin = 0.1 * max(max(xs) - min(xs), max(ys) - min(ys), 1.0)
    return (min(xs) - margin, max(xs) + margin), (min(ys) - margin, max(ys) + margin)


def _trajectory(plt: Any, data: RecordingData, path: Path) -> Path:
    figure, axes = plt.subplots(figsize=FIGSIZE)
    for name, per_tag in sorted(data.estimates.items()):
        for tag, items in per_tag.items():
            label = name if len(per_tag) == 1 else f"{name} ({tag})"
            axes.plot(
                [e.position.x for e in items], [e.position.y for e in items], lw=0.8, label=label
            )
    for tag, truth in data.truth.items():
        # an invalid sample (a motion-capture dropout) breaks the line instead of drawing to 0, 0
        xs_t = [g.x if g.valid else math.nan for g in truth]
        ys_t = [g.y if g.valid else math.nan for g in truth]
        axes.plot(xs_t, ys_t, "k-", lw=1.5, label=f"ground truth ({tag})")
    if data.anchors:
        anchors = data.anchors[0].anchors
        axes.plot(
            [a.position.x for a in anchors],
            [a.position.y for a in anchors],
            "r^",
            ms=10,
            label="anchors",
        )
        for a in anchors:
            axes.annotate(
                a.anchor_id, (a.position.x, a.position.y), textcoords="offset points", xytext=(5, 5)
            )
    if data.config is not None and data.config.control_points:
        points = data.config.control_points
        axes.plot(
            [c.position[0] for c in points],
            [c.position[1] for c in points],
            "bs",
            ms=8,
            label="control points",
        )
        for c in points:
            axes.annotate(c.name, c.position, textcoords="offset points", xytext=(5, -12))
    (x0, x1), (y0, y1) = _room_limits(data)
    axes.set_xlim(x0, x1)
    axes.set_ylim(y0, y1)
    axes.set_aspect("equal", adjustable="box")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.set_title(f"Trajectories: {data.path.name}")
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize="small", loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _errors_over_time(
    plt: Any, data: RecordingData, reference: str, passes: list[Any], path: Path
) -> Path:
    figure, axes = plt.subplots(figsize=FIGSIZE)
    if reference == "ground_truth":
        tracks = {tag: Track(list(samples)) for tag, samples in data.truth.items()}
        origin = min(g.stamp_ns for samples in data.truth.values() for g in samples)
        for name, per_tag in sorted(data.estimates.items()):
            for tag, items in per_tag.items():
                if tag not in tracks:
                    continue
                track = tracks[tag]
                kept = [e for e in items if track.t[0] <= e.stamp_ns <= track.t[-1]]
                errors = track.errors(kept)
                axes.plot([(e.stamp_ns - origin) / 1e9 for e in kept], errors, lw=0.7, label=name)
        axes.set_title("Error against ground truth")
    else:
        origin = min((p.stamp_ns for p in passes), default=0)
        names = sorted({n for p in passes for n in p.errors})
        for name in names:
            points = [(p.stamp_ns, p.errors[name]) for p in passes if name in p.errors]
            axes.plot(
                [(t - origin) / 1e9 for t, _ in points],
                [e for _, e in points],
                "o-",
                ms=3,
                label=name,
            )
        axes.set_title("Error at the control points")
    axes.set_xlabel("time (s)")
    axes.set_ylabel("error (m)")
    axes.set_yscale("log")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend(fontsize="small", loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _control_points(plt: Any, passes: list[Any], path: Path) -> Path:
    figure, axes = plt.subplots(figsize=FIGSIZE)
    names = sorted({n for p in passes for n in p.errors})
    labels = [f"L{p.lap} {p.name}" for p in passes]
    width = 0.8 / max(len(names), 1)
    positions = np.arange(len(passes))
    for k, name in enumerate(names):
        values = [p.errors.get(name, np.nan) for p in passes]
        axes.bar(positions + k * width, values, width, label=name)
    axes.set_xticks(positions + 0.4 - width / 2, labels, rotation=90, fontsize="small")
    axes.set_ylabel("error (m)")
    axes.set_yscale("log")
    axes.set_title("Error at each control point, per lap" if passes else "No control points passed")
    if names:
        axes.legend(fontsize="small", loc="best")
    axes.grid(True, axis="y", which="both", alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def _summary(data: RecordingData, evaluation: Any, figures: list[Path]) -> str:
    frames = sum(len(v) for v in data.frames.values())
    imu = sum(len(v) for v in data.imu.values())
    syncs = sum(len(v) for v in data.syncs.values())
    stamps = [f.stamp_ns for v in data.frames.values() for f in v]
    span = (max(stamps) - min(stamps)) / 1e9 if stamps else 0.0
    lines = [
        f"# augbot report: {data.path.name}",
        "",
        f"- {span:.1f} s of data: {frames} UWB frames, {imu} IMU samples, "
        f"{syncs} control-point passes",
        f"- tags: {', '.join(sorted(set(data.frames) | set(data.imu))) or 'none'}",
        f"- reference: {evaluation.reference}"
        + (
            ""
            if evaluation.crlb_rmse_m is None
            else f"; Cramér–Rao bound (RMS) {evaluation.crlb_rmse_m:.3f} m"
        ),
    ]
    if data.truncated:
        lines.append(
            "- the recording is truncated (its writer did not finish); this covers what it holds"
        )
    lines += [
        "",
        "| estimator | n | RMSE (m) | mean (m) | p95 (m) | max (m) |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in sorted(evaluation.estimators.items()):
        lines.append(
            f"| {name} | {s.n} | {s.rmse_m:.3f} | {s.mean_m:.3f} | {s.p95_m:.3f} | {s.max_m:.3f} |"
        )
    if evaluation.laps:
        names = sorted({n for stats in evaluation.laps.values() for n in stats})
        lines += [
            "",
            "RMSE per lap (m):",
            "",
            "| lap | " + " | ".join(names) + " |",
            "|---" * (len(names) + 1) + "|",
        ]
        for lap, stats in sorted(evaluation.laps.items()):
            cells = [f"{stats[n].rmse_m:.3f}" if n in stats else "" for n in names]
            lines.append(f"| {lap} | " + " | ".join(cells) + " |")
    lines += ["", *[f"![{p.stem}]({p.name})" for p in figures], ""]
    return "\n".join(lines)
