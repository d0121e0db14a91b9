"""A study's outputs: the table of every case (markdown, CSV, JSON), the leaderboard across
cases, each input's error CDFs and the grid of cases × estimators; each names the study file
(its hash, and in the markdown and JSON its text) and augbot's version.

The leaderboard ranks, within each input (a recording, or one seed of a scenario), every
estimator under every variant by its RMSE over all tags (1 is best, ties share the mean rank);
across inputs it gives each pair's mean rank, median RMSE, worst case and the inputs it won.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from augbot.study.runner import Outcome, StudyRun, write_atomic
from augbot.study.spec import describe

#: The table's columns, after the study's own (``study``, ``study_sha256``, ``augbot``).
COLUMNS = (
    "case",
    "input",
    "variant",
    "seed",
    "tag",
    "estimator",
    "n",
    "rmse_m",
    "median_m",
    "mean_m",
    "p95_m",
    "max_m",
    "heading_rmse_deg",
    "frames_in",
    "refused",
    "cached",
    "error",
)
STATS = ("n", "rmse_m", "median_m", "mean_m", "p95_m", "max_m")


def rows(run: StudyRun) -> list[dict[str, Any]]:
    """The table: per case, a row for each estimator over all tags (``tag`` empty), then one
    per tag when the case has several; a failed case is one row with its error."""
    out: list[dict[str, Any]] = []
    for outcome in run.outcomes:
        case = outcome.case
        base = {
            "case": case.label,
            "input": case.input.name,
            "variant": case.variant,
            "seed": "" if case.input.seed is None else case.input.seed,
            "cached": outcome.cached,
        }
        if outcome.result is None:
            out.append(
                {
                    **base,
                    "tag": "",
                    "estimator": "",
                    "error": outcome.error or "not run (interrupted)",
                }
            )
            continue
        result = outcome.result["eval"]
        refused = result.get("refused", {})
        blocks: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
            ("", result["estimators"], result.get("heading_deg", {}))
        ]
        for tag, by_name in sorted(result.get("tags", {}).items()):
            blocks.append((tag, by_name, result.get("tags_heading_deg", {}).get(tag, {})))
        for tag, stats, heading in blocks:
            for name, fields in sorted(stats.items()):
                counts = refused.get(name, {})
                out.append(
                    {
                        **base,
                        "tag": tag,
                        "estimator": name,
                        **{k: fields[k] for k in STATS},
                        "heading_rmse_deg": heading.get(name, {}).get("rmse_deg", ""),
                        "frames_in": counts.get("frames_in", "") if not tag else "",
                        "refused": counts.get("frames_without_estimate", "") if not tag else "",
                        "error": "",
                    }
                )
    return out


@dataclass(frozen=True, slots=True)
class Standing:
    """One estimator under one variant, across the inputs."""

    estimator: str
    variant: str
    inputs: int
    mean_rank: float
    median_rmse_m: float
    worst_rmse_m: float
    worst_input: str
    wins: int

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def leaderboard(table: list[dict[str, Any]]) -> list[Standing]:
    """Each (estimator, variant)'s standing, best mean rank first."""
    contests: dict[str, dict[tuple[str, str], float]] = defaultdict(dict)
    for row in table:
        if row["tag"] == "" and row["estimator"] and not row["error"]:
            contests[row["input"]][(row["estimator"], row["variant"])] = row["rmse_m"]
    ranks: dict[tuple[str, str], list[float]] = defaultdict(list)
    errors: dict[tuple[str, str], list[tuple[float, str]]] = defaultdict(list)
    wins: dict[tuple[str, str], int] = defaultdict(int)
    from scipy.stats import rankdata  # noqa: PLC0415 - scipy.stats alone takes 0.8 s to import

    for name, entries in contests.items():
        best = min(entries.values())
        ranked = rankdata(list(entries.values()))  # ties share the mean rank
        for (who, rmse), rank in zip(entries.items(), ranked.tolist(), strict=True):
            ranks[who].append(rank)
            errors[who].append((rmse, name))
            if rmse == best:
                wins[who] += 1
    standings = []
    for who, got in ranks.items():
        worst = max(errors[who])
        standings.append(
            Standing(
                who[0],
                who[1],
                len(got),
                sum(got) / len(got),
                statistics.median(v for v, _ in errors[who]),
                worst[0],
                worst[1],
                wins[who],
            )
        )
    return sorted(standings, key=lambda s: (s.mean_rank, s.median_rmse_m, s.estimator, s.variant))


def _meta(run: StudyRun) -> dict[str, str]:
    return {"study": run.study.study.name, "study_sha256": run.study.sha256, "augbot": run.version}


def _csv(records: list[dict[str, Any]], columns: tuple[str, ...]) -> str:
    stream = io.StringIO()
    writer = csv.DictWriter(stream, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for record in records:
        writer.writerow({k: _cell(v) for k, v in record.items()})
    return stream.getvalue()


def _cell(value: Any) -> Any:
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return value


def to_json(run: StudyRun, table: list[dict[str, Any]], board: list[Standing]) -> dict[str, Any]:
    """Everything: the study, augbot's version, the counts, each case with its ``eval`` and
    CDF, the table and the leaderboard."""
    return {
        "study": describe(run.study),
        "augbot": run.version,
        "engine": run.engine,
        "seconds": run.seconds,
        "interrupted": run.interrupted,
        "counts": counts(run),
        "cases": [
            {
                "case": o.case.label,
                "input": o.case.input.name,
                "variant": o.case.variant,
                "seed": o.case.input.seed,
                "key": o.task.key if o.task else None,
                "cached": o.cached,
                "error": o.error,
                "eval": o.result["eval"] if o.result else None,
                "cdf": o.result["cdf"] if o.result else None,
                "seconds": o.result["seconds"] if o.result else None,
            }
            for o in run.outcomes
        ],
        "table": table,
        "leaderboard": [s.to_json() for s in board],
    }


def counts(run: StudyRun) -> dict[str, int]:
    return {
        "cases": len(run.outcomes),
        "computed": run.count("computed"),
        "cached": run.count("cached"),
        "failed": run.count("failed"),
        "missing": run.count("missing"),
    }


def _number(value: Any, digits: int = 3) -> str:
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown(
    run: StudyRun, table: list[dict[str, Any]], board: list[Standing], figures: list[Path]
) -> str:
    """The study's summary: what ran, the leaderboard, every case's row, the failures, the
    figures and the study file."""
    study = run.study
    c = counts(run)
    lines = [f"# Study {study.study.name}", ""]
    if study.study.description:
        lines += [study.study.description.strip(), ""]
    lines += [
        f"- study file: `{study.path}` (sha256 {study.sha256[:16]})",
        f"- augbot {run.version}, on {run.engine}, {run.seconds:.1f} s",
        f"- {c['cases']} cases: {c['computed']} computed, {c['cached']} from the cache, "
        f"{c['failed']} failed"
        + (f", {c['missing']} not run (interrupted)" if c["missing"] else ""),
        "",
        "## Leaderboard",
        "",
        "Within each input, every estimator under every variant ranked by RMSE (1 is best).",
        "",
        "| estimator | variant | inputs | mean rank | median RMSE m | worst RMSE m | worst input "
        "| wins |",
        "|---|---|---:|---:|---:|---:|---|---:|",
    ]
    for s in board:
        lines.append(
            f"| {s.estimator} | {s.variant} | {s.inputs} | {s.mean_rank:.2f} | "
            f"{s.median_rmse_m:.3f} | {s.worst_rmse_m:.3f} | {s.worst_input} | "
            f"{s.wins} |"
        )
    lines += [
        "",
        "## Cases",
        "",
        "| case | tag | estimator | n | RMSE m | median m | p95 m | max m | heading ° | refused |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in table:
        if row["error"]:
            continue
        refused = f"{row['refused']}/{row['frames_in']}" if row["frames_in"] not in ("", 0) else ""
        lines.append(
            f"| {row['case']}{' (cached)' if row['cached'] else ''} | {row['tag'] or 'all'} | "
            f"{row['estimator']} | {row['n']} | {_number(row['rmse_m'])} | "
            f"{_number(row['median_m'])} | {_number(row['p95_m'])} | {_number(row['max_m'])} | "
            f"{_number(row['heading_rmse_deg'], 1)} | {refused} |"
        )
    failed = [row for row in table if row["error"]]
    if failed:
        lines += ["", "## Failed cases", ""]
        lines += [f"- {row['case']}: {row['error']}" for row in failed]
    if figures:
        lines += ["", "## Figures", ""]
        lines += [f"![{p.stem}]({p.name})" for p in figures if p.suffix == ".png"]
    lines += ["", "## The study file", "", "```toml", study.text.rstrip(), "```", ""]
    return "\n".join(lines)


def write_outputs(run: StudyRun, out: Path, *, draw: bool = True) -> list[Path]:
    """``study.md``, ``cases.csv``, ``leaderboard.csv``, ``study.json`` and (with ``draw``) the
    figures, in ``out``; the files written."""
    table = rows(run)
    board = leaderboard(table)
    meta = _meta(run)
    figures = draw_figures(run, out) if draw else []
    written = []
    outputs = {
        "cases.csv": _csv([{**meta, **row} for row in table], (*meta, *COLUMNS)),
        "leaderboard.csv": _csv(
            [{**meta, **s.to_json()} for s in board], (*meta, *Standing.__slots__)
        ),
        "study.json": json.dumps(to_json(run, table, board), indent=1),
        "study.md": markdown(run, table, board, figures),
    }
    for name, text in outputs.items():
        write_atomic(out / name, text)
        written.append(out / name)
    return [*written, *figures]


def draw_figures(run: StudyRun, out: Path) -> list[Path]:
    """Each input's error CDFs (``cdf_<input>``: colour by estimator, line style by variant)
    and ``grid`` (cases × estimators, each cell the RMSE), PNG and SVG."""
    from augbot.analysis.report import (  # noqa: PLC0415 - matplotlib only when drawing
        error_cdf,
        estimator_colours,
        pyplot,
        save,
    )

    plt = pyplot()
    done = [(o, o.result) for o in run.outcomes if o.result is not None]
    if not done:
        return []
    corner = f"study {run.study.study.name} ({run.study.sha256[:12]}) · augbot {run.version}"
    names = sorted({n for _, result in done for n in result["cdf"]})
    colours = estimator_colours(names)
    written: list[Path] = []
    by_input: dict[str, dict[str, Any]] = defaultdict(dict)
    for o, result in done:
        by_input[o.case.input.name][o.case.variant] = {
            name: (None, np.asarray(q, dtype=np.float64)) for name, q in result["cdf"].items()
        }
    for name, runs in by_input.items():
        figure = error_cdf(
            plt, runs, None, colours, title=f"Error distribution: {name}", runs_title="variant"
        )
        figure.text(0.005, 0.005, corner, fontsize=7, color="0.35")
        written += save(plt, figure, out / f"cdf_{name.replace('.', '_')}")
    written += save(plt, _grid(plt, done, names, corner), out / "grid")
    return written


def _grid(
    plt: Any, done: list[tuple[Outcome, dict[str, Any]]], names: list[str], corner: str
) -> Any:
    """Cases × estimators, each cell coloured by its RMSE (log scale) and labelled with it."""
    from matplotlib.colors import LogNorm  # noqa: PLC0415

    values = np.full((len(done), len(names)), np.nan)
    for i, (_, result) in enumerate(done):
        for j, name in enumerate(names):
            stats = result["eval"]["estimators"].get(name)
            if stats is not None:
                values[i, j] = stats["rmse_m"]
    finite = values[np.isfinite(values)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.01, 1.0)
    figure, axes = plt.subplots(figsize=(1.6 + 1.1 * len(names), 1.4 + 0.32 * len(done)))
    image = axes.imshow(
        values,
        cmap="viridis_r",
        aspect="auto",
        norm=LogNorm(vmin=max(low, 1e-4), vmax=max(high, low * 1.01, 1e-4)),
    )
    for i in range(len(done)):
        for j in range(len(names)):
            if np.isfinite(values[i, j]):
                axes.text(
                    j,
                    i,
                    f"{values[i, j]:.3f}",
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="w" if values[i, j] > np.sqrt(low * high) else "k",
                )
    axes.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    axes.set_yticks(range(len(done)), [o.case.label for o, _ in done], fontsize=7)
    figure.colorbar(image, ax=axes, label="RMSE (m)")
    axes.set_title("RMSE of every case and estimator", fontsize=10)
    figure.tight_layout(rect=(0, 0.04, 1, 1))
    figure.text(0.005, 0.005, corner, fontsize=7, color="0.35")
    return figure


__all__ = ["leaderboard", "rows", "write_outputs"]
