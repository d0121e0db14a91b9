"""The bench's own checks: a CPU figure of a run where nothing flowed fails the bench; the
batch-draining queue baseline delivers every message; the tuned scipy baseline solves what
augbot's solver solves (to a tenth of a millimetre: each stops at its own tolerance)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest

from augbot.bench import bus, estimators
from augbot.bench.robot import UWB_HZ, _await_flow, _check_flow
from augbot.config import Config
from augbot.estimators.least_squares import LeastSquares

FLOWED = (
    "INFO augbot.runtime.adapters: estimator:least_squares: {ls} estimates from {ls} inputs\n"
    "INFO augbot.runtime.adapters: estimator:ekf: {ls} estimates from {ekf} inputs\n"
)


def test_a_cpu_figure_counts_only_if_the_frames_flowed() -> None:
    seconds = 20.0
    frames = int(UWB_HZ * seconds)
    _check_flow(FLOWED.format(ls=frames, ekf=6 * frames), seconds)
    with pytest.raises(RuntimeError, match="too little flowed to measure"):
        _check_flow(FLOWED.format(ls=frames // 2, ekf=6 * frames), seconds)
    with pytest.raises(RuntimeError, match="0 ekf inputs"):
        _check_flow(FLOWED.format(ls=frames, ekf=0).splitlines()[0], seconds)
    with pytest.raises(RuntimeError, match="0 least_squares estimates"):
        _check_flow("the port never opened\n", seconds)


def test_the_window_opens_only_once_both_devices_flow(tmp_path: Path) -> None:
    """Before: a fixed 3 s warm-up, which a loaded machine's start-up outlasted (CI: 26 of 27
    frames answered over the window, and the bench failed)."""
    log = tmp_path / "robot.log"
    said = "INFO augbot.sources.serial_link: {} /dev/pts/{}: data flowing\n"
    writer = (f"import pathlib, time; p = pathlib.Path({str(log)!r}); "
              f"p.write_text({said.format('uwb', 1)!r}); time.sleep(0.3); "
              f"p.write_text({(said.format('uwb', 1) + said.format('imu', 2))!r}); "
              "time.sleep(60)")  # fmt: skip
    log.write_text("")
    process = subprocess.Popen([sys.executable, "-c", writer])
    try:
        _await_flow(log, process, ("/dev/pts/1", "/dev/pts/2"))
        assert "imu /dev/pts/2: data flowing" in log.read_text()  # not returned before it
    finally:
        process.kill()
        process.wait()
    log.write_text(said.format("uwb", 1))  # the IMU's port never flowed, and the run ended
    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    with pytest.raises(RuntimeError, match="no data flowed from /dev/pts/1, /dev/pts/2"):
        _await_flow(log, ended, ("/dev/pts/1", "/dev/pts/2"))


def test_both_queue_baselines_deliver_every_message() -> None:
    for batched in (False, True):
        assert asyncio.run(bus.queue_fanout(2000, batched=batched)) > 0


def test_the_tuned_scipy_solve_finds_augbots_fix() -> None:
    frames = estimators.uwb_frames(20)
    solver = LeastSquares.from_config(Config())
    for frame in frames:
        (fix,) = solver.update(frame)
        anchors, ranges = estimators._frame_arrays(frame)
        x, y = estimators._tuned_solve(anchors, ranges, anchors[:, :2].mean(axis=0), 0.15)
        assert (x, y) == pytest.approx((fix.position.x, fix.position.y), abs=1e-4)
