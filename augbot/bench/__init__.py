"""``augbot bench``: performance figures, each measured next to its baseline in the same run.

Each figure is a plain JSON key. Baselines are named ``*_baseline_*`` and measured by the same
harness on the same machine at the same time, so a figure and its baseline share the noise.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import tempfile
import time
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any

from augbot.messages import Point
from augbot.runtime.bus import Bus, Overflow
from augbot.topics import Topic

BUS_SUBSCRIBERS = 4
BUS_MESSAGES = 100_000
BUS_QUEUE = 1024

_BENCH_TOPIC = Topic("/bench", Point)


async def _bus_fanout(messages: int) -> float:
    """Deliveries per second through :class:`~augbot.bus.Bus`, 1 publisher → 4 subscribers."""
    bus = Bus()
    publisher = bus.publisher(_BENCH_TOPIC, name="bench")
    subscriptions = [
        bus.subscribe(_BENCH_TOPIC.name, maxsize=BUS_QUEUE, policy=Overflow.BLOCK, name=f"s{i}")
        for i in range(BUS_SUBSCRIBERS)
    ]
    bus.start()
    received = [0] * BUS_SUBSCRIBERS

    async def consume(index: int) -> None:
        subscription = subscriptions[index]
        with subscription:  # as augbot's estimators and recorder consume: a batch per wake-up
            while batch := await subscription.next_batch():
                received[index] += len(batch)

    async def produce() -> None:
        message = Point(1.0, 2.0, 3.0)
        with publisher:
            for _ in range(messages):
                await publisher.publish(_BENCH_TOPIC, message)

    start = time.perf_counter()
    async with asyncio.TaskGroup() as group:
        for index in range(BUS_SUBSCRIBERS):
            group.create_task(consume(index))
        group.create_task(produce())
    elapsed = time.perf_counter() - start
    if received != [messages] * BUS_SUBSCRIBERS:
        raise RuntimeError(f"bus benchmark lost messages: {received}")
    return sum(received) / elapsed


async def _queue_fanout(messages: int) -> float:
    """The baseline: the same fan-out over one ``asyncio.Queue`` per subscriber."""
    queues: list[asyncio.Queue[Point | None]] = [
        asyncio.Queue(BUS_QUEUE) for _ in range(BUS_SUBSCRIBERS)
    ]
    received = [0] * BUS_SUBSCRIBERS

    async def consume(index: int) -> None:
        queue = queues[index]
        while await queue.get() is not None:
            received[index] += 1

    async def produce() -> None:
        message = Point(1.0, 2.0, 3.0)
        for _ in range(messages):
            for queue in queues:
                await queue.put(message)
        for queue in queues:
            await queue.put(None)

    start = time.perf_counter()
    async with asyncio.TaskGroup() as group:
        for index in range(BUS_SUBSCRIBERS):
            group.create_task(consume(index))
        group.create_task(produce())
    return sum(received) / (time.perf_counter() - start)


def _best_of(runs: int, bench: Callable[[], Coroutine[Any, Any, float]]) -> float:
    return max(asyncio.run(bench()) for _ in range(runs))


SIM_SECONDS = 120.0


def _run_x_realtime(seconds: float, **options: Any) -> float:
    """Data seconds per wall second of a whole augbot run at max speed, recording to MCAP."""
    from augbot import runtime  # noqa: PLC0415 - the simulator is heavy; import it when asked
    from augbot.config import Config  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as folder, _quiet():
        run = runtime.Options(
            record=Path(folder) / "bench.mcap", speed=math.inf, progress=False, **options
        )
        start = time.perf_counter()
        code = asyncio.run(runtime.run(Config(), run))
        elapsed = time.perf_counter() - start
    if code != 0:
        raise RuntimeError(f"{run.mode} benchmark run failed with exit code {code}")
    return seconds / elapsed


def _sim_x_realtime(seconds: float) -> float:
    """Simulated seconds per wall second: the square, every estimator, recording to MCAP."""
    return _run_x_realtime(seconds, mode="sim", duration_s=seconds)


def _world_x_realtime(seconds: float) -> float:
    """The baseline: the same world stepped alone, with no bus, estimators or recording."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    world = World(Config(), 0)
    end = round(seconds * 1e9)
    start = time.perf_counter()
    world.start()
    while world.time_ns < end and not world.finished:
        world.step()
    return seconds / (time.perf_counter() - start)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    logger = logging.getLogger("augbot")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


REPLAY_SECONDS = 3600.0


def _sim_recording(path: Path, seconds: float) -> None:
    """A sensors-only recording of the square scenario, written straight from the world."""
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.recording import RecordingWriter  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    world = World(load_config(None, ["sim.laps=1000"]), 7)
    end = round(seconds * 1e9)
    with RecordingWriter(path) as writer:
        for topic, message in world.start():
            writer.write(topic.name, message)
        while world.time_ns < end:
            for topic, message in world.step():
                writer.write(topic.name, message)


def _replay_x_realtime(recording: Path, seconds: float) -> float:
    """Recorded seconds per wall second: replay at max speed, every estimator, recording on."""
    return _run_x_realtime(seconds, mode="replay", replay=recording)


def _read_x_realtime(recording: Path, seconds: float) -> float:
    """The baseline: the same recording read and decoded, with nothing done with it."""
    from augbot.recording import RecordingReader  # noqa: PLC0415

    start = time.perf_counter()
    for _ in RecordingReader(recording).messages():
        pass
    return seconds / (time.perf_counter() - start)


def _frames(count: int, seed: int = 1, tags: int = 1) -> list[Any]:
    """UWB frames of the square scenario with the default noise, ``tags`` tags interleaved."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.messages import UwbFrame  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    world = World(Config(), seed)
    frames: list[UwbFrame] = []
    world.start()
    while len(frames) < max(count // tags, 1) and not world.finished:
        for topic, message in world.step():
            if topic.name == "/uwb":
                frames.append(message)
    if tags == 1:
        return frames[:count]
    return [
        UwbFrame(f.stamp_ns, f"tag{t}", f.ranges, f.firmware) for f in frames for t in range(tags)
    ]


def _p50_us(samples: list[float]) -> float:
    samples.sort()
    return samples[len(samples) // 2] * 1e6


def _ls_solve_us(frames: list[Any]) -> float:
    """One warm-started 2D solve, as least_squares does it per epoch (median, µs)."""
    from augbot.geometry.multilateration import linearised_2d, solve_2d  # noqa: PLC0415

    z = 0.15
    rows = [
        [(r.position.x, r.position.y, (r.position.z - z) ** 2, r.range_m) for r in f.ranges]
        for f in frames
    ]
    last = linearised_2d(rows[0])
    clock = time.perf_counter
    times = []
    for epoch in rows:
        start = clock()
        fix = solve_2d(epoch, last, 20)
        times.append(clock() - start)
        last = (fix.x, fix.y)
    return _p50_us(times)


def _ls_baseline_us(frames: list[Any]) -> float:
    """The original's method: scipy.optimize.least_squares on squared-range residuals, warm."""
    import numpy as np  # noqa: PLC0415
    from scipy.optimize import least_squares  # noqa: PLC0415

    z = 0.15
    clock = time.perf_counter
    times = []
    last = np.zeros(2)
    for frame in frames:
        anchors = np.array([(r.position.x, r.position.y, r.position.z) for r in frame.ranges])
        ranges = np.array([r.range_m for r in frame.ranges])

        def residuals(p: Any, anchors: Any = anchors, ranges: Any = ranges) -> Any:
            d2 = (
                (anchors[:, 0] - p[0]) ** 2 + (anchors[:, 1] - p[1]) ** 2 + (anchors[:, 2] - z) ** 2
            )
            return d2 - ranges**2

        start = clock()
        last = least_squares(residuals, last).x
        times.append(clock() - start)
    return _p50_us(times)


def _ekf_update_us(frames: list[Any]) -> float:
    """One EKF step on a frame of 5 ranges: predict to its stamp, gate and apply each range."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.estimators.ekf import Ekf  # noqa: PLC0415

    ekf = Ekf(Config())
    ekf.update(frames[0])
    clock = time.perf_counter
    times = []
    for frame in frames[1:]:
        start = clock()
        ekf.update(frame)
        times.append(clock() - start)
    return _p50_us(times)


def _multitag_epochs_per_s(tags: int, epochs_per_tag: int) -> float:
    """Frames of ``tags`` tags, interleaved, through least_squares and ekf on one core."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.estimators.ekf import Ekf  # noqa: PLC0415
    from augbot.estimators.least_squares import LeastSquares  # noqa: PLC0415

    frames = _frames(tags * epochs_per_tag, seed=2, tags=tags)
    config = Config()
    ls, ekf = LeastSquares(config), Ekf(config)
    start = time.perf_counter()
    for frame in frames:
        ls.update(frame)
        ekf.update(frame)
    return len(frames) / (time.perf_counter() - start)


def run_benchmarks(*, quick: bool = False) -> dict[str, float | None]:
    """Every figure, in a stable key order; ``quick`` shrinks every workload (a smoke test)."""
    scale = 0.05 if quick else 1.0
    frames = _frames(max(int(2000 * scale), 50))
    sim_s = SIM_SECONDS * scale
    return {
        "ls_solve_us_p50": _ls_solve_us(frames),
        "ls_baseline_us_p50": _ls_baseline_us(frames[:500]),
        "ekf_update_us_p50": _ekf_update_us(frames),
        "multitag_epochs_per_s": _multitag_epochs_per_s(1000, 20 if not quick else 2),
        "bus_msgs_per_s": _best_of(3, lambda: _bus_fanout(int(BUS_MESSAGES * scale))),
        "bus_baseline_asyncio_queue_msgs_per_s": _best_of(
            3, lambda: _queue_fanout(int(BUS_MESSAGES * scale))
        ),
        "sim_x_realtime": max(_sim_x_realtime(sim_s) for _ in range(2)),
        "sim_baseline_world_only_x_realtime": max(_world_x_realtime(sim_s) for _ in range(2)),
        **_replay_figures(REPLAY_SECONDS * scale),
        **_latency_figures(max(int(LATENCY_LINES * scale), 20)),
        **_mqtt_figures(
            max(int(MQTT_MESSAGES * scale), 200), max(int(MQTT_LATENCY_SAMPLES * scale), 20)
        ),
    }


def _latency_figures(lines: int) -> dict[str, float]:
    through_pty, plain = _line_to_estimate_ms(lines)
    return {
        "uwb_line_to_estimate_ms_p99": through_pty,
        "uwb_baseline_parse_and_solve_ms_p99": plain,
    }


def _replay_figures(seconds: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as folder:
        recording = Path(folder) / "hour.mcap"
        _sim_recording(recording, seconds)
        return {
            # best of two, as for the simulation: this machine is shared and noisy
            "replay_x_realtime": max(_replay_x_realtime(recording, seconds) for _ in range(2)),
            "replay_baseline_read_only_x_realtime": max(
                _read_x_realtime(recording, seconds) for _ in range(2)
            ),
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
    from augbot.estimators.least_squares import LeastSquares  # noqa: PLC0415
    from augbot.runtime.bus import Bus  # noqa: PLC0415
    from augbot.sources.dwm1001 import Dwm1001Source  # noqa: PLC0415
    from augbot.topics import DIAGNOSTICS, UWB, estimate_topic  # noqa: PLC0415

    anchors = [("1151", 5.0, 8.0, 2.25), ("0CA8", 0.0, 8.0, 2.25), ("111C", 5.0, 0.0, 2.25),
               ("1150", 0.0, 0.0, 2.25)]  # fmt: skip

    def line(k: int) -> bytes:
        x, y = 2.0 + (k % 50) * 0.01, 3.0
        parts = [f"DIST,{len(anchors)}"]
        for i, (a, ax, ay, az) in enumerate(anchors):
            r = math.sqrt((ax - x) ** 2 + (ay - y) ** 2 + (az - 0.15) ** 2)
            parts.append(f"AN{i},{a},{ax:.2f},{ay:.2f},{az:.2f},{r:.2f}")
        return (",".join(parts) + ",POS,2.00,3.00,0.15,99\r\n").encode()

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    config = load_config(None, [f"uwb.port='{path}'", "drive.enabled=false"])
    written: list[float] = []
    received: list[float] = []

    async def scenario() -> None:
        bus_ = Bus()
        source = Dwm1001Source(config, settle_s=0.3, pace_s=0.0)
        publisher = bus_.publisher(*source.topics, name="source")
        ls = LeastSquares(config)
        sub = bus_.subscribe(UWB.name, maxsize=4096, name="ls")
        out = bus_.publisher(estimate_topic(ls.name), DIAGNOSTICS, name="ls")
        watch = bus_.subscribe(estimate_topic(ls.name).name, maxsize=4096, name="watch")
        bus_.start()

        async def listen() -> None:
            with watch:
                async for _ in watch:
                    received.append(time.perf_counter())  # noqa: PERF401 - the arrival time

        async def feed() -> None:
            for k in range(60):  # frames already flowing: the source sends no command
                os.write(master, line(k))
                await asyncio.sleep(0.005)
            written.clear()
            received.clear()
            for k in range(lines):
                written.append(time.perf_counter())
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

    with _quiet():
        try:
            asyncio.run(scenario())
        finally:
            os.close(master)
            os.close(slave)
    if len(received) < lines:
        raise RuntimeError(f"latency benchmark: {len(received)} of {lines} estimates arrived")
    latencies = sorted((r - w) * 1000 for w, r in zip(written, received[-lines:], strict=True))
    p99 = latencies[int(len(latencies) * 0.99) - 1]

    solver = LeastSquares(config)
    plain = []
    for k in range(lines):
        data = line(k)
        start = time.perf_counter()
        parsed = parse_line(data)
        solver.update(parsed.frame(0, "t"))  # type: ignore[union-attr]
        plain.append((time.perf_counter() - start) * 1000)
    plain.sort()
    return p99, plain[int(len(plain) * 0.99) - 1]


MQTT_MESSAGES = 20_000
MQTT_LATENCY_SAMPLES = 500


@contextlib.contextmanager
def _mosquitto() -> Iterator[int | None]:
    """A throwaway Mosquitto on a free loopback port (None when it is not installed)."""
    import os  # noqa: PLC0415
    import shutil  # noqa: PLC0415
    import socket  # noqa: PLC0415
    import subprocess  # noqa: PLC0415

    binary = shutil.which("mosquitto") or (
        "/usr/sbin/mosquitto" if os.path.exists("/usr/sbin/mosquitto") else None
    )
    if binary is None:
        yield None
        return
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    with tempfile.TemporaryDirectory() as folder:
        conf = Path(folder) / "mosquitto.conf"
        lines = [f"listener {port} 127.0.0.1", "allow_anonymous true", "persistence false",
                 "set_tcp_nodelay true", "max_queued_messages 0"]  # fmt: skip
        if os.geteuid() == 0:
            lines.append("user root")
        conf.write_text("\n".join(lines) + "\n")
        process = subprocess.Popen(  # noqa: S603 - our own broker binary and config
            [binary, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            for _ in range(200):
                try:
                    with socket.create_connection(("127.0.0.1", port), timeout=0.1):
                        break
                except OSError:
                    time.sleep(0.02)
            yield port
        finally:
            process.terminate()
            process.wait(timeout=10)


def _mqtt_figures(messages_: int, samples: int) -> dict[str, float | None]:
    with _mosquitto() as port:
        if port is None:
            return {"mqtt_latency_ms_p99": None, "mqtt_msgs_per_s": None,
                    "mqtt_baseline_sequential_qos1_msgs_per_s": None}  # fmt: skip
        with _quiet():
            return asyncio.run(_mqtt_bench(port, messages_, samples))


async def _mqtt_bench(port: int, count: int, samples: int) -> dict[str, float | None]:
    import aiomqtt  # noqa: PLC0415

    from augbot.config import load_config  # noqa: PLC0415
    from augbot.messages import Estimate, Point  # noqa: PLC0415
    from augbot.runtime.bus import Bus  # noqa: PLC0415
    from augbot.sinks.mqtt import MqttBridge  # noqa: PLC0415
    from augbot.topics import estimate_topic  # noqa: PLC0415

    config = load_config(
        None, [f"mqtt.url='mqtt://127.0.0.1:{port}'", "mqtt.publish_sensors=false"]
    )
    topic = estimate_topic("bench")
    bus_ = Bus()
    publisher = bus_.publisher(topic, name="bench")
    subscription = bus_.subscribe("/estimate/*", maxsize=count + 10, name="sink:mqtt")
    bus_.start()
    bridge = MqttBridge(config, subscription, None)
    sent: dict[int, float] = {}
    latencies: list[float] = []
    received = 0
    done = asyncio.Event()
    ready = asyncio.Event()
    target = samples + count

    async def listen() -> None:
        nonlocal received
        async with aiomqtt.Client("127.0.0.1", port) as client:
            await client.subscribe("augbot/+/estimate/#", qos=1)
            ready.set()
            async for message in client.messages:
                now = time.perf_counter()
                stamp = int(json.loads(message.payload)["stamp_ns"])
                if stamp in sent:
                    latencies.append((now - sent.pop(stamp)) * 1000)
                received += 1
                if received >= target:
                    done.set()

    listener = asyncio.create_task(listen())
    runner = asyncio.create_task(bridge.run())
    await asyncio.wait_for(ready.wait(), 10)
    await asyncio.wait_for(bridge.connected.wait(), 10)
    for k in range(samples):  # latency: one estimate every 2 ms, as an estimator publishes them
        sent[k] = time.perf_counter()
        await publisher.publish(topic, Estimate(k, "t", "bench", Point(1.0, 2.0)))
        await asyncio.sleep(0.002)
    start = time.perf_counter()
    for k in range(samples, samples + count):  # throughput: a burst through the outbox
        await publisher.publish(topic, Estimate(k, "t", "bench", Point(1.0, 2.0)))
    while bridge.outbox or bridge.counts["published"] < target:  # noqa: ASYNC110 - a counter
        await asyncio.sleep(0.005)
    rate = count / (time.perf_counter() - start)
    try:
        await asyncio.wait_for(done.wait(), 30)
    except TimeoutError:
        raise RuntimeError(
            f"mqtt bench: {received} of {target} received, bridge {dict(bridge.counts)}"
        ) from None
    publisher.close()
    await runner
    listener.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await listener

    async with aiomqtt.Client("127.0.0.1", port) as client:  # the baseline: await each publish
        payload = b'{"stamp_ns": 1}'
        n = min(count, 5000)
        start = time.perf_counter()
        for _ in range(n):
            await client.publish("augbot/baseline", payload, qos=1)
        baseline = n / (time.perf_counter() - start)
    latencies.sort()
    return {
        "mqtt_latency_ms_p99": latencies[int(len(latencies) * 0.99) - 1] if latencies else None,
        "mqtt_msgs_per_s": rate,
        "mqtt_baseline_sequential_qos1_msgs_per_s": baseline,
    }
