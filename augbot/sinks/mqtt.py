"""The MQTT bridge: every estimate (and the raw sensors) to a broker; anchor layouts from it.

* Outbound, ``augbot/<robot_id>/estimate/<estimator>``, ``.../uwb``, ``.../imu``,
  ``.../sync_point``: the message as JSON. Messages go through an **outbox**, a bounded queue that
  keeps them, in order, while the broker is unreachable; when it is full the oldest are dropped
  and counted. The bridge takes messages off the bus as they come (its bus queue drops the
  oldest, never blocks), so the estimators never wait for the network. A message leaves the
  outbox only once the broker has acknowledged it (QoS 1), so a connection lost mid-way resends
  it: at least once, in order.
* ``augbot/<robot_id>/status``: ``online``, retained; the broker's last will says ``offline``.
* Reconnection with capped exponential backoff and jitter; MQTT v5, falling back to v3.1.1.
* Inbound, when enabled, ``augbot/<robot_id>/anchor_config/set``: a JSON layout
  ``{"anchors": [{"id": "A0", "position": [x, y, z]}, ...]}``, validated (finite coordinates
  within bounds, unique ids, a maximum count, a size limit); a good one goes on the bus as
  ``/anchor_config/set``, a bad one is logged with the reason and answered on
  ``augbot/<robot_id>/anchor_config/error``.
* Security: ``mqtts://`` verifies the broker's certificate (``ca_file``, or the system's CAs);
  a client certificate is optional; the password is read from ``password_file`` and never logged.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import json
import logging
import math
import random
import socket
import ssl
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Final, Literal, Self
from urllib.parse import urlsplit

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from augbot.core.bus import Overflow, Publisher, Subscription
from augbot.core.clock import now_ns
from augbot.core.parts import RunContext
from augbot.core.settings import MqttConfig
from augbot.errors import ConfigError
from augbot.geometry.multilateration import FLAT_RATIO, MIN_RANGES, principal_axis
from augbot.ids import checked_id
from augbot.messages import Anchor, AnchorConfig, Point, encoder
from augbot.sinks import Sink
from augbot.topics import ANCHOR_CONFIG_SET, ESTIMATE_PREFIX, IMU, SYNC_POINT, UWB

log = logging.getLogger(__name__)

#: Largest inbound payload looked at (bytes); anything longer is refused unread.
MAX_PAYLOAD = 64 * 1024
#: Largest packet the broker may send augbot (MQTT v5's Maximum Packet Size): a larger one is
#: dropped by the broker, never read into memory here. Above :data:`MAX_PAYLOAD`, so a payload
#: a little too long still gets its answer on the error topic.
MAX_INBOUND_PACKET = 1024 * 1024
#: Messages published together, acknowledged together.
BATCH = 200
#: A batch the broker has not acknowledged in this long (a broker that stopped answering, the
#: connection still up) ends the connection, and the bridge connects again; one timer a batch,
#: not one a message (aiomqtt's own, each a task and a timer, were half its cost per publish).
PUBLISH_TIMEOUT_S = 10.0


@dataclass(frozen=True, slots=True)
class Outgoing:
    """One message waiting in the outbox."""

    topic: str
    payload: bytes
    qos: int
    retain: bool = False


class AnchorIn(BaseModel):
    """One anchor of an inbound layout."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    id: Annotated[str, AfterValidator(checked_id)]
    position: tuple[
        Annotated[float, Field(allow_inf_nan=False)],
        Annotated[float, Field(allow_inf_nan=False)],
        Annotated[float, Field(allow_inf_nan=False)],
    ]


class LayoutIn(BaseModel):
    """An inbound anchor layout."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    anchors: list[AnchorIn]


def validate_layout(payload: bytes, settings: MqttConfig) -> tuple[Anchor, ...]:
    """The anchors of an inbound layout; :class:`ValueError` with the reason when it is bad."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes is over the {MAX_PAYLOAD} byte limit")
    try:
        layout = LayoutIn.model_validate_json(payload)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "payload"
        raise ValueError(f"{where}: {first['msg']}") from None
    if len(layout.anchors) > settings.max_anchors:
        raise ValueError(f"{len(layout.anchors)} anchors: at most {settings.max_anchors}")
    ids = [a.id for a in layout.anchors]
    if len(set(ids)) != len(ids):
        raise ValueError("anchor ids must be unique")
    bound = settings.anchor_bounds_m
    for a in layout.anchors:
        if any(abs(v) > bound for v in a.position):
            raise ValueError(f"anchor {a.id}: a coordinate is beyond ±{bound:g} m")
    degenerate = layout_degeneracy([tuple(a.position) for a in layout.anchors])
    if degenerate:
        raise ValueError(degenerate)
    return tuple(Anchor(a.id, Point(*a.position)) for a in layout.anchors)


#: Anchors within this of each other (m) are at one place, as far as a fix is concerned.
COINCIDENT_M = 0.05


def layout_degeneracy(points: list[tuple[float, ...]]) -> str:
    """Why these anchor positions can fix no position ("" when they can): fewer than 3, all at
    one place, or all on one line seen from above (a plane fix needs them spread)."""
    if len(points) < MIN_RANGES[2]:
        return f"{len(points)} anchors: a position needs at least {MIN_RANGES[2]}"
    flat = [(p[0], p[1]) for p in points]
    centre = (sum(p[0] for p in flat) / len(flat), sum(p[1] for p in flat) / len(flat))
    if max(math.dist(p, centre) for p in flat) < COINCIDENT_M:
        return "the anchors are all at one place (within 5 cm): no position can be fixed"
    if principal_axis(flat).thinness <= FLAT_RATIO:
        return "the anchors lie on one line: a position off it cannot be told from its mirror"
    return ""


#: CONNACK codes that refuse the protocol version: 0x01 from a v3.1.1 broker (which answers a v5
#: CONNECT in its own format), 0x84 "Unsupported Protocol Version" from a v5 one.
UNSUPPORTED_PROTOCOL = frozenset({0x01, 0x84})


def connack_code(exc: BaseException) -> int | None:
    """The CONNACK return or reason code of a refused connection; None for any other failure."""
    if not isinstance(exc, importlib.import_module("aiomqtt.exceptions").MqttConnectError):
        return None  # a socket, TLS or timeout error: nothing was said about the protocol
    rc = getattr(exc, "rc", None)
    value = getattr(rc, "value", rc)
    return value if isinstance(value, int) else None


def _aiomqtt() -> Any:
    return importlib.import_module("aiomqtt")


#: The sensor topics the bridge publishes when ``mqtt.publish_sensors`` is on.
SENSORS: Final = (UWB.name, IMU.name, SYNC_POINT.name)


class MqttBridge(Sink):
    """Publishes bus messages to the broker, takes anchor layouts from it; see the module doc."""

    #: Never blocks a publisher: the bridge's own outbox is where messages wait for the network.
    overflow = Overflow.DROP_OLDEST

    @classmethod
    def for_run(cls, settings: MqttConfig, run: RunContext) -> list[Self]:
        """The bridge, when ``mqtt.url`` is set; inbound layouts by default in sim only."""
        if not settings.url:
            log.info("mqtt: off (no mqtt.url configured)")
            return []
        inbound = settings.inbound_anchor_config
        if inbound is None:
            inbound = run.mode == "sim"
        return [cls(settings, robot_id=run.robot_id, inbound=inbound, clock=run.clock)]

    def __init__(
        self,
        settings: MqttConfig,
        *,
        robot_id: str = "augbot",
        inbound: bool = False,
        clock: Callable[[], int] = now_ns,
    ) -> None:
        self.settings = settings
        self.subscribes = (ESTIMATE_PREFIX + "*", *(SENSORS if settings.publish_sensors else ()))
        self.publishes = (ANCHOR_CONFIG_SET,) if inbound else ()
        self.subscription: Subscription | None = None
        self.inbound: Publisher | None = None
        self._clock = clock
        parts = urlsplit(settings.url)
        self.tls = parts.scheme == "mqtts"
        self.host = parts.hostname or "localhost"
        self.port = parts.port or (8883 if self.tls else 1883)
        self.prefix = f"augbot/{robot_id}/"
        self.password = _read_password(settings.password_file)
        self.outbox: deque[Outgoing] = deque()
        self.counts: Counter[str] = Counter()
        self._wake = asyncio.Event()
        self._empty = asyncio.Event()
        self._protocol: Literal["5", "3.1.1"] = "3.1.1" if settings.protocol == "3.1.1" else "5"
        self._encoders: dict[type[Any], Callable[[Any], bytes]] = {}
        self._topics: dict[str, tuple[str, int] | None] = {}
        self.connected = asyncio.Event()

    @property
    def counters(self) -> Mapping[str, int]:
        """published, dropped, connections, connection_failures, layouts_accepted/_rejected;
        batches (sends to the broker) and batches_held (those that waited for the flush
        interval)."""
        return self.counts

    async def aclose(self) -> None:
        """Nothing left to release: :meth:`run` closes its connection however it ends."""

    # -- outbound -------------------------------------------------------------------------

    def _route(self, topic: str) -> tuple[str, int] | None:
        route = self._topics.get(topic, ())
        if route != ():
            return route  # type: ignore[return-value]
        s = self.settings
        if topic.startswith(ESTIMATE_PREFIX):
            route = (self.prefix + topic.lstrip("/"), s.qos_estimates)
        elif topic in SENSORS and s.publish_sensors:
            route = (self.prefix + topic.lstrip("/"), s.qos_sensors)
        else:
            route = None
        self._topics[topic] = route
        return route

    def offer(self, topic: str, message: Any) -> None:
        """Put one bus message in the outbox (dropping the oldest when full)."""
        route = self._route(topic)
        if route is None:
            return
        kind = type(message)
        encode = self._encoders.get(kind)
        if encode is None:
            encode = self._encoders[kind] = encoder(kind)
        self._queue(Outgoing(route[0], encode(message), route[1]))

    def _queue(self, item: Outgoing) -> None:
        if len(self.outbox) >= self.settings.outbox_size:
            self.outbox.popleft()
            self.counts["dropped"] += 1
            if self.counts["dropped"] in (1, 100) or self.counts["dropped"] % 10_000 == 0:
                log.warning(
                    "mqtt: outbox full; %d oldest message(s) dropped", self.counts["dropped"]
                )
        self.outbox.append(item)
        self._wake.set()

    async def run(
        self, subscription: Subscription | None = None, publisher: Publisher | None = None
    ) -> None:
        """Feed the outbox from the bus and keep a connection to the broker, until the bus ends.

        ``publisher`` (owning ``/anchor_config/set``) takes the inbound layouts, if any.
        """
        if subscription is None:
            raise ConfigError("the MQTT bridge needs a subscription to publish from")
        self.subscription = subscription
        self.inbound = publisher if self.publishes else None
        connection = asyncio.create_task(self._connection(), name="mqtt:connection")
        try:
            while batch := await subscription.next_batch():
                for topic, message in batch:
                    self.offer(topic, message)
            # the bus has ended: let the outbox reach the broker, if there is one to reach
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._drained(), self.settings.drain_s)
        finally:
            subscription.close()
            connection.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await connection
            if self.inbound is not None:
                self.inbound.close()
            self._said_what_was_left()

    def _said_what_was_left(self) -> None:
        """At the end: how many messages never reached the broker (counted ``undelivered``)."""
        left = len(self.outbox)
        if not left:
            return
        estimates = sum(1 for m in self.outbox if "/estimate/" in m.topic)
        self.counts["undelivered"] = left
        log.warning(
            "mqtt: stopped with %d message(s) not delivered to the broker (%d estimates), after "
            "waiting %.0f s for it; they are in the recording, if one was made",
            left,
            estimates,
            self.settings.drain_s,
        )

    async def _drained(self) -> None:
        if self.outbox:
            self._empty.clear()
            await self._empty.wait()

    async def _connection(self) -> None:
        aiomqtt = _aiomqtt()
        delay = self.settings.reconnect_min_s
        while True:
            try:
                async with self._client(aiomqtt) as client:
                    delay = self.settings.reconnect_min_s
                    self.counts["connections"] += 1
                    log.info(
                        "mqtt: connected to %s:%d (MQTT %s)", self.host, self.port, self._protocol
                    )
                    await client.publish(self.prefix + "status", b"online", qos=1, retain=True)
                    self.connected.set()
                    tasks = [asyncio.create_task(self._send(client))]
                    if self.inbound is not None:
                        tasks.append(asyncio.create_task(self._receive(client)))
                    try:
                        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                        for task in done:
                            task.result()
                    except asyncio.CancelledError:
                        # a clean shutdown: say so, since the broker sends the will only when a
                        # connection is lost
                        with contextlib.suppress(Exception):
                            await asyncio.wait_for(
                                client.publish(
                                    self.prefix + "status", b"offline", qos=1, retain=True
                                ),
                                1.0,
                            )
                        raise
                    finally:
                        for task in tasks:
                            task.cancel()
                        await asyncio.gather(*tasks, return_exceptions=True)
            except aiomqtt.MqttError as exc:
                self.connected.clear()
                if self._fall_back(exc):
                    continue
                self.counts["connection_failures"] += 1
                if (
                    self.counts["connection_failures"] in (1, 10)
                    or self.counts["connection_failures"] % 100 == 0
                ):
                    log.warning("mqtt: %s:%d: %s; retrying", self.host, self.port, exc)
                await asyncio.sleep(delay * random.uniform(0.5, 1.5))  # noqa: S311 - jitter
                delay = min(delay * 2, self.settings.reconnect_max_s)

    def _fall_back(self, exc: Exception) -> bool:
        """Whether a refused v5 connection means "this broker speaks v3.1.1": switch once."""
        if self.settings.protocol != "auto" or self._protocol != "5":
            return False
        if connack_code(exc) not in UNSUPPORTED_PROTOCOL:
            return False
        log.info("mqtt: broker does not speak MQTT v5 (%s); using v3.1.1", exc)
        self._protocol = "3.1.1"
        return True

    def _client(self, aiomqtt: Any) -> Any:
        version = (
            aiomqtt.ProtocolVersion.V5 if self._protocol == "5" else aiomqtt.ProtocolVersion.V311
        )
        will = aiomqtt.Will(self.prefix + "status", b"offline", qos=1, retain=True)
        properties = None
        if self._protocol == "5":
            from paho.mqtt.packettypes import PacketTypes  # noqa: PLC0415 - with aiomqtt
            from paho.mqtt.properties import Properties  # noqa: PLC0415

            properties = Properties(PacketTypes.CONNECT)  # type: ignore[no-untyped-call]
            properties.MaximumPacketSize = MAX_INBOUND_PACKET
        client = aiomqtt.Client(
            self.host,
            self.port,
            username=self.settings.username or None,
            password=self.password,
            protocol=version,
            will=will,
            keepalive=self.settings.keepalive_s,
            tls_context=self._tls() if self.tls else None,
            timeout=10,
            logger=logging.getLogger("augbot.mqtt.client"),
            # a batch in flight at once, and no Nagle delay on small messages
            max_inflight_messages=BATCH,
            socket_options=((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),),
            properties=properties,
        )
        client.pending_calls_threshold = 2 * BATCH  # a batch in flight is expected, not a leak
        return client

    def _tls(self) -> ssl.SSLContext:
        s = self.settings
        try:
            context = ssl.create_default_context(cafile=s.ca_file or None)
            if s.client_cert:
                context.load_cert_chain(s.client_cert, s.client_key or None)
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(f"mqtt: cannot load the TLS files: {exc}") from exc
        return context

    async def _send(self, client: Any) -> None:
        loop = asyncio.get_running_loop()
        last = -math.inf
        while True:
            if not self.outbox:
                self._wake.clear()
                await self._wake.wait()
                continue
            # at most one send per flush interval, what comes meanwhile going out together; a
            # full batch waiting (a backlog, a simulation at max speed) goes at once
            wait = last + self.settings.flush_interval_s - loop.time()
            if wait > 0 and len(self.outbox) < BATCH:
                self.counts["batches_held"] += 1
                await asyncio.sleep(wait)
            last = loop.time()
            self.counts["batches"] += 1
            batch = [self.outbox[i] for i in range(min(BATCH, len(self.outbox)))]
            sent = asyncio.gather(
                *(client.publish(m.topic, m.payload, qos=m.qos, retain=m.retain, timeout=math.inf)
                  for m in batch),
                return_exceptions=True,
            )  # fmt: skip
            try:
                results = await asyncio.wait_for(sent, PUBLISH_TIMEOUT_S)
            except TimeoutError:
                raise _aiomqtt().MqttError(
                    f"the broker did not acknowledge a batch of {len(batch)} messages "
                    f"within {PUBLISH_TIMEOUT_S:g} s"
                ) from None
            # acknowledged: only now do they leave, and only up to the first that was not (the
            # outbox may have dropped some from its front meanwhile)
            for m, result in zip(batch, results, strict=True):
                if isinstance(result, BaseException):
                    raise result
                if self.outbox and self.outbox[0] is m:
                    self.outbox.popleft()
                self.counts["published"] += 1
            if not self.outbox:
                self._empty.set()

    # -- inbound --------------------------------------------------------------------------

    async def _receive(self, client: Any) -> None:
        topic = self.prefix + "anchor_config/set"
        await client.subscribe(topic, qos=1)
        async for message in client.messages:
            payload = (
                message.payload
                if isinstance(message.payload, bytes)
                else str(message.payload).encode()
            )
            await self.handle_layout(payload, client)

    async def handle_layout(self, payload: bytes, client: Any) -> None:
        """Validate one inbound layout; pass it on, or answer on the error topic."""
        try:
            anchors = validate_layout(payload, self.settings)
        except ValueError as exc:
            self.counts["layouts_rejected"] += 1
            log.warning("mqtt: rejected anchor layout: %s", exc)
            answer = json.dumps({"error": str(exc), "bytes": len(payload)}).encode()
            self._queue(Outgoing(self.prefix + "anchor_config/error", answer, 1))
            return
        self.counts["layouts_accepted"] += 1
        log.info("mqtt: anchor layout received: %s", ", ".join(a.anchor_id for a in anchors))
        if self.inbound is not None and not self.inbound.closed:
            await self.inbound.publish(ANCHOR_CONFIG_SET, AnchorConfig(self._clock(), anchors))


def _read_password(path: str) -> str | None:
    if not path:
        return None
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"mqtt.password_file {path}: cannot read: {exc.strerror}") from exc
    return text.rstrip("\r\n")
