"""The progress display says how much of the run is really done, and logs never land on it."""

from __future__ import annotations

import io
import logging
import re

import pytest

from augbot import runtime
from augbot.cli import main
from augbot.config import load_config
from augbot.core.progress import CLEAR_LINE, LogHandler, Progress
from tests.conftest import CONFIGS

LINE = re.compile(r"sim: +(\d+)% \(([\d.]+) s of data, lap ([\d.]+) of (\d+)\)")


def progress_lines(caplog: pytest.LogCaptureFixture) -> list[tuple[float, float, float]]:
    found = []
    for record in caplog.records:
        match = LINE.search(record.getMessage())
        if record.name == "augbot.core.progress" and match:
            found.append((int(match[1]) / 100, float(match[2]), float(match[3])))
    return found


@pytest.mark.parametrize("scenario", [None, "sim_room.toml"])
def test_the_share_shown_follows_the_run_turns_included(
    scenario: str | None, caplog: pytest.LogCaptureFixture
) -> None:
    """Before: 100 % at 83 % of a sim.toml run and at 61 % of sim_room's (the estimate left out
    the turns). Now each tenth is said when a tenth of the laps is behind the robot."""
    files = [CONFIGS / scenario] if scenario else None
    config = load_config(files, ["sim.laps=2"])
    options = runtime.Options(mode="sim", speed=float("inf"), progress=True)
    with caplog.at_level(logging.INFO, logger="augbot"):
        import asyncio  # noqa: PLC0415

        assert asyncio.run(runtime.run(config, options)) == 0
    lines = progress_lines(caplog)
    assert len(lines) >= 9
    end = lines[-1][1]
    assert lines[-1][0] == 1.0 and lines[-1][2] == 2.0
    for share, seconds, _ in lines:
        assert abs(share - seconds / end) < 0.08, (share, seconds, end)


def test_a_plain_sim_run_shows_its_progress(caplog: pytest.LogCaptureFixture) -> None:
    """Before: at real-time speed without --duration there was no progress at all."""
    with caplog.at_level(logging.INFO, logger="augbot"):
        assert main(["run", "--mode", "sim", "--set", "sim.laps=1",
                     "--set", "sim.square.speed_m_s=2.0", "--speed", "20"]) == 0  # fmt: skip
    assert progress_lines(caplog)[-1][0] == 1.0


def test_a_log_record_clears_the_progress_line_and_it_is_drawn_again() -> None:
    stream = io.StringIO()
    now = [0.0]
    progress = Progress("sim", 10.0, stream=stream, interactive=True, clock=lambda: now[0])
    now[0] = 1.0
    logger = logging.getLogger("augbot.test.progress")
    handler = LogHandler(stream)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    logger.addHandler(handler)
    logger.propagate = False
    try:
        progress.update(5.0)
        logger.warning("something happened")
        progress.close()
    finally:
        logger.removeHandler(handler)
    text = stream.getvalue()
    drawn = f"{CLEAR_LINE}sim:  50% (5.0 s of data), 5x real time"
    # the line, cleared, the record on a line of its own, the line again, the last state
    assert text.startswith(drawn + CLEAR_LINE + "WARNING something happened\n")
    after = text.split("WARNING something happened\n", 1)[1]
    assert after.startswith("sim:  50% (5.0 s of data)")
    assert text.endswith("\n") and Progress.active is None
