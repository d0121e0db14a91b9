"""``augbot report``: figures fit for a paper, as PNG and SVG, and a Markdown summary.

* ``trajectories``: one panel per estimator (small multiples, the same axes), its track over
  the ground truth, with the anchors (labelled), walls and tables, the taped track or the
  scripted path, and the control points.
* ``error_over_time``: each estimator's error as light points and their rolling median (in
  time bins, so 5 laps and 50 read alike), the Cramér–Rao bound as a dashed line.
* ``error_cdf``: the error's cumulative distribution, every estimator on one axes, the bound
  as a dashed vertical line.
* ``control_points``: at each control point, one box per estimator of its errors across laps.
* ``summary.md``: what the recording holds and the evaluation table.

Every figure names the recording and the config that made it in its corner. Dense layers
(points, tracks) are rasterised inside the SVG, so it stays small for 50 laps.
matplotlib is the ``report`` extra (``pip install 'augbot[report]'``, part of the dev install).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from augbot.analysis.evaluation import (
    ErrorStats,
    Evaluation,
    PointError,
    RecordingData,
    control_point_passes,
    error_series,
    evaluate_data,
    load,
)
from augbot.config import Config
from augbot.errors import AugbotError, ConfigError
from augbot.messages import Estimate

#: What the report writes, in this order, each as PNG and SVG.
FIGURES = ("trajectories", "error_over_time", "error_cdf", "control_points")
FORMATS = ("png", "svg")
#: The rolling median of the error over time: this many equal time bins over the recording.
MEDIAN_BINS = 120
DPI = 130


def pyplot() -> Any:
    """matplotlib's pyplot on the file-only backend, or an error naming the extra."""
    try:
        matplotlib = importlib.import_module("matplotlib")
    except ImportError as exc:
        raise AugbotError(
            "augbot report needs matplotlib: pip install 'augbot[report]' (or ./install.sh)"
        ) from exc
    matplotlib.use("Agg")
    return importlib.import_module("matplotlib.pyplot")


def write_report(
    recording: Path | str,
    out: Path | str,
    config: Config | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[Path]:
    """Write the figures and the summary for ``recording`` into ``out``; the files written.
    ``progress`` is told each step as it starts."""
    folder = Path(out)
    say = progress or (lambda _: None)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {folder}: cannot create the folder: {exc}") from exc
    plt = pyplot()
    say(f"reading {Path(recording).name}")
    data = load(recording, config)
    evaluation = evaluate_data(data)
    written: list[Path] = []
    for name, figure in figures(plt, data, evaluation, say).items():
        say(f"writing {name}")
        written += save(plt, figure, folder / name)
    summary = folder / "summary.md"
    summary.write_text(_summary(data, evaluation, written), encoding="utf-8")
    return [*written, summary]


def save(plt: Any, figure: Any, stem: Path) -> list[Path]:
    """``figure`` as ``stem.png`` and ``stem.svg``; closed afterwards."""
    paths = []
    for fmt in FORMATS:
        path = stem.with_suffix(f".{fmt}")
        figure.savefig(path, dpi=DPI)
        paths.append(path)
    plt.close(figure)
    return paths


def figures(
    plt: Any,
    data: RecordingData,
    evaluation: Evaluation,
    say: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Every figure of the report as a matplotlib figure, by name (:data:`FIGURES`)."""
    say("scoring every estimate")
    # the evaluation has the control-point passes when it scored against them; with ground
    # truth they are found here, for their own figure
    passes = evaluation.passes
    if not passes and data.config is not None and data.syncs:
        passes = control_point_passes(data)
    series = error_series(data, passes)
    colours = estimator_colours(sorted(data.estimates))
    corner = config_summary(data)
    out = {
        "trajectories": trajectories(plt, data, evaluation, colours),
        "error_over_time": errors_over_time(plt, series, evaluation, colours),
        "error_cdf": error_cdf(plt, {"": series}, evaluation.crlb_rmse_m, colours),
        "control_points": control_point_boxes(plt, passes, colours),
    }
    for figure in out.values():
        figure.text(0.005, 0.005, corner, fontsize=7, color="0.35", ha="left", va="bottom")
    return out


def estimator_colours(names: list[str]) -> dict[str, Any]:
    """One colour per estimator, the same in every figure."""
    plt = pyplot()
    cycle = plt.get_cmap("tab10").colors
    return {name: cycle[k % len(cycle)] for k, name in enumerate(names)}


def config_summary(data: RecordingData) -> str:
    """The recording and the config that made its data, in one line."""
    parts = [data.path.name]
    if data.data_mode:
        parts.append(f"data: {data.data_mode}")
    config = data.config
    if config is not None:
        if data.data_mode == "sim":
            sim = config.sim
            parts.append(f"sim {sim.controller}, {sim.laps} laps, UWB σ {sim.uwb.noise_std:g} m"
                         f"{', NLoS' if sim.uwb.nlos.enabled else ''}")  # fmt: skip
        parts.append(f"{len(config.anchors)} anchors")
        parts.append(f"estimators: range σ {config.estimators.range_std_m:g} m")
    tags = sorted(set(data.frames) | set(data.truth))
    if tags:
        parts.append(f"tags: {', '.join(tags)}")
    return " · ".join(parts)


def room_limits(data: RecordingData) -> tuple[tuple[float, float], tuple[float, float]]:
    """The axes' extent: anchors, control points and ground truth (so an estimator that runs
    away leaves the frame rather than shrinking everything else)."""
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
    margin = 0.08 * max(max(xs) - min(xs), max(ys) - min(ys), 1.0)
    return (min(xs) - margin, max(xs) + margin), (min(ys) - margin, max(ys) + margin)


def _grid(count: int) -> tuple[int, int]:
    columns = max(1, math.ceil(math.sqrt(count)))
    return math.ceil(count / columns), columns


def trajectories(
    plt: Any, data: RecordingData, evaluation: Evaluation, colours: dict[str, Any]
) -> Any:
    """One panel per estimator, the same axes: its track over the room and the truth."""
    names = sorted(data.estimates)
    rows, columns = _grid(len(names))
    figure, grid = plt.subplots(rows, columns, figsize=(3.6 * columns, 3.4 * rows + 0.6),
                                sharex=True, sharey=True, squeeze=False)  # fmt: skip
    (x0, x1), (y0, y1) = room_limits(data)
    for k, axes in enumerate(grid.flat):
        if k >= len(names):
            axes.set_visible(False)
            continue
        name = names[k]
        _room(axes, data)
        for tag, items in sorted(data.estimates[name].items()):
            axes.plot([e.position.x for e in items], [e.position.y for e in items], lw=0.6,
                      color=colours[name], alpha=0.85, rasterized=True,
                      label=name if tag == min(data.estimates[name]) else None)  # fmt: skip
            _headings(axes, items, colours[name])
        stats = evaluation.estimators.get(name)
        score = f": RMSE {stats.rmse_m:.3f} m" if stats is not None else ""
        axes.set_title(f"{name}{score}", fontsize=9)
        axes.set_xlim(x0, x1)
        axes.set_ylim(y0, y1)
        axes.set_aspect("equal", adjustable="box")
        axes.grid(True, alpha=0.25)
        if k % columns == 0:
            axes.set_ylabel("y (m)")
        if k >= len(names) - columns:
            axes.set_xlabel("x (m)")
    handles, labels = [], []
    for axes in grid.flat[:1]:
        handles, labels = axes.get_legend_handles_labels()
    unique = {lab: h for h, lab in zip(handles, labels, strict=True) if lab not in names}
    keep = [(h, lab) for lab, h in unique.items()]
    if keep:
        figure.legend(*zip(*keep, strict=True), loc="upper right", fontsize=7, ncol=len(keep))
    figure.suptitle(f"Trajectories: {data.path.name}", fontsize=11)
    figure.tight_layout(rect=(0, 0.03, 1, 0.97))
    return figure


#: Heading arrows drawn along each track that has a heading.
HEADING_ARROWS = 40


def _headings(axes: Any, items: list[Estimate], colour: Any) -> None:
    """Arrows along a track at :data:`HEADING_ARROWS` evenly spaced estimates with a heading."""
    with_yaw = [e for e in items if e.yaw_rad is not None and math.isfinite(e.yaw_rad)]
    if not with_yaw:
        return
    picked = with_yaw[:: max(1, len(with_yaw) // HEADING_ARROWS)]
    yaw = [e.yaw_rad or 0.0 for e in picked]
    axes.quiver([e.position.x for e in picked], [e.position.y for e in picked],
                [math.cos(a) for a in yaw], [math.sin(a) for a in yaw], color=colour,
                angles="xy", scale=25, width=0.006, alpha=0.9)  # fmt: skip


def _room(axes: Any, data: RecordingData) -> None:
    """Ground truth, anchors, walls and tables, the track or path, control points."""
    config = data.config
    if config is not None:
        for k, obstacle in enumerate(config.sim.obstacles):
            outline = list(obstacle.points)
            label = "walls, tables" if k == 0 else None
            shade = 0.6 if obstacle.blocks_uwb else 0.25
            if len(outline) == 2:  # a wall given as a segment
                axes.plot([p[0] for p in outline], [p[1] for p in outline], color="0.45",
                          lw=2.0, alpha=shade + 0.2, label=label)  # fmt: skip
            else:
                axes.fill([p[0] for p in outline], [p[1] for p in outline], color="0.75",
                          alpha=shade, lw=0.5, ec="0.45", label=label)  # fmt: skip
        track = config.sim.track.points
        if track:
            loop = [*track, track[0]]
            axes.plot([p[0] for p in loop], [p[1] for p in loop], color="0.2", lw=2.2,
                      alpha=0.25, label="taped track")  # fmt: skip
        elif data.data_mode == "sim" and config.sim.controller != "line_follow":
            path = (config.sim.square if config.sim.controller == "square"
                    else config.sim.holonomic)  # fmt: skip
            route = [path.start, *path.path]
            axes.plot([p[0] for p in route], [p[1] for p in route], color="0.2", lw=2.2,
                      alpha=0.2, label="scripted path")  # fmt: skip
    for tag, truth in sorted(data.truth.items()):
        # an invalid sample (a motion-capture dropout) breaks the line instead of drawing to 0, 0
        axes.plot([g.x if g.valid else math.nan for g in truth],
                  [g.y if g.valid else math.nan for g in truth], color="k", lw=0.8,
                  ls="--", rasterized=True,
                  label="ground truth" if tag == min(data.truth) else None)  # fmt: skip
    if data.anchors:
        anchors = data.anchors[0].anchors
        axes.plot([a.position.x for a in anchors], [a.position.y for a in anchors], "^",
                  color="firebrick", ms=6, label="anchors")  # fmt: skip
        for a in anchors:
            axes.annotate(a.anchor_id, (a.position.x, a.position.y), fontsize=6,
                          textcoords="offset points", xytext=(3, 3))  # fmt: skip
    if config is not None and config.control_points:
        marks = config.control_points
        axes.plot([c.position[0] for c in marks], [c.position[1] for c in marks], "s",
                  color="navy", ms=4, label="control points")  # fmt: skip
        for c in marks:
            axes.annotate(c.name, c.position, fontsize=6, textcoords="offset points",
                          xytext=(3, -8))  # fmt: skip


def rolling_median(
    t: np.ndarray[Any, Any], e: np.ndarray[Any, Any], bins: int = MEDIAN_BINS
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Medians of ``e`` in ``bins`` equal time bins (empty bins left out): the bin centres and
    their medians."""
    if t.size == 0:
        return t, e
    edges = np.linspace(t[0], t[-1] + 1e-9, bins + 1)
    index = np.searchsorted(edges, t, side="right") - 1
    centres, medians = [], []
    for k in range(bins):
        chosen = e[index == k]
        if chosen.size:
            centres.append((edges[k] + edges[k + 1]) / 2)
            medians.append(float(np.median(chosen)))
    return np.array(centres), np.array(medians)


def errors_over_time(
    plt: Any,
    series: dict[str, tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]],
    evaluation: Evaluation,
    colours: dict[str, Any],
) -> Any:
    """Each estimator's error over time: light points, and the rolling median as a line."""
    figure, axes = plt.subplots(figsize=(10.0, 5.5))
    for name, (t, e) in sorted(series.items()):
        axes.scatter(t, np.maximum(e, 1e-4), s=1.5, color=colours.get(name), alpha=0.12,
                     lw=0, rasterized=True)  # fmt: skip
        centres, medians = rolling_median(t, e)
        axes.plot(centres, np.maximum(medians, 1e-4), color=colours.get(name), lw=1.4,
                  label=f"{name} (median)")  # fmt: skip
    if evaluation.crlb_rmse_m is not None:
        axes.axhline(evaluation.crlb_rmse_m, color="k", ls="--", lw=1.0,
                     label=f"CRLB of one fix, RMS {evaluation.crlb_rmse_m:.3f} m")  # fmt: skip
    every = np.concatenate([e for _, e in series.values()]) if series else np.empty(0)
    if every.size:
        axes.set_ylim(bottom=max(1e-3, 0.5 * float(np.percentile(every, 1))))
    against = ("ground truth" if evaluation.reference == "ground_truth"
               else "the control points")  # fmt: skip
    axes.set_title(f"Error against {against} over time (points: each estimate; line: rolling "
                   "median)", fontsize=10)  # fmt: skip
    axes.set_xlabel("time since the recording's start (s)")
    axes.set_ylabel("planar error (m)")
    axes.set_yscale("log")
    axes.grid(True, which="both", alpha=0.25)
    axes.legend(fontsize=7, loc="upper left", ncol=2)
    figure.tight_layout(rect=(0, 0.03, 1, 1))
    return figure


def error_cdf(
    plt: Any,
    runs: dict[str, dict[str, tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]]],
    crlb_m: float | None,
    colours: dict[str, Any],
    *,
    title: str = "Error distribution",
    runs_title: str = "recording",
) -> Any:
    """The errors' CDF, every estimator on one axes; several runs (``compare``) in line styles,
    with one legend for the estimators' colours and one for the runs' styles."""
    figure, axes = plt.subplots(figsize=(8.0, 5.5))
    styles = ["-", "--", ":", "-."]
    several = len(runs) > 1
    every: list[np.ndarray[Any, Any]] = []
    for k, (_, series) in enumerate(runs.items()):
        for name, (_, e) in sorted(series.items()):
            ordered = np.sort(e)
            every.append(ordered)
            share = np.arange(1, ordered.size + 1) / max(ordered.size, 1)
            axes.plot(np.maximum(ordered, 1e-4), share, color=colours.get(name),
                      ls=styles[k % len(styles)], lw=1.3,
                      label=None if several else name)  # fmt: skip
    if crlb_m is not None:
        axes.axvline(crlb_m, color="k", ls="--" if not several else "-", lw=0.8, alpha=0.7,
                     label=f"CRLB of one fix, RMS {crlb_m:.3f} m")  # fmt: skip
    if several:
        for name in sorted({n for series in runs.values() for n in series}):
            axes.plot([], [], color=colours.get(name), lw=2, label=name)
        first = axes.legend(fontsize=7, loc="lower right", title="estimator", title_fontsize=7)
        axes.add_artist(first)
        styled = [axes.plot([], [], color="k", ls=styles[k % len(styles)], lw=1.3)[0]
                  for k in range(len(runs))]  # fmt: skip
        axes.legend(styled, list(runs), fontsize=7, loc="upper left", title=runs_title,
                    title_fontsize=7)  # fmt: skip
    else:
        axes.legend(fontsize=7, loc="lower right")
    if every:
        joined = np.concatenate(every)
        axes.set_xlim(left=max(1e-4, 0.5 * float(np.percentile(joined, 0.5))))
    axes.set_xscale("log")
    axes.set_ylim(0, 1)
    axes.set_xlabel("planar error (m)")
    axes.set_ylabel("share of estimates with a smaller error")
    axes.set_title(title, fontsize=10)
    axes.grid(True, which="both", alpha=0.25)
    figure.tight_layout(rect=(0, 0.03, 1, 1))
    return figure


def control_point_boxes(plt: Any, passes: list[PointError], colours: dict[str, Any]) -> Any:
    """At each control point, one box per estimator: its errors over every lap."""
    figure, axes = plt.subplots(figsize=(10.0, 5.5))
    points = list(dict.fromkeys(p.name for p in passes))
    names = sorted({n for p in passes for n in p.errors})
    width = 0.8 / max(len(names), 1)
    for k, name in enumerate(names):
        values = [[p.errors[name] for p in passes if p.name == point and name in p.errors]
                  for point in points]  # fmt: skip
        positions = [i + (k - (len(names) - 1) / 2) * width for i in range(len(points))]
        boxes = axes.boxplot(values, positions=positions, widths=width * 0.85,
                             patch_artist=True, showfliers=True, manage_ticks=False,
                             flierprops={"markersize": 2})  # fmt: skip
        for box in boxes["boxes"]:
            box.set_facecolor(colours.get(name))
            box.set_alpha(0.7)
        axes.plot([], [], "s", color=colours.get(name), label=name)
    laps = len({p.lap for p in passes})
    axes.set_xticks(range(len(points)), points)
    axes.set_xlabel("control point")
    axes.set_ylabel("planar error (m)")
    axes.set_yscale("log")
    axes.set_title(f"Error at each control point across {laps} laps" if passes
                   else "No control points passed", fontsize=10)  # fmt: skip
    axes.grid(True, axis="y", which="both", alpha=0.25)
    if names:
        axes.legend(fontsize=7, loc="upper left", ncol=2)
    figure.tight_layout(rect=(0, 0.03, 1, 1))
    return figure


def _stats_row(name: str, s: ErrorStats, digits: int) -> str:
    """One estimator's statistics as a Markdown table row."""
    cells = (s.rmse_m, s.median_m, s.mean_m, s.p95_m, s.max_m)
    return f"| {name} | {s.n} | " + " | ".join(f"{v:.{digits}f}" for v in cells) + " |"


def _summary(data: RecordingData, evaluation: Evaluation, figures: list[Path]) -> str:
    frames = sum(len(v) for v in data.frames.values())
    imu = sum(len(v) for v in data.imu.values())
    syncs = sum(len(v) for v in data.syncs.values())
    stamps = [f.stamp_ns for v in data.frames.values() for f in v]
    span = (max(stamps) - min(stamps)) / 1e9 if stamps else 0.0
    lines = [
        f"# augbot report: {data.path.name}",
        "",
        f"- {config_summary(data)}",
        f"- {span:.1f} s of data: {frames} UWB frames, {imu} IMU samples, "
        f"{syncs} control-point passes",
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
        "| estimator | n | RMSE (m) | median (m) | mean (m) | p95 (m) | max (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [_stats_row(name, s, 3) for name, s in sorted(evaluation.estimators.items())]
    if evaluation.heading:
        lines += [
            "",
            "Heading error (degrees), of the estimators that give a heading:",
            "",
            "| estimator | n | RMSE | median | mean | p95 | max |",
            "|---|---|---|---|---|---|---|",
        ]
        lines += [_stats_row(name, s, 1) for name, s in sorted(evaluation.heading.items())]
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
    lines += ["", *[f"![{p.stem}]({p.name})" for p in figures if p.suffix == ".png"], ""]
    return "\n".join(lines)
