"""The live view: a Foxglove WebSocket server in the augbot process (``viz.enabled``, ``--live``).

Every bus message goes out on its own channel, as in a recording (augbot's JSON and JSON
Schema), and so do the Foxglove records the recorder derives from them (the frame transform,
the anchors and control points as a scene, each estimator's and the ground truth's pose): a
recording and the live view look alike, in the same layout. The server is Foxglove's SDK
(``foxglove-sdk``, the ``live`` extra), which keeps a bounded queue per client
(``viz.client_queue``) and drops messages for a client that does not keep up: it logs when a
client's queue fills, and augbot counts those (``clients_fell_behind``) and says so, though the
SDK does not say how many messages the client lost. The view's own bus queue drops its oldest
and counts them. Either way a slow or vanished viewer never slows an estimator.

Safe by default: off unless enabled, bound to loopback unless ``viz.host`` says otherwise. The
protocol has no authentication: bind it beyond loopback only on a network you trust.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import threading
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any, Self, TypeVar

from augbot import messages
from augbot.core.bus import Overflow, Publisher, Subscription
from augbot.core.clock import now_ns
from augbot.core.parts import RunContext
from augbot.core.settings import BaseConfig, MqttConfig, VizConfig, retuned
from augbot.errors import ConfigError
from augbot.estimators import enabled_estimators, tunable_values
from augbot.messages import AnchorConfig, EstimatorSettings, Setting
from augbot.recording.files import record_encoder
from augbot.recording.foxglove import (
    ANCHORS_TOPIC,
    ROOM_TOPIC,
    TRANSFORM_TOPIC,
    FoxgloveView,
    sdk_module,
)
from augbot.sinks import Sink
from augbot.sinks.mqtt import validate_layout
from augbot.topics import (
    ANCHOR_CONFIG,
    ANCHOR_CONFIG_SET,
    ESTIMATE_PREFIX,
    ESTIMATOR_CONFIG_SET,
    FIXED_TOPICS,
    Topic,
    estimate_topic,
)

#: The service that sets the anchor layout: its name, and the JSON Schema of its request.
SET_ANCHORS = "set_anchors"
LAYOUT_SCHEMA = {
    "type": "object",
    "required": ["anchors"],
    "properties": {
        "anchors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["id", "position"],
                "properties": {
                    "id": {"type": "string"},
                    "position": {"type": "array", "items": {"type": "number"}},
                },
            },
        }
    },
}

log = logging.getLogger(__name__)
M = TypeVar("M")

#: Topics sent once (at the start, or on a change) that a client subscribing later must see.
LATCHED = frozenset({TRANSFORM_TOPIC, ANCHORS_TOPIC, ROOM_TOPIC, ANCHOR_CONFIG.name})

#: The end of a run waits this long at most for the live view's clients to close (s).
STOP_WAIT_S = 2.0

#: Where the SDK logs that a client's queue is full (Rust's log target, as a Python logger).
SDK_BEHIND_LOGGER = "foxglove.websocket.connected_client.send_lossy"


class _FellBehind(logging.Handler):
    """Counts the SDK's "outbox for client … full" records: a viewer that fell behind."""

    def __init__(self, counts: Counter[str], queue: int) -> None:
        super().__init__(logging.INFO)
        self.counts = counts
        self.queue = queue

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if "full" not in message:
            return
        self.counts["clients_fell_behind"] += 1
        client = message.removeprefix("outbox for client ").removesuffix(" full")
        log.warning(
            "viz: client %s fell behind: its queue of %d messages (viz.client_queue) is full, "
            "and it loses messages until it catches up; the estimates and recordings do not "
            "wait for it (counted: clients_fell_behind)",
            client,
            self.queue,
        )


def foxglove_sdk() -> Any:
    """The Foxglove SDK, or an error naming the extra that installs it."""
    return sdk_module("foxglove", "viz.enabled (--live)")


class Tunables:
    """The settings the run's estimators take while running, and the config they stand in."""

    def __init__(self, config: BaseConfig, mode: str) -> None:
        self.mode = mode
        self.apply(config)

    def check(self, requested: Mapping[str, Any]) -> tuple[dict[str, float], BaseConfig]:
        """``requested`` as numbers, and the config with them laid over it, validated as a
        config file is; a :class:`ConfigError` naming the setting and the reason otherwise."""
        values: dict[str, float] = {}
        for name, value in requested.items():
            if name not in self.values:
                known = ", ".join(self.values)
                raise ConfigError(f"{name}: not a setting estimators take while running ({known})")
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{name}: expected a number, got {value!r}")
            values[name] = float(value)
        return values, retuned(self.config, values, "viz parameters")

    def apply(self, config: BaseConfig) -> None:
        """Take a checked config's settings as the ones in force."""
        self.config = config
        self.values = tunable_values(config, self.mode)


class _Listener:
    """The SDK's server listener: a client subscribing to a latched topic gets its latest.

    Served as a subclass of the SDK's ``ServerListener`` (:func:`_listener`), whose defaults
    answer every other callback: the SDK calls each it knows of (``on_unsubscribe`` whenever a
    client leaves) and logs "Callback failed" for each one missing."""

    def __init__(self, view: LiveView) -> None:
        self.view = view

    def on_subscribe(self, client: Any, channel: Any) -> None:
        """Called in the SDK's thread."""
        self.view.resend_latched(channel.topic)

    def on_get_parameters(
        self, client: Any, param_names: list[str], request_id: str | None = None
    ) -> list[Any]:
        """The estimators' settings they take while running (all of them, or those named)."""
        return self.view.parameters(param_names)

    def on_set_parameters(
        self, client: Any, parameters: list[Any], request_id: str | None = None
    ) -> list[Any]:
        """Set them, or refuse them (the values returned are those in force either way)."""
        return self.view.set_parameters(parameters)


def _listener(sdk: Any, view: LiveView) -> Any:
    """:class:`_Listener` for ``view``, the SDK's own listener's defaults behind it."""
    return type("_Listener", (_Listener, sdk.ServerListener), {})(view)


def loopback(host: str) -> bool:
    """Whether ``host`` (an address or ``localhost``) is this machine's loopback only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name: it may resolve to anything
        return False


class LiveView(Sink):
    """Serves every bus message, and its Foxglove records, to Foxglove clients."""

    #: Every topic but those it may publish itself, the anchor requests and the estimators'
    #: settings (a sink that took its own topic would wait for itself at the end).
    subscribes = (
        *(t.name for t in FIXED_TOPICS if t not in (ANCHOR_CONFIG_SET, ESTIMATOR_CONFIG_SET)),
        ESTIMATE_PREFIX + "*",
    )
    #: A viewer never holds anyone up: what it cannot take in time is dropped, counted.
    overflow = Overflow.DROP_OLDEST

    @classmethod
    def for_run(cls, settings: VizConfig, run: RunContext) -> list[Self]:
        """The live view, when ``viz.enabled`` (``--live``)."""
        if not settings.enabled:
            return []
        view = FoxgloveView.of(run.config, settings.ground_truth_hz)
        # anchors can be set where something takes them: the simulator
        layouts = run.config.mqtt if run.options.mode == "sim" else None
        # a replay takes the settings that were changed while it was recorded, at the same
        # points: changing them again would leave the replay reproducing neither
        tunables = None if run.mode == "replay" else Tunables(run.config, run.mode)
        if not loopback(settings.host):
            if not settings.control:
                layouts = tunables = None  # no services, no parameters, nothing to publish
            elif layouts is not None or tunables is not None:
                log.warning(
                    "viz: the live view on %s:%d lets any client that reaches it set the "
                    "anchors and the estimators' settings (viz.control = true; the protocol has "
                    "no authentication)",
                    settings.host,
                    settings.port,
                )
        live = cls(settings, view, layouts, tunables, clock=run.clock)
        # every channel of a bus topic the run will publish, before any client can connect: a
        # channel added while a client subscribes can lose that client's subscription in the
        # SDK ("Unknown channel ID"; seen under load, the estimates then never reached it)
        topics = [t for t in FIXED_TOPICS if t.name in cls.subscribes]
        topics += [estimate_topic(name) for name in enabled_estimators(run.config, run.mode)]
        for topic in topics:
            live.channel(topic.name, topic.kind)
        # serving now, before the run: a port in use is an error in the config (exit 2), and
        # a run that never starts (another part failed) still lets go of the port
        live.start()
        run.closers.append(live.close)
        return [live]

    def __init__(
        self,
        settings: VizConfig,
        view: FoxgloveView,
        layouts: MqttConfig | None = None,
        tunables: Tunables | None = None,
        *,
        clock: Callable[[], int] = now_ns,
    ) -> None:
        self.settings = settings
        #: The run's time, for the requests it publishes (message time in sim and replay).
        self._clock = clock
        self.view = view
        #: With the limits of inbound layouts (MQTT's, the same validation): the
        #: ``set_anchors`` service, publishing on ``/anchor_config/set``.
        self.layouts = layouts
        #: The estimators' settings they take while running, as Foxglove parameters, set
        #: through ``/estimator_config/set``.
        self.tunables = tunables if tunables is not None and tunables.values else None
        self.publishes = (
            *((ANCHOR_CONFIG_SET,) if layouts is not None else ()),
            *((ESTIMATOR_CONFIG_SET,) if self.tunables is not None else ()),
        )
        self.inbound: Publisher | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        #: Set once the run has started: a service call from a client that connected before
        #: (the server is up from the assembly on) waits for it.
        self._running = threading.Event()
        self.counts: Counter[str] = Counter()
        self._sdk = foxglove_sdk()
        self._context = self._sdk.Context()
        self._channels: dict[str, Any] = {}
        self._encoders: dict[type[Any], Any] = {}
        self.server: Any = None
        self._port = settings.port
        self._behind = _FellBehind(self.counts, settings.client_queue)
        #: The latest message of each topic a client must see whenever it subscribes (the
        #: frame, the anchors, the room: they are sent once, at the start or on a change).
        self._latched: dict[str, tuple[bytes, int]] = {}

    @property
    def counters(self) -> Mapping[str, int]:
        """``sent`` messages, ``dropped`` ones (the bus queue's, for a slow run of ours) and
        ``clients_fell_behind`` (times a client's queue at the SDK filled)."""
        return self.counts

    @property
    def port(self) -> int:
        """The port the server listens on (``viz.port`` 0 picks a free one)."""
        return self._port

    def start(self) -> None:
        """Start the server (in the SDK's own threads)."""
        s = self.settings
        sdk = self._sdk
        # the SDK's log of a client falling behind, counted and said in augbot's words: its
        # logger passes INFO to the counter (and no further), and Python's root logger is
        # given a handler for the moment the SDK's set-up would add one (it calls basicConfig)
        behind = logging.getLogger(SDK_BEHIND_LOGGER)
        behind.setLevel(logging.INFO)
        behind.propagate = False
        behind.addHandler(self._behind)
        root, placeholder = logging.getLogger(), logging.NullHandler()
        root.addHandler(placeholder)
        try:
            sdk.set_log_level("INFO")  # the first call in a process sets it up; later: nothing
        finally:
            root.removeHandler(placeholder)
        services = []
        if self.layouts is not None:
            request = sdk.MessageSchema(encoding="json", schema=sdk.Schema(
                name="augbot.AnchorLayout", encoding="jsonschema",
                data=json.dumps(LAYOUT_SCHEMA).encode()))  # fmt: skip
            schema = sdk.ServiceSchema(SET_ANCHORS, request=request)
            services.append(sdk.Service(SET_ANCHORS, handler=self._set_anchors, schema=schema))
        capabilities = [sdk.Capability.Services] if services else []
        if self.tunables is not None:
            capabilities.append(sdk.Capability.Parameters)
        try:
            self.server = sdk.start_server(
                name="augbot", host=s.host, port=s.port, context=self._context,
                message_backlog_size=s.client_queue, services=services or None,
                server_listener=_listener(sdk, self), capabilities=capabilities or None,
                supported_encodings=["json"] if services else None,
            )  # fmt: skip
        except Exception as exc:
            raise ConfigError(f"viz: cannot serve on {s.host}:{s.port}: {exc}") from exc
        self._port = int(self.server.port)
        read_only = "" if self.publishes else ", read-only"
        log.info("viz: Foxglove live view on ws://%s:%d%s", s.host, self.port, read_only)

    async def run(
        self, subscription: Subscription | None = None, publisher: Publisher | None = None
    ) -> None:
        """Serve every message of ``subscription`` until it ends; then stop the server."""
        if subscription is None:
            raise ConfigError("the live view needs a subscription")
        self._loop = asyncio.get_running_loop()
        self.inbound = publisher if self.publishes else None
        self._running.set()
        if self.server is None:
            self.start()
        try:
            while batch := await subscription.next_batch():
                for topic, message in batch:
                    self._send(topic, message)
        finally:
            self.counts["dropped"] = subscription.dropped
            subscription.close()
            await self.aclose()
            if self.inbound is not None:
                self.inbound.close()

    def _set_anchors(self, request: Any) -> bytes:
        """The ``set_anchors`` service (in the SDK's thread): validated as MQTT's inbound
        layouts are, then on the bus as ``/anchor_config/set``; a bad one is refused with the
        reason, which the client gets as the call's error."""
        payload = bytes(request.payload)
        try:
            anchors = validate_layout(payload, self.layouts)  # type: ignore[arg-type]
        except ValueError as exc:
            self.counts["layouts_rejected"] += 1
            log.warning("viz: rejected anchor layout: %s", exc)
            raise
        self._publish(ANCHOR_CONFIG_SET, AnchorConfig(self._clock(), anchors))
        self.counts["layouts_accepted"] += 1
        log.info("viz: anchor layout received: %s", ", ".join(a.anchor_id for a in anchors))
        return json.dumps({"applied": [a.anchor_id for a in anchors]}).encode()

    def _publish(self, topic: Topic[M], message: M) -> None:
        """Publish on the bus from the SDK's thread, once the run is going (a client may call
        before it has started: the server is up from the assembly on); a :class:`ConfigError`
        when nothing would take it (the run has not started in 5 s, or is stopping)."""
        self._running.wait(5.0)
        loop, inbound = self._loop, self.inbound
        if loop is None or inbound is None or inbound.closed:
            raise ConfigError(f"the run has not started or is stopping: nothing takes {topic.name}")
        asyncio.run_coroutine_threadsafe(inbound.publish(topic, message), loop).result(5)

    def parameters(self, names: list[str] | None = None) -> list[Any]:
        """The tunable settings in force as Foxglove parameters: all, or those ``names``."""
        if self.tunables is None:
            return []
        values = self.tunables.values
        wanted = [n for n in names if n in values] if names else list(values)
        return [self._parameter(n, values[n]) for n in wanted]

    def _parameter(self, name: str, value: float) -> Any:
        sdk = self._sdk
        if isinstance(value, int):
            return sdk.Parameter(name, value=value)
        return sdk.Parameter(name, value=value, type=sdk.ParameterType.Float64)

    def set_parameters(self, parameters: list[Any]) -> list[Any]:
        """Parameters from a client (in the SDK's thread): validated as a config file is, then
        on the bus as ``/estimator_config/set``, which each estimator takes and answers on
        ``/estimator_config`` (recorded, replayed); otherwise refused whole with the reason
        (logged, counted, a status to the clients). The values in force either way."""
        tunables = self.tunables
        requested = {p.name: p.get_value() for p in parameters}
        names = list(requested)
        if tunables is None:
            return []
        try:
            values, config = tunables.check(requested)
            settings = tuple(Setting(k, v) for k, v in values.items())
            self._publish(ESTIMATOR_CONFIG_SET, EstimatorSettings(self._clock(), settings))
        except ConfigError as exc:
            self.counts["parameters_rejected"] += 1
            log.warning("viz: parameters refused, nothing changed: %s", exc)
            if self.server is not None:
                self.server.publish_status(f"augbot refused {', '.join(names)}: {exc}",
                                           self._sdk.StatusLevel.Error)  # fmt: skip
            return self.parameters(names)
        tunables.apply(config)
        self.counts["parameters_accepted"] += 1
        log.info("viz: parameters set: %s", ", ".join(f"{k} = {v:g}" for k, v in values.items()))
        changed = self.parameters(names)
        if self.server is not None:
            self.server.publish_parameter_values(changed)
        return changed

    def _send(self, topic: str, message: Any) -> None:
        stamp = message.stamp_ns
        self._log(topic, message, stamp)
        for extra_topic, record, extra_stamp in self.view.convert(topic, message):
            self._log(extra_topic, record, extra_stamp)

    def channel(self, topic: str, kind: type[Any]) -> Any:
        """The channel of ``topic`` (its records of type ``kind``), made on first use."""
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._channel(topic, kind)
        return channel

    def _log(self, topic: str, record: Any, stamp: int) -> None:
        kind = type(record)
        channel = self.channel(topic, kind)
        encode = self._encoders.get(kind)
        if encode is None:
            encode = self._encoders[kind] = record_encoder(kind)
        payload = encode(record)
        if topic in LATCHED:
            self._latched[topic] = (payload, max(stamp, 0))
        channel.log(payload, log_time=max(stamp, 0))
        self.counts["sent"] += 1

    def resend_latched(self, topic: str) -> None:
        """Send a latched topic's latest message again (a client subscribed to it)."""
        latest, channel = self._latched.get(topic), self._channels.get(topic)
        if latest is not None and channel is not None:
            channel.log(latest[0], log_time=latest[1])

    def _channel(self, topic: str, kind: type[Any]) -> Any:
        sdk = self._sdk
        schema = sdk.Schema(name=messages.schema_name(kind), encoding="jsonschema",
                            data=messages.json_schema_bytes(kind))  # fmt: skip
        return sdk.Channel(topic, schema=schema, message_encoding="json", context=self._context)

    def stop_soon(self) -> threading.Thread | None:
        """Start stopping the server (in a thread of its own: see :meth:`aclose`); None when
        it was not serving. Idempotent."""
        server, self.server = self.server, None
        if server is None:
            return None
        stopper = threading.Thread(target=server.stop, name="viz-stop", daemon=True)
        stopper.start()
        return stopper

    def close(self) -> None:
        """Let go of the port now, without waiting (a run that never started). Idempotent."""
        self.stop_soon()

    async def aclose(self) -> None:
        """Stop the server, waiting :data:`STOP_WAIT_S` at most: the SDK's stop waits for each
        client to close, and one that stopped reading holds it for tens of seconds — the run
        goes on to its end without it (the process exits from under its threads). Idempotent."""
        stopper = self.stop_soon()
        if stopper is not None:
            for _ in range(round(STOP_WAIT_S / 0.05)):
                if not stopper.is_alive():
                    break
                await asyncio.sleep(0.05)
            else:
                log.warning(
                    "viz: a client did not close within %.0f s of the end of the run; the live "
                    "view is left to close with the process",
                    STOP_WAIT_S,
                )
            logging.getLogger(SDK_BEHIND_LOGGER).removeHandler(self._behind)
            c = self.counts
            log.info(
                "viz: live view stopped: %d messages sent, %d dropped from its bus queue, "
                "clients fell behind %d time(s)",
                c["sent"], c["dropped"], c["clients_fell_behind"],
            )  # fmt: skip
