"""Whole runs: simulation and replay at maximum speed, beside the world alone and reading alone."""

from __future__ import annotations

import asyncio
import math
import tempfile
import time
from pathlib import Path
from typing import Any

from augbot.bench.harness import quiet

SIM_SECONDS = 120.0


def _run_x_realtime(seconds: float, **options: Any) -> float:
    """Data seconds per wall second of a whole augbot run at max speed, recording to MCAP."""
    from augbot import runtime  # noqa: PLC0415 - the simulator is heavy; import it when asked
    from augbot.config import Config  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as folder, quiet():
        run = runtime.Options(
            record=Path(folder) / "bench.mcap", speed=math.inf, progress=False, **options
        )
        start = time.perf_counter()
        code = asyncio.run(runtime.run(Config(), run))
        elapsed = time.perf_counter() - start
    if code != 0:
        raise RuntimeError(f"{run.mode} benchmark run failed with exit code {code}")
    return seconds / elapsed


def sim_x_realtime(seconds: float) -> float:
    """Simulated seconds per wall second: the square, every estimator, recording to MCAP."""
    return _run_x_realtime(seconds, mode="sim", duration_s=seconds)


def world_x_realtime(seconds: float) -> float:
    """The baseline: the same world stepped alone, with no bus, estimators or recording."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    world = World(Config(), 0)
    end = round(seconds * 1e9)
    start = time.perf_counter()
    world.start()
    while world.time_ns < end and not world.finished:
        world.step()
    return seconds / (time.perf_counter() - start)


REPLAY_SECONDS = 3600.0


def _sim_recording(path: Path, seconds: float) -> None:
    """A sensors-only recording of the square scenario, written straight from the world."""
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.recording import RecordingWriter  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    world = World(load_config(None, ["sim.laps=1000"]), 7)
    end = round(seconds * 1e9)
    with RecordingWriter(path) as writer:
        for topic, message in world.start():
            writer.write(topic.name, message)
        while world.time_ns < end:
            for topic, message in world.step():
                writer.write(topic.name, message)


def _replay_x_realtime(recording: Path, seconds: float) -> float:
    """Recorded seconds per wall second: replay at max speed, every estimator, recording on."""
    return _run_x_realtime(seconds, mode="replay", replay=recording)


def _read_x_realtime(recording: Path, seconds: float) -> float:
    """The baseline: the same recording read and decoded, with nothing done with it."""
    from augbot.recording import RecordingReader  # noqa: PLC0415

    start = time.perf_counter()
    for _ in RecordingReader(recording).messages():
        pass
    return seconds / (time.perf_counter() - start)


def replay_figures(seconds: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as folder:
        recording = Path(folder) / "hour.mcap"
        _sim_recording(recording, seconds)
        return {
            # best of two, as for the simulation: this machine is shared and noisy
            "replay_x_realtime": max(_replay_x_realtime(recording, seconds) for _ in range(2)),
            "replay_baseline_read_only_x_realtime": max(
                _read_x_realtime(recording, seconds) for _ in range(2)
            ),
        }
