"""The report's figure tests of ``test_report.py`` on an 8-lap run: boxes across every lap, every
track thinned to its arrows, the files within their size. What grows with the laps is drawn
rasterised at a fixed size (points, tracks) or in fixed numbers (arrows, median bins, boxes), so
8 laps (over half as many again as the 5 of ``test_report.py``: what grows shows) check what 50
would; 50 took a third of the suite's CPU, 12 a fifteenth (docs/guide/recordings.md has the
50-lap figures, measured). The 5-lap report's SVGs are 0.1-0.5 MB against the 3 MB allowed."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_report import (
    room_run,
    scored,
    test_each_figure_has_its_panels_and_lines,
    test_report_writes_png_and_svg_of_each,
)

__all__ = [
    "scored",
    "test_each_figure_has_its_panels_and_lines",
    "test_report_writes_png_and_svg_of_each",
]

LAPS = 8
pytestmark = pytest.mark.timeout(600)  # the 8-lap run and its report take a minute or two


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    # the figures at scale, not the estimators: the EKF on one model (the AlphaBot2's) halves
    # the run's time beside the default's two, and the smoother (as costly as the rest
    # together) is left out: 7 panels, not 8
    folder = tmp_path_factory.mktemp("room")
    return room_run(folder, LAPS, 1, "--set", "estimators.ekf.motion_model='differential_drive'",
                    "--set", "estimators.ekf_smoothed.enabled=false"), LAPS  # fmt: skip
