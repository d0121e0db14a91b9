"""``augbot bench``: performance figures, each measured next to its baseline in the same run.

Each figure is a plain JSON key. Baselines are named ``*_baseline_*`` and measured by the same
harness on the same machine at the same time, so a figure and its baseline share the noise. The
figures live by subject: :mod:`.estimators`, :mod:`.bus`, :mod:`.runs`, :mod:`.serial`,
:mod:`.mqtt`, :mod:`.robot`; :mod:`.broker` is the Mosquitto launcher the tests use too.
"""

from __future__ import annotations

from augbot.bench import bus, estimators, mqtt, robot, runs, serial
from augbot.bench.harness import best_of


def run_benchmarks(*, quick: bool = False) -> dict[str, float | None]:
    """Every figure, in a stable key order; ``quick`` shrinks every workload (a smoke test)."""
    scale = 0.05 if quick else 1.0
    frames = estimators.uwb_frames(max(int(2000 * scale), 50))
    sim_s = runs.SIM_SECONDS * scale
    messages = int(bus.BUS_MESSAGES * scale)
    return {
        "ls_solve_us_p50": estimators.ls_solve_us(frames),
        "ls_baseline_us_p50": estimators.ls_baseline_us(frames[:500]),
        "ekf_update_us_p50": estimators.ekf_update_us(frames),
        "ekf3d_update_us_p50": estimators.ekf3d_update_us(max(int(2000 * scale), 50)),
        "multitag_epochs_per_s": estimators.multitag_epochs_per_s(1000, 20 if not quick else 2),
        "bus_msgs_per_s": best_of(3, lambda: bus.bus_fanout(messages)),
        "bus_baseline_asyncio_queue_msgs_per_s": best_of(3, lambda: bus.queue_fanout(messages)),
        "sim_x_realtime": max(runs.sim_x_realtime(sim_s) for _ in range(2)),
        "sim_baseline_world_only_x_realtime": max(runs.world_x_realtime(sim_s) for _ in range(2)),
        **runs.replay_figures(runs.REPLAY_SECONDS * scale),
        **serial.latency_figures(max(int(serial.LATENCY_LINES * scale), 20)),
        **mqtt.mqtt_figures(
            max(int(mqtt.MQTT_MESSAGES * scale), 200),
            max(int(mqtt.MQTT_LATENCY_SAMPLES * scale), 20),
        ),
        **robot.robot_figures(robot.ROBOT_SECONDS * scale),
    }
