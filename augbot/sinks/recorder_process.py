"""The recorder in a process of its own: the recording and its Foxglove scene on another core.

At full speed (a simulation or a replay with ``--speed max``) the recorder costs about as much
as all the estimators together, most of it the Foxglove scene drawn from each estimate. With
``record.process`` (``auto``: at full speed, on a machine of more than one core, outside a pool
of workers that already takes every core), the run's process only encodes each message's JSON
— the bytes the recording holds — and hands them down a pipe; a child process decodes what
the scene shows, draws it, and writes the file with the same
:class:`~augbot.recording.session.RecordingSession` as inline: the same records in the same
order, so the same file (its metadata aside, which holds the setting).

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
import json
import logging
import os
import pickle
import select
import struct
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Protocol, Self

from augbot.core import forking
from augbot.core.forking import Forked
from augbot.errors import RecordingError
from augbot.recording.files import record_encoder, unwritable
from augbot.recording.pipe import (
    BUFFER_LIMIT,
    CHILD,
    FRAME,
    FRAME_BYTES,
    MESSAGES,
    PACKAGE_ROOT,
    PIPE_BYTES,
    RECORD,
    SETUP,
    TOPIC,
    Setup,
    forked_main,
)  # fmt: skip

if TYPE_CHECKING:
    from augbot.core.bus import Subscription
    from augbot.recording.session import RecordingSession

log = logging.getLogger(__name__)


class Piped:
    """The run's end of a recorder process: sends it the messages, takes its reports.

    Nothing here awaits while messages flow: the pipes are written and read without blocking
    between batches, so the run's tasks take turns exactly as with the recorder inline (which
    decides the order of the estimators' messages in the file).
    """

    def __init__(self, session: RecordingSession, process: Child) -> None:
        #: The run's view of the files: their names, refusals and failure, as reported.
        self.session = session
        self.process = process
        assert process.stdin is not None
        assert process.stdout is not None
        self._in = process.stdin.fileno()
        self._out = process.stdout.fileno()
        for fd in (self._in, self._out):
            os.set_blocking(fd, False)
            forking.widen_pipe(fd, PIPE_BYTES)
        #: What the child has not taken yet (it starts in about a fifth of a second).
        self._pending = bytearray()
        self._said = bytearray()
        self._topics: dict[str, tuple[int, Callable[[Any], bytes]]] = {}
        #: Messages the child has written, from its last report.
        self.written = 0
        #: Whether :meth:`close` has begun (it is idempotent).
        self.closed = False
        self._gone = False

    @classmethod
    def start(cls, session: RecordingSession, stream: IO[bytes]) -> Self:
        """Start the child on ``stream`` (the recording, created), and send it its setup;
        :class:`OSError` if it cannot be started (``stream`` is closed either way)."""
        fd = stream.fileno()
        try:
            process = forked(fd) or _started(fd)
        finally:
            stream.close()  # the child has its own copy
        how = "forked" if isinstance(process, Forked) else "started afresh"
        log.debug("%s: the recorder's process %d, %s", session.path, process.pid, how)
        piped = cls(session, process)
        level = logging.getLogger("augbot").getEffectiveLevel()
        live = session.clock is not None
        setup = Setup(session.path, session.metadata, session.view, session.rotation, live, level)
        piped._send(SETUP, pickle.dumps(setup))
        return piped

    def _send(self, kind: int, payload: bytes | bytearray) -> None:
        if not self._gone:
            self._pending += FRAME.pack(kind, len(payload))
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
                # wait for room, and hear the child meanwhile: a child whose own reports filled
                # their pipe would stop reading, and each would wait on the other
                readable, _, _ = select.select([self._out], [self._in], [])
                if readable:
                    self._listen()
                continue
            except OSError:  # a broken pipe: the child is gone
                self._gone = True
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
        session = self.session
        try:
            report = json.loads(line)
        except json.JSONDecodeError:
            log.warning("%s: the recorder's process said: %r", session.path, line)
            return
        if "log" in report:
            level, name, text = report["log"]
            logging.getLogger(name).log(level, "%s", text)
        if "written" in report:
            self.written = report["written"]
            session.paths[:] = [Path(p) for p in report["paths"]]
            session.path = session.paths[-1]
            session.rejected.update(report["rejected"])
        if "failure" in report:
            self._gone = True
            session.fail(RecordingError(report["failure"]), said=True)

    async def run(self, subscription: Subscription, every_s: float) -> None:
        """Encode each message of ``subscription`` and send it, until it ends or writing fails."""
        session = self.session
        topics = self._topics
        pack = RECORD.pack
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
                    reason = unwritable(session.path, topic, stamp)
                    reason.__cause__ = exc
                    session.reject(topic, reason)
                    continue
                frame += data
            if len(frame) > at_once:
                self._send(MESSAGES, frame)
                frame = bytearray()
                self._push()
                self._listen()
                if self._gone and session.failure is None:
                    self._lost()
                if session.failure is not None:
                    return
        if frame:
            self._send(MESSAGES, frame)

    def _lost(self) -> None:
        """The child took no more: say so now, with its exit code once it has one."""
        code = self.process.poll()
        ended = "stopped reading" if code is None else f"ended with exit code {code}"
        self.session.fail(RecordingError(f"{self.session.path}: the recorder's process {ended}"))

    def _topic(
        self, topic: str, kind: type[Any], frame: bytearray
    ) -> tuple[int, Callable[[Any], bytes]]:
        """Number ``topic`` (its messages' ``kind``) for the child, after what ``frame`` holds."""
        if frame:
            self._send(MESSAGES, frame)
        number = len(self._topics)
        self._send(TOPIC, pickle.dumps((number, topic, kind)))
        known = self._topics[topic] = (number, record_encoder(kind))
        return known

    async def close(self) -> None:
        """Send the rest, end the child's input, wait for it to finish the file and report (in
        a thread: the bus has ended, nothing the run does now changes the file)."""
        if self.closed:
            return
        self.closed = True
        await asyncio.to_thread(self._finish)
        if self.process.returncode != 0 and self.session.failure is None:
            self._lost()

    def _finish(self) -> None:
        self._push(wait=True)
        assert self.process.stdin is not None
        with contextlib.suppress(OSError):
            self.process.stdin.close()
        self._listen(wait=True)
        self.process.wait()
        assert self.process.stdout is not None
        self.process.stdout.close()


class Child(Protocol):
    """What the run uses of its child: a :class:`subprocess.Popen`, or a :class:`Forked`."""

    @property
    def pid(self) -> int: ...
    @property
    def stdin(self) -> IO[bytes] | None: ...
    @property
    def stdout(self) -> IO[bytes] | None: ...
    @property
    def returncode(self) -> int | None: ...
    def poll(self) -> int | None: ...
    def wait(self) -> int: ...
    def kill(self) -> None: ...


#: Fork the child from the run's process where that is safe (False: always start it afresh).
FORK = True


def forked(fd: int) -> Forked | None:
    """The child forked from this process, the recording open on ``fd``: it starts at once,
    with everything imported (started afresh, it imports the recording's modules first: 0.15 s
    on a quiet machine, 0.35 on a busy one, of a run of about a second). None where forking is
    not safe: a process with other threads (a lock one of them holds would stay held in the
    child), or a system other than Linux (macOS's own libraries are not safe to use after a
    fork without an exec); the child is then started afresh."""
    if not FORK or not forking.safe():
        return None
    source, feed = os.pipe()
    answers, reports = os.pipe()
    try:
        pid = forking.fork(lambda: forked_main(fd, source, reports), keep=(fd, source, reports))
    except OSError:
        for end in (source, feed, answers, reports):
            os.close(end)
        raise
    os.close(source)
    os.close(reports)
    return Forked(pid, os.fdopen(feed, "wb"), os.fdopen(answers, "rb"))


def _started(fd: int) -> subprocess.Popen[bytes]:
    """The child started afresh: this interpreter, the recorder's module."""
    path = os.pathsep.join(p for p in (PACKAGE_ROOT, os.environ.get("PYTHONPATH")) if p)
    return subprocess.Popen(  # noqa: S603 - this interpreter, our own module
        [sys.executable, "-c", CHILD, str(fd)], stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, pass_fds=(fd,), env={**os.environ, "PYTHONPATH": path},
        start_new_session=True,  # a terminal's Ctrl-C is the run's, not the child's
    )  # fmt: skip
