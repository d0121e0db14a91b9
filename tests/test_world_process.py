"""The simulated world in a process of its own (``sim.process``): the same run as in the run's.

A fork is taken only from a process of one thread, which a pytest worker need not be (a test
before may have left one): the tests that need the child run in a process of their own, spawned,
as an ``augbot run`` is.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing
import os
import threading
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from augbot.cli import main
from augbot.config import Config, load_config
from augbot.core.bus import Bus
from augbot.core.pacing import Pacer
from augbot.core.progress import Progress
from augbot.messages import AnchorConfig, ImuSample
from augbot.sim.world import World
from augbot.sources.sim import SimSource
from augbot.sources.world_process import WorldProcess, encode
from augbot.topics import ANCHOR_CONFIG_SET

SIM_ROOM = Path(__file__).resolve().parent.parent / "configs" / "sim_room.toml"


def spawned(function: Any, *args: Any) -> Any:
    """``function(*args)`` in a process of one thread, spawned."""
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(function, args)


class Said(Progress):
    """Every progress update, as said."""

    def __init__(self) -> None:
        super().__init__("sim", 1.0, interactive=False)
        self.said: list[tuple[float, float, str]] = []

    def update(self, done: float, *, fraction: float | None = None, detail: str = "") -> None:
        self.said.append((done, fraction or 0.0, detail))


def _messages(
    process: bool, config: Config, duration_s: float, stop_after: int | None = None
) -> tuple[list[tuple[str, Any]], list[tuple[float, float, str]], set[int], int | None]:
    """A source's messages, its progress, the descriptors its child held, its exit code."""
    progress = Said()
    source = SimSource(config, seed=5, pacer=Pacer(math.inf), duration_s=duration_s,
                       progress=progress, process=process)  # fmt: skip
    got: list[tuple[str, Any]] = []
    held: set[int] = set()

    async def take() -> None:
        async with source:
            async for topic, message in source:
                got.append((topic.name, message))
                if source.child is not None and len(got) == 1000:  # it has sent frames
                    held.update(int(n) for n in os.listdir(f"/proc/{source.child.process.pid}/fd"))
                if stop_after is not None and len(got) >= stop_after:
                    break

    asyncio.run(take())
    code = None if source.child is None else source.child.process.returncode
    return got, progress.said, held, code


def _both(duration_s: float) -> tuple[Any, Any]:
    config = load_config(SIM_ROOM, [])
    return _messages(False, config, duration_s), _messages(True, config, duration_s)


def test_the_child_steps_the_world_to_the_same_messages_and_progress() -> None:
    """Every message (its topic and its value, to the bit) and every progress update as with
    the world in the run's process; the child holds its pipe and the standard streams only,
    and ends well."""
    (here, said_here, _, _), (there, said_there, held, code) = spawned(_both, 30.0)
    assert len(here) > 3000
    assert there == here
    assert said_there == said_here and len(said_here) > 100
    assert said_here[-1][0] == 30.0
    assert len(held - {0, 1, 2}) == 1, held
    assert code == 0


def _stopped_early() -> tuple[int, int | None]:
    got, _, _, code = _messages(True, load_config(None, []), 600.0, stop_after=200)
    return len(got), code


def test_a_run_stopped_early_kills_its_child() -> None:
    """Ten minutes asked, 200 messages taken: the child is killed, and waited for."""
    taken, code = spawned(_stopped_early)
    assert taken == 200
    assert code == -9


def _failing() -> str:
    calls = 0
    step = World.step

    def failing(world: World) -> Any:
        nonlocal calls
        calls += 1
        if calls == 500:
            raise ZeroDivisionError("the physics broke")
        return step(world)

    World.step = failing  # type: ignore[method-assign] # the child inherits it
    try:
        _messages(True, load_config(None, []), 60.0)
    except RuntimeError as exc:
        return str(exc)
    return "no error"


def test_a_child_that_fails_says_why_and_the_run_fails() -> None:
    said = spawned(_failing)
    assert said.startswith("the simulated world failed in its process:")
    assert "ZeroDivisionError: the physics broke" in said
    assert "in failing" in said  # the child's traceback


def test_the_world_stays_in_the_run_where_anchors_may_move() -> None:
    """A live publisher of anchor layouts (the MQTT bridge, the live view): the world takes
    them between its steps, so it is not handed to a child."""
    bus = Bus()
    requests = bus.subscribe(ANCHOR_CONFIG_SET.name, name="sim requests")
    publisher = bus.publisher(ANCHOR_CONFIG_SET, name="mqtt")
    bus.start()
    source = SimSource(load_config(None, []), seed=1, pacer=Pacer(math.inf), duration_s=2.0,
                       requests=requests, process=True)  # fmt: skip

    async def first() -> Any:
        async with source:
            return await anext(source)

    assert isinstance(asyncio.run(first())[1], AnchorConfig)
    assert source.child is None
    publisher.close()
    requests.close()


def test_the_world_stays_in_the_run_beside_another_thread() -> None:
    """A fork beside another thread could inherit a lock held for ever: none is taken."""
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    config = load_config(None, [])
    try:
        got, _, held, _ = _messages(True, config, 2.0)
    finally:
        stop.set()
        other.join()
    assert not held  # no child
    assert got == _messages(False, config, 2.0)[0]
    assert len(got) > 200


def test_a_frame_holds_its_messages_to_the_bit() -> None:
    """The messages' own pickling (class and fields): the same values back."""
    import pickle  # noqa: PLC0415

    world = World(load_config(None, []), 3)
    steps = [world.start()] + [world.step() for _ in range(100)]
    sent = [(topic.name, message) for step in steps for topic, message in step]
    frame = encode(("steps", sent))
    assert int.from_bytes(frame[:4], "big") == len(frame) - 4
    assert pickle.loads(frame[4:]) == ("steps", sent)
    assert {type(m) for _, m in sent} >= {ImuSample, AnchorConfig}


def _recorded(folder: str) -> list[list[tuple[Any, ...]]]:
    out = []
    for process in ("off", "on"):
        path = Path(folder) / f"{process}.mcap"
        assert main(["--log-level", "warning", "run", "--mode", "sim", "--config", str(SIM_ROOM),
                     "--speed", "max", "--no-progress", "--duration", "20", "--seed", "3",
                     "--record", str(path), "--set", f"sim.process={process}"]) == 0  # fmt: skip
        with path.open("rb") as stream:
            records = make_reader(stream).iter_messages(log_time_order=False)
            out.append([(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                        for _, c, m in records])  # fmt: skip
    return out


def test_a_run_with_the_world_in_a_child_records_the_same_file(tmp_path: Path) -> None:
    """Every record, the estimates' and the scene's among them, in the same order: the run's
    tasks took turns as with the world in its process."""
    inline, child = spawned(_recorded, str(tmp_path))
    assert len(inline) > 5000
    assert child == inline
    assert any(topic.startswith("/estimate/ekf_smoothed") for topic, *_ in inline)


def test_an_unsafe_fork_is_none() -> None:
    """Beside another thread, ``WorldProcess.fork`` makes nothing."""
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        world = World(load_config(None, []), 0)
        world.start()
        assert WorldProcess.fork(world, None, False, {}) is None
    finally:
        stop.set()
        other.join()


def test_a_source_closed_before_its_first_message_forks_nothing() -> None:
    source = SimSource(load_config(None, []), seed=1, pacer=Pacer(math.inf), duration_s=2.0,
                       process=True)  # fmt: skip

    async def closed_first() -> None:
        await source.aclose()
        with pytest.raises(StopAsyncIteration):
            await anext(source)

    asyncio.run(closed_first())
    assert source.child is None
