"""The simulated world stepped in a process of its own, on another core.

At full speed the world's physics and sensors are about a quarter of a simulation's time in the
run's process. With ``sim.process`` (``auto``: at full speed, on a machine of more than one
core, outside a pool of workers that already takes every core), the run forks a child from the
world as built and started (:mod:`augbot.core.forking`, where that is safe); the child steps it
to the end and hands each step's messages down a pipe, many steps to a frame. The run's source
takes the steps where it would have stepped the world itself, and awaits its pacer at the same
steps, so the run's tasks take turns as with the world in the run's process: the same messages,
the same estimates and the same recording, record for record (tested; only its metadata,
which hold the setting, differ). A frame not there yet is waited for without yielding to the
event loop, as a step computed in the run's process would be; the child is faster than the
run, so that wait is rare and short.

The world stays in the run's process where something may move the anchors while running (the
MQTT bridge's or the live view's layouts, applied between physics steps), and where a fork is
not safe. If the child fails, the run hears why (the traceback) and fails as it would have with
the world in its process; if the run stops early, the child is killed.
"""

from __future__ import annotations

import copyreg
import dataclasses
import io
import logging
import operator
import os
import pickle
import struct
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from typing import IO, Any

from augbot import messages
from augbot.core import forking
from augbot.core.forking import Forked
from augbot.sim.world import Output, World
from augbot.topics import Topic

log = logging.getLogger(__name__)

#: A step of the world that had messages: its time, the laps done then, and the messages.
Step = tuple[int, float, list[Output]]
#: Steps sent in one frame: a second of a 50 Hz world.
FRAME_STEPS = 50
#: The pipe's capacity asked for: how far (in bytes) the child may run ahead of the run.
PIPE_BYTES = 1 << 20
_LENGTH = struct.Struct("!I")
_STEPS, _END, _ERROR = "steps", "end", "error"


def _reducer(cls: type) -> Callable[[Any], tuple[type, tuple[Any, ...]]]:
    """A message pickled as its class and its fields in order: rebuilt by its constructor,
    loaded 2.6 times as fast as a frozen dataclass's own pickling (its state, then setattr)."""
    names = [field.name for field in dataclasses.fields(cls)]
    if len(names) == 1:
        one = operator.attrgetter(names[0])
        return lambda message: (cls, (one(message),))
    every = operator.attrgetter(*names)
    return lambda message: (cls, every(message))


def _message_table() -> dict[type, Callable[[Any], Any]]:
    table = dict(copyreg.dispatch_table)
    for value in vars(messages).values():
        if not (isinstance(value, type) and dataclasses.is_dataclass(value)):
            continue
        if not any(field.kw_only or not field.init for field in dataclasses.fields(value)):
            table[value] = _reducer(value)
    return table


_TABLE = _message_table()


def encode(item: tuple[str, Any]) -> bytes:
    """One frame: its length, then ``item`` pickled (the messages by :func:`_reducer`)."""
    buffer = io.BytesIO()
    buffer.write(b"\0\0\0\0")
    pickler = pickle.Pickler(buffer, protocol=pickle.HIGHEST_PROTOCOL)
    pickler.dispatch_table = _TABLE
    pickler.dump(item)
    frame = buffer.getbuffer()
    _LENGTH.pack_into(frame, 0, len(frame) - _LENGTH.size)
    return bytes(frame)


def _steps(world: World, end_ns: int | None, laps: bool) -> Iterator[Step]:
    """The world's steps that have messages, to its end (``laps``: with the laps done)."""
    while not world.over(end_ns):
        out = world.step()
        if out:
            yield world.time_ns, world.laps_done if laps else 0.0, out


def _serve(world: World, end_ns: int | None, laps: bool, feed: int) -> int:
    """The child's work: every step down ``feed``, then the end (or why it failed)."""
    out = os.fdopen(feed, "wb")
    try:
        batch: list[tuple[int, float, list[tuple[str, Any]]]] = []
        for stamp_ns, done, step in _steps(world, end_ns, laps):
            batch.append((stamp_ns, done, [(topic.name, message) for topic, message in step]))
            if len(batch) >= FRAME_STEPS:
                out.write(encode((_STEPS, batch)))
                batch = []
        out.write(encode((_STEPS, batch)))
        out.write(encode((_END, (world.time_ns, world.laps_done))))
        out.flush()
    except BrokenPipeError:
        return 0  # the run stopped early and closed its end: nothing is waiting
    except Exception:  # noqa: BLE001 - the run is told why, and fails
        out.write(encode((_ERROR, traceback.format_exc())))
        out.flush()
        return 1
    return 0


class WorldProcess:
    """The run's end of a world stepped in a child: its steps in order, then None."""

    def __init__(self, process: Forked, topics: dict[str, Topic[Any]]) -> None:
        self.process = process
        assert process.stdout is not None
        self._in: IO[bytes] = process.stdout
        self._topics = topics
        #: The steps of the last frame not taken yet.
        self._steps: deque[Step] = deque()
        #: The world's time and laps at its end, once the child has said so.
        self.end: tuple[int, float] | None = None

    @classmethod
    def fork(
        cls, world: World, end_ns: int | None, laps: bool, topics: dict[str, Topic[Any]]
    ) -> WorldProcess | None:
        """The world handed to a child forked now; None where a fork is not safe."""
        if not forking.safe():
            return None
        source, feed = os.pipe()
        forking.widen_pipe(feed, PIPE_BYTES)
        try:
            pid = forking.fork(lambda: _serve(world, end_ns, laps, feed), keep=(feed,))
        except OSError:
            os.close(source)
            os.close(feed)
            raise
        os.close(feed)
        return cls(Forked(pid, None, os.fdopen(source, "rb")), topics)

    def next_step(self) -> Step | None:
        """The next step with messages (waiting for the child, without yielding); None after the
        last. A RuntimeError with the child's traceback if it failed, or if it ended unsaid."""
        while not self._steps:
            if self.end is not None:
                return None
            self._read_frame()
        return self._steps.popleft()

    def _read_frame(self) -> None:
        header = self._in.read(_LENGTH.size)
        payload = self._in.read(_LENGTH.unpack(header)[0]) if len(header) == _LENGTH.size else b""
        if not payload:
            code = self.process.wait()
            raise RuntimeError(f"the simulated world's process ended without a word (exit {code})")
        kind, body = pickle.loads(payload)  # noqa: S301 - our own child's frames
        if kind == _ERROR:
            self.process.wait()
            raise RuntimeError(f"the simulated world failed in its process:\n{body}")
        if kind == _END:
            self.end = body
            self.process.wait()
            return
        topics = self._topics
        self._steps.extend((t, laps, [(topics[n], m) for n, m in out]) for t, laps, out in body)

    def close(self) -> None:
        """Stop the child (killed if it is still stepping) and close the pipe. Idempotent."""
        self.process.kill()
        self.process.wait()
        self._in.close()
