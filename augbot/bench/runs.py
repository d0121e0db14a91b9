"""Whole runs: simulation and replay at maximum speed, beside the world alone and reading alone."""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from augbot.bench.harness import quiet

SIM_SECONDS = 120.0


def _run_x_realtime(seconds: float, *, one_core: bool = False, **options: Any) -> float:
    """Data seconds per wall second of a whole augbot run at max speed, recording to MCAP
    (``one_core``: with the recorder in the run's process, ``record.process = "off"``)."""
    from augbot import runtime  # noqa: PLC0415 - the simulator is heavy; import it when asked
    from augbot.config import load_config  # noqa: PLC0415

    config = load_config(None, ["record.process=off"] if one_core else [])
    with tempfile.TemporaryDirectory() as folder, quiet():
        run = runtime.Options(
            record=Path(folder) / "bench.mcap", speed=math.inf, progress=False, **options
        )
        start = time.perf_counter()
        code = asyncio.run(runtime.run(config, run))
        elapsed = time.perf_counter() - start
    if code != 0:
        raise RuntimeError(f"{run.mode} benchmark run failed with exit code {code}")
    return seconds / elapsed


def sim_x_realtime(seconds: float, *, one_core: bool = False) -> float:
    """Simulated seconds per wall second: the square, every estimator, recording to MCAP (the
    recorder in a process of its own, as ``auto`` has it here, unless ``one_core``)."""
    return _run_x_realtime(seconds, one_core=one_core, mode="sim", duration_s=seconds)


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


def _replay_x_realtime(recording: Path, seconds: float, *, one_core: bool = False) -> float:
    """Recorded seconds per wall second: replay at max speed, every estimator, recording on."""
    return _run_x_realtime(seconds, one_core=one_core, mode="replay", replay=recording)


def _read_x_realtime(recording: Path, seconds: float) -> float:
    """The baseline: the same recording read and decoded, with nothing done with it."""
    from augbot.recording import RecordingReader  # noqa: PLC0415

    start = time.perf_counter()
    for _ in RecordingReader(recording).messages():
        pass
    return seconds / (time.perf_counter() - start)


def _replay_many_x_realtime(recording: Path, seconds: float, folder: Path) -> float:
    """Recorded seconds per wall second of ``augbot replay`` of two copies per core of the same
    recording side by side (``--out-dir``, one process per core), each recorded as one alone."""
    from augbot.runtime.batch import ReplayJob, timed_replay_all  # noqa: PLC0415

    copies = []
    for k in range(2 * (os.cpu_count() or 1)):
        copy = folder / f"copy{k}.mcap"
        shutil.copyfile(recording, copy)
        copies.append(copy)
    outs = folder / "replayed"
    outs.mkdir(exist_ok=True)
    with quiet():
        elapsed = timed_replay_all([ReplayJob(c, outs / c.name) for c in copies])
    return len(copies) * seconds / elapsed


#: The arithmetic each process of :func:`parallel_x` does: about a second of one core here.
PARALLEL_LOOPS = 10_000_000


def _arithmetic(loops: int, start_at: float) -> float:
    """Seconds of ``loops`` of pure-Python arithmetic, begun at ``start_at`` (``time.time()``,
    so that every process of :func:`parallel_x` runs at once)."""
    while (wait := start_at - time.time()) > 0:
        time.sleep(min(wait, 0.01))
    start, total = time.perf_counter(), 0
    for k in range(loops):
        total += k * k
    return time.perf_counter() - start


def parallel_x(loops: int = PARALLEL_LOOPS) -> float:
    """How many times one process's throughput a process per core gets on this machine, each
    doing the same pure-Python arithmetic at once (the pool of ``replay --out-dir`` and of a
    study): about the most any pool of processes can give here, measured with the same noise as
    every figure. On a shared virtual machine it is below the number of cores (1.5-2.0 measured
    on this one's two, 2026-12-18)."""
    from augbot.runtime.batch import worker_pool  # noqa: PLC0415

    workers = os.cpu_count() or 1
    pool, alive = worker_pool(workers, ("augbot.bench.runs",))  # as a replay's and a study's
    with alive, pool:
        # every worker started first (each waits for the others), then one alone, then all
        list(pool.map(_arithmetic, [0] * workers, [time.time() + 0.5] * workers))
        alone, together = math.inf, math.inf
        for _ in range(3):  # the best of each, alternated: this machine is shared and noisy
            alone = min(alone, pool.submit(_arithmetic, loops, 0.0).result())
            start_at = time.time() + 0.1
            times = pool.map(_arithmetic, [loops] * workers, [start_at] * workers)
            together = min(together, max(times))
    return workers * alone / together


def replay_figures(seconds: float, *, loops: int = PARALLEL_LOOPS) -> dict[str, float]:
    """The replay's figures on a ``seconds`` recording of the square, beside reading alone, one
    core, and many recordings at once (with the machine's own ceiling for those, ``loops`` of
    arithmetic per process)."""
    with tempfile.TemporaryDirectory() as folder:
        recording = Path(folder) / "hour.mcap"
        _sim_recording(recording, seconds)
        return {
            # best of two, as for the simulation: this machine is shared and noisy
            "replay_x_realtime": max(_replay_x_realtime(recording, seconds) for _ in range(2)),
            # what each worker of replay --out-dir runs: one core, the recorder inline
            "replay_one_core_x_realtime": max(
                _replay_x_realtime(recording, seconds, one_core=True) for _ in range(2)
            ),
            "replay_many_x_realtime": _replay_many_x_realtime(recording, seconds, Path(folder)),
            "replay_baseline_read_only_x_realtime": max(
                _read_x_realtime(recording, seconds) for _ in range(2)
            ),
            "replay_many_baseline_parallel_x": parallel_x(loops),
        }


def scene_figures(seconds: float) -> dict[str, float]:
    """The recorder's cost per bus message of a ``seconds`` simulation (its estimates
    included): ``record_us_per_msg`` writes the messages alone, ``record_scene_us_per_msg``
    also draws and writes their Foxglove scene, as the recorder does (best of two each)."""
    from augbot import runtime  # noqa: PLC0415
    from augbot.config import Config  # noqa: PLC0415
    from augbot.recording import RecordingReader, RecordingWriter  # noqa: PLC0415
    from augbot.recording.foxglove import FoxgloveView  # noqa: PLC0415

    config = Config()
    with tempfile.TemporaryDirectory() as name, quiet():
        folder = Path(name)
        source = folder / "run.mcap"
        run = runtime.Options(mode="sim", record=source, speed=math.inf, duration_s=seconds,
                              progress=False)  # fmt: skip
        if asyncio.run(runtime.run(config, run)) != 0:
            raise RuntimeError("the scene benchmark's run failed")
        items = [(i.topic, i.message) for i in RecordingReader(source).messages()]

        def us_per_message(scene: bool) -> float:
            view = FoxgloveView.of(config, config.record.foxglove_ground_truth_hz)
            with RecordingWriter(folder / f"scene_{scene}.mcap") as writer:
                start = time.perf_counter()
                for topic, message in items:
                    writer.write(topic, message)
                    if scene:
                        for extra, record, stamp in view.convert(topic, message):
                            writer.write_record(extra, record, stamp)
                elapsed = time.perf_counter() - start
            return elapsed / len(items) * 1e6

        return {
            "record_scene_us_per_msg": min(us_per_message(True) for _ in range(2)),
            "record_us_per_msg": min(us_per_message(False) for _ in range(2)),
        }


#: The benchmark study: this many simulated cases (sim.toml, one seed each) of this many seconds.
STUDY_CASES = 6
STUDY_CASE_SECONDS = 120.0


def study_figures(cases: int, seconds: float) -> dict[str, float]:
    """``study_cases_per_s`` of ``augbot study`` on 2 local workers, beside the same cases on
    1 (each into an empty folder, so nothing comes from the cache; pools started inside)."""
    from augbot.study import LocalEngine, load_study, run_study  # noqa: PLC0415

    config = Path(__file__).resolve().parents[2] / "configs" / "sim.toml"
    seeds = ", ".join(str(k) for k in range(1, cases + 1))
    text = (f'name = "bench"\n[[scenarios]]\nname = "square"\nconfig = "{config}"\n'
            f"seeds = [{seeds}]\nduration_s = {seconds}\n")  # fmt: skip
    with tempfile.TemporaryDirectory() as name, quiet():
        folder = Path(name)
        (folder / "bench.toml").write_text(text, encoding="utf-8")
        study = load_study(folder / "bench.toml")
        rates = {}
        for workers in (1, 2):
            run = run_study(study, folder / f"out{workers}", LocalEngine(workers))
            if run.count("computed") != cases:
                failed = next((o.error for o in run.outcomes if o.error), "")
                raise RuntimeError(f"the benchmark study did not run every case: {failed}")
            rates[workers] = cases / run.seconds
    return {"study_cases_per_s": rates[2], "study_baseline_1_worker_cases_per_s": rates[1]}


SURVEY_LAPS = 5


def survey_figures(laps: int) -> dict[str, float | None]:
    """``survey_s``: ``augbot survey`` of a ``laps``-lap ``sim_room.toml`` run (range noise
    σ = 0.1 m, the frame by its control points), beside ``survey_laps_s``, the run's own
    duration: a survey must take less time than the laps it surveys."""
    from augbot import runtime  # noqa: PLC0415
    from augbot.analysis.evaluation import load  # noqa: PLC0415
    from augbot.analysis.survey import survey  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415

    room = Path(__file__).resolve().parents[2] / "configs" / "sim_room.toml"
    config = load_config([room], ["sim.uwb.noise_std=0.1", f"sim.laps={laps}"])
    with tempfile.TemporaryDirectory() as name, quiet():
        path = Path(name) / "laps.mcap"
        run = runtime.Options(
            mode="sim", record_sensors=path, speed=math.inf, seed=1, progress=False
        )
        code = asyncio.run(runtime.run(config, run))
        if code != 0:
            raise RuntimeError(f"the survey benchmark's run failed (exit {code})")
        start = time.perf_counter()
        data = load(path)
        assert data.config is not None
        survey(data, data.config, frame="control_points")
        seconds = time.perf_counter() - start
        span = data_span_s(data)
    return {"survey_s": seconds, "survey_laps_s": span}


def data_span_s(data: Any) -> float:
    """Seconds from a recording's first UWB frame to its last."""
    stamps: list[int] = [f.stamp_ns for frames in data.frames.values() for f in frames]
    return (max(stamps) - min(stamps)) / 1e9
