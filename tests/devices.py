"""Fake serial devices on real pseudo-terminals: a DWM1001 in shell mode and a micro:bit.

Each device owns a pty pair; augbot opens the slave side through a stable symlink (as udev's
``/dev/augbot-uwb`` would be), the device reads and writes the master side. Unplugging closes the
pair and removes the link; plugging in makes a new pair and points the link at it, so the
re-plugged device appears at the same path, as a real one does.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import random
import tty
from collections.abc import Callable
from pathlib import Path
from typing import Any

BANNER = (
    b"\r\n\r\nDWM1001 TWR Real Time Location System\r\n\r\n"
    b"Copyright :  2016-2019 LEAPS and Decawave\r\n"
    b"License   :  Please visit https://decawave.com/dwm1001_license\r\n"
    b"Compiled  :  Mar 18 2019 11:55:54\r\n\r\n"
    b"Help      :  ? or help\r\n\r\n"
)
PROMPT = b"dwm> "
ANCHORS = [
    ("1151", 5.0, 8.0, 2.25),
    ("0CA8", 0.0, 8.0, 2.25),
    ("111C", 5.0, 0.0, 2.25),
    ("1150", 0.0, 0.0, 2.25),
]


def lec_line(ranges: list[float], pos: tuple[float, float, float, int] | None) -> str:
    parts = [f"DIST,{len(ranges)}"]
    for k, ((anchor, x, y, z), r) in enumerate(zip(ANCHORS, ranges, strict=False)):
        parts.append(f"AN{k},{anchor},{x:.2f},{y:.2f},{z:.2f},{r:.2f}")
    if pos is not None:
        parts.append(f"POS,{pos[0]:.2f},{pos[1]:.2f},{pos[2]:.2f},{pos[3]}")
    return ",".join(parts)


def les_line(ranges: list[float], pos: tuple[float, float, float, int] | None) -> str:
    parts = [
        f"{a}[{x:.2f},{y:.2f},{z:.2f}]={r:.2f}"
        for (a, x, y, z), r in zip(ANCHORS, ranges, strict=False)
    ]
    parts.append("le_us=2576")
    if pos is not None:
        parts.append(f"est[{pos[0]:.2f},{pos[1]:.2f},{pos[2]:.2f},{pos[3]}]")
    return " ".join(parts)


class PtyDevice:
    """A device on a pty pair, reachable at ``path``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.master: int | None = None
        self._slave: int | None = None
        self.received = bytearray()
        self.plugs = 0
        self._task: asyncio.Task[None] | None = None

    def plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self._slave = master, slave
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self.path.symlink_to(os.ttyname(slave))
        asyncio.get_running_loop().add_reader(master, self._readable)
        self.plugs += 1

    def unplug(self) -> None:
        if self.master is None:
            return
        asyncio.get_running_loop().remove_reader(self.master)
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def start_streaming(self) -> None:
        """Run :meth:`_stream` for as long as the device exists."""
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._stream())

    async def _stream(self) -> None:
        """What the device prints on its own."""

    def stop(self) -> None:
        """The device is gone for good."""
        if self._task is not None:
            self._task.cancel()
            self._task = None
        self.unplug()

    def send(self, data: bytes) -> None:
        if self.master is None:
            return
        with contextlib.suppress(OSError):  # nobody reading: a real UART drops it too
            os.write(self.master, data)

    async def send_all(self, lines: list[bytes], done: asyncio.Event) -> None:
        """Write every line, none dropped: as many as the pty's buffer takes at a time (the
        same bytes as a line per write, in a hundredth of the system calls), waiting whenever it
        is full."""
        data = memoryview(b"".join(lines))
        while data:
            if self.master is None:
                return
            try:
                written = os.write(self.master, data[:65536])
            except BlockingIOError:
                await asyncio.sleep(0.001)
                continue
            data = data[written:]
        done.set()

    def _readable(self) -> None:
        assert self.master is not None
        try:
            data = os.read(self.master, 4096)
        except OSError:
            return
        self.received += data
        self.on_input(data)

    def on_input(self, data: bytes) -> None:
        """What the device does with bytes it receives."""


class FakeDwm1001(PtyDevice):
    """A DWM1001 in UART shell mode: double ``\\r`` enters it, ``lec``/``les`` toggle streams."""

    def __init__(
        self,
        path: Path,
        *,
        rate_hz: float = 10.0,
        seed: int = 1,
        log_every: int = 7,
        corrupt_every: int = 11,
        streaming: str | None = None,
        position: tuple[float, float, float] | None = None,
    ) -> None:
        super().__init__(path)
        #: Where the tag is: its ranges are the true distances with 1 cm noise (None: random
        #: ranges, 1-9 m, that fit no position).
        self.position = position
        self.rate_hz = rate_hz
        self.rng = random.Random(seed)
        self.shell = streaming is not None
        self.streaming = streaming
        self.last_command = b""
        self._line = bytearray()
        self._crs: list[float] = []
        self.log_every = log_every
        self.corrupt_every = corrupt_every
        #: Every data line sent, in order, with what a correct parser makes of it.
        self.sent: list[tuple[str, list[float], tuple[float, float, float, int] | None]] = []
        self.commands: list[bytes] = []
        self._count = 0

    def plug(self) -> None:
        super().plug()
        # the first time as constructed; a re-plugged module has restarted: no shell, no stream
        if self.plugs > 1:
            self.shell, self.streaming = False, None
        self.start_streaming()

    def on_input(self, data: bytes) -> None:
        loop = asyncio.get_running_loop()
        for byte in data:
            char = bytes((byte,))
            if not self.shell:
                if char == b"\r":
                    now = loop.time()
                    self._crs = [t for t in self._crs if now - t < 1.0] + [now]
                    if len(self._crs) >= 2:
                        self.shell = True
                        self._crs.clear()
                        self.send(BANNER + PROMPT)
                continue
            if char == b"\r":
                command = bytes(self._line).strip() or self.last_command
                self._line.clear()
                self.send(command + b"\r\n")  # the echo
                if command:
                    self.commands.append(command)
                    self.last_command = command
                if command in (b"lec", b"les"):
                    wanted = command.decode()
                    self.streaming = None if self.streaming == wanted else wanted
                self.send(PROMPT)
            elif char != b"\n":
                self._line += char

    def reset(self) -> None:
        """The module restarts with its USB port left open: no shell, no stream, no word."""
        self.shell, self.streaming, self.last_command = False, None, b""

    async def _stream(self) -> None:
        while True:
            await asyncio.sleep(1.0 / self.rate_hz)
            if self.streaming is None or self.master is None:
                continue
            self._count += 1
            if self.log_every and self._count % self.log_every == 0:
                self.send(f"[{self._count:06d}.290 INF] uwb: tag rx\r\n".encode())
            if self.corrupt_every and self._count % self.corrupt_every == 0:
                self.send(b"DIST,4,AN0,1151,5.00,8.0\xff\x13,2.25\r\n")
            ranges = [round(self._range(anchor), 2) for anchor in ANCHORS]
            if self._count % 13 == 0:
                ranges[2] = 0.0  # the module's "no range this epoch"
            pos = None if self._count % 5 == 0 else (2.57, 1.98, 1.68, 100)
            make: Callable[..., str] = lec_line if self.streaming == "lec" else les_line
            line = make(ranges, pos)
            self.sent.append((line, ranges, pos))
            self.send(line.encode() + b"\r\n")

    def _range(self, anchor: tuple[str, float, float, float]) -> float:
        if self.position is None:
            return self.rng.uniform(1.0, 9.0)
        return math.dist(anchor[1:], self.position) + self.rng.gauss(0.0, 0.01)


class FakeMicrobit(PtyDevice):
    """A micro:bit printing its JSON lines, with a bad one now and then."""

    def __init__(self, path: Path, *, rate_hz: float = 50.0, bad_every: int = 9) -> None:
        super().__init__(path)
        self.rate_hz = rate_hz
        self.bad_every = bad_every
        self.sent: list[dict[str, float]] = []

    def plug(self) -> None:
        super().plug()
        self.start_streaming()

    async def _stream(self) -> None:
        k = 0
        while True:
            await asyncio.sleep(1.0 / self.rate_hz)
            if self.master is None:
                continue
            k += 1
            if self.bad_every and k % self.bad_every == 0:
                self.send(b'{"heading": 12, "accel_x": \r\n')
            reading = {
                "heading": (k * 7) % 360,
                "accel_x": -12,
                "accel_y": 4,
                "accel_z": 1021,
                "timestamp": k * 20,
            }
            self.sent.append(reading)
            self.send(json.dumps(reading).encode() + b"\r\n")


class RobotRun:
    """Robot mode on a fake DWM1001 (``lec`` at ``uwb_hz``) and micro:bit (``imu_hz``) on
    ptys at ``folder/uwb`` and ``folder/imu``, recording to ``record``: ``async with`` starts
    the devices and the run; :meth:`stop` asks the run to stop and returns its exit code."""

    def __init__(
        self,
        config: Any,
        folder: Path,
        record: Path,
        uwb_hz: float = 10.0,
        imu_hz: float = 50.0,
        tags: dict[str, tuple[float, float, float]] | None = None,
    ) -> None:
        self.config = config
        self.record = record
        #: With ``tags``: one DWM1001 per tag at ``folder/uwb-<tag>``, at the tag's position.
        self.uwbs = [
            FakeDwm1001(folder / ("uwb" if tags is None else f"uwb-{tag}"), rate_hz=uwb_hz,
                        streaming="lec", log_every=0, corrupt_every=0, position=position,
                        seed=k + 1)
            for k, (tag, position) in enumerate((tags or {"": None}).items())
        ]  # fmt: skip
        self.uwb = self.uwbs[0]
        self.imu = FakeMicrobit(folder / "imu", rate_hz=imu_hz, bad_every=0)
        self.supervisor: Any = None
        self._run: asyncio.Task[int] | None = None

    async def __aenter__(self) -> RobotRun:
        from augbot import runtime  # noqa: PLC0415

        for uwb in self.uwbs:
            uwb.plug()
        self.imu.plug()
        options = runtime.Options(mode="robot", record=self.record, progress=False)
        self.supervisor = runtime.Supervisor(runtime.build_graph(self.config, options))
        self._run = asyncio.create_task(self.supervisor.run())
        return self

    async def stop(self, reason: str) -> int:
        """Stop the run; its exit code."""
        assert self._run is not None
        self.supervisor.request_stop(reason)
        return await self._run

    async def __aexit__(self, *exc: object) -> None:
        if self._run is not None and not self._run.done():
            self.supervisor.request_stop("test over")
            with contextlib.suppress(Exception):
                await self._run
        for uwb in self.uwbs:
            uwb.stop()
        self.imu.stop()
