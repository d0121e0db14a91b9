"""The live view: a Foxglove WebSocket server in the augbot process (``viz.enabled``, ``--live``).

Every bus message goes out on its own channel, as in a recording (augbot's JSON and JSON
Schema), and so do the Foxglove records the recorder derives from them (the frame transform,
the anchors and control points as a scene, each estimator's and the ground truth's pose): a
recording and the live view look alike, in the same layout. The server is Foxglove's SDK
(``foxglove-sdk``, the ``live`` extra), which keeps a bounded queue per client and drops its
oldest messages for a client that does not keep up; the bridge's own bus queue drops its oldest
too and counts them, so a slow or vanished viewer never slows an estimator.

Safe by default: off unless enabled, bound to loopback unless ``viz.host`` says otherwise. The
protocol has no authentication: bind it beyond loopback only on a network you trust.
"""

from __future__ import annotations

import importlib
import logging
from collections import Counter
from collections.abc import Mapping
from typing import Any, Self

from augbot import messages
from augbot.config import VizConfig
from augbot.errors import ConfigError
from augbot.recording.foxglove import FoxgloveView
from augbot.runtime.bus import Overflow, Publisher, Subscription
from augbot.runtime.parts import RunContext
from augbot.sinks import Sink

log = logging.getLogger(__name__)


def foxglove_sdk() -> Any:
    """The Foxglove SDK, or an error naming the extra that installs it."""
    try:
        return importlib.import_module("foxglove")
    except ImportError as exc:
        raise ConfigError(
            "viz.enabled (--live) needs the Foxglove SDK: pip install 'augbot[live]' "
            "(./install.sh installs it)"
        ) from exc


class LiveView(Sink):
    """Serves every bus message, and its Foxglove records, to Foxglove clients."""

    subscribes = ("*",)
    #: A viewer never holds anyone up: what it cannot take in time is dropped, counted.
    overflow = Overflow.DROP_OLDEST

    @classmethod
    def for_run(cls, settings: VizConfig, run: RunContext) -> list[Self]:
        """The live view, when ``viz.enabled`` (``--live``)."""
        if not settings.enabled:
            return []
        view = FoxgloveView(list(run.control_points.items()), settings.ground_truth_hz)
        return [cls(settings, view)]

    def __init__(self, settings: VizConfig, view: FoxgloveView) -> None:
        self.settings = settings
        self.view = view
        self.counts: Counter[str] = Counter()
        self._sdk = foxglove_sdk()
        self._context = self._sdk.Context()
        self._channels: dict[str, Any] = {}
        self._encoders: dict[type[Any], Any] = {}
        self.server: Any = None
        self._port = settings.port

    @property
    def counters(self) -> Mapping[str, int]:
        """``sent`` messages, and ``dropped`` ones (the bus queue's, for a slow run of ours)."""
        return self.counts

    @property
    def port(self) -> int:
        """The port the server listens on (``viz.port`` 0 picks a free one)."""
        return self._port

    def start(self) -> None:
        """Start the server (in the SDK's own threads)."""
        s = self.settings
        try:
            self.server = self._sdk.start_server(
                name="augbot", host=s.host, port=s.port, context=self._context,
                message_backlog_size=s.client_queue,
            )  # fmt: skip
        except Exception as exc:
            raise ConfigError(f"viz: cannot serve on {s.host}:{s.port}: {exc}") from exc
        self._port = int(self.server.port)
        log.info("viz: Foxglove live view on ws://%s:%d", s.host, self.port)

    async def run(
        self, subscription: Subscription | None = None, publisher: Publisher | None = None
    ) -> None:
        """Serve every message of ``subscription`` until it ends; then stop the server."""
        if subscription is None:
            raise ConfigError("the live view needs a subscription")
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

    def _send(self, topic: str, message: Any) -> None:
        stamp = message.stamp_ns
        self._log(topic, message, stamp)
        for extra_topic, record, extra_stamp in self.view.convert(topic, message):
            self._log(extra_topic, record, extra_stamp)

    def _log(self, topic: str, record: Any, stamp: int) -> None:
        channel = self._channels.get(topic)
        kind = type(record)
        if channel is None:
            channel = self._channels[topic] = self._channel(topic, kind)
        encode = self._encoders.get(kind)
        if encode is None:
            encode = self._encoders[kind] = (
                bytes if issubclass(kind, bytes) else (messages.encoder(kind))
            )
        channel.log(encode(record), log_time=max(stamp, 0))
        self.counts["sent"] += 1

    def _channel(self, topic: str, kind: type[Any]) -> Any:
        sdk = self._sdk
        schema = sdk.Schema(name=messages.schema_name(kind), encoding="jsonschema",
                            data=messages.json_schema_bytes(kind))  # fmt: skip
        return sdk.Channel(topic, schema=schema, message_encoding="json", context=self._context)

    async def aclose(self) -> None:
        """Stop the server. Idempotent."""
        server, self.server = self.server, None
        if server is not None:
            server.stop()
            log.info("viz: live view stopped (%d messages sent)", self.counts["sent"])
