"""A serial device that may vanish: opened with backoff, read by lines, written paced.

A USB cable pulled out makes reads fail or end; the link then closes, waits (capped exponential
backoff), reopens the same path (udev's stable names make the re-plugged device reappear there)
and the source starts the device again. Transport apart from framing: the opener returns asyncio
stream objects, so tests drive real pseudo-terminals and unit tests plain stream readers.
pyserial-asyncio is imported only when a real port is opened.
"""

from __future__ import annotations

import asyncio
import importlib
import logging
import time
from collections import Counter, deque
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from augbot.codecs import LineError
from augbot.errors import DeviceError
from augbot.messages import Counter as DiagnosticCounter
from augbot.messages import Diagnostics
from augbot.sources import Source
from augbot.topics import DIAGNOSTICS, Topic

log = logging.getLogger(__name__)

Streams = tuple[asyncio.StreamReader, asyncio.StreamWriter]
Opener = Callable[[], Awaitable[Streams]]

#: Longest line kept; a device spewing garbage without newlines cannot grow memory.
MAX_LINE = 4096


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
    ) -> None:
        self.name = name
        self._opener = opener
        self._backoff = backoff_s
        self._sleep = sleep
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        #: Times the device was lost and found again.
        self.reconnects = 0
        self.connected = False

    async def connect(self) -> None:
        """Open the device, retrying with capped exponential backoff until it is there."""
        delay, longest = self._backoff
        failures = 0
        while True:
            try:
                self._reader, self._writer = await self._opener()
            except DeviceError:
                raise  # a missing library, not a missing device
            except Exception as exc:  # noqa: BLE001 - OSError, SerialException, ...: not there yet
                failures += 1
                if failures == 1:
                    log.warning("%s: cannot open (%s); retrying", self.name, exc)
                await self._sleep(delay)
                delay = min(delay * 2, longest)
                continue
            if failures:
                log.info("%s: open again after %d attempts", self.name, failures + 1)
            self.connected = True
            return

    async def readline(self, wait_s: float | None = None) -> bytes | None:
        """The next line (without its end), or None when ``wait_s`` passed with none.

        Raises :class:`Disconnected` when the device went away.
        """
        reader = self._reader
        if reader is None:
            raise Disconnected(self.name)
        try:
            if wait_s is None:
                line = await reader.readuntil(b"\n")
            else:
                line = await asyncio.wait_for(reader.readuntil(b"\n"), wait_s)
        except TimeoutError:
            return None
        except asyncio.IncompleteReadError as exc:
            raise Disconnected(f"{self.name}: the device closed") from exc
        except asyncio.LimitOverrunError as exc:
            # no line end within the stream's buffer: hand on what there is; it will not parse
            return (await reader.readexactly(exc.consumed))[:MAX_LINE]
        except Exception as exc:
            raise Disconnected(f"{self.name}: {exc}") from exc
        return line[:MAX_LINE].rstrip(b"\r\n")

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


class SerialLineSource(Source):
    """A source that reads lines from a :class:`SerialLink` and turns them into messages.

    Subclasses set :attr:`topics` and implement :meth:`_parse` (and, if the device needs it,
    :meth:`_start` and :meth:`_stop`). Lost devices are reconnected and started again; every line
    is counted by what became of it, and the counters go to /diagnostics every 10 s and whenever
    a line is rejected.
    """

    kind = "serial"

    def __init__(self, link: SerialLink, *, clock: Callable[[], int] = time.time_ns) -> None:
        self.link = link
        self._clock = clock
        self._ready = False
        self._closed = False
        self._pending: deque[tuple[Topic[Any], Any]] = deque()
        self._next_report_ns = 0
        #: Lines by what became of them, and reconnections.
        self.counts: Counter[str] = Counter()

    @property
    def counters(self) -> Mapping[str, int]:
        """Lines by what became of them (frames, skipped_*, rejected), and reconnections."""
        return self.counts

    async def __anext__(self) -> tuple[Topic[Any], Any]:
        while not self._pending:
            if self._closed:
                raise StopAsyncIteration
            try:
                if not self._ready:
                    await self.link.connect()
                    await self._start()
                    self._ready = True
                line = await self.link.readline()
            except Disconnected:
                self._ready = False
                await self._lost()
                continue
            if line is not None:
                self._take(line)
        return self._pending.popleft()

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
            self.counts["rejected"] += 1
            log.warning("%s: rejected line %r: %s", self.link.name, line[:120], exc)
            self._report(stamp, f"rejected {line[:80]!r}: {exc}")
            return None
        if out is None:
            return None
        self._pending.append(out)
        if stamp >= self._next_report_ns:
            self._report(stamp, "ok")
        return out[0]

    def _parse(self, line: bytes, stamp_ns: int) -> tuple[Topic[Any], Any] | None:
        raise NotImplementedError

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
