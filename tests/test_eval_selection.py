"""`augbot eval`'s usual questions: the median, a window (--from/--to), one tag (--tag)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from augbot.analysis.evaluation import Track, load
from augbot.cli import main


@pytest.fixture
def trolley(trolley_cut_replayed: tuple[Path, dict[str, Any]]) -> Path:
    """The trolley cut (3 tags), imported and replayed: estimates against motion capture (made
    once per run, :func:`tests.conftest.trolley_cut_replayed`; read only here)."""
    return trolley_cut_replayed[0]


def scored(capsys: pytest.CaptureFixture[str], *args: str) -> dict[str, Any]:
    capsys.readouterr()
    assert main(["eval", *args, "--json"]) == 0
    result: dict[str, Any] = json.loads(capsys.readouterr().out)
    return result


def errors_of(path: Path, estimator: str, tag: str, low_s: float, high_s: float) -> np.ndarray:
    """The errors eval should score, worked out here from the raw messages."""
    data = load(path)
    first = min(items[0].stamp_ns for per in (data.truth, data.frames) for items in per.values())
    items = [e for e in data.estimates[estimator][tag]
             if first + low_s * 1e9 <= e.stamp_ns <= first + high_s * 1e9]  # fmt: skip
    errors = Track(data.truth[tag]).errors(items)
    return errors[np.isfinite(errors)]


def test_the_median_is_in_the_table_and_the_json(
    trolley: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    result = scored(capsys, str(trolley))
    data = load(trolley)
    every = np.concatenate([Track(data.truth[t]).errors(items)
                            for t, items in data.estimates["ekf"].items()])  # fmt: skip
    assert result["estimators"]["ekf"]["median_m"] == pytest.approx(
        np.median(every[np.isfinite(every)])
    )
    assert main(["eval", str(trolley)]) == 0
    table = capsys.readouterr().out
    assert "median m" in table.splitlines()[1]


def test_a_window_scores_only_its_estimates(
    trolley: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    result = scored(capsys, str(trolley), "--from", "10", "--to", "20", "--tag", "t1")
    expected = errors_of(trolley, "ekf", "t1", 10, 20)
    ekf = result["estimators"]["ekf"]
    assert ekf["n"] == expected.size > 50
    assert ekf["rmse_m"] == pytest.approx(float(np.sqrt(np.mean(expected**2))))
    assert result["selection"] == {"from_s": 10.0, "to_s": 20.0, "tag": "t1"}
    whole = scored(capsys, str(trolley))
    assert whole["estimators"]["ekf"]["n"] > 3 * ekf["n"]
    assert "selection" not in whole


def test_one_tag_is_that_tags_figures(trolley: Path, capsys: pytest.CaptureFixture[str]) -> None:
    every = scored(capsys, str(trolley))
    one = scored(capsys, str(trolley), "--tag", "t2")
    assert one["estimators"]["least_squares"] == every["tags"]["t2"]["least_squares"]
    assert "tags" not in one


@pytest.mark.parametrize(
    ("args", "said"),
    [
        (["--tag", "nope"], "no tag 'nope'; it holds t0, t1, t2"),
        (["--from", "9999"], "no estimate from 9999 s to the end"),
        (["--from", "20", "--to", "10"], "is not before"),
        (["--from", "-3"], "expected seconds >= 0"),
    ],
)
def test_a_selection_that_leaves_nothing_says_so(
    args: list[str], said: str, trolley: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", str(trolley), *args]) == 2
    assert said in capsys.readouterr().err


def test_every_row_of_the_table_lines_up_with_its_header(
    trolley: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Positions in metres under one header, headings in degrees under their own (before: the
    heading rows ran past the columns, under the metres' header)."""
    capsys.readouterr()
    assert main(["eval", str(trolley)]) == 0
    lines = capsys.readouterr().out.splitlines()
    heads = [k for k, line in enumerate(lines) if line.startswith(("estimator ", "heading "))]
    assert [lines[k].split()[0] for k in heads] == ["estimator", "heading"]
    assert "rmse °" in lines[heads[1]] and "rmse m" in lines[heads[0]]
    for start in heads:
        rows = []
        for line in lines[start + 1 :]:
            fields = line.split()
            if len(fields) != 7 or not fields[1].isdigit():
                break  # the block's end: a lap's or a tag's line, a refusal, the next header
            rows.append(line)
        assert rows, lines[start]
        assert all(len(row) == len(lines[start]) for row in rows), rows
        assert all(row.split()[1].isdigit() for row in rows)  # n, in its column
