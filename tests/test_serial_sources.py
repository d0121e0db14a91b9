"""The serial sources against fake devices on real pseudo-terminals, and the line parsers."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import random
import tty
from pathlib import Path
from typing import Any

import pytest

from augbot.codecs import LineError, dwm1001
from augbot.codecs.dwm1001 import Parsed, Skipped, parse_line
from augbot.codecs.microbit import parse_line as parse_microbit
from augbot.config import Config, load_config
from augbot.messages import UwbFrame
from augbot.recording import RecordingReader
from augbot.sources.dwm1001 import Dwm1001Source
from augbot.sources.microbit import MicrobitSource
from augbot.topics import IMU, UWB
from tests.conftest import estimators_off_but
from tests.devices import FakeDwm1001, FakeMicrobit, RobotRun

LES = ("1151[5.00,8.00,2.25]=6.48 0CA8[0.00,8.00,2.25]=6.51 111C[5.00,0.00,2.25]=3.18 "
       "1150[0.00,0.00,2.25]=3.16 le_us=2576 est[2.57,1.98,1.68,100]")  # fmt: skip
LEC = ("DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,0.00,8.00,2.25,6.50,AN2,111C,5.00,0.00,2.25,"
       "3.24,AN3,1150,0.00,0.00,2.25,3.19,POS,2.55,2.01,1.71,98")  # fmt: skip
LEP = "POS,2.57,2.00,1.67,97"


def config_for(uwb: Path | None = None, imu: Path | None = None, *extra: str) -> Config:
    sets = ["drive.enabled=false", *extra]
    if uwb is not None:
        sets.append(f"uwb.port='{uwb}'")
    if imu is not None:
        sets.append(f"imu.port='{imu}'")
    return load_config(None, sets)


# -- the parsers ------------------------------------------------------------------------------


def test_the_official_examples_parse_exactly() -> None:
    les = parse_line(LES)
    assert isinstance(les, Parsed)
    got = [(r.anchor_id, r.position.x, r.position.y, r.position.z, r.range_m) for r in les.ranges]
    assert got == [
        ("1151", 5.0, 8.0, 2.25, 6.48), ("0CA8", 0.0, 8.0, 2.25, 6.51),
        ("111C", 5.0, 0.0, 2.25, 3.18), ("1150", 0.0, 0.0, 2.25, 3.16),
    ]  # fmt: skip
    assert les.firmware is not None
    assert (les.firmware.position.x, les.firmware.position.y, les.firmware.position.z) == (
        2.57,
        1.98,
        1.68,
    )
    assert (les.firmware.quality, les.firmware.le_us, les.firmware.valid) == (100, 2576, True)
    lec = parse_line(LEC)
    assert isinstance(lec, Parsed)
    assert [r.range_m for r in lec.ranges] == [6.44, 6.50, 3.24, 3.19]
    assert [r.anchor_id for r in lec.ranges] == ["1151", "0CA8", "111C", "1150"]
    assert lec.firmware is not None and lec.firmware.quality == 98
    assert (lec.firmware.position.x, lec.firmware.position.y, lec.firmware.position.z) == (
        2.55,
        2.01,
        1.71,
    )
    lep = parse_line(LEP)
    assert isinstance(lep, Parsed) and lep.ranges == ()
    assert lep.firmware is not None and (lep.firmware.position.z, lep.firmware.quality) == (
        1.67,
        97,
    )


@pytest.mark.parametrize(
    ("line", "kind"),
    [("dwm> ", "prompt"), ("dwm> lec", "echo"), ("lec", "echo"), ("", "empty"),
     ("[000045.290 INF] cfg: acc", "log"), ("DWM1001 TWR Real Time Location System", "banner"),
     ("Copyright :  2016-2019 LEAPS and Decawave", "banner")],
)  # fmt: skip
def test_non_data_lines_are_skipped(line: str, kind: str) -> None:
    assert parse_line(line) == Skipped(kind)


def test_zero_and_nan_ranges_are_dropped_the_rest_kept() -> None:
    parsed = parse_line(
        "DIST,3,AN0,1151,5.00,8.00,2.25,0.00,AN1,0CA8,0.00,8.00,2.25,nan,AN2,111C,5.00,0.00,2.25,3.2"
    )
    assert isinstance(parsed, Parsed)
    assert [r.anchor_id for r in parsed.ranges] == ["111C"]
    assert parsed.dropped == 2


@pytest.mark.parametrize(
    "line",
    ["DIST,4,AN0,1151,5.00,8.00,2.25,6.44",
     "DIST,2,AN0,1151,5.00,8.00,2.25,6.44,AN2,0CA8,0,8,2,6.5",
     "DIST,1,AN0,1151,5.00,8.00,2.25,-3.0", "DIST,1,AN0,ZZZZZ,5.00,8.00,2.25,3.0",
     "POS,2.57,2.00", "POS,2.57,2.00,inf,97", "POS,1,2,3,101",
     "1151[5.00,8.00,2.25]=6.48 0CA8[0.00,8.0", "1151[5.00,8.00,2.25]=6.48 garbage",
     "est[1,2,3,100] 1151[5.00,8.00,2.25]=6.48", "\x00\x01\x02", "DIST,999999"],
)  # fmt: skip
def test_corrupt_lines_are_rejected_whole(line: str) -> None:
    with pytest.raises(LineError):
        parse_line(line)


def test_pos_without_a_quality_factor_keeps_the_ranges_and_the_fix() -> None:
    """Firmware that prints ``POS,x,y,z`` without a quality factor: before, the whole line was
    rejected and its three valid ranges lost."""
    line = ("DIST,3,AN0,8182,7.18,0.30,0.00,0.83,AN1,1C13,0.00,3.80,0.00,3.41,"
            "AN2,CA14,6.87,4.18,0.00,6.10,POS,0.83,0.52,0.00")  # fmt: skip
    parsed = parse_line(line)
    assert isinstance(parsed, Parsed)
    assert [(r.anchor_id, r.range_m) for r in parsed.ranges] == [
        ("8182", 0.83), ("1C13", 3.41), ("CA14", 6.10)
    ]  # fmt: skip
    assert parsed.firmware is not None
    assert (parsed.firmware.position.x, parsed.firmware.position.y) == (0.83, 0.52)
    assert parsed.firmware.quality is None  # unknown, not made up
    lep = parse_line("POS,0.83,0.52,0.00")
    assert isinstance(lep, Parsed) and lep.firmware is not None and lep.firmware.quality is None


def test_decawave_passes_a_fix_of_unknown_quality_unless_a_minimum_is_set() -> None:
    from augbot.estimators.decawave import Decawave  # noqa: PLC0415

    parsed = parse_line("POS,0.83,0.52,0.00")
    assert isinstance(parsed, Parsed)
    frame = parsed.frame(1, "t")
    assert len(Decawave.from_config(load_config(None)).update(frame)) == 1
    strict = Decawave.from_config(load_config(None, ["estimators.decawave.min_quality=50"]))
    assert strict.update(frame) == []
    assert strict.rejected["quality_unknown"] == 1


INSERTED = ",.[]=-0123456789eEnaNxDISTPOS \x00\xff"
REPLACED = "0123456789,.[]"


def mutate(rng: random.Random, line: str) -> str:
    """1-4 deletions, insertions or replacements at random places. Every draw is one
    ``rng.random()`` scaled (``randrange`` and ``choice`` cost ten times as much: half a million
    lines took 8 s to make)."""
    draw = rng.random
    chars = list(line)
    for _ in range(1 + int(draw() * 4)):
        op = draw()
        i = int(draw() * (len(chars) + 1))
        if op < 0.3 and chars:
            del chars[min(i, len(chars) - 1)]
        elif op < 0.6:
            chars.insert(i, INSERTED[int(draw() * len(INSERTED))])
        elif chars:
            chars[min(i, len(chars) - 1)] = REPLACED[int(draw() * len(REPLACED))]
    return "".join(chars)


def test_100k_random_and_mutated_lines_never_escape_and_valid_ones_still_parse() -> None:
    rng = random.Random(7)
    valid = [LES, LEC, LEP]
    outcomes = {"parsed": 0, "skipped": 0, "rejected": 0}
    for n in range(100_000):
        if n % 3 == 0:
            line = rng.randbytes(rng.randrange(0, 80)).decode("latin-1")
        else:
            line = mutate(rng, rng.choice(valid))
        try:
            result = parse_line(line.encode("latin-1"))
        except LineError:
            outcomes["rejected"] += 1
            continue
        outcomes["skipped" if isinstance(result, Skipped) else "parsed"] += 1
        if isinstance(result, Parsed):  # anything accepted is a well-formed frame
            assert all(math.isfinite(r.range_m) and r.range_m > 0 for r in result.ranges)
        if n % 1000 == 0:
            for good in valid:
                assert isinstance(parse_line(good), Parsed)
    assert outcomes["rejected"] > 50_000 and outcomes["parsed"] > 1000


def test_100k_random_and_mutated_microbit_lines() -> None:
    rng = random.Random(8)
    good = '{"heading": 93, "accel_x": -12, "accel_y": 4, "accel_z": 1021, "timestamp": 81234}'
    accepted = 0
    for n in range(100_000):
        line = (
            mutate(rng, good)
            if n % 2
            else "".join(chr(rng.randrange(0, 256)) for _ in range(rng.randrange(0, 60)))
        )
        try:
            reading = parse_microbit(line.encode("latin-1"))
        except LineError:
            continue
        accepted += 1
        assert 0 <= reading.heading_deg <= 360 and math.isfinite(reading.accel_x_mg)
    assert accepted > 100
    assert parse_microbit(good).heading_deg == 93


# -- the sources on pseudo-terminals ------------------------------------------------------------


async def collect(source: Any, frames: int, limit_s: float = 20.0) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []

    async def run() -> None:
        async for topic, message in source:
            out.append((topic.name, message))
            if sum(1 for t, _ in out if t != "/diagnostics") >= frames:
                return

    await asyncio.wait_for(run(), limit_s)
    return out


def test_dwm1001_source_enters_shell_mode_starts_lec_and_stops_it_on_close(tmp_path: Path) -> None:
    async def scenario() -> tuple[FakeDwm1001, list[tuple[str, Any]], Dwm1001Source]:
        device = FakeDwm1001(tmp_path / "augbot-uwb", rate_hz=50)
        device.plug()
        source = Dwm1001Source(config_for(tmp_path / "augbot-uwb").uwb[0], settle_s=0.2)
        async with source:
            out = await collect(source, 40)
            assert device.streaming == "lec"
        assert device.streaming is None  # left as it was found
        device.stop()
        return device, out, source

    device, out, source = asyncio.run(scenario())
    frames = [m for t, m in out if t == "/uwb"]
    assert device.commands[:1] == [b"lec"]
    assert b"\r\r" in bytes(device.received[:4])
    # every frame is one the device sent, value for value, zero ranges dropped
    sent = {line: (ranges, pos) for line, ranges, pos in device.sent}
    for frame in frames:
        assert isinstance(frame, UwbFrame)
        assert frame.tag_id == "tag0"
    by_ranges = {tuple(r for r in ranges if r): pos for ranges, pos in sent.values()}
    for frame in frames:
        key = tuple(r.range_m for r in frame.ranges)
        assert key in by_ranges
        pos = by_ranges[key]
        if pos is None:
            assert frame.firmware is None
        else:
            assert frame.firmware is not None and frame.firmware.quality == pos[3]
    assert source.counts["rejected"] >= 1  # the device sends corrupt lines
    assert (
        source.counts["skipped_log"] >= 1
        and source.counts["skipped_prompt"] + source.counts["skipped_echo"] >= 1
    )
    diagnostics = [m for t, m in out if t == "/diagnostics"]
    assert any("rejected" in d.message for d in diagnostics)


def test_a_module_already_streaming_is_left_streaming(tmp_path: Path) -> None:
    async def scenario() -> FakeDwm1001:
        device = FakeDwm1001(tmp_path / "uwb", rate_hz=50, streaming="les")
        device.plug()
        source = Dwm1001Source(
            config_for(tmp_path / "uwb", None, "uwb.stream='les'").uwb[0], settle_s=0.5
        )
        async with source:
            out = await collect(source, 10)
        assert sum(t == "/uwb" for t, _ in out) == 10
        device.stop()
        return device

    device = asyncio.run(scenario())
    assert device.commands == []  # never toggled it off
    assert device.streaming == "les"


def test_one_frame_in_the_settle_window_is_enough_to_leave_a_stream_alone(tmp_path: Path) -> None:
    """The first frame is followed by the first diagnostics report: it must still count.

    At 5 Hz a 0.3 s settle window holds exactly one frame. Before the fix that frame was missed
    (the report queued behind it hid it), so the source sent ``lec``, stopping the module's
    stream, and started it again: a gap at start and a stream left off at close.
    """

    async def scenario() -> tuple[FakeDwm1001, int]:
        device = FakeDwm1001(
            tmp_path / "uwb", rate_hz=5, streaming="lec", log_every=0, corrupt_every=0
        )
        device.plug()
        source = Dwm1001Source(config_for(tmp_path / "uwb").uwb[0], settle_s=0.3, pace_s=0.0)
        async with source:
            out = await collect(source, 3)
        device.stop()
        return device, sum(t == "/uwb" for t, _ in out)

    device, frames = asyncio.run(scenario())
    assert frames == 3
    assert device.commands == []  # nothing toggled
    assert device.streaming == "lec"  # left streaming, as it was found


async def uwb_frames(iterator: Any, count: int) -> None:
    """Read the source until ``count`` UWB frames came (10 s at most for each message)."""
    got = 0
    while got < count:
        topic, _ = await asyncio.wait_for(iterator.__anext__(), 10)
        got += topic is UWB


def test_100_unplug_replug_cycles_resume_each_time(tmp_path: Path) -> None:
    async def scenario() -> tuple[int, int]:
        device = FakeDwm1001(tmp_path / "uwb", rate_hz=100, log_every=0, corrupt_every=0)
        device.plug()
        source = Dwm1001Source(
            config_for(tmp_path / "uwb").uwb[0],
            backoff_s=(0.01, 0.05),
            pace_s=0.0,
            settle_s=0.05,
            confirm_s=1.0,
        )
        resumed = 0
        async with source:
            iterator = source.__aiter__()
            for _ in range(100):
                await uwb_frames(iterator, 3)  # frames flow...
                resumed += 1
                # ...the cable is pulled and plugged back
                device.unplug()
                await asyncio.sleep(0.02)
                device.plug()
            reconnects = source.counts["reconnects"]
        device.stop()
        return resumed, reconnects

    resumed, reconnects = asyncio.run(scenario())
    assert resumed == 100
    assert reconnects >= 99


def test_a_module_that_resets_with_its_port_open_is_started_again_20_times(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Before: a DWM1001 that reset or stalled with its USB port open was never noticed."""
    stall_s = 0.3

    async def scenario() -> tuple[list[float], Dwm1001Source]:
        device = FakeDwm1001(tmp_path / "uwb", rate_hz=50, log_every=0, corrupt_every=0)
        device.plug()
        settings = config_for(tmp_path / "uwb", None, f"uwb.stall_s={stall_s}").uwb[0]
        source = Dwm1001Source(settings, pace_s=0.0, settle_s=0.1, confirm_s=1.0)
        loop = asyncio.get_running_loop()
        recoveries: list[float] = []
        async with source:
            iterator = source.__aiter__()
            for _ in range(21):
                await uwb_frames(iterator, 3)
                if len(recoveries) < 20:
                    device.reset()
                    reset_at = loop.time()
                    while True:  # frames still in flight, then silence, then frames again
                        topic, _ = await asyncio.wait_for(iterator.__anext__(), 10)
                        if topic is UWB and loop.time() - reset_at > 0.1:
                            recoveries.append(loop.time() - reset_at)
                            break
        device.stop()
        return recoveries, source

    with caplog.at_level(logging.INFO):
        recoveries, source = asyncio.run(scenario())
    assert len(recoveries) == 20
    assert source.counts["stall_restarts"] == 20
    assert source.counts["stall_reopens"] == 0  # starting it again was enough each time
    stalls = [r for r in caplog.records if "nothing for" in r.getMessage()]
    assert len(stalls) == 20  # each stall logged once
    # the first data said once (what `augbot bench` waits for), each recovery once after it
    assert sum(m.endswith(": data flowing") for m in caplog.messages) == 1
    assert sum(m.endswith(": data flowing again") for m in caplog.messages) == 20


def test_a_silent_microbit_port_is_reopened(tmp_path: Path) -> None:
    async def scenario() -> tuple[MicrobitSource, int]:
        device = FakeMicrobit(tmp_path / "imu", rate_hz=100, bad_every=0)
        device.plug()
        source = MicrobitSource(config_for(None, tmp_path / "imu", "imu.stall_s=0.2").imu)
        after = 0
        async with source:
            iterator = source.__aiter__()
            await asyncio.wait_for(iterator.__anext__(), 10)
            task = device._task
            assert task is not None
            task.cancel()  # it stops printing; the port stays open
            device._task = None
            await asyncio.sleep(0.05)
            loop = asyncio.get_running_loop()
            loop.call_later(0.6, device.start_streaming)  # and prints again later
            while after < 20:
                topic, _ = await asyncio.wait_for(iterator.__anext__(), 10)
                after += topic is IMU
        device.stop()
        return source, after

    source, after = asyncio.run(scenario())
    assert after == 20  # samples again after the silence
    assert source.counts["stall_reopens"] >= 1  # the port was reopened, not left waiting


def test_a_parser_that_raises_costs_one_line_not_the_process(tmp_path: Path) -> None:
    """Defence in depth: any exception from a parser is a counted, rejected line."""

    async def scenario() -> tuple[int, MicrobitSource]:
        device = FakeMicrobit(tmp_path / "imu", rate_hz=100, bad_every=0)
        device.plug()
        source = MicrobitSource(config_for(None, tmp_path / "imu").imu)
        real = source._parse
        calls = 0

        def flaky(line: bytes, stamp: int) -> Any:
            nonlocal calls
            calls += 1
            if calls % 3 == 0:
                raise ZeroDivisionError("a bug")
            return real(line, stamp)

        source._parse = flaky  # type: ignore[method-assign]
        got = 0
        async with source:
            iterator = source.__aiter__()
            while got < 30:
                topic, _ = await asyncio.wait_for(iterator.__anext__(), 10)
                got += topic is IMU
        device.stop()
        return got, source

    got, source = asyncio.run(scenario())
    assert got == 30
    assert source.counts["parser_errors"] >= 14 and source.counts["rejected"] >= 14


def test_the_link_hands_on_every_line_of_a_burst_a_runaway_and_a_line_split_by_a_timeout() -> None:
    """Through a real pty: the port is read in chunks and split into lines by the link."""
    from augbot.sources.serial_link import MAX_LINE, READ_LIMIT, SerialLink, serial_opener  # noqa: PLC0415

    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)

    def write_all(data: bytes) -> None:  # in a thread: the pty holds a few kB, then blocks
        view = memoryview(data)
        while view:
            view = view[os.write(master, view) :]

    async def scenario() -> list[bytes | None]:
        loop = asyncio.get_running_loop()

        def send(data: bytes) -> asyncio.Future[None]:
            return loop.run_in_executor(None, write_all, data)

        link = SerialLink("test", serial_opener(name, 115200))
        await link.connect()
        got: list[bytes | None] = []
        sent = send(b"".join(b"line %d\r\n" % k for k in range(2000)))  # one burst
        got += [await link.readline(5.0) for _ in range(2000)]
        await sent
        await send(b"half a li")  # the rest comes after a stall
        got.append(await link.readline(0.2))
        sent = send(b"ne\r\nnext\n")
        got += [await link.readline(5.0), await link.readline(5.0)]
        await sent
        sent = send(b"x" * (READ_LIMIT + 10) + b"\r\nafter\r\n")  # a runaway: no line end
        got.append(await link.readline(5.0))
        while got[-1] != b"after" and len(got) < 2010:
            got.append(await link.readline(5.0))
        await sent
        await link.close()
        return got

    try:
        got = asyncio.run(scenario())
    finally:
        os.close(master)
        os.close(slave)
    assert got[:2000] == [b"line %d" % k for k in range(2000)]
    assert got[2000] is None  # the stall: nothing whole yet, and nothing lost
    assert got[2001:2003] == [b"half a line", b"next"]
    # handed on as far as it came, cut; its tail (however the reads fell) a line of its own
    assert got[2003] == b"x" * MAX_LINE
    assert got[-1] == b"after" and len(got) <= 2006
    assert all(set(line) == {ord("x")} for line in got[2004:-1])


MUTATED_LINES = 250_000


def mutated_lines(rng: random.Random, valid: list[str], n: int) -> list[bytes]:
    """``n`` lines: every third random bytes, the rest mutations of ``valid``; no line end
    inside one, so each is one line on the wire."""
    out = []
    for k in range(n):
        if k % 3 == 0:
            line = rng.randbytes(int(rng.random() * 80)).decode("latin-1")
        else:
            line = mutate(rng, valid[int(rng.random() * len(valid))])
        out.append(line.replace("\r", " ").replace("\n", " ").encode("latin-1") + b"\r\n")
    return out


@pytest.mark.timeout(600)  # half a million lines through ptys: 1-2 minutes, more when loaded
def test_250k_mutated_lines_per_device_into_robot_mode(tmp_path: Path) -> None:
    """Through real ptys into a running robot mode: it stays up, nothing non-finite or
    implausible reaches /uwb, /imu or an estimate, and every line is accounted for."""
    rng = random.Random(11)
    good_imu = '{"heading": 93, "accel_x": -12, "accel_y": 4, "accel_z": 1021, "timestamp": 81234}'
    uwb_lines = mutated_lines(rng, [LES, LEC, LEP], MUTATED_LINES)
    imu_lines = mutated_lines(rng, [good_imu], MUTATED_LINES)
    record = tmp_path / "fuzz.mcap"
    # least squares and the firmware's fix only: every estimator is fuzzed on its own
    # (tests/test_estimator_guard.py); here it is the lines' way into them that is
    config = config_for(tmp_path / "uwb", tmp_path / "imu", "uwb.stall_s=30", "imu.stall_s=30",
                        *estimators_off_but("least_squares", "decawave"))  # fmt: skip

    async def scenario() -> int:
        async with RobotRun(config, tmp_path, record, uwb_hz=20) as robot:
            uwb, imu = robot.uwb, robot.imu
            await asyncio.sleep(1.0)  # the source found the stream running
            for device in (uwb, imu):  # the fakes' own streams stop; the fuzz starts
                if device._task is not None:
                    device._task.cancel()
                    device._task = None
            done_uwb, done_imu = asyncio.Event(), asyncio.Event()
            senders = [
                asyncio.create_task(uwb.send_all(uwb_lines, done_uwb)),
                asyncio.create_task(imu.send_all(imu_lines, done_imu)),
            ]
            await asyncio.wait_for(asyncio.gather(done_uwb.wait(), done_imu.wait()), 300)
            await asyncio.sleep(2.0)  # let the last lines through
            code = await robot.stop("fuzz over")
            for task in senders:
                task.cancel()
            return code

    assert asyncio.run(scenario()) == 0  # alive to the end, and a clean stop
    limits = config.uwb[0]
    finals: dict[str, dict[str, int]] = {}
    for item in RecordingReader(record).messages():
        m = item.message
        if item.topic == "/uwb":
            for r in m.ranges:
                assert math.isfinite(r.range_m) and 0 < r.range_m <= limits.max_range_m
                p = r.position
                assert all(abs(v) <= limits.max_coordinate_m for v in (p.x, p.y, p.z))
        elif item.topic == "/imu":
            a = m.linear_acceleration
            assert all(math.isfinite(v) and abs(v) <= 16 * 9.81 for v in (a.x, a.y, a.z))
        elif item.topic.startswith("/estimate/"):
            p = m.position
            assert math.isfinite(p.x + p.y + p.z)
            assert m.covariance is None or all(map(math.isfinite, m.covariance))
        elif item.topic == "/diagnostics" and m.component.startswith("source:"):
            finals[m.component.split()[0]] = {c.name: c.value for c in m.counters}
    uwb_counts, imu_counts = finals["source:uwb"], finals["source:imu"]
    # every fuzz line became a frame, a skipped line or a counted rejection (the start-up's own
    # lines — shell prompt, echoes — come on top)
    uwb_seen = sum(v for k, v in uwb_counts.items() if k == "frames" or k == "rejected"
                   or k.startswith("skipped"))  # fmt: skip
    assert MUTATED_LINES <= uwb_seen <= MUTATED_LINES + 1000
    assert uwb_counts["rejected"] > MUTATED_LINES // 3
    imu_seen = sum(v for k, v in imu_counts.items() if k in ("samples", "rejected")
                   or k.startswith("skipped"))  # fmt: skip
    assert MUTATED_LINES <= imu_seen <= MUTATED_LINES + 1000


def test_microbit_source_reads_samples_and_counts_bad_lines(tmp_path: Path) -> None:
    async def scenario() -> tuple[FakeMicrobit, list[tuple[str, Any]], MicrobitSource]:
        device = FakeMicrobit(tmp_path / "imu", rate_hz=100)
        device.plug()
        source = MicrobitSource(config_for(None, tmp_path / "imu").imu)
        async with source:
            out = await collect(source, 30)
        device.stop()
        return device, out, source

    device, out, source = asyncio.run(scenario())
    samples = [m for t, m in out if t == "/imu"]
    assert len(samples) == 30
    headings = {r["heading"] for r in device.sent}
    for sample in samples:
        yaw = math.degrees(2 * math.atan2(sample.orientation.z, sample.orientation.w))
        heading = round(-yaw - 10.0) % 360  # the configured 10° offset undone
        assert heading in headings
        assert sample.linear_acceleration.z == pytest.approx(1.021 * 9.80665)
    assert source.counts["rejected"] >= 2


def test_robot_mode_without_motors_records_uwb_imu_and_estimates(tmp_path: Path) -> None:
    from augbot.cli import main  # noqa: PLC0415

    async def devices(stop: asyncio.Event) -> None:
        uwb = FakeDwm1001(tmp_path / "uwb", rate_hz=20)
        imu = FakeMicrobit(tmp_path / "imu", rate_hz=50)
        uwb.plug()
        imu.plug()
        await stop.wait()
        uwb.stop()
        imu.stop()

    record = tmp_path / "robot.mcap"

    async def scenario() -> int:
        stop = asyncio.Event()
        task = asyncio.create_task(devices(stop))
        await asyncio.sleep(0.1)
        code = await asyncio.to_thread(
            main,
            ["run", "--mode", "robot", "--duration", "3", "--record", str(record),
             "--set", "drive.enabled=false", "--set", f"uwb.port='{tmp_path / 'uwb'}'",
             "--set", f"imu.port='{tmp_path / 'imu'}'"],
        )  # fmt: skip
        stop.set()
        await task
        return code

    assert asyncio.run(scenario()) == 0
    counts = RecordingReader(record).topic_counts()
    assert counts["/uwb"] >= 20
    assert counts["/imu"] >= 60
    assert counts["/estimate/least_squares"] >= 10  # random ranges: some epochs have no fix
    assert counts["/diagnostics"] >= 2
    metadata = RecordingReader(record).run_metadata()
    assert metadata["mode"] == "robot"
    assert json.loads(metadata["config"])["drive"]["enabled"] is False
    assert dwm1001.PROMPT == "dwm>"


def test_anchor_positions_from_the_config_replace_the_modules(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """uwb.anchor_positions = 'config': a survey's positions, by anchor id; an anchor not in the
    config keeps the module's, counted and logged once."""
    from augbot.core.parts import Options, RunContext  # noqa: PLC0415
    from augbot.sources.dwm1001 import Dwm1001Source  # noqa: PLC0415

    config = load_config(None, [
        "drive.enabled=false", "uwb.anchor_positions='config'",
        'anchors=[{id="1151", position=[5.1, 8.2, 2.3]}, {id="0CA8", position=[0.1, 8.1, 2.2]},'
        ' {id="111C", position=[5.2, 0.1, 2.25]}]',
    ])  # fmt: skip
    (source,) = Dwm1001Source.for_run(config.uwb, RunContext.of(config, Options(mode="robot")))
    for _ in range(2):
        parsed = source._parse(LEC.encode(), 1)
        assert parsed is not None
        frame = parsed[1]
    placed = {r.anchor_id: (r.position.x, r.position.y, r.position.z) for r in frame.ranges}
    assert placed == {"1151": (5.1, 8.2, 2.3), "0CA8": (0.1, 8.1, 2.2), "111C": (5.2, 0.1, 2.25),
                      "1150": (0.0, 0.0, 2.25)}  # fmt: skip
    assert [r.range_m for r in frame.ranges] == [r.range_m for r in parse_line(LEC).ranges]
    assert source.counts["anchor_not_in_config"] == 2
    assert sum("anchor 1150 is not in the config" in m for m in caplog.messages) == 1
    # by default the module's positions stand
    (plain,) = Dwm1001Source.for_run(
        load_config(None, ["drive.enabled=false"]).uwb,
        RunContext.of(config, Options(mode="robot")),
    )
    parsed = plain._parse(LEC.encode(), 1)
    assert parsed is not None
    assert parsed[1].ranges[0].position.x == 5.0


@pytest.mark.parametrize(("kind", "reason"), [
    ("file", "a regular file, not a serial device"),
    ("directory", "a directory, not a serial device"),
    ("/dev/null", "not a serial device (ENOTTY"),
])  # fmt: skip
def test_a_port_that_is_not_a_serial_device_is_exit_2_at_start_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str, reason: str
) -> None:
    """Before: a regular file as uwb.port was retried every 5 s forever after one WARNING."""
    from augbot.cli import main  # noqa: PLC0415

    port = tmp_path / "port"
    if kind == "file":
        port.write_text("not a device\n")
    elif kind == "directory":
        port.mkdir()
    else:
        port = Path(kind)
    code = main(["run", "--mode", "robot", "--duration", "1", "--no-progress",
                 "--set", "drive.enabled=false", "--set", "imu.enabled=false",
                 "--set", f"uwb.port='{port}'"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2
    assert f"uwb.port = '{port}': {reason}" in err
    assert "Traceback" not in err


def test_a_missing_port_is_retried_counted_on_diagnostics_and_said_every_10_minutes(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A port that is not there (the USB cable not plugged yet) stays retried: each failed open
    is counted ``open_failures`` on /diagnostics, and the log says it again at most every 10
    minutes."""
    now = [0.0]
    waited: list[float] = []

    async def sleep(seconds: float) -> None:
        waited.append(seconds)
        now[0] += seconds

    async def absent() -> Any:
        raise FileNotFoundError(2, "No such file or directory", "/dev/augbot-imu")

    source = MicrobitSource(Config().imu, opener=absent, clock=lambda: int(now[0] * 1e9))
    source.link._sleep = sleep
    source.link._monotonic = lambda: now[0]

    async def scenario() -> list[Any]:
        iterator = source.__aiter__()
        return [await iterator.__anext__() for _ in range(400)]

    with caplog.at_level(logging.WARNING):
        reports = asyncio.run(scenario())
    assert all(topic.name == "/diagnostics" for topic, _ in reports)
    counters = [{c.name: c.value for c in m.counters} for _, m in reports]
    tries = [c["open_failures"] for c in counters]
    assert tries == sorted(tries) and tries[-1] == source.link.open_failures > 700
    assert now[0] > 3600  # an hour and more of retrying, at most 5 s apart
    assert max(waited) == 5.0
    said = [r.getMessage() for r in caplog.records if "cannot open" in r.getMessage()]
    assert said[0].startswith("imu /dev/ttyACM0: cannot open")
    assert 6 <= len(said) <= 1 + now[0] // 600
