"""A serial device that may vanish: opened with backoff, read by lines, written paced.

A USB cable pulled out makes reads fail or end; the link then closes, waits (capped exponential
backoff), reopens the same path (udev's stable names make the re-plugged device reappear there)
and the source starts the device again. Transport apart from framing: the opener returns asyncio
stream objects, so tests drive real pseudo-terminals and unit tests plain stream readers.
pyserial-asyncio is imported only when a real port is opened.
"""

from __future__ import annotations

import asyncio
import errno
import importlib
import logging
import os
import re
import stat
import termios
import time
from collections import Counter, deque
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from augbot.codecs import LineError
from augbot.core.clock import now_ns
from augbot.errors import ConfigError, DeviceError
from augbot.messages import Counter as DiagnosticCounter
from augbot.messages import Diagnostics
from augbot.sources import Source
from augbot.topics import DIAGNOSTICS, Topic

log = logging.getLogger(__name__)

Streams = tuple[asyncio.StreamReader, asyncio.StreamWriter]
Opener = Callable[[], Awaitable[Streams]]

#: Longest line kept; a device spewing garbage without newlines cannot grow memory.
MAX_LINE = 4096
#: The most read from the port at once (the stream's own buffer limit): a line this long with
#: no end in it is handed on as it is.
READ_LIMIT = 65_536
#: A port that stays unopenable is said again at most this often (s).
REMIND_S = 600.0


def serial_opener(port: str, baud: int) -> Opener:
    """An opener for a real serial port (or a pseudo-terminal) through pyserial-asyncio."""

    async def open_port() -> Streams:
        try:
            serial_asyncio = importlib.import_module("serial_asyncio")
        except ImportError as exc:
            raise DeviceError("robot mode needs pyserial-asyncio: pip install augbot") from exc
        reader, writer = await serial_asyncio.open_serial_connection(url=port, baudrate=baud)
        return reader, writer

    return open_port


def check_port(port: str, key: str) -> None:
    """Refuse at start a port that can never be a serial device: a directory, a regular file, a
    device that is not a terminal (``/dev/null``). A port that is not there yet passes (USB can
    come later), as does a pyserial URL (``socket://``, ``rfc2217://``)."""
    if "://" in port:
        return
    try:
        mode = os.stat(port).st_mode
    except FileNotFoundError:
        return
    except OSError as exc:
        raise ConfigError(f"{key} = {port!r}: cannot be read ({exc.strerror})") from exc
    kinds = {
        stat.S_ISDIR: "a directory",
        stat.S_ISREG: "a regular file",
        stat.S_ISFIFO: "a pipe",
        stat.S_ISSOCK: "a socket",
        stat.S_ISBLK: "a block device",
    }
    for test, what in kinds.items():
        if test(mode):
            raise ConfigError(f"{key} = {port!r}: {what}, not a serial device")
    if not stat.S_ISCHR(mode):
        return
    try:
        fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return  # busy or not permitted now: the link says so when it opens, and retries
    try:
        termios.tcgetattr(fd)
    except termios.error as exc:
        if exc.args and exc.args[0] == errno.ENOTTY:
            raise ConfigError(f"{key} = {port!r}: not a serial device (ENOTTY: it is a "
                              "character device that is not a terminal)") from exc  # fmt: skip
    finally:
        os.close(fd)


class Disconnected(Exception):  # noqa: N818 - a state, handled by reconnecting
    """The device went away; the link reconnects."""


class SerialLink:
    """Lines from one serial device, reconnecting whenever it vanishes."""

    def __init__(
        self,
        name: str,
        opener: Opener,
        *,
        backoff_s: tuple[float, float] = (0.2, 5.0),
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.name = name
        self._opener = opener
        self._backoff = backoff_s
        self._sleep = sleep
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        #: Lines read ahead of the caller, and the start of the next one.
        self._lines: deque[bytes] = deque()
        self._partial = b""
        #: Times the device was lost and found again.
        self.reconnects = 0
        #: Attempts to open it that failed, over the whole run.
        self.open_failures = 0
        self.connected = False
        self._monotonic = monotonic
        self._delay = backoff_s[0]
        self._failing = 0
        self._reminded_at = 0.0

    async def connect(self) -> None:
        """Open the device, retrying with capped exponential backoff until it is there."""
        while not await self.try_open():
            pass

    async def try_open(self) -> bool:
        """One attempt to open the device; on failure it is counted, said (the first time, then
        at most every :data:`REMIND_S`), and the backoff waited before False is returned."""
        try:
            self._reader, self._writer = await self._opener()
        except DeviceError:
            raise  # a missing library, not a missing device
        except Exception as exc:  # noqa: BLE001 - OSError, SerialException, ...: not there yet
            self.open_failures += 1
            self._failing += 1
            now = self._monotonic()
            if self._failing == 1:
                log.warning("%s: cannot open (%s); retrying", self.name, exc)
                self._reminded_at = now
            elif now - self._reminded_at >= REMIND_S:
                log.warning(
                    "%s: still cannot open after %d attempts (%s); retrying",
                    self.name,
                    self._failing,
                    exc,
                )
                self._reminded_at = now
            await self._sleep(self._delay)
            self._delay = min(self._delay * 2, self._backoff[1])
            return False
        if self._failing:
            log.info("%s: open again after %d attempts", self.name, self._failing + 1)
        self._failing = 0
        self._delay = self._backoff[0]
        self.connected = True
        return True

    async def readline(self, wait_s: float | None = None) -> bytes | None:
        """The next line (without its end), or None when ``wait_s`` passed with none.

        Raises :class:`Disconnected` when the device went away.

        The port is read in chunks of what has arrived, split into lines here: a burst of many
        lines (a backlog after a reconnection, a fast device) costs one read and one timeout,
        not one of each per line. A line longer than :data:`READ_LIMIT` without its end is
        handed on as far as it came (cut to :data:`MAX_LINE`); it will not parse.
        """
        lines = self._lines
        if lines:
            return lines.popleft()
        reader = self._reader
        if reader is None:
            raise Disconnected(self.name)
        deadline = None if wait_s is None else asyncio.get_running_loop().time() + wait_s
        chunk = b""
        try:
            async with asyncio.timeout_at(deadline):  # no extra task per read, as wait_for makes
                while not lines:
                    chunk = await reader.read(READ_LIMIT)
                    if not chunk:
                        break
                    self._split(chunk)
        except TimeoutError:
            return None
        except Exception as exc:
            raise Disconnected(f"{self.name}: {exc}") from exc
        if not chunk:
            raise Disconnected(f"{self.name}: the device closed")
        return lines.popleft()

    def _split(self, chunk: bytes) -> None:
        """``chunk``'s complete lines into :attr:`_lines`, the rest kept for the next."""
        *complete, rest = (self._partial + chunk).split(b"\n")
        self._lines.extend(line[:MAX_LINE].rstrip(b"\r\n") for line in complete)
        if len(rest) >= READ_LIMIT:  # no line end in sight: hand on what there is
            self._lines.append(rest[:MAX_LINE])
            rest = b""
        self._partial = rest

    async def write(self, data: bytes, *, pace_s: float = 0.0) -> None:
        """Write ``data``, one byte at a time ``pace_s`` apart when the device needs it."""
        writer = self._writer
        if writer is None:
            raise Disconnected(self.name)
        try:
            if pace_s <= 0:
                writer.write(data)
                await writer.drain()
                return
            for byte in data:
                writer.write(bytes((byte,)))
                await writer.drain()
                await self._sleep(pace_s)
        except Exception as exc:
            raise Disconnected(f"{self.name}: {exc}") from exc

    async def lost(self) -> None:
        """Close after a disconnection, count it; :meth:`connect` follows."""
        self.reconnects += 1
        log.warning("%s: device lost; reconnecting", self.name)
        await self.close()

    async def close(self) -> None:
        """Close the port. Idempotent."""
        writer, self._writer, self._reader = self._writer, None, None
        self._lines.clear()
        self._partial = b""
        self.connected = False
        if writer is None:
            return
        try:
            writer.close()
            await asyncio.wait_for(writer.wait_closed(), 1.0)
        except Exception as exc:  # noqa: BLE001 - closing a vanished device fails in many ways
            log.debug("%s: close: %s", self.name, exc)


#: Sources report their counters on /diagnostics at most this often.
DIAGNOSTICS_EVERY_NS = 10_000_000_000
#: A rejected line is logged at most once per reason this often; the count of the others follows.
LOG_EVERY_NS = 10_000_000_000
#: Rejections are reported on /diagnostics at most this often.
REJECTION_REPORT_EVERY_NS = 1_000_000_000


def _reason(why: str) -> str:
    """A rejection's reason without its values: what rejections are grouped by in the log."""
    return re.sub(r"[-+]?[0-9][0-9a-fA-FxX.e+]*|'[^']*'|\"[^\"]*\"", "#", why)[:80]


class SerialLineSource(Source):
    """A source that reads lines from a :class:`SerialLink` and turns them into messages.

    Subclasses set :attr:`topics` and implement :meth:`_parse` (and, if the device needs it,
    :meth:`_start` and :meth:`_stop`). Lost devices are reconnected and started again; every line
    is counted by what became of it, and the counters go to /diagnostics every 10 s and whenever
    a line is rejected.
    """

    kind = "serial"

    #: Whether :meth:`_start` can bring a stalled device back without reopening its port.
    restartable = False

    def __init__(
        self,
        link: SerialLink,
        *,
        clock: Callable[[], int] = now_ns,
        stall_s: float | None = None,
    ) -> None:
        self.link = link
        self._clock = clock
        #: No message for this long with the port open: a stall (see :meth:`_stalled`).
        self.stall_s = stall_s
        self._alive_at = 0.0
        self._stalls_in_a_row = 0
        self._ready = False
        self._closed = False
        self._flowing = False
        self._pending: deque[tuple[Topic[Any], Any]] = deque()
        self._next_report_ns = 0
        #: Rejection reason → (when it was last logged, how many since).
        self._quiet: dict[str, tuple[int, int]] = {}
        self._last_rejection_report_ns = -REJECTION_REPORT_EVERY_NS
        #: Lines by what became of them, and reconnections.
        self.counts: Counter[str] = Counter()

    @property
    def counters(self) -> Mapping[str, int]:
        """Lines by what became of them (frames, skipped_*, rejected), and reconnections."""
        return self.counts

    async def __anext__(self) -> tuple[Topic[Any], Any]:
        loop = asyncio.get_running_loop()
        while not self._pending:
            if self._closed:
                raise StopAsyncIteration
            try:
                if not self._ready:
                    if not await self.link.try_open():
                        self._open_failed()
                        continue
                    await self._start()
                    self._ready = True
                    self._alive_at = loop.time()
                wait = None
                if self.stall_s is not None:
                    wait = max(self._alive_at + self.stall_s - loop.time(), 0.001)
                line = await self.link.readline(wait)
                if line is None:
                    await self._stalled(loop.time() - self._alive_at)
                    continue
            except Disconnected:
                self._ready = False
                await self._lost()
                continue
            topic = self._take(line)
            if topic is not None and topic is not DIAGNOSTICS:
                self._alive_at = loop.time()
                if not self._flowing:
                    log.info("%s: data flowing", self.link.name)
                    self._flowing = True
                if self._stalls_in_a_row:
                    log.info("%s: data flowing again", self.link.name)
                    self._stalls_in_a_row = 0
        return self._pending.popleft()

    def _open_failed(self) -> None:
        """Counted (``open_failures``), and on /diagnostics every so often while it lasts."""
        self.counts["open_failures"] = self.link.open_failures
        stamp = self._clock()
        if stamp >= self._next_report_ns:
            self._report(stamp, f"cannot open {self.link.name} ({self.link.open_failures} tries)")

    async def _stalled(self, silent_s: float) -> None:
        """No message for :attr:`stall_s` with the port open. First (for a device that can be
        started again) re-initialise it; if it stays silent, close the port, to be reopened."""
        self._stalls_in_a_row += 1
        restart = self.restartable and self._stalls_in_a_row == 1
        counter, action = (
            ("stall_restarts", "starting the device again")
            if restart
            else ("stall_reopens", "reopening the port")
        )
        self.counts[counter] += 1
        log.warning(
            "%s: nothing for %.1f s with the port open: %s", self.link.name, silent_s, action
        )
        self._report(self._clock(), f"stalled {silent_s:.1f} s: {action}")
        if restart:
            await self._start()
        else:
            self._stalls_in_a_row = 0
            self._ready = False
            await self.link.close()
        self._alive_at = asyncio.get_running_loop().time()

    async def _lost(self) -> None:
        await self.link.lost()
        self.counts["reconnects"] += 1

    def _take(self, line: bytes) -> Topic[Any] | None:
        """Parse one line into the pending queue; the topic of the message it gave, if any.

        A diagnostics report may follow the message in the queue; the topic returned is the
        message's own.
        """
        stamp = self._clock()
        try:
            out = self._parse(line, stamp)
        except LineError as exc:
            self._rejected(stamp, line, str(exc))
            return None
        except Exception as exc:  # noqa: BLE001 - a parser bug must not end the process
            self.counts["parser_errors"] += 1
            self._rejected(stamp, line, f"the parser failed: {type(exc).__name__}: {exc}")
            return None
        if out is None:
            return None
        self._pending.append(out)
        if stamp >= self._next_report_ns:
            self._report(stamp, "ok")
        return out[0]

    def _rejected(self, stamp: int, line: bytes, why: str) -> None:
        """Count a rejected line; log it, one line per reason per :data:`LOG_EVERY_NS` (with how
        many of that reason since), and report the counters at most once a second."""
        self.counts["rejected"] += 1
        reason = _reason(why)
        since = self._quiet.get(reason)
        if since is None or stamp - since[0] >= LOG_EVERY_NS:
            more = (
                f" (and {since[1]} more like it since the last such line)"
                if since and since[1]
                else ""
            )
            log.warning("%s: rejected line %r: %s%s", self.link.name, line[:120], why, more)
            self._quiet[reason] = (stamp, 0)
        else:
            self._quiet[reason] = (since[0], since[1] + 1)
        if stamp - self._last_rejection_report_ns >= REJECTION_REPORT_EVERY_NS:
            self._last_rejection_report_ns = stamp
            self._report(stamp, f"rejected {line[:80]!r}: {why}")

    def _parse(self, line: bytes, stamp_ns: int) -> tuple[Topic[Any], Any] | None:
        raise NotImplementedError

    def final(self) -> list[tuple[Topic[Any], Any]]:
        """Its counters as they are at the end."""
        counters = tuple(DiagnosticCounter(k, v) for k, v in sorted(self.counts.items()))
        component = f"source:{self.kind} {self.link.name}"
        return [(DIAGNOSTICS, Diagnostics(self._clock(), component, "info", "final", counters))]

    def _report(self, stamp: int, note: str) -> None:
        self._next_report_ns = stamp + DIAGNOSTICS_EVERY_NS
        counters = tuple(DiagnosticCounter(k, v) for k, v in sorted(self.counts.items()))
        level = "info" if note == "ok" else "warn"
        component = f"source:{self.kind} {self.link.name}"
        self._pending.append((DIAGNOSTICS, Diagnostics(stamp, component, level, note, counters)))

    async def _start(self) -> None:
        """Bring the device to streaming (nothing, for a device that always streams)."""

    async def _stop(self) -> None:
        """Leave the device as it was found (nothing, by default)."""

    async def aclose(self) -> None:
        """Stop the device's stream if this source started it; close the port. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.link.connected:
            try:
                await asyncio.wait_for(self._stop(), 1.0)
            except (Disconnected, TimeoutError):
                log.warning("%s: could not leave the device as found", self.link.name)
        await self.link.close()
