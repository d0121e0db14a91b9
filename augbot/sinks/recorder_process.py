"""The recorder in a process of its own: the recording and its Foxglove scene on another core.

At full speed (a simulation or a replay with ``--speed max``) the recorder costs about as much
as all the estimators together, most of it the Foxglove scene drawn from each estimate. With
``record.process`` (``auto``: at full speed, on a machine of more than one core, outside a pool
of workers that already takes every core), the run's process only encodes each message's JSON
— the bytes the recording holds — and hands them down a pipe; a child process
 decodes what the scene shows, draws it, and writes
the file with the same :class:`~augbot.sinks.recorder.Recorder` as inline: the same records in
the same order, so the same file, byte for byte.

The file is created by the run's process (a path that cannot be written fails at once, as
inline) and handed down open. The child reports on its standard output, one JSON object a line:
its log records (logged by the run's process, under its handlers and level), its progress
(messages written, the files), and a failure (a full disk: the run goes on without it, as
inline). It runs in a session of its own (a terminal's Ctrl-C goes to the run, not to it), ignores
SIGINT and SIGTERM once started, and finishes the file at the end of its input, so a stopped run
leaves a whole recording; if the run's process dies, its input ends too.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import logging
import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, BinaryIO, Self

from augbot import messages
from augbot.errors import RecordingError
from augbot.recording.files import unwritable
from augbot.topics import ANCHOR_CONFIG

if TYPE_CHECKING:
    from augbot.core.bus import Subscription
    from augbot.recording.foxglove import FoxgloveView
    from augbot.sinks.recorder import Recorder, Rotation

log = logging.getLogger(__name__)

#: A frame down the pipe: its kind and length, then that many bytes.
_FRAME = struct.Struct("<BI")
#: One message in a MESSAGES frame: its topic's number, stamp and JSON's length, then the JSON.
_RECORD = struct.Struct("<HQI")
SETUP, TOPIC, MESSAGES = 0, 1, 2
#: The child's program (not ``-m``: its classes must be this module's, for unpickling).
_CHILD = "import sys; from augbot.sinks.recorder_process import main; sys.exit(main())"
#: Where ``augbot`` is imported from, for the child (which may not have it installed).
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])
#: At full speed the messages go down the pipe in frames of about this many bytes.
FRAME_BYTES = 256 * 1024
#: The pipes' size asked for (Linux; 64 KB otherwise).
PIPE_BYTES = 1024 * 1024
#: At most this much waits for the child (it starts in about a third of a second; a minute
#: of every estimator is a few MB) before the run waits for it.
BUFFER_LIMIT = 64 * 1024 * 1024


@dataclass(frozen=True, slots=True)
class Setup:
    """What the child is told first: the recorder to be."""

    path: Path
    metadata: dict[str, dict[str, str]]
    view: FoxgloveView | None
    rotation: Rotation
    #: Flush by the wall clock (live) rather than by message time.
    live: bool
    log_level: int


class Piped:
    """The run's end of a recorder process: sends it the messages, takes its reports.

    Nothing here awaits while messages flow: the pipes are written and read without blocking
    between batches, so the run's tasks take turns exactly as with the recorder inline (which
    decides the order of the estimators' messages in the file).
    """

    def __init__(self, recorder: Recorder, process: subprocess.Popen[bytes]) -> None:
        self.recorder = recorder
        self.process = process
        assert process.stdin is not None
        assert process.stdout is not None
        self._in = process.stdin.fileno()
        self._out = process.stdout.fileno()
        for fd in (self._in, self._out):
            os.set_blocking(fd, False)
            with contextlib.suppress(OSError):  # larger pipes, fewer system calls (Linux)
                fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
        #: What the child has not taken yet (it starts in about a third of a second).
        self._pending = bytearray()
        self._said = bytearray()
        self._topics: dict[str, tuple[int, Callable[[Any], bytes]]] = {}
        #: Messages the child has written, from its last report.
        self.written = 0
        self._gone = False

    @classmethod
    def start(cls, recorder: Recorder, stream: IO[bytes]) -> Self:
        """Start the child on ``stream`` (the recording, created), and send it its setup."""
        fd = stream.fileno()
        path = os.pathsep.join(p for p in (_PACKAGE_ROOT, os.environ.get("PYTHONPATH")) if p)
        try:
            process = subprocess.Popen(  # noqa: S603 - this interpreter, our own module
                [sys.executable, "-c", _CHILD, str(fd)], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, pass_fds=(fd,), env={**os.environ, "PYTHONPATH": path},
                start_new_session=True,  # a terminal's Ctrl-C is the run's, not the child's
            )  # fmt: skip
        except OSError as exc:
            said = f"{recorder.path}: cannot start the recorder's process: {exc}"
            raise RecordingError(said) from exc
        finally:
            stream.close()  # the child has its own copy
        piped = cls(recorder, process)
        level = logging.getLogger("augbot").getEffectiveLevel()
        setup = Setup(recorder.path, recorder.metadata, recorder.view, recorder.rotation,
                      recorder.clock_is_live, level)  # fmt: skip
        piped._send(SETUP, pickle.dumps(setup))
        return piped

    def _send(self, kind: int, payload: bytes | bytearray) -> None:
        if not self._gone:
            self._pending += _FRAME.pack(kind, len(payload))
            self._pending += payload

    def _push(self, *, wait: bool = False) -> None:
        """Write what the pipe takes now (all of it when ``wait``, or past BUFFER_LIMIT)."""
        pending = self._pending
        while pending and not self._gone:
            try:
                sent = os.write(self._in, pending)
            except BlockingIOError:
                if not (wait or len(pending) > BUFFER_LIMIT):
                    return
                select.select([], [self._in], [])
                continue
            except (BrokenPipeError, OSError):
                self._gone = True  # the child is gone: close() says why
                break
            del pending[:sent]
        if self._gone:
            pending.clear()

    def _listen(self, *, wait: bool = False) -> None:
        """The child's reports so far (all of them, to its end, when ``wait``)."""
        while True:
            try:
                chunk = os.read(self._out, 65536)
            except BlockingIOError:
                if not wait:
                    break
                select.select([self._out], [], [])
                continue
            if not chunk:
                break
            self._said += chunk
            *lines, rest = self._said.split(b"\n")
            self._said = bytearray(rest)
            for line in lines:
                self._heard(bytes(line))

    def _heard(self, line: bytes) -> None:
        recorder = self.recorder
        try:
            report = json.loads(line)
        except json.JSONDecodeError:
            log.warning("%s: the recorder's process said: %r", recorder.path, line)
            return
        if "log" in report:
            level, name, text = report["log"]
            logging.getLogger(name).log(level, "%s", text)
        if "written" in report:
            self.written = report["written"]
            recorder.paths[:] = [Path(p) for p in report["paths"]]
            recorder.path = recorder.paths[-1]
            for topic, count in report["rejected"].items():
                recorder.rejected[topic] = count
        if "failure" in report:
            self._gone = True
            recorder._fail(RecordingError(report["failure"]), said=True)

    async def run(self, subscription: Subscription, every_s: float) -> None:
        """Encode each message of ``subscription`` and send it, until it ends or writing fails."""
        recorder = self.recorder
        topics = self._topics
        pack = _RECORD.pack
        frame = bytearray()
        at_once = 0 if every_s > 0 else FRAME_BYTES  # live: each batch as it comes
        while batch := await subscription.next_batch(every_s=every_s):
            for topic, message in batch:
                known = topics.get(topic)
                if known is None:
                    known = self._topic(topic, type(message), frame)
                    frame = bytearray()
                number, encode = known
                stamp = message.stamp_ns
                try:
                    data = encode(message)
                    frame += pack(number, stamp, len(data))
                except (struct.error, OverflowError, TypeError) as exc:
                    reason = unwritable(recorder.path, topic, stamp)
                    reason.__cause__ = exc
                    recorder._reject(topic, reason)
                    continue
                frame += data
            if len(frame) > at_once:
                self._send(MESSAGES, frame)
                frame = bytearray()
                self._push()
                self._listen()
                if recorder.failure is not None:
                    return
        if frame:
            self._send(MESSAGES, frame)

    def _topic(
        self, topic: str, kind: type[Any], frame: bytearray
    ) -> tuple[int, Callable[[Any], bytes]]:
        """Number ``topic`` (its messages' ``kind``) for the child, after what ``frame`` holds."""
        if frame:
            self._send(MESSAGES, frame)
        number = len(self._topics)
        self._send(TOPIC, pickle.dumps((number, topic, kind)))
        encode = bytes if issubclass(kind, bytes) else messages.encoder(kind)
        known = self._topics[topic] = (number, encode)
        return known

    async def close(self) -> None:
        """Send the rest, end the child's input, wait for it to finish the file and report (in
        a thread: the bus has ended, nothing the run does now changes the file)."""
        await asyncio.to_thread(self._finish)
        recorder = self.recorder
        code = self.process.returncode
        if code != 0 and recorder.failure is None:
            said = f"{recorder.path}: the recorder's process ended with exit code {code}"
            recorder._fail(RecordingError(said))

    def _finish(self) -> None:
        self._push(wait=True)
        assert self.process.stdin is not None
        with contextlib.suppress(OSError):
            self.process.stdin.close()
        self._listen(wait=True)
        self.process.wait()
        assert self.process.stdout is not None
        self.process.stdout.close()


# -- the child ---------------------------------------------------------------------------------


class _Reports(logging.Handler):
    """The child's log records, as report lines for the run's process to log."""

    def __init__(self, out: IO[str]) -> None:
        super().__init__()
        self.out = out

    def emit(self, record: logging.LogRecord) -> None:
        _report(self.out, log=[record.levelno, record.name, record.getMessage()])


def _report(out: IO[str], **fields: Any) -> None:
    out.write(json.dumps(fields) + "\n")
    out.flush()


def _frames(source: BinaryIO) -> Any:
    """(kind, payload) of each whole frame; a frame cut short (the run died) ends them."""
    while len(head := source.read(_FRAME.size)) == _FRAME.size:
        kind, size = _FRAME.unpack(head)
        payload = source.read(size)
        if len(payload) < size:
            return
        yield kind, payload


def serve(fd: int, source: BinaryIO, out: IO[str]) -> int:
    """Write what comes down ``source`` to the recording open on ``fd``; report to ``out``."""
    frames = _frames(source)
    first = next(frames, None)
    if first is None or first[0] != SETUP:
        return 2
    child = _Child(fd, out, pickle.loads(first[1]))  # noqa: S301 - our parent, our pipe
    try:
        for kind, payload in frames:
            if child.recorder.failure is not None:
                continue  # read to the end: the run's process never waits on a full pipe
            if kind == TOPIC:
                child.topic(*pickle.loads(payload))  # noqa: S301
            else:
                child.messages(payload)
                child.progress()
    except RecordingError as exc:
        child.recorder._fail(exc)
    child.close()
    return 0


class _Child:
    """The child's recorder, and what it knows of the topics."""

    def __init__(self, fd: int, out: IO[str], setup: Setup) -> None:
        from augbot.sinks.recorder import Recorder  # noqa: PLC0415 - not to import it twice

        self.out = out
        root = logging.getLogger("augbot")
        root.addHandler(_Reports(out))
        root.setLevel(setup.log_level)
        root.propagate = False
        clock = time.monotonic if setup.live else None
        self.recorder = Recorder(setup.path, clock=clock, metadata=setup.metadata,
                                 view=setup.view, rotation=setup.rotation)  # fmt: skip
        self.recorder.open(os.fdopen(fd, "wb"))
        #: Each topic's name and type by its number, and whether its messages are decoded.
        self.topics: dict[int, tuple[str, type[Any], bool]] = {}
        #: Messages written but not drawn (JSON that does not decode: not finite).
        self.undrawn = 0

    def topic(self, number: int, topic: str, kind: type[Any]) -> None:
        """Messages numbered ``number`` are ``kind`` on ``topic``."""
        view = self.recorder.view
        decoded = topic == ANCHOR_CONFIG.name or (view is not None and view.shows(kind))
        self.topics[number] = (topic, kind, decoded)

    def messages(self, payload: bytes) -> None:
        """Write each message of a MESSAGES frame."""
        recorder, topics, view = self.recorder, self.topics, self.recorder.view
        decode, unpack, head = messages.decode, _RECORD.unpack_from, _RECORD.size
        offset, end, data_of = 0, len(payload), memoryview(payload)
        while offset < end:
            number, stamp, size = unpack(payload, offset)
            offset += head
            data = bytes(data_of[offset : offset + size])
            offset += size
            topic, kind, decoded = topics[number]
            message = None
            if decoded or (view is not None and not view.started):
                try:
                    message = decode(kind, data)
                except messages.DecodeError:
                    self.undrawn += 1  # not finite (written as null): nothing the scene draws
            recorder.take(topic, stamp, message, kind, data)

    def progress(self) -> None:
        recorder = self.recorder
        paths = [str(p) for p in recorder.paths]
        written = recorder.counters["written"]
        _report(self.out, written=written, paths=paths, rejected=dict(recorder.rejected))

    def close(self) -> None:
        """Finish the file; the last report, and the failure if there was one."""
        recorder = self.recorder
        recorder.close()
        if self.undrawn:
            log.warning("%d messages recorded but not drawn in the Foxglove scene: not finite",
                        self.undrawn)  # fmt: skip
        self.progress()
        if recorder.failure is not None:
            _report(self.out, failure=str(recorder.failure))


def main() -> int:
    """The child's entry (``FD``, the recording's, its argument)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run's Ctrl-C: finish at the input's end
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    return serve(int(sys.argv[1]), sys.stdin.buffer, sys.stdout)
