"""The bench's own checks: a CPU figure of a run where nothing flowed fails the bench; the
batch-draining queue baseline delivers every message; the tuned scipy baseline solves what
augbot's solver solves (to a tenth of a millimetre: each stops at its own tolerance)."""

from __future__ import annotations

import asyncio

import pytest

from augbot.bench import bus, estimators
from augbot.bench.robot import UWB_HZ, _check_flow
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
