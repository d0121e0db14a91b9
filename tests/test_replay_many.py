"""``augbot replay A.mcap B.mcap ... --out-dir DIR``: side by side, one process per core, each
output the replay of that file alone; a file that fails is named and stops nothing."""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest

from augbot.cli import main
from augbot.core import once
from augbot.runtime import batch
from tests.conftest import REPO, augbot_process, estimates_by_topic


def sim(path: Path, seed: int, seconds: int = 8) -> Path:
    assert main(["run", "--mode", "sim", "--speed", "max", "--duration", str(seconds),
                 "--seed", str(seed), "--record", str(path), "--no-progress"]) == 0  # fmt: skip
    return path


def test_several_recordings_replay_side_by_side_each_as_alone(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sources = [sim(tmp_path / f"run{seed}.mcap", seed) for seed in (1, 2, 3)]
    alone = []
    for source in sources:
        out = tmp_path / f"alone_{source.name}"
        assert main(["replay", str(source), "--record", str(out), "--no-progress"]) == 0
        alone.append(out)
    folder = tmp_path / "many"
    folder.mkdir()
    with caplog.at_level(logging.INFO, logger="augbot"):
        code = main(["replay", *map(str, sources), "--out-dir", str(folder), "--workers", "2",
                     "--no-progress"])  # fmt: skip
    assert code == 0
    for source, out in zip(sources, alone, strict=True):
        replayed = estimates_by_topic(folder / source.name)
        assert replayed == estimates_by_topic(out)
        assert sum(map(len, replayed.values())) > 300
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("replay ")]
    assert [m.split(",")[0] for m in said if "files" in m] == [
        "replay 1/3 files", "replay 2/3 files", "replay 3/3 files"]  # fmt: skip
    assert said[-1].endswith(" done") and "100% of" in said[-1]


def test_a_failing_recording_is_named_and_the_others_replay(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    good = sim(tmp_path / "good.mcap", 5, seconds=4)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(good.read_bytes()[:8])  # the magic, then nothing
    folder = tmp_path / "out"
    folder.mkdir()
    with caplog.at_level(logging.INFO, logger="augbot"):
        code = main(["replay", str(good), str(broken), "--out-dir", str(folder),
                     "--no-progress"])  # fmt: skip
    assert code == 2
    assert estimates_by_topic(folder / "good.mcap")
    assert not (folder / "broken.mcap").exists()
    failed = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert any("broken.mcap" in m and "nothing to replay" in m for m in failed), failed


@pytest.mark.parametrize(("extra", "message"), [
    ([], "say where their replays go with --out-dir DIR"),
    (["--out-dir", "{tmp}", "--record", "{tmp}/x.mcap"], "--record replays one recording"),
    (["--out-dir", "{tmp}/nowhere"], "no such folder"),
    (["--out-dir", "{tmp}", "--workers", "0"], "--workers 0: at least 1"),
])  # fmt: skip
def test_replays_of_several_are_refused_when_they_cannot_go_anywhere(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    a = sim(tmp_path / "a.mcap", 1, seconds=1)
    b = sim(tmp_path / "b.mcap", 2, seconds=1)
    out = tmp_path / "o"
    out.mkdir()
    args = [x.replace("{tmp}", str(out)) for x in extra]
    assert main(["replay", str(a), str(b), *args, "--no-progress"]) == 2
    assert message in capsys.readouterr().err


def test_a_temporary_directory_too_long_for_the_forkserver_spawns_the_workers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The forkserver's socket lives in the temporary directory; past about 75 bytes of path
    (a deep CI or container TMPDIR) it cannot bind ("AF_UNIX path too long") and no worker
    starts. Then the workers are spawned instead, said once, and the replays run."""
    deep = tmp_path / ("d" * 40) / ("e" * 40)
    deep.mkdir(parents=True)
    monkeypatch.setattr(tempfile, "tempdir", str(deep))
    monkeypatch.setattr(once, "_said", set())
    sources = [sim(tmp_path / f"run{seed}.mcap", seed, seconds=4) for seed in (1, 2)]
    folder = tmp_path / "many"
    folder.mkdir()
    with caplog.at_level(logging.INFO, logger="augbot"):
        assert batch.pool_context().get_start_method() == "spawn"
        code = main(["replay", *map(str, sources), "--out-dir", str(folder), "--workers", "2",
                     "--no-progress"])  # fmt: skip
    assert code == 0
    assert all(estimates_by_topic(folder / source.name) for source in sources)
    said = [r.getMessage() for r in caplog.records if "too long" in r.getMessage()]
    assert len(said) == 1 and str(deep) in said[0]
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path.anchor) + "tmp")
    assert batch.pool_context().get_start_method() == "forkserver"


def test_what_a_worker_logs_reads_as_the_command_s_own_lines(tmp_path: Path) -> None:
    """Before: a worker had no handler, so Python's last resort printed its warnings bare (no
    level, no logger, no time): ``run1.mcap holds no config; replaying with ...``."""
    from augbot.bench.runs import _sim_recording  # noqa: PLC0415 - a recording with no config

    sources = [tmp_path / "run1.mcap", tmp_path / "run2.mcap"]
    for source in sources:
        _sim_recording(source, 2.0)
    folder = tmp_path / "out"
    folder.mkdir()
    process = augbot_process("replay", *map(str, sources), "--out-dir", str(folder),
                             "--workers", "2", "--no-progress",
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    _, err = process.communicate(timeout=120)
    assert process.returncode == 0, err
    said = [line for line in err.splitlines() if "holds no config" in line]
    assert len(said) == 2, err
    assert all(" WARNING augbot.runtime.batch: " in line for line in said), said


def worker_pid() -> int:
    return os.getpid()


def worker_stopping() -> bool:
    return batch._worker["stopping"]


def interruptible_work() -> str:
    with batch.interruptible():
        return "ran"


class CtrlCLoop(asyncio.SelectorEventLoop):
    """An event loop that Ctrl-C reaches while it is being made (``at = "making"``) or as it
    closes (``"closing"``)."""

    at = "making"

    def __init__(self) -> None:
        if self.at == "making":
            os.kill(os.getpid(), signal.SIGINT)
        super().__init__()

    def close(self) -> None:
        super().close()
        if self.at == "closing":  # closed, not yet out of its close
            os.kill(os.getpid(), signal.SIGINT)


@contextlib.contextmanager
def ctrl_c_in_the_loop(at: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[list[object]]:
    """Every event loop made meanwhile a :class:`CtrlCLoop`; what Python could only print as
    unraisable (an exception in a ``__del__``), collected."""
    unraisable: list[object] = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    monkeypatch.setattr(CtrlCLoop, "at", at)
    policy = asyncio.DefaultEventLoopPolicy()
    policy.new_event_loop = CtrlCLoop  # type: ignore[method-assign]
    asyncio.set_event_loop_policy(policy)
    try:
        yield unraisable
    finally:
        asyncio.set_event_loop_policy(None)


async def no_work() -> int:
    return 0


def test_ctrl_c_as_the_event_loop_is_made_stops_the_run_and_leaves_no_half_made_loop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Before (CI, a pool's worker): ``asyncio.run`` took the Ctrl-C as a KeyboardInterrupt in
    the loop's making, and the half-made loop printed a traceback when it was collected
    (``'_UnixSelectorEventLoop' object has no attribute '_thread_id'``), with a coroutine
    never awaited."""
    began = []

    async def work() -> int:
        began.append(True)
        return 0

    before = signal.getsignal(signal.SIGINT)
    with (
        ctrl_c_in_the_loop("making", monkeypatch) as unraisable,
        warnings.catch_warnings(record=True) as warned,
    ):
        warnings.simplefilter("always")
        with pytest.raises(KeyboardInterrupt):
            batch.run_stopping_on_ctrl_c(work)
        gc.collect()
    assert unraisable == []
    assert [str(w.message) for w in warned] == []
    assert began == []  # cancelled before it began
    assert signal.getsignal(signal.SIGINT) is before


def test_ctrl_c_as_the_event_loop_closes_is_a_stop_not_an_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The run has ended, the loop is closing: the Ctrl-C still stops (the caller keeps no output
    and starts no more), and is no RuntimeError of a closed loop raised inside its closing."""
    with ctrl_c_in_the_loop("closing", monkeypatch) as unraisable:
        with pytest.raises(KeyboardInterrupt):
            batch.run_stopping_on_ctrl_c(no_work)
        gc.collect()
    assert unraisable == []


def test_a_second_ctrl_c_lets_the_run_s_clean_up_finish() -> None:
    """Before: the second Ctrl-C was a KeyboardInterrupt in the middle of the run's clean-up
    (a recorder's last chunk, a partial output's removal)."""
    cleaned = []

    async def work() -> int:
        try:
            os.kill(os.getpid(), signal.SIGINT)
            await asyncio.sleep(60)
        finally:
            os.kill(os.getpid(), signal.SIGINT)  # impatient
            await asyncio.sleep(0.01)
            cleaned.append(True)
        return 0

    with pytest.raises(KeyboardInterrupt):
        batch.run_stopping_on_ctrl_c(work)
    assert cleaned == [True]

    async def answer() -> int:
        return 42

    assert batch.run_stopping_on_ctrl_c(answer) == 42  # and a run not stopped is a run


#: In a process of its own (its pool's forkserver and workers report to its stderr): a pool's
#: worker, idle between two jobs, takes a Ctrl-C, then is handed a job.
IDLE_CTRL_C = """
import os, signal, sys, time
from concurrent.futures import ProcessPoolExecutor
from augbot.runtime import batch
from tests.test_replay_many import interruptible_work, worker_pid, worker_stopping

context = batch.pool_context(("tests.test_replay_many",))
with ProcessPoolExecutor(1, mp_context=context, initializer=batch.pool_worker) as pool:
    pid = pool.submit(worker_pid).result(timeout=60)
    os.kill(pid, signal.SIGINT)  # the worker waits on its queue for the next job
    deadline = time.monotonic() + 60
    while not pool.submit(worker_stopping).result(timeout=60):
        assert time.monotonic() < deadline, "the worker never saw its Ctrl-C"
    refused = pool.submit(interruptible_work).exception(timeout=60)
    print(type(refused).__name__, pool.submit(worker_pid).result(timeout=60) == pid)
"""


def test_a_ctrl_c_between_two_jobs_stops_the_worker_s_next_job_and_nothing_else() -> None:
    """Before: the idle worker died of a KeyboardInterrupt inside multiprocessing's read of its
    queue, its traceback printed (and the pool broken; two workers share that queue, which a
    read cut short can leave mid-message for the other)."""
    done = subprocess.run([sys.executable, "-c", IDLE_CTRL_C], capture_output=True, text=True,
                          cwd=REPO, timeout=120, check=False)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["KeyboardInterrupt", "True"]  # refused, and still there
    assert "Traceback" not in done.stderr, done.stderr


@pytest.mark.parametrize(("stop", "code", "said_as"), [
    ("ctrl-c", 130, "Ctrl-C"),  # SIGINT to the process group, workers included
    ("sigterm", 143, "SIGTERM"),  # to the command alone, as systemd or a batch scheduler stops it
])  # fmt: skip
def test_ctrl_c_stops_the_replays_under_way_keeps_no_part_of_them_and_starts_no_more(
    tmp_path: Path, square_60s: Path, stop: str, code: int, said_as: str
) -> None:
    """Before: Ctrl-C went on to replay every file still waiting, and left each replay it cut
    short at its output's name, a whole-looking recording of part of the file; SIGTERM killed
    the command and left its workers running for good."""
    sources = copies(tmp_path, 4, square_60s)
    folder = tmp_path / "out"
    folder.mkdir()
    # its own session: the signal goes to its process group, workers included, as Ctrl-C does
    process = augbot_process("replay", *map(str, sources), "--out-dir", str(folder),
                             "--workers", "1", "--no-progress", start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    assert process.stderr is not None
    said = []
    for line in process.stderr:  # until the first is done: the second is then under way
        said.append(line)
        if "replay 1/4 files" in line:
            break
    if stop == "ctrl-c":
        os.killpg(process.pid, signal.SIGINT)
    else:
        process.terminate()
    _, rest = process.communicate(timeout=120)  # its stderr ends once every worker has ended
    err = "".join(said) + rest
    assert process.returncode == code, err
    assert f"replay interrupted ({said_as})" in err, err
    # the second is stopped mid-way, unless a loaded machine let it end before the signal came
    kept = sorted(p.name for p in folder.iterdir())
    assert kept in (["run1.mcap"], ["run1.mcap", "run2.mcap"]), err
    names = [source.name for source in sources]
    assert f"{len(kept)} of 4 recordings replayed" in err, err
    assert f"none of {', '.join(names[len(kept) :])} (" in err, err
    whole = estimates_by_topic(folder / "run1.mcap")
    assert sum(map(len, whole.values())) > 2000
    for name in kept[1:]:  # each file there is a whole replay: the first's
        assert estimates_by_topic(folder / name) == whole
    assert "Traceback" not in err, err


def children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from ``/proc``)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


@pytest.fixture(scope="module")
def square_60s(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """60 s of the square, made once for the tests that replay copies of it."""
    return sim(tmp_path_factory.mktemp("square") / "square.mcap", 1, seconds=60)


def copies(tmp_path: Path, count: int, source: Path) -> list[Path]:
    """``run1.mcap`` ... ``runCOUNT.mcap`` in ``tmp_path``, each a copy of ``source``: the
    same file ``count`` times, each whole replay of them the same."""
    sources = [tmp_path / f"run{k}.mcap" for k in range(1, count + 1)]
    for copy in sources:
        shutil.copyfile(source, copy)
    return sources


def first_under_way(
    tmp_path: Path, count: int, source: Path, stderr: int
) -> tuple[subprocess.Popen[str], Path, list[Path]]:
    """``augbot replay`` of :func:`copies` into ``out/`` on one worker, once the first replay's
    file is there (it is under way); the process, the folder and the recordings."""
    sources = copies(tmp_path, count, source)
    folder = tmp_path / "out"
    folder.mkdir()
    process = augbot_process("replay", *map(str, sources), "--out-dir", str(folder),
                             "--workers", "1", "--no-progress",
                             stdout=subprocess.DEVNULL, stderr=stderr)  # fmt: skip
    deadline = time.monotonic() + 120
    while not (folder / "run1.mcap").exists():
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.01)
    return process, folder, sources


def test_a_worker_killed_mid_replay_loses_no_replay(tmp_path: Path, square_60s: Path) -> None:
    """Before: one worker killed (the OOM killer, say) broke the pool, and every replay in it
    failed, those not begun included, each partial output left at its name."""
    process, folder, sources = first_under_way(tmp_path, 3, square_60s, subprocess.PIPE)
    # augbot's children: the forkserver (and multiprocessing's resource tracker); its: the worker
    workers = [w for child in children_of(process.pid) for w in children_of(child)]
    assert len(workers) == 1
    os.kill(workers[0], signal.SIGKILL)
    _, err = process.communicate(timeout=300)
    assert process.returncode == 0, err
    assert "a worker process died (killed, out of memory?)" in err
    assert "replayed 3 of 3 recordings" in err
    whole = estimates_by_topic(folder / "run1.mcap")
    assert sum(map(len, whole.values())) > 2000
    assert all(estimates_by_topic(folder / s.name) == whole for s in sources[1:])


def test_a_replay_that_fails_mid_way_leaves_no_output(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    source = sim(tmp_path / "run.mcap", 1, seconds=1)
    out = tmp_path / "out.mcap"

    async def fails_mid_way(config: object, options: object) -> int:
        out.write_bytes(b"\x89MCAP0\r\n part of a recording")  # what a run cut short leaves
        raise RuntimeError("an estimator's bug")

    monkeypatch.setattr(batch, "run", fails_mid_way)
    done = batch.replay_one(batch.ReplayJob(source, out))
    assert done.code == 1
    assert done.error == ("RuntimeError: an estimator's bug (its output, less than the whole "
                          "replay, removed)")  # fmt: skip
    assert not out.exists()


def test_the_workers_end_with_their_parent_killed_outright_and_leave_no_partial_file(
    tmp_path: Path, square_60s: Path
) -> None:
    """Before: the forkserver and the workers stayed, one waiting for the other, for good (the
    workers went on with the replays queued before the parent died, too)."""
    process, folder, _ = first_under_way(tmp_path, 2, square_60s, subprocess.DEVNULL)
    left = children_of(process.pid)  # the forkserver, multiprocessing's resource tracker
    left += [w for child in left for w in children_of(child)]  # the worker
    assert len(left) == 3
    process.kill()
    process.wait()
    deadline = time.monotonic() + 60
    while alive := [pid for pid in left if Path(f"/proc/{pid}").exists()]:
        if time.monotonic() > deadline:
            for pid in alive:
                os.kill(pid, signal.SIGKILL)
            pytest.fail(f"processes left behind their killed parent: {alive}")
        time.sleep(0.05)
    assert list(folder.iterdir()) == []  # the replay cut short took its file with it
