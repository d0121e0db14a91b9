"""`augbot report` and `augbot compare`: the figures a researcher would publish, checked from
the figure objects (panels, lines, boxes), on 5 laps and on 50."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.quiver import Quiver

from augbot.analysis.evaluation import Evaluation, RecordingData, evaluate_data, load
from augbot.analysis.report import FIGURES, HEADING_ARROWS, figures, pyplot
from augbot.cli import main
from tests.conftest import CONFIGS, only_estimators

ROOM = str(CONFIGS / "sim_room.toml")
pytestmark = pytest.mark.timeout(600)  # a simulated run and its report take a minute or two


def room_run(folder: Path, laps: int, seed: int = 1, *extra: str) -> Path:
    path = folder / f"room_{laps}_{seed}.mcap"
    assert main(["run", "--mode", "sim", "--config", ROOM, "--set", f"sim.laps={laps}",
                 "--speed", "max", "--seed", str(seed), "--record", str(path),
                 "--no-progress", *extra]) == 0  # fmt: skip
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """5 laps; ``test_report_many_laps.py`` runs the same tests on 12 (a module of its own, so
    that the suite's workers build the two recordings side by side)."""
    return room_run(tmp_path_factory.mktemp("room"), 5), 5


@pytest.fixture(scope="module")
def scored(run: tuple[Path, int]) -> tuple[RecordingData, Evaluation]:
    """The run read and scored once for the module's tests (the report reads it on its own)."""
    data = load(run[0])
    return data, evaluate_data(data)


def test_each_figure_has_its_panels_and_lines(
    run: tuple[Path, int], scored: tuple[RecordingData, Evaluation]
) -> None:
    path, laps = run
    plt = pyplot()
    data, evaluation = scored
    made = figures(plt, data, evaluation)
    names = sorted(data.estimates)
    assert data.config is not None
    smoothed = data.config.estimators.sections()["ekf_smoothed"].enabled  # off in the many laps
    assert list(made) == list(FIGURES) and len(names) == (8 if smoothed else 7)
    crlb = evaluation.crlb_rmse_m
    assert crlb is not None

    # small multiples: a panel per estimator, the same axes, the room drawn in each
    panels = [a for a in made["trajectories"].axes if a.get_visible()]
    assert [a.get_title().split(":")[0] for a in panels] == names
    assert len({(a.get_xlim(), a.get_ylim()) for a in panels}) == 1
    for axes in panels:
        labels = {line.get_label() for line in axes.get_lines()}
        assert {"ground truth", "anchors", "control points", "taped track"} <= labels
        tables = [o for o in data.config.sim.obstacles if len(o.points) > 2]
        assert len(axes.patches) == len(tables) == 2
        assert len(axes.texts) == 5 + 4  # anchors and control points, labelled
        # the estimators that give a heading draw it along their track, as arrows
        name = axes.get_title().split(":")[0]
        (estimates,) = data.estimates[name].values()
        quivers = [c for c in axes.collections if isinstance(c, Quiver)]
        with_yaw = [e for e in estimates if e.yaw_rad is not None]
        if not with_yaw:
            assert not quivers
            continue
        (arrows,) = quivers
        step = len(with_yaw) // HEADING_ARROWS
        assert len(with_yaw[::step]) == arrows.N
        drawn = np.arctan2(arrows.V, arrows.U)
        wanted = [e.yaw_rad for e in with_yaw[::step]]
        assert np.allclose(np.angle(np.exp(1j * (drawn - wanted))), 0.0, atol=1e-6)
    # error over time: raw points and a rolling median per estimator, and the bound
    (over_time,) = made["error_over_time"].axes
    assert len(over_time.collections) == len(names)
    lines = {line.get_label(): line for line in over_time.get_lines()}
    assert {f"{n} (median)" for n in names} <= set(lines)
    bound = next(v for k, v in lines.items() if k.startswith("CRLB"))
    assert bound.get_ydata()[0] == pytest.approx(crlb)
    # the CDF: every estimator, rising to 1, and the bound
    (cdf,) = made["error_cdf"].axes
    curves = [line for line in cdf.get_lines() if line.get_label() in names]
    assert len(curves) == len(names) and all(c.get_ydata()[-1] == 1.0 for c in curves)
    assert any(line.get_label().startswith("CRLB") for line in cdf.get_lines())
    # control points: one box per estimator at each of A-D, each over every lap
    (boxes,) = made["control_points"].axes
    assert [t.get_text() for t in boxes.get_xticklabels()] == ["B", "C", "D", "A"]
    assert len(boxes.patches) == len(names) * 4
    assert f"across {laps} laps" in boxes.get_title()
    # every figure names the recording and its config in its corner
    for figure in made.values():
        assert any(path.name in t.get_text() and "sim line_follow" in t.get_text()
                   for t in figure.texts)  # fmt: skip
        plt.close(figure)


def test_report_writes_png_and_svg_of_each(
    run: tuple[Path, int], scored: tuple[RecordingData, Evaluation], tmp_path: Path
) -> None:
    path, _ = run
    out = tmp_path / "report"
    assert main(["report", str(path), "--out", str(out)]) == 0
    for name in FIGURES:
        assert (out / f"{name}.png").stat().st_size > 20_000
        svg = (out / f"{name}.svg").read_text()
        assert svg.lstrip().startswith("<?xml") and len(svg) < 3_000_000  # dense layers rasterised
    # the heading errors, in their own table
    summary = (out / "summary.md").read_text()
    assert "Heading error (degrees)" in summary
    ekf = scored[1].heading["ekf"]
    assert f"| ekf | {ekf.n} | {ekf.rmse_m:.1f} |" in summary


def test_compare_three_seeds_prints_the_table_and_writes_the_cdf(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the EKF alone: the comparison is of one estimator over the seeds
    paths = [room_run(tmp_path, 1, seed, *only_estimators("ekf")) for seed in (1, 2, 3)]
    capsys.readouterr()
    out = tmp_path / "compare"
    assert main(["compare", *map(str, paths), "--out", str(out)]) == 0
    table = capsys.readouterr().out
    rows = [line.split() for line in table.splitlines() if line.startswith("ekf ")]
    assert [r[1] for r in rows] == [p.name for p in paths]
    assert (out / "error_cdf.png").stat().st_size > 20_000 and (out / "error_cdf.svg").exists()
    assert main(["compare", *map(str, paths), "--json"]) == 0
    result: dict[str, Any] = json.loads(capsys.readouterr().out)
    for path, row in zip(paths, rows, strict=True):
        one = main(["eval", str(path), "--json"])
        assert one == 0
        alone = json.loads(capsys.readouterr().out)["estimators"]["ekf"]
        mine = result["estimators"]["ekf"][path.name]
        assert mine["rmse_m"] == pytest.approx(alone["rmse_m"]) and mine["n"] == alone["n"]
        assert float(row[3]) == pytest.approx(alone["rmse_m"], abs=5e-4)
        assert mine["frames_in"] > 0 and mine["refused"] == 0


def test_compare_refuses_the_same_recording_twice(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = room_run(tmp_path, 1, 1, *only_estimators("least_squares"))
    assert main(["compare", str(path), str(path)]) == 2
    assert "named twice" in capsys.readouterr().err
