"""Refactoring the estimators changes no estimate: ``augbot eval --json`` of each simulated
platform and of the shared trolley equals, to 1e-9, what the tree before the refactoring gave.

The expected files in ``tests/data/golden/`` were written by this module on commit 25b9361 (before
the layers, the CLI package and the filter core moved): ``AUGBOT_WRITE_GOLDEN=1 pytest
tests/test_estimates_unchanged.py`` writes them anew, for a change that is meant to change the
estimates (say so in its commit)."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Any

import pytest

from augbot.cli import main
from tests.conftest import CONFIGS, REPO

GOLDEN = REPO / "tests" / "data" / "golden"
#: The first 30 s of the shared trolley dataset (tests/data/lias_planar_cut/README.md).
SCENARIOS = ("sim", "sim_room", "sim_drone", "sim_handheld")
#: Relative (to 1, for figures under 1) difference allowed between two evaluations.
TOLERANCE = 1e-9


def evaluation(path: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    capsys.readouterr()
    assert main(["--log-level", "warning", "eval", str(path), "--json"]) == 0
    result: dict[str, Any] = json.loads(capsys.readouterr().out)
    return result


def differences(want: Any, got: Any, path: str = "") -> list[str]:
    """Where ``got`` differs from ``want``: keys, lengths, values (floats beyond TOLERANCE)."""
    if isinstance(want, dict) and isinstance(got, dict):
        if set(want) != set(got):
            return [f"{path}: keys {sorted(set(want) ^ set(got))}"]
        return [d for k in want for d in differences(want[k], got[k], f"{path}.{k}")]
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return [f"{path}: {len(want)} items, now {len(got)}"]
        return [d for k, (a, b) in enumerate(zip(want, got, strict=True))
                for d in differences(a, b, f"{path}[{k}]")]  # fmt: skip
    if isinstance(want, float) and isinstance(got, float):
        close = abs(want - got) <= TOLERANCE * max(1.0, abs(want))
        return [] if close else [f"{path}: {want!r}, now {got!r}"]
    return [] if want == got else [f"{path}: {want!r}, now {got!r}"]


def check(name: str, got: dict[str, Any]) -> None:
    golden = GOLDEN / f"{name}.json"
    if os.environ.get("AUGBOT_WRITE_GOLDEN") == "1":
        golden.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(golden.read_text())
    assert want["estimators"], f"{golden}: no estimator scored"
    found = differences(want, got)
    assert not found, f"{name}: {len(found)} figures changed, e.g. {found[:5]}"


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_each_simulated_platform_scores_as_before(
    scenario: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / f"{scenario}.mcap"
    assert main(["--log-level", "warning", "run", "--mode", "sim", "--config",
                 str(CONFIGS / f"{scenario}.toml"), "--duration", "60", "--speed", "max",
                 "--seed", "3", "--no-progress", "--record", str(path)]) == 0  # fmt: skip
    check(scenario, evaluation(path, capsys))


def test_the_shared_trolley_scores_as_before(
    trolley_cut_replayed: tuple[Path, dict[str, Any]],
) -> None:
    """The cut imported with the shipped spec, replayed and evaluated
    (:func:`tests.conftest.trolley_cut_replayed`, made once per run)."""
    got = copy.deepcopy(trolley_cut_replayed[1])
    check("trolley", got)
    # uncalibrated, no motion model, dimensions or gate in the spec: the fused estimate is no
    # worse than least squares on any tag (before the defaults found the noise: 0.28 m on t0)
    tags = {tag: stats for tag, stats in got["tags"].items() if "least_squares" in stats}
    for tag, stats in tags.items():
        assert stats["ekf"]["rmse_m"] <= stats["least_squares"]["rmse_m"], tag
    # and the body of three tags, its ranges' common offset a state: better than its best tag
    # (before: 0.226 m, worse than every tag alone)
    best = min(stats["least_squares"]["rmse_m"] for stats in tags.values())
    assert got["estimators"]["rigid_body"]["rmse_m"] <= 0.9 * best
