"""The MQTT bridge against real Mosquitto brokers on loopback ports."""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import ssl
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import aiomqtt
import pytest

from augbot import messages, runtime, topics
from augbot.config import load_config
from augbot.messages import Estimate, Point
from augbot.recording import RecordingReader
from augbot.sinks.mqtt import MqttBridge, validate_layout
from tests.broker import Mosquitto, make_certificates
from tests.conftest import CONFIGS, estimators_off_but
from tests.old_broker import OldBroker, v5_connack

PREFIX = "augbot/augbot/"


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Mosquitto]:
    server = Mosquitto(tmp_path)
    server.start()
    yield server
    server.stop()


def sim(
    url: str, record: Path, *extra: str, duration: float = 20, speed: float = float("inf")
) -> tuple[Any, Any]:
    config = load_config(
        None, [f"mqtt.url='{url}'", "mqtt.reconnect_min_s=0.1", "mqtt.reconnect_max_s=0.5", *extra]
    )
    options = runtime.Options(
        mode="sim", record=record, duration_s=duration, speed=speed, progress=False
    )
    graph = runtime.build_graph(config, options)
    return graph, runtime.Supervisor(graph)


def decoded(item: tuple[str, bytes]) -> Estimate:
    return messages.decode(Estimate, item[1])


def recorded_estimates(path: Path) -> dict[str, list[Estimate]]:
    out: dict[str, list[Estimate]] = {}
    for item in RecordingReader(path).messages():
        if item.topic.startswith("/estimate/"):
            out.setdefault(item.message.estimator, []).append(item.message)
    return out


async def subscriber(
    url_port: int, topic: str, into: list[Any], ready: asyncio.Event, **options: Any
) -> None:
    async with aiomqtt.Client("127.0.0.1", url_port, **options) as client:
        await client.subscribe(topic, qos=1)
        ready.set()
        async for message in client.messages:
            into.append((str(message.topic), message.payload))


async def until(condition: Callable[[], bool], what: str, timeout_s: float = 60.0) -> None:
    """Wait for ``condition`` (checked every 10 ms): an event the test awaits, however loaded the
    machine, never a fixed sleep; past ``timeout_s`` the test fails naming ``what``."""
    try:
        async with asyncio.timeout(timeout_s):
            # the condition is on what other tasks append (no event to set): looked at often
            while not condition():  # noqa: ASYNC110
                await asyncio.sleep(0.01)
    except TimeoutError:
        pytest.fail(f"still waiting after {timeout_s:g} s for {what}")


def estimates_in(got: list[Any]) -> int:
    return sum("/estimate/" in topic for topic, _ in got)


def test_a_subscriber_receives_every_estimate_in_order(broker: Mosquitto, tmp_path: Path) -> None:
    record = tmp_path / "run.mcap"

    async def scenario() -> list[Any]:
        got: list[Any] = []
        ready = asyncio.Event()
        listener = asyncio.create_task(subscriber(broker.port, PREFIX + "#", got, ready))
        await asyncio.wait_for(ready.wait(), 10)
        _, supervisor = sim(broker.url, record)
        assert await supervisor.run() == 0
        sent = sum(map(len, recorded_estimates(record).values()))
        await until(lambda: estimates_in(got) >= sent, f"{sent} estimates at the subscriber")
        listener.cancel()
        return got

    got = asyncio.run(scenario())
    want = recorded_estimates(record)
    received: dict[str, list[Estimate]] = {}
    for topic, payload in got:
        if "/estimate/" in topic:
            estimate = messages.decode(Estimate, payload)
            assert topic == PREFIX + "estimate/" + estimate.estimator
            received.setdefault(estimate.estimator, []).append(estimate)
    assert received == want  # every estimate, in order, value for value
    assert sum(len(v) for v in want.values()) > 1000
    # each fix says what it rests on, over MQTT as in the recording
    ls_payload = next(json.loads(p) for t, p in got if t == PREFIX + "estimate/least_squares")
    assert ls_payload["anchors"] == ["A0", "A1", "A2", "A3", "A4"]
    assert 0.5 < ls_payload["gdop"] < 5
    assert len(ls_payload["covariance"]) == 9
    assert (PREFIX + "status", b"online") in got
    topics = {t for t, _ in got}
    assert {PREFIX + "uwb", PREFIX + "imu", PREFIX + "sync_point"} <= topics


def test_the_broker_away_for_10_s_loses_no_qos1_estimate(tmp_path: Path) -> None:
    server = Mosquitto(tmp_path, persistence=True)
    server.start()
    record = tmp_path / "outage.mcap"

    async def scenario() -> tuple[list[Any], int, Any]:
        got: list[Any] = []
        ready = asyncio.Event()

        async def listen() -> None:
            while True:  # a persistent session: queued for it while it is away
                try:
                    await subscriber(
                        server.port,
                        PREFIX + "estimate/#",
                        got,
                        ready,
                        identifier="watcher",
                        clean_session=False,
                    )
                except aiomqtt.MqttError:
                    await asyncio.sleep(0.2)

        listener = asyncio.create_task(listen())
        await asyncio.wait_for(ready.wait(), 10)
        graph, supervisor = sim(
            server.url, record, "mqtt.publish_sensors=false", duration=90, speed=5
        )
        run = asyncio.create_task(supervisor.run())
        await asyncio.sleep(3)
        await asyncio.to_thread(server.stop)
        await asyncio.sleep(10)
        await asyncio.to_thread(server.start)
        code = await run
        want = recorded_estimates(record)

        def all_arrived() -> bool:
            stamps = {(e.estimator, e.stamp_ns) for e in map(decoded, got)}
            return all((e.estimator, e.stamp_ns) in stamps for v in want.values() for e in v)

        await until(all_arrived, "every recorded estimate at the persistent subscriber")
        listener.cancel()
        bridge_node = next(n for n in graph.nodes if n.name == "sink:mqtt")
        return got, code, bridge_node

    try:
        got, code, _ = asyncio.run(scenario())
    finally:
        server.stop()
    assert code == 0
    want = recorded_estimates(record)
    received: dict[str, list[Estimate]] = {}
    for _, payload in got:
        estimate = messages.decode(Estimate, payload)
        received.setdefault(estimate.estimator, []).append(estimate)
    for name, expected in want.items():
        seen: list[Estimate] = []
        firsts = set()
        for e in received.get(name, []):
            if e.stamp_ns not in firsts:  # QoS 1 is at least once: a re-sent one may repeat
                firsts.add(e.stamp_ns)
                seen.append(e)
        assert seen == expected, name  # every one arrived, in order
        assert len(received[name]) - len(seen) < 200  # repeats only from the batch in flight
    # the estimators did not wait for the network: the run recorded every estimate
    assert len(want["least_squares"]) == 900


# paho-mqtt leaves the socket of a refused TLS handshake for the garbage collector to close
@pytest.mark.filterwarnings(
    "ignore::ResourceWarning", "ignore::pytest.PytestUnraisableExceptionWarning"
)
def test_tls_and_passwords_let_augbot_in_and_nobody_else(tmp_path: Path) -> None:
    tls = make_certificates(tmp_path)
    server = Mosquitto(tmp_path, tls=tls, users={"augbot": "s3cret-pass", "viewer": "look"})
    server.start()
    password_file = tmp_path / "mqtt-password"
    password_file.write_text("s3cret-pass\n")
    context = ssl.create_default_context(cafile=str(tls.ca))

    async def refused(**options: Any) -> str:
        try:
            async with aiomqtt.Client(
                "127.0.0.1", server.port, tls_context=context, timeout=5, **options
            ):
                return "connected"
        except aiomqtt.MqttError as exc:
            return str(exc)

    async def scenario() -> tuple[list[str], list[Any]]:
        answers = [
            await refused(),
            await refused(username="augbot", password="wrong"),
        ]
        try:  # and without the CA, the server is not trusted
            async with aiomqtt.Client(
                "127.0.0.1",
                server.port,
                username="viewer",
                password="look",
                tls_context=ssl.create_default_context(),
                timeout=5,
            ):
                answers.append("connected")
        except aiomqtt.MqttError as exc:
            answers.append(str(exc))
        got: list[Any] = []
        ready = asyncio.Event()
        listener = asyncio.create_task(
            subscriber(
                server.port,
                PREFIX + "estimate/ekf",
                got,
                ready,
                username="viewer",
                password="look",
                tls_context=context,
            )
        )
        await asyncio.wait_for(ready.wait(), 10)
        _, supervisor = sim(
            server.url,
            tmp_path / "tls.mcap",
            "mqtt.username='augbot'",
            f"mqtt.password_file='{password_file}'",
            f"mqtt.ca_file='{tls.ca}'",
            f"mqtt.client_cert='{tls.client_cert}'",
            f"mqtt.client_key='{tls.client_key}'",
            duration=5,
        )
        assert await supervisor.run() == 0
        await until(lambda: len(got) >= 50, "50 ekf estimates over TLS")
        listener.cancel()
        return answers, got

    try:
        answers, got = asyncio.run(scenario())
    finally:
        server.stop()
    assert all(answer != "connected" for answer in answers), answers
    assert "not authori" in answers[0].lower() or "bad user" in answers[0].lower()
    assert len(got) == 50  # ekf at 10 Hz for 5 s, over TLS with the password
    log_text = (tmp_path / "mosquitto.log").read_text()
    assert "s3cret-pass" not in log_text


def test_the_shipped_acl_lets_the_operator_set_anchors_and_the_dashboard_only_read(
    tmp_path: Path,
) -> None:
    """Before: with passwords and no ACL, the read-only dashboard moved the anchors and spoofed
    an estimate. With ``configs/mosquitto/augbot.acl`` it can do neither; the operator can."""
    users = {"augbot": "robot-pass", "operator": "op-pass", "dashboard": "look"}
    server = Mosquitto(
        tmp_path, users=users, acl=CONFIGS / "mosquitto" / "augbot.acl", max_packet_size=65536
    )
    server.start()
    password_file = tmp_path / "mqtt-password"
    password_file.write_text("robot-pass\n")
    record = tmp_path / "acl.mcap"

    def layout(prefix: str, x: float) -> bytes:
        spots = [(x, 0.0), (x - 9.0, -9.0), (x - 9.0, 3.0)]
        anchors = [
            {"id": f"{prefix}{i}", "position": [a, b, 2.0]} for i, (a, b) in enumerate(spots)
        ]
        return json.dumps({"anchors": anchors}).encode()

    async def scenario() -> tuple[list[Any], int]:
        seen: list[Any] = []
        ready = asyncio.Event()
        watcher = asyncio.create_task(
            subscriber(server.port, PREFIX + "estimate/#", seen, ready,
                       username="operator", password="op-pass")
        )  # fmt: skip
        await asyncio.wait_for(ready.wait(), 10)
        _, supervisor = sim(server.url, record, "mqtt.username='augbot'",
                            f"mqtt.password_file='{password_file}'", "mqtt.publish_sensors=false",
                            duration=12, speed=1)  # fmt: skip
        run = asyncio.create_task(supervisor.run())
        await asyncio.sleep(1.5)
        spoof = Estimate(1, "tag0", "ekf", Point(99.0, 99.0))
        for topic, payload in ((PREFIX + "anchor_config/set", layout("D", 3.0)),
                               (PREFIX + "estimate/ekf", messages.encode(spoof))):  # fmt: skip
            # the broker denies it (Mosquitto answers "not authorised" and paho then drops the
            # connection): the publish goes nowhere, whichever way the client hears of it
            with contextlib.suppress(aiomqtt.MqttError):
                async with aiomqtt.Client("127.0.0.1", server.port, username="dashboard",
                                          password="look") as dashboard:  # fmt: skip
                    await dashboard.publish(topic, payload, qos=1)
                    await asyncio.sleep(0.3)
        await asyncio.sleep(2.0)
        async with aiomqtt.Client("127.0.0.1", server.port, username="operator",
                                  password="op-pass") as operator:  # fmt: skip
            await operator.publish(PREFIX + "anchor_config/set", layout("O", 4.0), qos=1)
        code = await run
        watcher.cancel()
        return seen, code

    try:
        seen, code = asyncio.run(scenario())
    finally:
        server.stop()
    assert code == 0
    layouts = [i.message for i in RecordingReader(record).messages() if i.topic == "/anchor_config"]
    names = [[a.anchor_id for a in layout.anchors] for layout in layouts]
    assert ["D0", "D1", "D2"] not in names  # the dashboard's layout never reached augbot
    assert names[-1] == ["O0", "O1", "O2"]  # the operator's did
    positions = [json.loads(p)["position"] for _, p in seen]
    assert len(positions) > 50
    assert all(p["x"] != 99.0 for p in positions)  # nor did its spoofed estimate
    log_text = (tmp_path / "mosquitto.log").read_text()
    assert log_text.count("Denied PUBLISH") == 2


def test_stopping_with_the_broker_away_says_how_much_was_not_delivered(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Before: about 1,500 estimates in the outbox were dropped at shutdown without a word."""
    import logging  # noqa: PLC0415

    from tests.broker import free_port  # noqa: PLC0415

    nobody = f"mqtt://127.0.0.1:{free_port()}"  # no broker listens there
    record = tmp_path / "away.mcap"
    _, supervisor = sim(nobody, record, "mqtt.drain_s=0.3", "mqtt.publish_sensors=false",
                            duration=10)  # fmt: skip
    with caplog.at_level(logging.WARNING):
        assert asyncio.run(supervisor.run()) == 0
    estimates = sum(len(v) for v in recorded_estimates(record).values())
    said = [r.getMessage() for r in caplog.records if "not delivered" in r.getMessage()]
    assert len(said) == 1
    assert f"({estimates} estimates)" in said[0] and "in the recording" in said[0]


def hostile_payloads(n: int) -> list[bytes]:
    rng = random.Random(3)
    makers = [
        lambda: b"not json at all",
        lambda: b"",
        lambda: b"\xff\xfe\x00garbage",
        lambda: b"[" * 5000 + b"]" * 5000,
        lambda: b'{"anchors": ' + b"[" * 300 + b"]" * 300 + b"}",
        lambda: json.dumps({"anchors": "A0"}).encode(),
        lambda: json.dumps({"anchors": [{"id": "A0", "position": [1, 2]}]}).encode(),
        lambda: b'{"anchors": [{"id": "A0", "position": [NaN, 0, 0]}]}',
        lambda: b'{"anchors": [{"id": "A0", "position": [Infinity, 0, 0]}]}',
        lambda: json.dumps({"anchors": [{"id": "A0", "position": [1e9, 0, 0]}]}).encode(),
        lambda: json.dumps(
            {"anchors": [{"id": f"A{i}", "position": [0, 0, 0]} for i in range(5000)]}
        ).encode(),
        lambda: json.dumps(
            {"anchors": [{"id": f"A{i}", "position": [0, 0, 0]} for i in range(100)]}
        ).encode(),
        lambda: json.dumps({"anchors": [{"id": "A0", "position": [0, 0, 0]}] * 2}).encode(),
        lambda: json.dumps({"anchors": [{"id": "", "position": [0, 0, 0]}]}).encode(),
        lambda: json.dumps({"anchors": [{"id": "x" * 100, "position": [0, 0, 0]}]}).encode(),
        lambda: json.dumps({"anchors": [{"id": "A0", "position": ["1", 0, 0]}]}).encode(),
        lambda: json.dumps({"anchors": [], "extra": 1}).encode(),
        lambda: b"x" * 70_000,
        lambda: bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))),
    ]
    # every kind but the random bytes is the same each time: made once (the 5,000 anchors took
    # a tenth of the 10,000's run when made again for each)
    fixed = [make() for make in makers[:-1]]
    return [fixed[i % len(makers)] if i % len(makers) < len(fixed) else makers[-1]()
            for i in range(n)]  # fmt: skip


def test_the_validator_refuses_each_kind_of_hostile_payload() -> None:
    settings = load_config().mqtt
    for payload in hostile_payloads(19):
        with pytest.raises(ValueError, match=r"."):  # each with its reason
            validate_layout(payload, settings)
    good = validate_layout(
        json.dumps({"anchors": [{"id": "A9", "position": [1.0, -2.0, 2.5]},
                                {"id": "B1", "position": [5.0, -2.0, 2.5]},
                                {"id": "B2", "position": [3.0, 4.0, 2.5]}]}).encode(), settings
    )  # fmt: skip
    assert [(a.anchor_id, a.position.y) for a in good] == [("A9", -2.0), ("B1", -2.0), ("B2", 4.0)]


@pytest.mark.parametrize(
    ("positions", "why"),
    [
        ([], "0 anchors: a position needs at least 3"),
        ([[0, 0, 2], [10, 0, 2]], "2 anchors"),
        ([[1, 1, 2], [1.01, 1, 2], [1, 1.02, 2.5]], "all at one place"),
        ([[0, 0, 2], [5, 0, 2], [10, 0, 2], [15, 0, 3]], "on one line"),
    ],
)
def test_a_layout_that_fixes_nothing_is_refused(positions: list[list[float]], why: str) -> None:
    """Before: empty, two-anchor, coincident and collinear layouts were accepted, retained by the
    broker and applied again at every start."""
    payload = {"anchors": [{"id": f"A{i}", "position": p} for i, p in enumerate(positions)]}
    with pytest.raises(ValueError, match=why):
        validate_layout(json.dumps(payload).encode(), load_config().mqtt)


#: The size of the probe that says the service is listening (no hostile layout has it).
PROBE_BYTES = 12_345


@pytest.mark.timeout(300)  # 25-85 s beside the rest of the suite on 2 cores
def test_10000_hostile_layouts_are_each_answered_and_a_good_one_applied(
    broker: Mosquitto, tmp_path: Path
) -> None:
    record = tmp_path / "hostile.mcap"
    payloads = hostile_payloads(10_000)

    probe = b"p" * PROBE_BYTES  # not JSON: answered on the error topic, told apart by its size

    counted = [0, 0]  # answers read so far, and how many of them were not the probe's

    def answered(errors: list[Any]) -> int:
        """How many hostile layouts were answered (each answer read once, as the test polls)."""
        for _, answer in errors[counted[0] :]:
            counted[1] += json.loads(answer)["bytes"] != PROBE_BYTES
        counted[0] = len(errors)
        return counted[1]

    async def scenario() -> tuple[list[Any], int]:
        errors: list[Any] = []
        ready = asyncio.Event()
        listener = asyncio.create_task(
            subscriber(broker.port, PREFIX + "anchor_config/error", errors, ready)
        )
        await asyncio.wait_for(ready.wait(), 10)
        # a guard, not the test's length: it stops once every layout has been answered
        # least squares only: the layouts are what is read, and the run is paced in real time
        graph, supervisor = sim(broker.url, record, "mqtt.publish_sensors=false",
                                *estimators_off_but("least_squares"), duration=600,
                                speed=1)  # fmt: skip
        layouts = graph.bus.subscribe(
            "/anchor_config", maxsize=64, policy=runtime.Overflow.DROP_OLDEST, name="test"
        )
        applied = asyncio.Event()

        async def watch_layouts() -> None:
            with layouts:
                async for _, layout in layouts:
                    if [a.anchor_id for a in layout.anchors] == ["N1", "N2", "N3"]:
                        applied.set()

        run = asyncio.create_task(supervisor.run())
        watcher = asyncio.create_task(watch_layouts())
        async with aiomqtt.Client("127.0.0.1", broker.port) as attacker:
            for _ in range(600):  # until the service is listening: a probe gets its answer
                await attacker.publish(PREFIX + "anchor_config/set", probe, qos=1)
                await asyncio.sleep(0.1)
                if errors:
                    break
            # in flight together, a hundred at a time: the broker and the service take them
            # as fast as they come, and the test does not wait out 10,000 round trips
            for k in range(0, len(payloads), 100):
                await asyncio.gather(*(attacker.publish(PREFIX + "anchor_config/set", p, qos=1)
                                       for p in payloads[k : k + 100]))  # fmt: skip
            good = {
                "anchors": [
                    {"id": "N1", "position": [3.0, 3.0, 2.0]},
                    {"id": "N2", "position": [-9.0, -9.0, 2.0]},
                    {"id": "N3", "position": [-9.0, 3.0, 2.0]},
                ]
            }
            await attacker.publish(PREFIX + "anchor_config/set", json.dumps(good).encode(), qos=1)
        for _ in range(6000):  # every hostile layout answered (10 minutes at most)
            if answered(errors) >= len(payloads):
                break
            await asyncio.sleep(0.1)
        await asyncio.wait_for(applied.wait(), 600)  # and the good one taken after them
        supervisor.request_stop("test over")
        code = await run
        listener.cancel()
        watcher.cancel()
        return errors, code

    errors, code = asyncio.run(scenario())
    assert code == 0  # the service stayed up
    assert answered(errors) == len(payloads)  # and answered every one
    reasons = [json.loads(payload)["error"] for _, payload in errors]
    assert any("NaN" in r or "finite" in r for r in reasons)
    assert any("at most 64" in r for r in reasons)
    assert any("unique" in r for r in reasons)
    layouts = [i.message for i in RecordingReader(record).messages() if i.topic == "/anchor_config"]
    assert [a.anchor_id for a in layouts[-1].anchors] == ["N1", "N2", "N3"]
    # the layouts arrived from outside, stamped with the simulation's time, not the wall's
    stamps = [i.message.stamp_ns for i in RecordingReader(record).messages()]
    requests = [i.message.stamp_ns for i in RecordingReader(record).messages(
        ["/anchor_config/set"])]  # fmt: skip
    assert requests and all(0 <= s <= max(stamps) for s in requests)


def test_mqtt_3_1_1_and_the_v5_fallback(broker: Mosquitto, tmp_path: Path) -> None:
    record = tmp_path / "v311.mcap"

    async def scenario() -> tuple[list[Any], Any]:
        got: list[Any] = []
        ready = asyncio.Event()
        listener = asyncio.create_task(subscriber(broker.port, PREFIX + "estimate/ekf", got, ready))
        await asyncio.wait_for(ready.wait(), 10)
        graph, supervisor = sim(broker.url, record, "mqtt.protocol='3.1.1'", duration=3)
        assert await supervisor.run() == 0
        await asyncio.sleep(0.3)
        listener.cancel()
        return got, graph

    got, _ = asyncio.run(scenario())
    assert len(got) == 30


def bridge_against(
    old: OldBroker, estimates: int, seconds: float
) -> tuple[MqttBridge, list[int], list[str]]:
    """A bridge in ``auto`` mode publishing ``estimates`` to ``old`` for at most ``seconds``."""

    async def scenario() -> MqttBridge:
        async with old:
            config = load_config(
                None,
                [f"mqtt.url='mqtt://127.0.0.1:{old.port}'", "mqtt.reconnect_min_s=0.05",
                 "mqtt.reconnect_max_s=0.1", "mqtt.publish_sensors=false"],
            )  # fmt: skip
            bus_ = runtime.Bus()
            topic = topics.estimate_topic("ls")
            publisher = bus_.publisher(topic, name="test")
            subscription = bus_.subscribe("/estimate/*", name="sink:mqtt")
            bus_.start()
            bridge = MqttBridge(config.mqtt, robot_id=config.robot_id)
            run = asyncio.create_task(bridge.run(subscription))
            for k in range(estimates):
                await publisher.publish(topic, Estimate(k, "t", "ls", messages.Point(1.0, 2.0)))
            loop = asyncio.get_running_loop()
            deadline = loop.time() + seconds
            while bridge.counts["published"] < estimates and loop.time() < deadline:  # noqa: ASYNC110 - a counter
                await asyncio.sleep(0.05)
            publisher.close()
            run.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                # bounded: once, with a second suite beside it, this test hung past its 120 s
                # guard somewhere in here; a hang is then a failure that says where
                await asyncio.wait_for(run, 30)
            return bridge

    bridge = asyncio.run(scenario())
    return bridge, old.connects, old.published


def test_a_v3_1_1_broker_refusing_v5_gets_v3_1_1_once() -> None:
    """A v3.1.1 broker answers a v5 CONNECT with return code 0x01 in its own format."""
    bridge, connects, published = bridge_against(OldBroker(), 20, 15)
    assert connects[:2] == [5, 4]  # one v5 try, then v3.1.1 for good
    assert set(connects[1:]) == {4}
    assert bridge._protocol == "3.1.1"
    assert published.count(PREFIX + "estimate/ls") == 20
    assert bridge.counts["connection_failures"] == 0


def test_a_v5_broker_saying_unsupported_protocol_version_gets_v3_1_1() -> None:
    _, connects, published = bridge_against(OldBroker(v5_connack(0x84)), 5, 15)
    assert connects[:2] == [5, 4]
    assert published.count(PREFIX + "estimate/ls") == 5


@pytest.mark.parametrize(
    ("reason", "what"), [(0x82, "Protocol Error"), (0x86, "Bad User Name or Password")]
)
def test_other_refusals_do_not_change_the_protocol(reason: int, what: str) -> None:
    """Only the protocol-version codes switch: "Protocol Error" mentions the protocol but is not
    about its version, and a bad password is a bad password at any version."""
    bridge, connects, published = bridge_against(OldBroker(v5_connack(reason)), 5, 1.5)
    assert len(connects) >= 2, what  # it kept retrying...
    assert set(connects) == {5}  # ...at v5
    assert bridge._protocol == "5"
    assert published == []
    assert bridge.counts["connection_failures"] >= 2


def test_a_socket_error_mentioning_protocol_does_not_change_the_protocol() -> None:
    bridge = MqttBridge(load_config(None, ["mqtt.url='mqtt://127.0.0.1:1'"]).mqtt)
    switched = bridge._fall_back(aiomqtt.MqttError("[Errno 71] Protocol error"))
    assert (switched, bridge._protocol) == (False, "5")


def test_status_is_online_while_running_and_offline_after(
    broker: Mosquitto, tmp_path: Path
) -> None:
    async def retained() -> bytes:
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            await client.subscribe(PREFIX + "status", qos=1)
            async for message in client.messages:
                return bytes(message.payload)  # type: ignore[arg-type]
        return b""

    async def scenario() -> tuple[bytes, bytes]:
        _, supervisor = sim(broker.url, tmp_path / "status.mcap", duration=30, speed=1)
        run = asyncio.create_task(supervisor.run())
        await asyncio.sleep(1.5)
        during = await asyncio.wait_for(retained(), 10)
        supervisor.request_stop("test over")
        assert await run == 0
        after = await asyncio.wait_for(retained(), 10)
        return during, after

    assert asyncio.run(scenario()) == (b"online", b"offline")


def paced_bridge(broker: Mosquitto, name: str, flush_interval_s: float) -> tuple[Any, ...]:
    """A bridge to ``broker`` on a bus of its own: the estimate topic ``name``, its publisher,
    the bridge's subscription and the bridge."""
    from augbot.core.bus import Bus  # noqa: PLC0415

    config = load_config(
        None, [f"mqtt.url='{broker.url}'", f"mqtt.flush_interval_s={flush_interval_s}"]
    )
    topic = topics.estimate_topic(name)
    bus = Bus()
    publisher = bus.publisher(topic, name="test")
    subscription = bus.subscribe("/estimate/*", maxsize=2000, name="sink:mqtt")
    bus.start()
    return topic, publisher, subscription, MqttBridge(config.mqtt)


def test_messages_within_the_flush_interval_go_out_together_and_none_is_lost(
    broker: Mosquitto,
) -> None:
    """``mqtt.flush_interval_s``: one send per interval on the robot (the CPU it saves is in
    ``augbot bench``'s ``robot_cpu_pct``), every message delivered, in order."""

    async def scenario() -> tuple[list[tuple[int, float]], Counter[str]]:
        loop = asyncio.get_running_loop()
        topic, publisher, subscription, bridge = paced_bridge(broker, "paced", 0.4)
        arrived: list[tuple[int, float]] = []
        ready, first = asyncio.Event(), asyncio.Event()

        async def listen() -> None:
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                await client.subscribe(PREFIX + "estimate/paced", qos=1)
                ready.set()
                async for message in client.messages:
                    stamp = json.loads(message.payload)["stamp_ns"]  # type: ignore[arg-type]
                    arrived.append((stamp, loop.time()))
                    first.set()

        listener = asyncio.create_task(listen())
        runner = asyncio.create_task(bridge.run(subscription))
        await asyncio.wait_for(ready.wait(), 10)
        await asyncio.wait_for(bridge.connected.wait(), 10)
        await publisher.publish(topic, Estimate(0, "t", "paced", Point(1.0, 2.0)))
        await asyncio.wait_for(first.wait(), 10)
        for k in range(1, 5):  # within the interval of the first send
            await publisher.publish(topic, Estimate(k, "t", "paced", Point(1.0, 2.0)))
        publisher.close()
        await asyncio.wait_for(runner, 10)
        await asyncio.sleep(0.3)
        listener.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await listener
        return arrived, bridge.counts

    arrived, counts = asyncio.run(scenario())
    assert [stamp for stamp, _ in arrived] == [0, 1, 2, 3, 4]
    # the first alone, the next four held for the interval after it, then sent as one batch
    assert counts["batches"] == 2 and counts["batches_held"] == 1
    assert counts["published"] == 5


def rss_mb(pid: int) -> float:
    for row in Path(f"/proc/{pid}/status").read_text().splitlines():
        if row.startswith("VmRSS:"):
            return int(row.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def test_a_50_mb_payload_leaves_augbots_memory_where_it_was(
    broker: Mosquitto, tmp_path: Path
) -> None:
    """Before: a 42 MB layout raised the RSS from 57 to 98 MB for good (paho reads a packet
    whole). Now augbot tells the broker (MQTT v5 Maximum Packet Size) to send it nothing over
    1 MiB: the broker drops the 50 MB packet; a payload a little over the 64 KiB limit still
    reaches augbot and is answered on the error topic."""
    import subprocess  # noqa: PLC0415
    import sys  # noqa: PLC0415

    process = subprocess.Popen(
        [sys.executable, "-m", "augbot", "run", "--mode", "sim", "--speed", "1",
         "--duration", "60", "--no-progress", "--set", f"mqtt.url='{broker.url}'",
         "--set", "mqtt.publish_sensors=false",
         "--set", "estimators.ekf_smoothed.enabled=false"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip

    async def scenario() -> tuple[float, float, list[dict[str, Any]]]:
        answers: list[dict[str, Any]] = []
        ready = asyncio.Event()

        async def listen() -> None:
            async with aiomqtt.Client("127.0.0.1", broker.port) as client:
                await client.subscribe(PREFIX + "anchor_config/error", qos=1)
                ready.set()
                async for message in client.messages:
                    answers.append(json.loads(message.payload))  # type: ignore[arg-type]

        listener = asyncio.create_task(listen())
        await asyncio.wait_for(ready.wait(), 10)
        await asyncio.sleep(8)  # started, connected, its estimators warm
        before = rss_mb(process.pid)
        async with aiomqtt.Client("127.0.0.1", broker.port, timeout=60) as client:
            await client.publish(PREFIX + "anchor_config/set", b"[" * (50 << 20), qos=1)
        await asyncio.sleep(3)
        after = rss_mb(process.pid)
        async with aiomqtt.Client("127.0.0.1", broker.port) as client:
            await client.publish(PREFIX + "anchor_config/set", b"x" * 70_000, qos=1)
        for _ in range(100):
            if answers:
                break
            await asyncio.sleep(0.1)
        listener.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await listener
        return before, after, answers

    try:
        before, after, answers = asyncio.run(scenario())
    finally:
        process.terminate()
        process.wait(30)
    assert after <= before + 5, (before, after)
    assert [a["bytes"] for a in answers] == [70_000]  # the big one never reached augbot
    assert "over the 65536 byte limit" in answers[0]["error"]


def test_a_backlog_goes_out_at_once_whatever_the_flush_interval(broker: Mosquitto) -> None:
    """The flush interval paces small batches only: a full one (a simulation at max speed, an
    outbox refilled after an outage) is sent at once. Before, 200 messages per interval was a
    ceiling (4,000 a second at 0.05 s), and a fast run overflowed the outbox."""

    async def scenario() -> Counter[str]:
        topic, publisher, subscription, bridge = paced_bridge(broker, "burst", 5.0)
        runner = asyncio.create_task(bridge.run(subscription))
        await asyncio.wait_for(bridge.connected.wait(), 10)
        for k in range(1000):
            await publisher.publish(topic, Estimate(k, "t", "burst", Point(1.0, 2.0)))
        publisher.close()
        await asyncio.wait_for(runner, 60)  # the bus has ended: the bridge drains its outbox
        return bridge.counts

    counts = asyncio.run(scenario())
    assert counts["published"] == 1000
    # five batches of 200 (or a few more, smaller, as they arrive), none held for the 5 s
    # interval but, at most, the last partial one
    assert counts["batches"] >= 5 and counts["batches_held"] <= 1


def test_a_broker_that_stops_answering_is_left_and_found_again_and_nothing_is_lost(
    broker: Mosquitto, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The connection up but the broker frozen (SIGSTOP): no batch is acknowledged, so after
    ``PUBLISH_TIMEOUT_S`` the bridge says so, connects again once the broker answers, and
    delivers what it held."""
    import os  # noqa: PLC0415
    import signal  # noqa: PLC0415

    from augbot.sinks import mqtt as bridge_module  # noqa: PLC0415

    monkeypatch.setattr(bridge_module, "PUBLISH_TIMEOUT_S", 1.0)
    assert broker.process is not None
    pid = broker.process.pid

    async def scenario() -> tuple[list[int], Counter[str]]:
        topic, publisher, subscription, bridge = paced_bridge(broker, "frozen", 0.0)
        arrived: list[int] = []
        ready = asyncio.Event()

        async def listen() -> None:
            async with aiomqtt.Client("127.0.0.1", broker.port, keepalive=600) as client:
                await client.subscribe(PREFIX + "estimate/frozen", qos=1)
                ready.set()
                async for message in client.messages:
                    arrived.append(json.loads(message.payload)["stamp_ns"])  # type: ignore[arg-type]

        listener = asyncio.create_task(listen())
        runner = asyncio.create_task(bridge.run(subscription))
        await asyncio.wait_for(ready.wait(), 10)
        await asyncio.wait_for(bridge.connected.wait(), 10)
        os.kill(pid, signal.SIGSTOP)
        try:
            await publisher.publish(topic, Estimate(1, "t", "frozen", Point(1.0, 2.0)))
            await until(lambda: bridge.counts["connection_failures"] >= 1, "the timeout said")
        finally:
            os.kill(pid, signal.SIGCONT)
        await until(lambda: bridge.counts["connections"] >= 2, "connected again")
        await publisher.publish(topic, Estimate(2, "t", "frozen", Point(1.0, 2.0)))
        publisher.close()
        await asyncio.wait_for(runner, 10)
        await until(lambda: {1, 2} <= set(arrived), "both estimates at the subscriber")
        listener.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await listener
        return arrived, bridge.counts

    arrived, counts = asyncio.run(scenario())
    assert "did not acknowledge a batch of 1 messages within 1 s" in caplog.text
    assert counts["connections"] >= 2
    assert sorted(set(arrived)) == [1, 2]  # the one held through the freeze, and the next
