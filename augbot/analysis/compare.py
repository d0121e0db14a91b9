"""``augbot compare``: the same estimators on several recordings, side by side.

The recordings may be different runs, seeds or scenarios, or replays of one recording with
other settings. Each is scored as ``eval`` scores it (the same window and tag for all); the
table has a row per estimator and recording, and the figure one CDF line per pair, coloured by
estimator and dashed by recording.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from augbot.analysis.evaluation import (
    ErrorStats,
    Evaluation,
    error_series,
    evaluate_data,
    load,
    select,
)
from augbot.config import Config
from augbot.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Comparison:
    """What ``compare`` found: each recording's evaluation, by its label."""

    evaluations: dict[str, Evaluation]
    figures: list[Path] = field(default_factory=list)

    def estimators(self) -> list[str]:
        return sorted({name for e in self.evaluations.values() for name in e.estimators})

    def to_json(self) -> dict[str, Any]:
        """``{"recordings": [...], "estimators": {name: {recording: {n, rmse_m, ...}}}}``."""
        table: dict[str, dict[str, Any]] = {}
        for name in self.estimators():
            table[name] = {}
            for label, evaluation in self.evaluations.items():
                stats = evaluation.estimators.get(name)
                if stats is None:
                    continue
                table[name][label] = {**_stats(stats), **_refused(evaluation, name)}
        return {
            "recordings": [
                {"recording": label, "reference": e.reference, "crlb_rmse_m": e.crlb_rmse_m}
                for label, e in self.evaluations.items()
            ],
            "estimators": table,
        }

    def table(self) -> str:
        """A fixed-width table: per estimator, a row for each recording."""
        width = max(12, *(len(label) for label in self.evaluations)) + 2
        lines = [
            f"{'estimator':<20}{'recording':<{width}}{'n':>8}{'rmse m':>9}{'median m':>10}"
            f"{'p95 m':>9}{'max m':>9}{'refused':>9}"
        ]
        for name in self.estimators():
            for label, evaluation in self.evaluations.items():
                s = evaluation.estimators.get(name)
                if s is None:
                    lines.append(f"{name:<20}{label:<{width}}{'(no estimates)':>20}")
                    continue
                refused = _refused(evaluation, name)
                share = (
                    f"{100 * refused['refused'] / refused['frames_in']:.1f}%"
                    if refused.get("frames_in")
                    else ""
                )
                lines.append(
                    f"{name:<20}{label:<{width}}{s.n:>8}{s.rmse_m:>9.3f}{s.median_m:>10.3f}"
                    f"{s.p95_m:>9.3f}{s.max_m:>9.3f}{share:>9}"
                )
        for label, evaluation in self.evaluations.items():
            bound = evaluation.crlb_rmse_m
            if bound is not None:
                lines.append(f"CRLB of one fix, {label}: {bound:.3f} m ({evaluation.crlb_noise})")
        return "\n".join(lines)


def _stats(s: ErrorStats) -> dict[str, Any]:
    return {"n": s.n, "rmse_m": s.rmse_m, "median_m": s.median_m, "p95_m": s.p95_m,
            "max_m": s.max_m}  # fmt: skip


def _refused(evaluation: Evaluation, name: str) -> dict[str, int]:
    counts = evaluation.refused.get(name, {})
    if "frames_in" not in counts:
        return {}
    return {"frames_in": counts["frames_in"], "refused": counts.get("frames_without_estimate", 0)}


def labels(paths: list[Path]) -> list[str]:
    """Each recording's name in the table: its file name, or its path when names repeat."""
    names = [p.name for p in paths]
    if len(set(names)) == len(names):
        return names
    return [str(p) for p in paths]


def compare(
    paths: list[Path],
    config: Config | None = None,
    *,
    start_s: float | None = None,
    end_s: float | None = None,
    tag: str | None = None,
    out: Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> Comparison:
    """Score every recording the same way; with ``out``, write ``error_cdf.png``/``.svg``."""
    say = progress or (lambda _: None)
    if len(set(map(Path.resolve, paths))) < len(paths):
        raise ConfigError("compare: a recording is named twice")
    evaluations: dict[str, Evaluation] = {}
    series: dict[str, Any] = {}
    for label, path in zip(labels(paths), paths, strict=True):
        say(f"scoring {label}")
        data = load(path, config)
        if start_s is not None or end_s is not None or tag is not None:
            data = select(data, start_s=start_s, end_s=end_s, tag=tag)
        evaluations[label] = evaluate_data(data)
        if out is not None:
            series[label] = error_series(data)
    result = Comparison(evaluations)
    if out is None:
        return result
    from augbot.analysis.report import (  # noqa: PLC0415 - matplotlib only when drawing
        error_cdf,
        estimator_colours,
        pyplot,
        save,
    )

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot create the folder: {exc}") from exc
    plt = pyplot()
    bounds = [e.crlb_rmse_m for e in evaluations.values()]
    bound = None  # drawn only when the recordings share it (within 2 %)
    if all(b is not None for b in bounds):
        known = [b for b in bounds if b is not None]
        if max(known) <= 1.02 * min(known):
            bound = sum(known) / len(known)
    figure = error_cdf(plt, series, bound, estimator_colours(result.estimators()),
                       title=f"Error distribution: {', '.join(evaluations)}")  # fmt: skip
    figure.text(0.005, 0.005, " · ".join(evaluations), fontsize=7, color="0.35")
    say("writing error_cdf")
    return Comparison(evaluations, save(plt, figure, out / "error_cdf"))


__all__ = ["Comparison", "compare", "labels"]
