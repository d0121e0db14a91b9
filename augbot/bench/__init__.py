"""``augbot bench``: performance figures, each measured next to its baseline in the same run.

Each figure is a plain JSON key. Baselines are named ``*_baseline_*`` and measured by the same
harness on the same machine at the same time, so a figure and its baseline share the noise. The
figures live by subject: :mod:`.estimators`, :mod:`.bus`, :mod:`.runs`, :mod:`.serial`,
:mod:`.mqtt`, :mod:`.robot`; :mod:`.broker` is the Mosquitto launcher the tests use too.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, NamedTuple

from augbot.bench import bus, estimators, mqtt, robot, runs, serial
from augbot.bench.harness import best_of

Figures = dict[str, float | None]


class Step(NamedTuple):
    """One measurement: what it is called while it runs, and the figures it returns."""

    name: str
    measure: Callable[[], Figures]


#: Each figure beside the figure it is compared with (its baseline, or a sibling in the run).
BASELINES: dict[str, str] = {
    "ls_solve_us_p50": "ls_baseline_tuned_us_p50",
    "ls_update_us_p50": "ls_baseline_tuned_update_us_p50",
    "ekf_update_us_p50": "ekf_baseline_python_update_us_p50",
    "ekf_dd_update_us_p50": "ekf_baseline_python_dd_update_us_p50",
    "ekf3d_update_us_p50": "ekf_update_us_p50",
    "rigid_body_update_us_p50": "ekf_update_us_p50",
    "bus_msgs_per_s": "bus_baseline_batched_msgs_per_s",
    "sim_x_realtime": "sim_baseline_world_only_x_realtime",
    "replay_x_realtime": "replay_baseline_read_only_x_realtime",
    "replay_many_x_realtime": "replay_x_realtime",
    "replay_one_core_x_realtime": "replay_x_realtime",
    "sim_one_core_x_realtime": "sim_x_realtime",
    "record_scene_us_per_msg": "record_us_per_msg",
    "uwb_line_to_estimate_ms_p99": "uwb_baseline_parse_and_solve_ms_p99",
    "mqtt_latency_ms_p99": "mqtt_baseline_unbatched_latency_ms_p99",
    "mqtt_msgs_per_s": "mqtt_baseline_sequential_qos1_msgs_per_s",
    "robot_cpu_pct": "robot_cpu_pct_no_sinks",
    "robot_rss_mb": "robot_rss_mb_no_sinks",
    "viz_cpu_pct": "robot_cpu_pct",
    "survey_s": "survey_laps_s",
    "study_cases_per_s": "study_baseline_1_worker_cases_per_s",
}


def steps(*, quick: bool = False) -> list[Step]:
    """Every measurement, in the order they run; ``quick`` shrinks every workload."""
    scale = 0.05 if quick else 1.0
    frames: list[Any] = []

    def with_frames(measure: Callable[[list[Any]], Figures]) -> Callable[[], Figures]:
        def run() -> Figures:
            if not frames:
                frames.extend(estimators.uwb_frames(max(int(2000 * scale), 50)))
            return measure(frames)

        return run

    sim_s = runs.SIM_SECONDS * scale
    messages = int(bus.BUS_MESSAGES * scale)
    return [
        Step("least squares", with_frames(lambda f: {
            "ls_solver_compiled": estimators.ls_solver_compiled(),
            "ls_solve_us_p50": estimators.ls_solve_us(f),
            "ls_baseline_python_solve_us_p50": estimators.ls_solve_us(f, python=True),
            "ls_baseline_us_p50": estimators.ls_baseline_us(f[:500]),
            "ls_baseline_tuned_us_p50": estimators.ls_baseline_tuned_us(f[:500]),
            "ls_update_us_p50": estimators.ls_update_us(f),
            "ls_baseline_tuned_update_us_p50": estimators.ls_baseline_tuned_update_us(f[:500])})),
        Step("EKF", with_frames(lambda f: {
            "ekf_kernel_compiled": estimators.ekf_kernel_compiled(),
            "ekf_update_us_p50": estimators.ekf_update_us(f),
            "ekf_baseline_python_update_us_p50": estimators.ekf_update_us(f, kernel="python"),
            "ekf_dd_update_us_p50": estimators.ekf_update_us(f, "differential_drive"),
            "ekf_baseline_python_dd_update_us_p50":
                estimators.ekf_update_us(f, "differential_drive", kernel="python"),
            "ekf3d_update_us_p50": estimators.ekf3d_update_us(max(int(2000 * scale), 50)),
            "rigid_body_update_us_p50":
                estimators.rigid_body_update_us(max(int(2000 * scale), 50))})),
        Step("1,000 tags", lambda: {"multitag_epochs_per_s":
             estimators.multitag_epochs_per_s(1000, 20 if not quick else 2)}),
        Step("bus", lambda: {
            "bus_msgs_per_s": best_of(3, lambda: bus.bus_fanout(messages)),
            "bus_baseline_asyncio_queue_msgs_per_s":
                best_of(3, lambda: bus.queue_fanout(messages)),
            "bus_baseline_batched_msgs_per_s":
                best_of(3, lambda: bus.queue_fanout(messages, batched=True))}),
        Step("simulation", lambda: {
            "sim_x_realtime": max(runs.sim_x_realtime(sim_s) for _ in range(2)),
            "sim_one_core_x_realtime":
                max(runs.sim_x_realtime(sim_s, one_core=True) for _ in range(2)),
            "sim_baseline_world_only_x_realtime":
                max(runs.world_x_realtime(sim_s) for _ in range(2))}),
        # quick: 20 s of recording (each replay runs every part, the smoother's lags included)
        Step("replay", lambda: dict(runs.replay_figures(
            runs.REPLAY_SECONDS * scale if not quick else 20.0,
            loops=runs.PARALLEL_LOOPS if not quick else runs.PARALLEL_LOOPS // 4))),
        Step("recorder and scene", lambda: dict(runs.scene_figures(max(sim_s, 30.0)))),
        Step("serial latency", lambda: dict(
            serial.latency_figures(max(int(serial.LATENCY_LINES * scale), 20)))),
        Step("MQTT", lambda: mqtt.mqtt_figures(
            max(int(mqtt.MQTT_MESSAGES * scale), 200),
            max(int(mqtt.MQTT_LATENCY_SAMPLES * scale), 20))),
        Step("study, 1 and 2 workers", lambda: dict(runs.study_figures(
            runs.STUDY_CASES if not quick else 2,
            runs.STUDY_CASE_SECONDS if not quick else 6.0))),
        Step("survey", lambda: runs.survey_figures(1 if quick else runs.SURVEY_LAPS)),
        Step(f"robot mode, 3 x {robot.ROBOT_SECONDS * scale:.0f} s",
             lambda: robot.robot_figures(robot.ROBOT_SECONDS * scale)),
    ]  # fmt: skip


def run_benchmarks(
    *, quick: bool = False, progress: Callable[[int, int, str, float | None], None] | None = None
) -> Figures:
    """Every figure, in a stable key order. ``progress(k, n, name, seconds)`` is told before
    each step (``seconds`` None) and after it (how long it took)."""
    figures: Figures = {}
    plan = steps(quick=quick)
    for k, step in enumerate(plan, 1):
        if progress is not None:
            progress(k, len(plan), step.name, None)
        start = time.perf_counter()
        figures.update(step.measure())
        if progress is not None:
            progress(k, len(plan), step.name, time.perf_counter() - start)
    return figures


def table(figures: Figures) -> str:
    """Each figure, its baseline beside it and their ratio; the baselines are not repeated."""
    shown = {v for v in BASELINES.values()
             if "_baseline_" in v or v.endswith(("_no_sinks", "_laps_s"))
             or v == "record_us_per_msg"}  # fmt: skip
    rows = [f"{'figure':<34}{'value':>14}  {'compared with':<40}{'value':>14}{'ratio':>9}"]
    for key, value in figures.items():
        if key in shown:
            continue
        other = BASELINES.get(key)
        base = figures.get(other) if other else None
        ratio = f"{value / base:.3g}x" if value is not None and base else ""
        rows.append(f"{key:<34}{_value(value):>14}  {other or '':<40}"
                    f"{_value(base) if other else '':>14}{ratio:>9}")  # fmt: skip
    return "\n".join(rows)


def _value(value: float | None) -> str:
    return "n/a (no broker)" if value is None else f"{value:,.2f}"
