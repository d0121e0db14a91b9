"""The recorder in a process of its own (``record.process``): the same files as inline."""

from __future__ import annotations

import asyncio
import json
import math
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from augbot.cli import main
from augbot.config import Config
from augbot.core.forking import worth_a_child
from augbot.messages import ImuSample
from augbot.recording import RecordingReader
from augbot.recording.foxglove import FoxgloveView
from augbot.sim.world import World
from augbot.sinks import recorder_process
from augbot.sinks.recorder import Recorder, Rotation
from tests.conftest import augbot_process


def records(path: Path) -> list[tuple[str, str, int, int, int, bytes]]:
    """Every message of ``path`` in file order: topic, schema, times, sequence, bytes."""
    with path.open("rb") as stream:
        return [
            (c.topic, s.name if s else "", m.log_time, m.publish_time, m.sequence, m.data)
            for s, c, m in make_reader(stream).iter_messages(log_time_order=False)
        ]


def metadata(path: Path) -> dict[str, dict[str, str]]:
    with path.open("rb") as stream:
        return {m.name: dict(m.metadata) for m in make_reader(stream).iter_metadata()}


def recorded(folder: Path, process: str, *extra: str) -> list[Path]:
    folder.mkdir()
    paths = ("--record", str(folder / "all.mcap"), "--record-sensors", str(folder / "s.mcap"))
    options = ("--speed", "max", "--no-progress", "--duration", "25")
    setting = ("--set", f"record.process={process}")
    assert main(["run", "--mode", "sim", *options, *paths, *setting, *extra]) == 0
    return sorted(folder.iterdir())


def test_the_process_writes_what_the_inline_recorder_writes(tmp_path: Path) -> None:
    """Every record of both recordings (scene included), in the same order, and the same
    files when they rotate; the metadata differ only in the setting itself."""
    rotate = ("--set", "record.max_duration_s=10")
    inline = recorded(tmp_path / "inline", "off", *rotate)
    piped = recorded(tmp_path / "piped", "on", *rotate)
    assert [p.name for p in piped] == [p.name for p in inline]
    assert len(inline) == 6  # all.mcap with 2 more parts, and the sensors' the same
    for a, b in zip(inline, piped, strict=True):
        ours, theirs = records(a), records(b)
        assert len(ours) > 100
        assert theirs == ours, a.name
        meta_a, meta_b = metadata(a), metadata(b)
        for key in ("config", "data_config"):  # the same but for the setting itself
            config_a = json.loads(meta_a["augbot.run"].pop(key))
            config_b = json.loads(meta_b["augbot.run"].pop(key))
            assert (config_a["record"]["process"], config_b["record"]["process"]) == ("off", "on")
            config_a["record"]["process"] = "on"
            assert config_a == config_b
        assert meta_a == meta_b
    scene = [r for r in records(piped[0]) if r[0].startswith("/foxglove/estimate/")]
    assert len(scene) > 20  # the child drew it


def test_auto_takes_a_process_at_full_speed_on_more_than_one_core(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert worth_a_child("auto", math.inf)
    assert not worth_a_child("auto", 1.0)  # paced: CPU matters more than time
    assert not worth_a_child("off", math.inf)
    assert worth_a_child("on", 1.0)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)  # this machine's: the world's child too
    assert worth_a_child("auto", math.inf)
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert not worth_a_child("auto", math.inf)


def test_auto_stays_inline_in_a_pool_worker() -> None:
    """A study's or ``replay --out-dir``'s worker: the pool already takes every core."""
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        assert pool.apply(worth_a_child, ("auto", math.inf)) is False
        assert pool.apply(worth_a_child, ("on", math.inf)) is True


class Batches:
    """A subscription's two calls the recorder makes, over a simulated world's messages, with
    a hook run before each batch (the bus itself is tested with the whole run above)."""

    def __init__(self, seconds: float, before: Any = None, *, first: type | None = None) -> None:
        world = World(Config(), 3)
        self.items = [(t.name, m) for t, m in world.start()]
        while world.time_ns < seconds * 1e9:
            self.items += [(t.name, m) for t, m in world.step()]
        if first is not None:  # begin with a message of this type (the layout after it)
            k = next(k for k, (_, m) in enumerate(self.items) if type(m) is first)
            self.items.insert(0, self.items.pop(k))
        self.before = before
        self.at = 0
        self.closed = False

    async def next_batch(self, limit: int = 1024, *, every_s: float = 0.0) -> list[Any]:
        if self.closed:
            return []
        if self.before is not None and self.at < len(self.items):
            self.before(self.items[self.at][1].stamp_ns)
        batch = self.items[self.at : self.at + 200]
        self.at += len(batch)
        await asyncio.sleep(0)
        return batch

    def close(self) -> None:
        self.closed = True


async def feed(recorder: Recorder, batches: Batches) -> int:
    async with recorder:
        await recorder.run(batches)  # type: ignore[arg-type]
    return batches.at


def test_a_recorder_process_that_dies_is_said_and_the_run_goes_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    recorder = Recorder(tmp_path / "killed.mcap", clock=None, process=True)

    def kill_at_10_s(stamp_ns: int) -> None:
        piped = recorder._piped
        if stamp_ns >= 10e9 and piped is not None and piped.process.poll() is None:
            piped.process.kill()
            piped.process.wait()

    batches = Batches(30.0, kill_at_10_s)
    sent = asyncio.run(feed(recorder, batches))
    assert isinstance(recorder.failure, Exception)
    assert "the recorder's process ended with exit code -9" in str(recorder.failure)
    assert "recording stopped" in caplog.text
    assert recorder.counters["written"] < sent
    assert batches.closed  # the recorder let go of its subscription: nothing waits on it
    assert batches.at < len(batches.items) / 2  # at once, not at the end


@pytest.mark.parametrize("fork", [True, False], ids=["forked", "started afresh"])
def test_a_recorder_process_counts_says_and_writes_what_inline_writes(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch, fork: bool
) -> None:
    """From a file's first message, whatever its type (an IMU sample here, which the scene
    does not show: it still starts the scene), to each rotated file's layout; the child forked
    from the run's process or started afresh."""
    monkeypatch.setattr(recorder_process, "FORK", fork)
    caplog.set_level("INFO", "augbot")

    def recorder(path: Path, process: bool) -> Recorder:
        view = FoxgloveView.of(Config(), 10.0)
        rotation = Rotation(max_duration_ns=8_000_000_000)
        return Recorder(path, clock=None, view=view, process=process, rotation=rotation)

    inline = recorder(tmp_path / "inline" / "fed.mcap", process=False)
    piped = recorder(tmp_path / "piped" / "fed.mcap", process=True)
    for r in (inline, piped):
        r.path.parent.mkdir()
        sent = asyncio.run(feed(r, Batches(20.0, first=ImuSample)))
        assert r.failure is None
    assert piped._piped is not None
    # forked only from a process of one thread: a test before this one may have left another
    kind = recorder_process.Forked if fork and threading.active_count() == 1 else subprocess.Popen
    assert type(piped._piped.process) is kind
    assert piped._piped.process.returncode == 0
    folder = tmp_path / "piped"
    assert piped.paths == [folder / "fed.mcap", folder / "fed-0001.mcap", folder / "fed-0002.mcap"]
    for a, b in zip(inline.paths, piped.paths, strict=True):
        assert records(b) == records(a)
    assert records(piped.paths[0])[0][0] == "/imu"
    assert records(piped.paths[0])[1][0] == "/foxglove/tf"
    ours = sum(RecordingReader(p).topic_counts().total() for p in piped.paths)
    # augbot's own topics: every message sent, none lost, and each new file's anchor layout
    assert ours == sent + 2
    assert piped.counters["written"] == inline.counters["written"] > sent  # the scene too
    # the child's log records are the run's: "recorded N messages to ..." for each file
    said = [r for r in caplog.records if r.getMessage().startswith("recorded ")]
    assert [r.name for r in said] == ["augbot.sinks.recorder"] * 6


def test_ctrl_c_at_full_speed_leaves_a_whole_recording(tmp_path: Path) -> None:
    """The child ignores the terminal's SIGINT and finishes the file at its input's end."""
    path = tmp_path / "stopped.mcap"
    process = augbot_process(
        "run", "--mode", "sim", "--speed", "max", "--duration", "3600", "--record", str(path),
        "--set", "record.process=on", stderr=subprocess.PIPE, start_new_session=True,
    )  # fmt: skip
    assert process.stderr is not None
    for line in process.stderr:  # progress: it is running
        if "sim: " in line and " s of data" in line:
            break
    os.killpg(process.pid, signal.SIGINT)  # the whole group, as a terminal's Ctrl-C
    _, err = process.communicate(timeout=60)
    assert process.returncode == 0, err  # a stop asked for ends well
    reader = RecordingReader(path)
    stamps = [item.message.stamp_ns for item in reader.messages()]
    assert not reader.truncated  # summary and index written: the file is whole
    assert len(stamps) > 1000


def test_a_recorder_process_that_cannot_start_leaves_the_recording_inline(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(recorder_process, "FORK", False)  # started afresh, by no interpreter
    monkeypatch.setattr(sys, "executable", str(tmp_path / "no-python"))
    path = tmp_path / "inline.mcap"
    recorder = Recorder(path, clock=None, process=True)
    sent = asyncio.run(feed(recorder, Batches(5.0)))
    assert recorder.failure is None
    assert "cannot start the recorder's process" in caplog.text
    assert RecordingReader(path).topic_counts().total() == sent  # all of it, written here


#: A child that says a great deal before it reads anything: 4.4 MB of reports, more than a
#: pipe holds, then its whole input (and dies after 20 s: a run that never hears it fails the
#: test then, instead of hanging it).
TALKATIVE = """
import json, signal, sys
signal.alarm(20)
line = json.dumps({"log": [10, "augbot.test", "x" * 200]}) + "\\n"
for _ in range(20_000):
    sys.stdout.write(line)
sys.stdout.flush()
sys.stdin.buffer.read()
"""


def test_the_run_hears_its_child_while_it_waits_for_room_in_the_pipe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Past its buffer the run waits for the pipe to take more; a child that is itself
    waiting for its reports to be read must be heard meanwhile, or each waits on the other."""
    monkeypatch.setattr(recorder_process, "FORK", False)  # the child below, started afresh
    monkeypatch.setattr(recorder_process, "CHILD", TALKATIVE)
    monkeypatch.setattr(recorder_process, "BUFFER_LIMIT", 64 * 1024)
    monkeypatch.setattr(recorder_process, "PIPE_BYTES", 64 * 1024)  # the pipes as they come
    recorder = Recorder(tmp_path / "talk.mcap", clock=None, process=True)
    sent = asyncio.run(feed(recorder, Batches(60.0)))
    assert sent > 6000  # about 1 MB: far past what the pipe and the buffer hold
    assert recorder._piped is not None
    assert recorder._piped.process.returncode == 0


def test_the_child_is_forked_only_from_a_process_of_one_thread(tmp_path: Path) -> None:
    """Another thread might hold a lock the forked child would then wait on for ever: with one
    alive, the child is started afresh; the recording is whole either way."""
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        recorder = Recorder(tmp_path / "threads.mcap", clock=None, process=True)
        sent = asyncio.run(feed(recorder, Batches(5.0)))
    finally:
        stop.set()
        other.join()
    assert recorder._piped is not None
    assert type(recorder._piped.process) is subprocess.Popen
    assert RecordingReader(recorder.path).topic_counts().total() == sent


def test_a_forked_child_keeps_nothing_of_the_run_open(tmp_path: Path) -> None:
    """The run's sockets and files are not the child's: it holds the standard streams, the
    recording and its two pipes, nothing else (a broker would otherwise not see the run's
    connection close until the child ended). In a process of its own, of one thread, as an
    ``augbot run`` is (this one may hold threads other tests left)."""
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        held, mine, sent, written = pool.apply(_descriptors_of_a_forked_child, (tmp_path,))
    assert len(held - {0, 1, 2}) == 3, held
    assert not held & mine
    assert written == sent > 400


def _descriptors_of_a_forked_child(folder: Path) -> tuple[set[int], set[int], int, int]:
    """The descriptors a forked child holds, those of the run's it must not, the messages sent
    and those its recording holds."""
    held: list[set[int]] = []
    recorder = Recorder(folder / "fds.mcap", clock=None, process=True)

    def look(stamp_ns: int) -> None:
        piped = recorder._piped
        if not held and stamp_ns > 1e9 and piped is not None:
            assert isinstance(piped.process, recorder_process.Forked)
            held.append({int(n) for n in os.listdir(f"/proc/{piped.process.pid}/fd")})

    with socket.socket() as sock, (folder / "other").open("wb") as other:
        sent = asyncio.run(feed(recorder, Batches(5.0, look)))
        mine = {sock.fileno(), other.fileno()}
    written = RecordingReader(recorder.path).topic_counts().total()
    return held[0], mine, sent, written


def test_the_child_is_forked_only_on_linux(monkeypatch: pytest.MonkeyPatch) -> None:
    """macOS's own libraries are not safe to use after a fork without an exec: elsewhere the
    child is started afresh (``forked`` says so by giving none, before it makes anything)."""
    monkeypatch.setattr(sys, "platform", "darwin")
    assert recorder_process.forked(0) is None
