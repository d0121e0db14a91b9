"""Time you can trust: a recording whose clock stepped back an hour, or jumped 10⁶ s ahead, replays
with every estimator answering again within 2 s; live stamps come from the monotonic clock."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from augbot.analysis.evaluation import Track
from augbot.cli import main
from augbot.core import clock
from augbot.recording import RecordingReader
from tests.conftest import CONFIGS, copy_recording

STEP_AT_NS = 30 * 10**9
#: The simulation's stamps start at 0; a robot's at the wall clock. Moved there first.
BASE_NS = 10**4 * 10**9


def stepped(source: Path, target: Path, shift_ns: int) -> None:
    """A copy of ``source`` whose every stamp from 30 s on is moved by ``shift_ns``."""

    def moved(topic: str, message: Any) -> Any | None:
        if topic.startswith(("/estimate/", "/foxglove", "/diagnostics")):
            return None
        shift = BASE_NS + (shift_ns if message.stamp_ns >= STEP_AT_NS else 0)
        return dataclasses.replace(message, stamp_ns=message.stamp_ns + shift)

    copy_recording(source, target, moved)


@pytest.fixture(scope="module")
def square(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("steps") / "square.mcap"
    assert main(["run", "--mode", "sim", "--config", str(CONFIGS / "sim.toml"), "--seed", "3",
                 "--duration", "60", "--speed", "max", "--record", str(path),
                 "--no-progress"]) == 0  # fmt: skip
    return path


def estimates_of(path: Path) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    for item in RecordingReader(path).messages():
        if item.topic.startswith("/estimate/"):
            out.setdefault(item.topic.removeprefix("/estimate/"), []).append(item.message)
    return out


@pytest.mark.parametrize("shift_s", [-3600, 10**6])
def test_every_estimator_answers_again_soon_after_a_clock_step(
    square: Path, tmp_path: Path, shift_s: int
) -> None:
    """Before: after the hour's step back the EKF and dead reckoning refused every input
    ("out of order") for the rest of the run; after the jump, dead reckoning ran speed × 10⁶ s."""
    shifted = tmp_path / "stepped.mcap"
    stepped(square, shifted, shift_s * 10**9)
    replayed = tmp_path / "replayed.mcap"
    assert main(["replay", str(shifted), "--record", str(replayed), "--no-progress"]) == 0
    step_ns = BASE_NS + STEP_AT_NS + shift_s * 10**9
    estimates = estimates_of(replayed)
    assert set(estimates) >= {"least_squares", "ekf", "dead_reckoning", "ekf_smoothed"}
    for name, items in estimates.items():
        after = [e.stamp_ns for e in items if step_ns <= e.stamp_ns < step_ns + 30 * 10**9]
        assert after, name
        assert min(after) - step_ns <= 2 * 10**9, name
        assert len(after) > 0.8 * 30 * 10, name  # and it goes on answering at 10 Hz
    # dead reckoning went on from where it was, not across the gap
    truth = [i.message for i in RecordingReader(shifted).messages() if i.topic == "/ground_truth"]
    track = Track(truth)
    dr = estimates["dead_reckoning"]

    def error(window: tuple[int, int]) -> float:
        chosen = [e for e in dr if window[0] <= e.stamp_ns < window[1]]
        stamps = np.array([e.stamp_ns for e in chosen], dtype=float)
        xs, ys, _, _ = track.at(stamps)
        return float(
            max(
                math.hypot(e.position.x - x, e.position.y - y)
                for e, x, y in zip(chosen, xs, ys, strict=True)
            )
        )

    before = error((BASE_NS + STEP_AT_NS - 5 * 10**9, BASE_NS + STEP_AT_NS))
    after = error((step_ns, step_ns + 2 * 10**9))
    assert after <= before + 1.0


def test_live_stamps_follow_the_monotonic_clock_not_the_wall(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    first = clock.now_ns()
    wall_anchor, _ = clock.anchor()
    real = time.time_ns
    monkeypatch.setattr(time, "time_ns", lambda: real() - 3600 * 10**9)  # NTP steps back an hour
    later = clock.now_ns()
    assert 0 <= later - first < 10**9
    assert clock.anchor()[0] == wall_anchor
