"""The serial path: a DWM1001 line on a pseudo-terminal until its estimate is on the bus."""

from __future__ import annotations

import asyncio
import math
import time

from augbot.bench.harness import p99, quiet


def latency_figures(lines: int) -> dict[str, float]:
    through_pty, plain = _line_to_estimate_ms(lines)
    return {
        "uwb_line_to_estimate_ms_p99": through_pty,
        "uwb_baseline_parse_and_solve_ms_p99": plain,
    }


LATENCY_LINES = 400


def _line_to_estimate_ms(lines: int) -> tuple[float, float]:
    """A ``lec`` line written to a pseudo-terminal until its least_squares estimate is on the bus
    (p99, ms), beside the same line parsed and solved in a plain loop (p99, ms)."""
    import os  # noqa: PLC0415
    import tty  # noqa: PLC0415

    from augbot import runtime  # noqa: PLC0415
    from augbot.codecs.dwm1001 import parse_line  # noqa: PLC0415
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.core.bus import Bus  # noqa: PLC0415
    from augbot.estimators.least_squares import LeastSquares  # noqa: PLC0415
    from augbot.sources.dwm1001 import Dwm1001Source  # noqa: PLC0415
    from augbot.topics import DIAGNOSTICS, UWB, estimate_topic  # noqa: PLC0415

    anchors = [("1151", 5.0, 8.0, 2.25), ("0CA8", 0.0, 8.0, 2.25), ("111C", 5.0, 0.0, 2.25),
               ("1150", 0.0, 0.0, 2.25)]  # fmt: skip

    def line(k: int) -> bytes:
        """Line ``k``: its number in the firmware fix's x (cm), so that each estimate is paired
        with the line it answers through its frame's stamp, not by its place in a list."""
        x, y = 2.0 + (k % 50) * 0.01, 3.0
        parts = [f"DIST,{len(anchors)}"]
        for i, (a, ax, ay, az) in enumerate(anchors):
            r = math.sqrt((ax - x) ** 2 + (ay - y) ** 2 + (az - 0.15) ** 2)
            parts.append(f"AN{i},{a},{ax:.2f},{ay:.2f},{az:.2f},{r:.2f}")
        return (",".join(parts) + f",POS,{k / 100:.2f},3.00,0.15,99\r\n").encode()

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    config = load_config(None, [f"uwb.port='{path}'", "drive.enabled=false"])
    written: dict[int, float] = {}
    line_of: dict[int, int] = {}  # a frame's stamp → the line it came from
    received: dict[int, float] = {}  # an estimate's stamp → when it was on the bus

    async def scenario() -> None:
        bus_ = Bus()
        source = Dwm1001Source(config.uwb[0], tag_id=config.tag.id, settle_s=0.3, pace_s=0.0)
        publisher = bus_.publisher(*source.topics, name="source")
        ls = LeastSquares.from_config(config)
        sub = bus_.subscribe(UWB.name, maxsize=4096, name="ls")
        out = bus_.publisher(estimate_topic(ls.name), DIAGNOSTICS, name="ls")
        watch = bus_.subscribe(estimate_topic(ls.name).name, UWB.name, maxsize=4096,
                               name="watch")  # fmt: skip
        bus_.start()

        async def listen() -> None:
            with watch:
                async for topic, message in watch:
                    if topic == UWB.name and message.firmware is not None:
                        line_of[message.stamp_ns] = round(message.firmware.position.x * 100)
                    elif topic != UWB.name:
                        received[message.stamp_ns] = time.perf_counter()

        async def feed() -> None:
            for k in range(lines, lines + 60):  # frames already flowing: no command is sent
                os.write(master, line(k))
                await asyncio.sleep(0.005)
            for k in range(lines):
                written[k] = time.perf_counter()
                os.write(master, line(k))
                await asyncio.sleep(0.005)
            await asyncio.sleep(0.2)

        tasks = [
            asyncio.create_task(runtime.run_source(source, publisher)),
            asyncio.create_task(runtime.run_estimator(ls, sub, out)),
            asyncio.create_task(listen()),
        ]
        await feed()
        tasks[0].cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    with quiet():
        try:
            asyncio.run(scenario())
        finally:
            os.close(master)
            os.close(slave)
    paired = {line_of[stamp]: at for stamp, at in received.items() if stamp in line_of}
    answered = [k for k in range(lines) if k in paired]
    if len(answered) < lines:
        raise RuntimeError(f"latency benchmark: {len(answered)} of {lines} lines were answered")
    latencies = [(paired[k] - written[k]) * 1000 for k in answered]

    solver = LeastSquares.from_config(config)
    plain = []
    for k in range(lines):
        data = line(k)
        start = time.perf_counter()
        parsed = parse_line(data)
        solver.update(parsed.frame(0, "t"))  # type: ignore[union-attr]
        plain.append((time.perf_counter() - start) * 1000)
    return p99(latencies), p99(plain)
