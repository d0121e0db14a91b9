"""MQTT: estimate latency and throughput through a real Mosquitto, beside sequential QoS 1."""

from __future__ import annotations

import asyncio
import contextlib
import json
import tempfile
import time
from pathlib import Path

from augbot.bench.broker import Mosquitto, mosquitto_binary
from augbot.bench.harness import p99, quiet

MQTT_MESSAGES = 20_000
MQTT_LATENCY_SAMPLES = 500


def mqtt_figures(messages_: int, samples: int) -> dict[str, float | None]:
    """Latency and throughput through a throwaway broker (None each without Mosquitto)."""
    if mosquitto_binary() is None:
        return {"mqtt_latency_ms_p99": None, "mqtt_baseline_unbatched_latency_ms_p99": None,
                "mqtt_msgs_per_s": None,
                "mqtt_baseline_sequential_qos1_msgs_per_s": None}  # fmt: skip
    with tempfile.TemporaryDirectory() as folder, Mosquitto(Path(folder)) as broker, quiet():
        figures = asyncio.run(_mqtt_bench(broker.port, messages_, samples))
        unbatched = asyncio.run(_mqtt_bench(broker.port, samples, samples, "flush_interval_s=0"))
    return {
        "mqtt_latency_ms_p99": figures["mqtt_latency_ms_p99"],
        "mqtt_baseline_unbatched_latency_ms_p99": unbatched["mqtt_latency_ms_p99"],
        "mqtt_msgs_per_s": figures["mqtt_msgs_per_s"],
        "mqtt_baseline_sequential_qos1_msgs_per_s": figures[
            "mqtt_baseline_sequential_qos1_msgs_per_s"
        ],
    }


async def _mqtt_bench(
    port: int, count: int, samples: int, *settings: str
) -> dict[str, float | None]:
    """At the default settings, or with ``mqtt.`` ``settings`` laid over them."""
    import aiomqtt  # noqa: PLC0415

    from augbot.config import load_config  # noqa: PLC0415
    from augbot.core.bus import Bus  # noqa: PLC0415
    from augbot.messages import Estimate, Point  # noqa: PLC0415
    from augbot.sinks.mqtt import MqttBridge  # noqa: PLC0415
    from augbot.topics import estimate_topic  # noqa: PLC0415

    config = load_config(
        None,
        [f"mqtt.url='mqtt://127.0.0.1:{port}'", "mqtt.publish_sensors=false",
         *(f"mqtt.{setting}" for setting in settings)],
    )  # fmt: skip
    topic = estimate_topic("bench")
    bus_ = Bus()
    publisher = bus_.publisher(topic, name="bench")
    subscription = bus_.subscribe("/estimate/*", maxsize=count + 10, name="sink:mqtt")
    bus_.start()
    bridge = MqttBridge(config.mqtt, robot_id=config.robot_id)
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
    runner = asyncio.create_task(bridge.run(subscription))
    await asyncio.wait_for(ready.wait(), 10)
    await asyncio.wait_for(bridge.connected.wait(), 10)
    for k in range(samples):  # latency: one estimate every 2 ms, as an estimator publishes them
        sent[k] = time.perf_counter()
        await publisher.publish(topic, Estimate(k, "t", "bench", Point(1.0, 2.0)))
        await asyncio.sleep(0.002)
    for _ in range(2000):  # the last may wait out a flush interval; 10 s at most
        if received >= samples:
            break
        await asyncio.sleep(0.005)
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
    return {
        "mqtt_latency_ms_p99": p99(latencies) if latencies else None,
        "mqtt_msgs_per_s": rate,
        "mqtt_baseline_sequential_qos1_msgs_per_s": baseline,
    }
