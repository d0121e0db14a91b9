"""What a user can type: bad values, Ctrl-C, a closed stdout, an empty recording, the log level
in either place. Each is one line on stderr and an exit code, never a Python traceback."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from augbot.cli import main
from augbot.recording import RecordingWriter
from tests.conftest import augbot_process

TRACEBACK = ("Traceback", "Exception ignored")


def run(*args: str, environment: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    saved = dict(os.environ)
    os.environ.update(environment or {})
    try:
        process = augbot_process(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    out, err = process.communicate(timeout=120)
    return subprocess.CompletedProcess(args, process.returncode, out, err)


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("short") / "short.mcap"
    assert main(["run", "--mode", "sim", "--duration", "20", "--speed", "max", "--seed", "1",
                 "--record", str(path), "--no-progress"]) == 0  # fmt: skip
    return path


@pytest.fixture
def header_only(tmp_path: Path) -> Path:
    path = tmp_path / "empty.mcap"
    RecordingWriter(path).close()  # a run stopped before its first message
    return path


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["run", "--mode", "sim", "--seed", "-5"], "--seed"),
        (["run", "--mode", "sim", "--seed", "x"], "--seed"),
        (["run", "--mode", "sim", "--duration", "-1"], "--duration"),
        (["run", "--mode", "sim", "--speed", "fast"], "--speed"),
        (["run", "--mode", "sim", "--set", "sim.laps=-3"], "sim.laps"),
        (["run", "--mode", "sim", "--set", "nonsense"], "nonsense"),
        (["replay", "missing.mcap"], "missing.mcap"),
        (["eval", "missing.mcap", "--json"], "missing.mcap"),
        (["import-csv", "missing.toml", "--out", "x.mcap"], "missing.toml"),
        (["bench", "--frobnicate"], "--frobnicate"),
    ],
)
def test_a_bad_value_is_one_line_naming_it_and_exit_2(
    args: list[str], named: str, tmp_path: Path
) -> None:
    result = run(*args, "--no-progress") if args[0] in ("run", "replay") else run(*args)
    assert result.returncode == 2, result.stderr
    assert not any(t in result.stderr for t in TRACEBACK), result.stderr
    assert named in result.stderr


def test_a_bad_log_level_in_the_environment_is_a_usage_error() -> None:
    result = run("info", "missing.mcap", environment={"AUGBOT_LOG_LEVEL": "verbose"})
    assert result.returncode == 2
    assert "AUGBOT_LOG_LEVEL='verbose'" in result.stderr
    assert not any(t in result.stderr for t in TRACEBACK), result.stderr


@pytest.mark.parametrize(
    "command",
    [["eval"], ["report", "--out", "OUT"], ["calibrate"], ["info"], ["export", "--csv", "OUT"]],
)
def test_ctrl_c_while_reading_exits_130_quietly(command: list[str], tmp_path: Path) -> None:
    """The recording is a FIFO nobody writes: the command is surely still reading it."""
    fifo = tmp_path / "slow.mcap"
    os.mkfifo(fifo)
    args = [str(tmp_path / "out") if a == "OUT" else a for a in command[1:]]
    # faulthandler: a command that does not stop is made to print where it is (below)
    process = augbot_process(command[0], str(fifo), *args, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE,
                             extra_env={"PYTHONFAULTHANDLER": "1"})  # fmt: skip
    writer = None
    for _ in range(1200):  # until the command has opened the recording (60 s at most)
        try:
            writer = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)  # ENXIO while nobody reads
            break
        except OSError:
            assert process.poll() is None, process.communicate()
            time.sleep(0.05)
    assert writer is not None, "the command never opened the recording"
    try:
        process.send_signal(signal.SIGINT)  # it is reading: blocked on the FIFO
        try:
            _, err = process.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            process.send_signal(signal.SIGABRT)  # every thread's stack, on its stderr
            _, err = process.communicate(timeout=30)
            pytest.fail(f"still running 30 s after Ctrl-C; where it was:\n{err[-4000:]}")
    finally:
        os.close(writer)
    assert process.returncode == 130
    assert not any(t in err for t in TRACEBACK), err


def test_ctrl_c_in_bench_exits_130_quietly() -> None:
    process = augbot_process("bench", "--quick", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert process.stderr is not None
    for line in process.stderr:  # the progress line says it has started measuring
        if "bench [1/" in line:
            break
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130
    assert not any(t in err for t in TRACEBACK), err


@pytest.mark.parametrize("command", [["eval"], ["eval", "--json"], ["info"]])
def test_a_closed_stdout_is_quiet(command: list[str], short: Path) -> None:
    """`augbot eval x.mcap | head`: the reader went away; no traceback, exit 141."""
    process = augbot_process(command[0], str(short), *command[1:], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE)  # fmt: skip
    assert process.stdout is not None
    process.stdout.close()
    _, err = process.communicate(timeout=120)
    assert process.returncode == 141
    assert not any(t in err for t in TRACEBACK), err


@pytest.mark.parametrize(
    ("command", "said"),
    [
        (["replay"], "nothing to replay"),
        (["replay", "--record", "OUT"], "nothing to replay"),
        (["export", "--csv", "OUT"], "nothing to export"),
        (["eval"], "holds no messages"),
        (["report", "--out", "OUT"], "holds no messages"),
    ],
)
def test_a_header_only_recording_is_exit_2_with_the_reason(
    command: list[str], said: str, header_only: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: replay and export did nothing with exit 0; eval advised passing --config."""
    out = header_only.parent / "out"
    args = [str(out) if a == "OUT" else a for a in command[1:]]
    assert main([command[0], str(header_only), *args]) == 2
    err = capsys.readouterr().err
    assert said in err
    assert "--config" not in err
    assert not (out.exists() and any(out.iterdir()) if out.is_dir() else out.exists())


def test_eval_of_sensors_only_says_to_replay_first(
    short: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sensors = tmp_path / "sensors.mcap"
    assert main(["replay", str(short), "--record-sensors", str(sensors), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["eval", str(sensors)]) == 2
    err = capsys.readouterr().err
    assert "no /estimate/* topic" in err and "augbot replay" in err


@pytest.mark.parametrize("where", ["before", "after"])
def test_the_log_level_goes_before_or_after_the_command(
    where: str, short: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Before: `augbot replay --log-level debug` was refused. Debug shows what each part did in
    each second; info does not."""
    args = ["replay", str(short), "--no-progress"]
    args = ["--log-level", "debug", *args] if where == "before" else [*args, "--log-level", "debug"]
    with caplog.at_level(logging.DEBUG, logger="augbot"):
        assert main(args) == 0
    debug = [r.getMessage() for r in caplog.records if r.levelno == logging.DEBUG]
    seconds = [m for m in debug if "in the last second" in m]
    ekf = [m for m in seconds if m.startswith("estimator:ekf ")]
    assert len(ekf) >= 15  # a 20 s recording: one line a second
    assert "estimates 10" in ekf[5] and "last tag0 (" in ekf[5]
    assert any(m.startswith("source:replay") for m in seconds)


def test_info_level_has_no_per_second_lines(short: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.DEBUG, logger="augbot"):
        assert main(["--log-level", "info", "replay", str(short), "--no-progress"]) == 0
    assert not [r for r in caplog.records if "in the last second" in r.getMessage()]
