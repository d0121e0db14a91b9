"""End to end through the command line: sim → record → replay → eval, stops and failures."""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from augbot import runtime, topics
from augbot.cli import main
from augbot.config import Config
from augbot.estimators import ESTIMATORS, Estimator
from augbot.messages import Estimate, Message
from augbot.recording import RecordingReader
from tests.conftest import CONFIGS, augbot_process, only_estimators


def estimates(path: Path, estimator: str | None = None) -> list[Estimate]:
    """One estimator's estimates in recorded order; or every estimator's, grouped by estimator.

    Each estimator's sequence is fixed by its inputs; how the estimators' outputs interleave in a
    recording depends on task scheduling, which differs between a live run and a replay.
    """
    found: dict[str, list[Estimate]] = {}
    for item in RecordingReader(path).messages():
        if item.topic.startswith("/estimate/"):
            found.setdefault(item.message.estimator, []).append(item.message)
    if estimator is not None:
        return found.get(estimator, [])
    return [e for name in sorted(found) for e in found[name]]


@pytest.fixture(scope="module")
def minute(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sim") / "a.mcap"
    code = main(
        ["run", "--mode", "sim", "--duration", "60", "--speed", "max", "--seed", "1",
         "--record", str(path), "--no-progress"]
    )  # fmt: skip
    assert code == 0
    return path


def test_help_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for command in ("run", "replay", "eval", "bench"):
        assert f"    {command}" in out
    assert main([]) == 2
    assert main(["run", "--help"]) == 0
    assert "--speed X|max" in capsys.readouterr().out


def test_sim_run_records_every_topic(minute: Path) -> None:
    counts = RecordingReader(minute).topic_counts()
    assert counts["/uwb"] == 600
    assert counts["/imu"] == 3000
    assert counts["/ground_truth"] == 3001
    assert counts["/sync_point"] >= 4
    assert counts["/anchor_config"] == 1
    assert counts["/estimate/least_squares"] == 600
    with minute.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.chunk_indexes


def test_info_lists_the_estimators_that_ran(
    minute: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: the dead reckonings the square's run configured for itself were left out, and a
    rigid_body without a body would have been listed."""
    assert main(["info", str(minute), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    ran = {t.removeprefix("/estimate/") for t in summary["topics"] if t.startswith("/estimate/")}
    assert set(summary["config"]["estimators"]) == ran
    assert "dead_reckoning" in ran and "rigid_body" not in ran
    assert summary["config"]["body"] is None


def test_replay_at_max_speed_reproduces_every_estimate(minute: Path, tmp_path: Path) -> None:
    out = tmp_path / "b.mcap"
    assert (
        main(["replay", str(minute), "--speed", "max", "--record", str(out), "--no-progress"]) == 0
    )
    live, again = estimates(minute), estimates(out)
    assert len(estimates(minute, "least_squares")) == 600
    assert {e.estimator for e in live} == set(ESTIMATORS) - {"rigid_body"}  # no body
    assert again == live  # every estimator, value for value, stamp for stamp
    counts = RecordingReader(out).topic_counts()
    assert counts["/uwb"] == 600 and counts["/ground_truth"] == 3001


def test_replay_paced_reproduces_every_estimate(tmp_path: Path) -> None:
    short = tmp_path / "short.mcap"
    out = tmp_path / "paced.mcap"
    assert main(["run", "--mode", "sim", "--duration", "2", "--speed", "max", "--seed", "4",
                 "--record", str(short)]) == 0  # fmt: skip
    assert main(["replay", str(short), "--speed", "5", "--record", str(out)]) == 0
    assert estimates(out) == estimates(short)
    assert len(estimates(short, "least_squares")) == 20


def test_replay_with_another_config_recomputes(minute: Path, tmp_path: Path) -> None:
    out = tmp_path / "off.mcap"
    code = main(["replay", str(minute), "--set", "estimators.least_squares.enabled=false",
                 "--record", str(out)])  # fmt: skip
    assert code == 0
    assert estimates(out, "least_squares") == []
    assert estimates(out, "ekf") == estimates(minute, "ekf")


def test_replay_uses_the_recordings_own_config(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Before: replay took the built-in sim.toml, and a sim_room.toml recording's EKF and reset
    dead reckoning came out different, without a word."""
    room = tmp_path / "room.mcap"
    assert main(["run", "--mode", "sim", "--config", str(CONFIGS / "sim_room.toml"),
                 "--duration", "30", "--speed", "max", "--record", str(room),
                 "--no-progress"]) == 0  # fmt: skip
    again = tmp_path / "again.mcap"
    assert main(["replay", str(room), "--record", str(again), "--no-progress"]) == 0
    assert "config from " + str(room) + "'s stored config" in caplog.text
    live = estimates(room)
    assert {e.estimator for e in live} == {e.estimator for e in estimates(again)}
    assert estimates(again) == live  # every /estimate/* message identical, smoother included
    defaults = tmp_path / "defaults.mcap"
    assert main(["replay", str(room), "--no-stored-config", "--record", str(defaults),
                 "--no-progress"]) == 0  # fmt: skip
    assert estimates(defaults, "dead_reckoning_sp") != estimates(room, "dead_reckoning_sp")


def test_eval_json_shape(minute: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", str(minute), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"reference", "crlb_rmse_m", "crlb_noise", "estimators", "refused",
                           "heading_deg", "motion_models"}  # fmt: skip
    assert result["reference"] == "ground_truth"
    # the AlphaBot2 by default: the multiple-model EKF finds it a differential-drive platform
    assert set(result["motion_models"]) == {"ekf", "ekf_smoothed"}
    assert result["motion_models"]["ekf"]["differential_drive"] > 0.9
    # the estimators that give a heading are scored on it too, in degrees
    assert set(result["heading_deg"]) == {"ekf", "ekf_smoothed", "dead_reckoning",
                                          "dead_reckoning_sp", "dead_reckoning_acc"}  # fmt: skip
    ekf = result["heading_deg"]["ekf"]
    assert set(ekf) == {"n", "rmse_deg", "median_deg", "mean_deg", "p95_deg", "max_deg"}
    # a heading once the differential-drive model is 90% probable: after the first seconds
    assert 0.9 * 600 <= ekf["n"] <= 600 and 0.0 < ekf["rmse_deg"] < 10.0
    assert 0.3 < result["crlb_rmse_m"] < 0.7
    assert result["crlb_noise"] == "sim.uwb.noise_std"  # a simulation knows its true noise
    # every UWB frame of the minute is accounted for; least squares answered each one
    assert result["refused"]["least_squares"] == {"frames_in": 600, "frames_without_estimate": 0}
    assert result["refused"]["ekf"]["frames_in"] == 600
    stats = result["estimators"]["least_squares"]
    assert set(stats) == {"n", "rmse_m", "median_m", "mean_m", "p95_m", "max_m"}
    assert stats["median_m"] <= stats["p95_m"]
    assert stats["n"] == 600
    assert 0.1 < stats["rmse_m"] < 1.0  # 0.5 m range noise
    assert stats["mean_m"] <= stats["rmse_m"] <= stats["max_m"]
    assert stats["p95_m"] <= stats["max_m"]
    assert main(["eval", str(minute)]) == 0
    assert "least_squares" in capsys.readouterr().out


def test_an_estimator_that_refuses_most_frames_says_so_once_and_eval_counts_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "picky.mcap"
    with caplog.at_level(logging.WARNING):
        assert main(["run", "--mode", "sim", "--duration", "60", "--speed", "max", "--seed", "1",
                     "--set", "sim.uwb.firmware_estimate=false", "--record", str(path),
                     *only_estimators("decawave", "least_squares"),
                     "--no-progress"]) == 0  # fmt: skip
    warnings = [r.getMessage() for r in caplog.records if "gave no estimate" in r.getMessage()]
    assert len(warnings) == 1, warnings
    assert warnings[0].startswith("estimator:decawave: ")
    assert "{'no_firmware_estimate': 200}" in warnings[0]  # judged after 200 frames
    capsys.readouterr()
    assert main(["eval", str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    refused = result["refused"]["decawave"]
    published = result["estimators"].get("decawave", {}).get("n", 0)
    assert refused["frames_in"] == 600
    assert published == 0
    assert refused["frames_without_estimate"] == refused["no_firmware_estimate"] == 600
    assert main(["eval", str(path)]) == 0
    assert (
        f"decawave: no estimate for {600 - published} of 600 UWB frames" in capsys.readouterr().out
    )


def test_eval_with_zero_noise_is_exact(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "clean.mcap"
    assert main(["run", "--mode", "sim", "--duration", "60", "--speed", "max", "--seed", "1",
                 "--set", "sim.uwb.noise_std=0", *only_estimators("least_squares"),
                 "--record", str(path)]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["eval", str(path), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)["estimators"]["least_squares"]
    assert stats["n"] == 600
    assert stats["rmse_m"] < 0.01


def test_eval_and_replay_of_a_missing_or_foreign_file_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", str(tmp_path / "none.mcap")]) == 2
    assert "none.mcap" in capsys.readouterr().err
    text = tmp_path / "x.mcap"
    text.write_text("not mcap")
    assert main(["replay", str(text)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_robot_mode_off_the_robot_says_what_is_missing(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--mode", "robot", "--duration", "1"]) == 1
    err = capsys.readouterr().err
    assert "no GPIO here" in err
    assert "--set drive.enabled=false" in err


class Exploding(Estimator):
    """An estimator that fails on its 50th input."""

    name = "exploding"

    def __init__(self) -> None:
        self.seen = 0
        self.rejected = Counter()

    def update(self, message: Message) -> list[Estimate]:
        self.seen += 1
        if self.seen == 50:
            raise ZeroDivisionError("the 50th message")
        return []


def test_a_failing_task_is_named_and_the_recording_still_closes(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    record = tmp_path / "fail.mcap"
    options = runtime.Options(mode="sim", record=record, speed=float("inf"), progress=False)
    graph = runtime.build_graph(Config(), options)
    estimator = Exploding()
    sub = graph.subscribe(
        "/uwb", "/imu", maxsize=16, policy=runtime.Overflow.BLOCK, name="estimator:exploding"
    )
    pub = graph.publisher(topics.estimate_topic("exploding"), name="estimator:exploding")

    async def fragile_node() -> None:
        """A node that fails (run_estimator would restart an estimator that raises: a node
        itself failing is what the supervisor must name)."""
        with sub, pub:
            while batch := await sub.next_batch():
                for _, message in batch:
                    estimator.update(message)

    graph.nodes.append(runtime.Node("estimator:exploding", runtime.Role.ESTIMATOR, fragile_node))
    code = asyncio.run(runtime.Supervisor(graph).run())
    assert code == 1
    assert "task 'estimator:exploding' failed: ZeroDivisionError: the 50th message" in caplog.text
    with record.open("rb") as stream:
        assert make_reader(stream).get_summary() is not None
    assert RecordingReader(record).topic_counts()["/imu"] > 0


def test_sigterm_during_a_recorded_run_exits_0_with_an_indexed_file(tmp_path: Path) -> None:
    record = tmp_path / "term.mcap"
    process = augbot_process(
        *("run", "--mode", "sim", "--speed", "20", "--record", str(record)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        for _ in range(600):  # until it has started recording (30 s at most)
            if record.exists() and record.stat().st_size > 0:
                break
            assert process.poll() is None, process.communicate()
            time.sleep(0.05)
        else:
            raise AssertionError(f"{record} was not started within 30 s")
        time.sleep(0.5)  # let it record for a while
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 0, err
    assert "stopping (SIGTERM)" in err
    with record.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.chunk_indexes
    counts = Counter(item.topic for item in RecordingReader(record).messages())
    assert counts["/uwb"] > 0
    assert counts["/estimate/least_squares"] == counts["/uwb"]  # estimators drained
    assert not RecordingReader(record).truncated


@pytest.mark.timeout(300)  # a minute alone; twice that beside the rest of the suite on 2 cores
def test_bench_reports_every_figure_beside_its_baseline(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--json", "--quick"]) == 0
    figures: dict[str, Any] = json.loads(capsys.readouterr().out)
    assert set(figures) == {
        "bus_msgs_per_s", "bus_baseline_asyncio_queue_msgs_per_s",
        "bus_baseline_batched_msgs_per_s",
        "sim_x_realtime", "sim_baseline_world_only_x_realtime", "sim_one_core_x_realtime",
        "ls_solver_compiled", "ls_solve_us_p50", "ls_baseline_python_solve_us_p50",
        "ls_baseline_us_p50", "ls_baseline_tuned_us_p50",
        "ls_update_us_p50", "ls_baseline_tuned_update_us_p50",
        "ekf_kernel_compiled", "ekf_update_us_p50", "ekf_baseline_python_update_us_p50",
        "ekf_dd_update_us_p50", "ekf_baseline_python_dd_update_us_p50", "ekf3d_update_us_p50",
        "rigid_body_update_us_p50", "multitag_epochs_per_s",
        "replay_x_realtime", "replay_baseline_read_only_x_realtime", "replay_many_x_realtime",
        "replay_one_core_x_realtime", "replay_many_baseline_parallel_x",
        "record_scene_us_per_msg", "record_us_per_msg",
        "uwb_line_to_estimate_ms_p99", "uwb_baseline_parse_and_solve_ms_p99",
        "mqtt_latency_ms_p99", "mqtt_baseline_unbatched_latency_ms_p99", "mqtt_msgs_per_s",
        "mqtt_baseline_sequential_qos1_msgs_per_s",
        "robot_cpu_pct", "robot_rss_mb", "robot_cpu_pct_no_sinks", "robot_rss_mb_no_sinks",
        "viz_cpu_pct", "survey_s", "survey_laps_s",
        "study_cases_per_s", "study_baseline_1_worker_cases_per_s",
    }  # fmt: skip
    assert all(isinstance(v, float) and v > 0 for v in figures.values())  # mosquitto is installed
    assert figures["ekf_kernel_compiled"] == 1.0  # the development install builds it
    assert figures["ls_solver_compiled"] == 1.0


def test_epochs_without_a_fix_are_counted_on_diagnostics(tmp_path: Path) -> None:
    config = tmp_path / "two_anchors.toml"
    config.write_text(
        '[[anchors]]\nid = "A0"\nposition = [-1.0, 2.0, 2.0]\n'
        '[[anchors]]\nid = "A1"\nposition = [2.0, -6.0, 2.0]\n'
    )
    record = tmp_path / "two.mcap"
    assert main(["run", "--mode", "sim", "--config", str(config), "--duration", "30",
                 "--speed", "max", "--record", str(record)]) == 0  # fmt: skip
    items = list(RecordingReader(record).messages())
    assert not [i for i in items if i.topic in {"/estimate/least_squares", "/estimate/ekf"}]
    final = [
        i.message
        for i in items
        if i.topic == "/diagnostics" and i.message.component == "estimator:least_squares"
    ][-1]
    assert {c.name: c.value for c in final.counters} == {
        "too_few_ranges": 300,
        "frames_in": 300,
        "frames_without_estimate": 300,
    }


def test_record_onto_an_existing_file_is_refused_unless_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: `--record` onto an existing recording replaced it silently (823 KB -> 39 KB)."""
    path = tmp_path / "keep.mcap"
    argv = ["run", "--mode", "sim", "--duration", "2", "--speed", "max", "--no-progress"]
    assert main([*argv, "--record", str(path)]) == 0
    before = path.read_bytes()
    capsys.readouterr()
    assert main([*argv, "--seed", "9", "--record", str(path)]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--overwrite" in err
    assert path.read_bytes() == before  # untouched
    # a rotated part of that name counts too
    (tmp_path / "keep-0001.mcap").write_bytes(before)
    path.unlink()
    assert main([*argv, "--record", str(path)]) == 2
    assert main([*argv, "--seed", "9", "--record", str(path), "--overwrite"]) == 0
    assert path.read_bytes() != before
    replayed = tmp_path / "replayed.mcap"
    assert main(["replay", str(path), "--record", str(replayed), "--no-progress"]) == 0
    assert main(["replay", str(path), "--record", str(replayed), "--no-progress"]) == 2


def test_the_process_exits_past_a_live_view_still_stopping(tmp_path: Path) -> None:
    """A live view whose client stopped reading is still stopping (in the SDK's native code)
    when the run ends; returning into Python after shutdown began aborted the process (SIGABRT,
    "FATAL: exception not rethrown", seen in CI). The command line ends the process first."""
    record = tmp_path / "a.mcap"
    assert main(["run", "--mode", "sim", "--duration", "2", "--speed", "max", "--record",
                 str(record), "--no-progress"]) == 0  # fmt: skip
    script = (
        "import atexit, sys, threading, time\n"
        "atexit.register(lambda: print('finalised', flush=True))\n"
        "threading.Thread(target=time.sleep, args=(600,), name='viz-stop', daemon=True).start()\n"
        "from augbot.cli import main\n"
        f"sys.argv = ['augbot', 'info', {str(record)!r}]\n"
        "sys.exit(main())\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "a.mcap" in done.stdout and "finalised" not in done.stdout
