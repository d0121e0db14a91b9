"""The recorder's own process: what the run hands down its pipe, and the child that writes it.

The run's end is :class:`~augbot.sinks.recorder_process.Piped`. The child is forked from the
run's process where that is safe (:mod:`augbot.core.forking`: it starts at once, with everything
imported), or started afresh (``python -c "...; from augbot.recording.pipe import main; ..."``:
it imports this module and the recording's, not the config's, in about a fifth of a second).
Frames, each its kind and length: SETUP (a pickled :class:`Setup`), TOPIC (a topic's number,
name and record type, pickled), MESSAGES (messages, each its topic's number, stamp and JSON's
length, then the JSON). The child answers on its standard output (forked: a pipe of its own),
one JSON object a line: ``log`` (a log record for the run to log), ``written`` with ``paths``
and ``rejected`` (its progress), ``failure``.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import struct
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, BinaryIO

from augbot import messages
from augbot.core.forking import ignore_stops
from augbot.errors import RecordingError
from augbot.topics import ANCHOR_CONFIG

if TYPE_CHECKING:
    from augbot.recording.foxglove import FoxgloveView
    from augbot.recording.session import Rotation

log = logging.getLogger(__name__)

#: A frame down the pipe: its kind and length, then that many bytes.
FRAME = struct.Struct("<BI")
#: One message in a MESSAGES frame: its topic's number, stamp and JSON's length, then the JSON.
RECORD = struct.Struct("<HQI")
SETUP, TOPIC, MESSAGES = 0, 1, 2
#: The child's program (not ``-m``: its classes must be this module's, for unpickling).
CHILD = "import sys; from augbot.recording.pipe import main; sys.exit(main())"
#: Where ``augbot`` is imported from, for the child (which may not have it installed).
PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])
#: At full speed the messages go down the pipe in frames of about this many bytes.
FRAME_BYTES = 64 * 1024
#: The pipes' size asked for (Linux; 64 KB otherwise).
PIPE_BYTES = 1024 * 1024
#: At most this much waits for the child (it starts in about a fifth of a second; a minute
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


class _Reports(logging.Handler):
    """The child's log records, as report lines for the run's process to log."""

    def __init__(self, out: IO[str]) -> None:
        super().__init__()
        self.out = out

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if record.exc_info:
            text += "\n" + logging.Formatter().formatException(record.exc_info)
        _report(self.out, log=[record.levelno, record.name, text])


def _report(out: IO[str], **fields: Any) -> None:
    out.write(json.dumps(fields) + "\n")
    out.flush()


def _frames(source: BinaryIO) -> Iterator[tuple[int, bytes]]:
    """(kind, payload) of each whole frame; a frame cut short (the run died) ends them."""
    while len(head := source.read(FRAME.size)) == FRAME.size:
        kind, size = FRAME.unpack(head)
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
    try:  # until the input ends, or the file cannot be written (said, then the child ends)
        for kind, payload in frames:
            if kind == TOPIC:
                child.topic(*pickle.loads(payload))  # noqa: S301
            else:
                child.messages(payload)
                child.progress()
    except RecordingError as exc:
        child.session.fail(exc)
    child.close()
    return 0


class _Child:
    """The child's recording, and what it knows of the topics."""

    def __init__(self, fd: int, out: IO[str], setup: Setup) -> None:
        from augbot.recording.session import RecordingSession  # noqa: PLC0415 - the child's

        self.out = out
        root = logging.getLogger("augbot")
        root.handlers[:] = [_Reports(out)]  # forked, it had the run's
        root.setLevel(setup.log_level)
        root.propagate = False
        clock = time.monotonic if setup.live else None
        self.session = RecordingSession(setup.path, clock=clock, metadata=setup.metadata,
                                        view=setup.view, rotation=setup.rotation)  # fmt: skip
        self.session.open(os.fdopen(fd, "wb"))
        #: Each topic's name and type by its number, and whether its messages are decoded.
        self.topics: dict[int, tuple[str, type[Any], bool, Callable[[bytes], Any]]] = {}
        #: Messages written but not drawn (JSON that does not decode: not finite).
        self.undrawn = 0

    def topic(self, number: int, topic: str, kind: type[Any]) -> None:
        """Messages numbered ``number`` are ``kind`` on ``topic``."""
        view = self.session.view
        decoded = topic == ANCHOR_CONFIG.name or (view is not None and view.shows(kind))
        self.topics[number] = (topic, kind, decoded, messages.decoder(kind))

    def messages(self, payload: bytes) -> None:
        """Write each message of a MESSAGES frame."""
        session, topics, view = self.session, self.topics, self.session.view
        unpack, head = RECORD.unpack_from, RECORD.size
        offset, end, data_of = 0, len(payload), memoryview(payload)
        while offset < end:
            number, stamp, size = unpack(payload, offset)
            offset += head
            data = bytes(data_of[offset : offset + size])
            offset += size
            topic, kind, decoded, decode = topics[number]
            message = None
            if decoded or (view is not None and not view.started):
                try:
                    message = decode(data)
                except messages.DecodeError:
                    self.undrawn += 1  # not finite (written as null): nothing the scene draws
            session.take(topic, stamp, message, kind, data)

    def progress(self) -> None:
        session = self.session
        paths = [str(p) for p in session.paths]
        _report(self.out, written=session.written, paths=paths, rejected=dict(session.rejected))

    def close(self) -> None:
        """Finish the file; the last report, and the failure if there was one."""
        session = self.session
        session.close()
        if self.undrawn:
            log.warning("%d messages recorded but not drawn in the Foxglove scene: not finite",
                        self.undrawn)  # fmt: skip
        self.progress()
        if session.failure is not None:
            _report(self.out, failure=str(session.failure))


def main() -> int:
    """The child's entry (``FD``, the recording's, its argument)."""
    ignore_stops()  # the run's Ctrl-C: finish at the input's end
    code = serve(int(sys.argv[1]), sys.stdin.buffer, sys.stdout)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # the file is closed and synced: the interpreter's teardown is only a wait


def forked_main(fd: int, source: int, reports: int) -> int:
    """The child's work when forked from the run's process (``recorder_process.forked``, by
    :func:`augbot.core.forking.fork`, which keeps these three descriptors): the recording open
    on ``fd``, its input on ``source``, its reports to ``reports``; its exit code."""
    out = os.fdopen(reports, "w", encoding="utf-8")
    code = serve(fd, os.fdopen(source, "rb"), out)
    out.flush()
    return code
