"""The task graph of one augbot process, and the supervisor that runs it.

:func:`build_graph` turns a config and a mode into named nodes — sources, estimators (through the
generic adapter :func:`run_estimator`) and sinks — wired on one :class:`~augbot.bus.Bus`.
:class:`Supervisor` runs every node in one :class:`asyncio.TaskGroup`:

* end of data: sources finish, their publishers close, estimators drain and finish, sinks write
  the last message and close — in that order, because each subscription ends only when every
  publisher it listens to has gone;
* SIGINT/SIGTERM: the sources are cancelled and the same drain follows; whatever has not drained
  after ``grace_s`` is cancelled (sinks still close their files) and the process exits 0;
* a node that raises: the group cancels the rest, sinks close, the failure is reported with the
  node's name, and the exit code is 1.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import signal
import time
from collections.abc import Callable, Coroutine
from contextlib import suppress
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Literal

from augbot import __version__, topics
from augbot.config import Config
from augbot.errors import AugbotError, ConfigError
from augbot.estimators import Estimator, create_estimator, enabled_estimators
from augbot.messages import Counter, Diagnostics
from augbot.recording import RUN_METADATA
from augbot.runtime.bus import Bus, Overflow, Publisher, Subscription
from augbot.runtime.pacing import Pacer
from augbot.runtime.progress import Progress
from augbot.sources import Source

log = logging.getLogger(__name__)

Mode = Literal["sim", "robot", "replay"]

#: The topics estimators may read: never ground truth, which only evaluation may see.
ESTIMATOR_INPUTS = (topics.UWB, topics.IMU, topics.SYNC_POINT, topics.ANCHOR_CONFIG)
#: Estimators report their counters on /diagnostics at most this often, in message time.
DIAGNOSTICS_EVERY_NS = 10_000_000_000


class Role(StrEnum):
    """Where a node sits in the graph."""

    SOURCE = "source"
    ESTIMATOR = "estimator"
    SINK = "sink"


@dataclass
class Node:
    """One named task of the graph."""

    name: str
    role: Role
    run: Callable[[], Coroutine[Any, Any, None]]
    #: For nodes that can fail without stopping the graph (a recorder): what went wrong, if any.
    failure: Callable[[], BaseException | None] | None = None


@dataclass
class Options:
    """What the command line asked for, beyond the config."""

    mode: Mode
    record: Path | None = None
    #: A second recording with the sensor topics only (the original's second bag).
    record_sensors: Path | None = None
    duration_s: float | None = None
    speed: float = 1.0
    seed: int = 0
    replay: Path | None = None
    progress: bool = True
    #: gpiozero pin factory for the AlphaBot2 (None: gpiozero's default, the real pins).
    pin_factory: Any = None


@dataclass
class Graph:
    """The bus and the nodes that use it; :meth:`close` releases whatever a node left open."""

    bus: Bus
    nodes: list[Node] = field(default_factory=list)
    subscriptions: list[Subscription] = field(default_factory=list)
    publishers: list[Publisher] = field(default_factory=list)
    #: Closed after every node has finished (hardware: the motors are left off).
    resources: list[Callable[[], None]] = field(default_factory=list)

    def subscribe(self, *patterns: str, maxsize: int, policy: Overflow, name: str) -> Subscription:
        """A subscription the graph will close at the end of the run."""
        subscription = self.bus.subscribe(*patterns, maxsize=maxsize, policy=policy, name=name)
        self.subscriptions.append(subscription)
        return subscription

    def publisher(self, *owned: topics.Topic[Any], name: str) -> Publisher:
        """A publisher the graph will close at the end of the run."""
        publisher = self.bus.publisher(*owned, name=name)
        self.publishers.append(publisher)
        return publisher

    def close(self) -> None:
        """Close every subscription and publisher (idempotent; nodes normally close their own)."""
        for publisher in self.publishers:
            publisher.close()
        for subscription in self.subscriptions:
            subscription.close()
        for close in self.resources:
            close()
        self.resources.clear()


async def run_source(source: Source, publisher: Publisher) -> None:
    """Pump a source into the bus until it ends or the task is cancelled."""
    with publisher:
        async with source:
            async for topic, message in source:
                await publisher.publish(topic, message)


async def run_estimator(
    estimator: Estimator, subscription: Subscription, publisher: Publisher
) -> None:
    """The generic adapter: feed every input to ``estimator.update``, publish what it returns."""
    out = topics.estimate_topic(estimator.name)
    component = f"estimator:{estimator.name}"
    rejected = getattr(estimator, "rejected", None)
    inputs = estimates = 0
    last_stamp = 0
    next_report = DIAGNOSTICS_EVERY_NS
    reported: dict[str, int] = {}
    with subscription, publisher:
        while batch := await subscription.next_batch():
            for _, message in batch:
                inputs += 1
                last_stamp = message.stamp_ns
                for estimate in estimator.update(message):
                    estimates += 1
                    await publisher.publish(out, estimate)
                if rejected is not None and last_stamp >= next_report:
                    next_report = last_stamp + DIAGNOSTICS_EVERY_NS
                    if dict(rejected) != reported:
                        reported = dict(rejected)
                        await publisher.publish(
                            topics.DIAGNOSTICS, _diagnostics(component, last_stamp, reported)
                        )
        if rejected:
            await publisher.publish(
                topics.DIAGNOSTICS, _diagnostics(component, last_stamp, dict(rejected))
            )
    log.info(
        "%s: %d estimates from %d inputs%s",
        component,
        estimates,
        inputs,
        f"; no estimate for {dict(rejected)}" if rejected else "",
    )


def _diagnostics(component: str, stamp_ns: int, counts: dict[str, int]) -> Diagnostics:
    counters = tuple(Counter(name, value) for name, value in sorted(counts.items()))
    return Diagnostics(stamp_ns, component, "info", "inputs without an estimate", counters)


def _source(config: Config, options: Options, graph: Graph) -> Source:
    pacer = Pacer(options.speed)
    if options.mode == "sim":
        from augbot.sources.sim import SimSource, expected_duration_s  # noqa: PLC0415 - lazy

        progress = None
        if options.progress and (math.isinf(options.speed) or options.duration_s is not None):
            progress = Progress("sim", expected_duration_s(config, options.duration_s))
        # anchor change requests are few and must not hold anyone up: drop_oldest
        requests = graph.subscribe(
            topics.ANCHOR_CONFIG_SET.name,
            maxsize=64,
            policy=Overflow.DROP_OLDEST,
            name="source:sim requests",
        )
        return SimSource(
            config,
            seed=options.seed,
            pacer=pacer,
            duration_s=options.duration_s,
            progress=progress,
            requests=requests,
        )
    if options.mode == "replay":
        from augbot.sources.replay import ReplaySource  # noqa: PLC0415 - lazy

        if options.replay is None:
            raise ConfigError("replay needs a recording to read")
        source = ReplaySource(options.replay, pacer=pacer)
        span = source.reader.span_s()
        if options.progress and span:
            source.progress = Progress(f"replay {options.replay.name}", span)
        return source
    raise AugbotError(f"no single source for mode {options.mode!r}")


def _robot_sources(config: Config, options: Options, graph: Graph) -> list[tuple[str, Source]]:
    """The robot's sources: the DWM1001 tag, the micro:bit and, driving, the control points.

    With ``drive.enabled`` the AlphaBot2's line follower joins as a node that is cancelled with
    the sources, so the motors stop first.
    """
    from augbot.sources.dwm1001 import Dwm1001Source  # noqa: PLC0415 - lazy: pyserial
    from augbot.sources.microbit import MicrobitSource  # noqa: PLC0415

    sources: list[tuple[str, Source]] = [
        ("source:uwb", Dwm1001Source(config)),
        ("source:imu", MicrobitSource(config)),
    ]
    if config.drive.enabled:
        from augbot.drive.alphabot2 import AlphaBot2  # noqa: PLC0415 - lazy: gpiozero
        from augbot.sinks.line_follow import LineFollower  # noqa: PLC0415
        from augbot.sources.control_points import ControlPointSource  # noqa: PLC0415

        robot = AlphaBot2(pin_factory=options.pin_factory)
        graph.resources.append(robot.close)
        follower = LineFollower(config, robot)
        graph.nodes.append(Node("drive:line_follow", Role.SOURCE, follower.run))
        sources.append(("source:control_points", ControlPointSource(config, robot)))
    return sources


def build_graph(config: Config, options: Options) -> Graph:
    """The nodes for ``options.mode``: one source, the enabled estimators, the sinks."""
    graph = Graph(Bus())
    # Live sensors must never wait on a slow consumer; sim and replay must never lose a message.
    policy = Overflow.DROP_OLDEST if options.mode == "robot" else Overflow.BLOCK
    size = config.bus.queue_size

    sources = (
        _robot_sources(config, options, graph)
        if options.mode == "robot"
        else [(f"source:{options.mode}", _source(config, options, graph))]
    )
    for source_name, source in sources:
        publisher = graph.publisher(*source.topics, name=source_name)
        graph.nodes.append(Node(source_name, Role.SOURCE, _bind(run_source, source, publisher)))

    for name in enabled_estimators(config):
        estimator = create_estimator(name, config)
        wanted = getattr(estimator, "inputs", ESTIMATOR_INPUTS)
        node_name = f"estimator:{name}"
        subscription = graph.subscribe(
            *(t.name for t in wanted), maxsize=size, policy=policy, name=node_name
        )
        publisher = graph.publisher(topics.estimate_topic(name), topics.DIAGNOSTICS, name=node_name)
        graph.nodes.append(
            Node(
                node_name,
                Role.ESTIMATOR,
                _bind(run_estimator, estimator, subscription, publisher),
            )
        )

    if config.mqtt.url:
        graph.nodes.append(_mqtt_node(config, options, graph))
    else:
        log.info("mqtt: off (no mqtt.url configured)")

    sensors = tuple(t.name for t in topics.SENSOR_TOPICS)
    targets = [
        (options.record, "sink:mcap", ("*",)),
        (options.record_sensors, "sink:mcap-sensors", sensors),
    ]
    for path, name, patterns in targets:
        if path is not None:
            graph.nodes.append(
                _logger_node(config, options, graph, path, name=name, patterns=patterns)
            )
    return graph


def _mqtt_node(config: Config, options: Options, graph: Graph) -> Node:
    from augbot.sinks.mqtt import MqttBridge  # noqa: PLC0415 - lazy: aiomqtt

    inbound_on = config.mqtt.inbound_anchor_config
    if inbound_on is None:
        inbound_on = options.mode == "sim"
    # never blocks a publisher: the bridge's own outbox is where messages wait for the network
    subscription = graph.subscribe(
        "/estimate/*",
        topics.UWB.name,
        topics.IMU.name,
        topics.SYNC_POINT.name,
        maxsize=config.bus.queue_size,
        policy=Overflow.DROP_OLDEST,
        name="sink:mqtt",
    )
    inbound = graph.publisher(topics.ANCHOR_CONFIG_SET, name="sink:mqtt") if inbound_on else None
    bridge = MqttBridge(config, subscription, inbound)
    return Node("sink:mqtt", Role.SINK, bridge.run)


def check_writable(path: Path, flag: str) -> None:
    """Refuse, before anything starts, a recording path that cannot be created."""
    folder = path.resolve().parent
    if not folder.is_dir():
        raise ConfigError(f"{flag} {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"{flag} {path}: folder {folder} is not writable")
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: is a folder")


def _logger_node(
    config: Config,
    options: Options,
    graph: Graph,
    path: Path,
    *,
    name: str,
    patterns: tuple[str, ...],
) -> Node:
    from augbot.recording.foxglove import FoxgloveView  # noqa: PLC0415 - lazy
    from augbot.sinks.recorder import McapLogger  # noqa: PLC0415 - lazy

    live = options.mode == "robot"
    full = patterns == ("*",)
    view = None
    if full and config.record.foxglove:
        view = FoxgloveView(
            [(c.name, c.position) for c in config.control_points],
            config.record.foxglove_ground_truth_hz,
        )
    policy = Overflow.DROP_OLDEST if live else Overflow.BLOCK
    subscription = graph.subscribe(
        *patterns, maxsize=config.bus.queue_size, policy=policy, name=name
    )
    logger = McapLogger(
        path,
        subscription,
        clock=time.monotonic if live else None,
        metadata={RUN_METADATA: _run_metadata(config, options)},
        view=view,
    )
    return Node(name, Role.SINK, _bind(_run_logger, logger), failure=lambda: logger.failure)


def _run_metadata(config: Config, options: Options) -> dict[str, str]:
    """Provenance for the recording; a replay keeps the config that produced its sensor data."""
    effective = config.model_dump_json()
    data_config = effective
    if options.mode == "replay" and options.replay is not None:
        from augbot.recording import RecordingReader  # noqa: PLC0415 - lazy

        data_config = RecordingReader(options.replay).run_metadata().get("data_config", "")
    return {
        "mode": options.mode,
        "seed": str(options.seed) if options.mode == "sim" else "",
        "config": effective,
        "data_config": data_config,
        "augbot_version": __version__,
    }


def _bind(
    function: Callable[..., Coroutine[Any, Any, None]], *args: Any
) -> Callable[[], Coroutine[Any, Any, None]]:
    return lambda: function(*args)


async def _run_logger(logger: Any) -> None:
    async with logger:
        await logger.run()


class NodeFailedError(AugbotError):
    """A node of the graph raised; carries the node's name."""

    def __init__(self, node: str, cause: BaseException) -> None:
        super().__init__(f"task {node!r} failed: {type(cause).__name__}: {cause}")
        self.node = node
        self.cause = cause


class Supervisor:
    """Runs a :class:`Graph` to completion, to a stop request, or to the first failure."""

    def __init__(self, graph: Graph, *, grace_s: float = 1.5) -> None:
        self.graph = graph
        self.grace_s = grace_s
        self._stop = asyncio.Event()
        self._stop_reason = ""
        self._sources: list[asyncio.Task[None]] = []

    def request_stop(self, reason: str) -> None:
        """Ask the graph to stop: sources end, everything else drains."""
        if not self._stop.is_set():
            self._stop_reason = reason
            self._stop.set()

    async def run(self) -> int:
        """Exit code: 0 on end of data or a requested stop, 1 when a node failed."""
        loop = asyncio.get_running_loop()
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self.request_stop, sig.name)
                installed.append(sig)
            except (NotImplementedError, RuntimeError):  # not the main thread, or not Unix
                pass
        group = asyncio.create_task(self._run_group(), name="augbot:graph")
        stop = asyncio.create_task(self._stop.wait(), name="augbot:stop")
        try:
            await asyncio.wait({group, stop}, return_when=asyncio.FIRST_COMPLETED)
            if not group.done():
                log.info(
                    "stopping (%s): sources end, estimators and sinks drain", self._stop_reason
                )
                for task in self._sources:
                    task.cancel()
                done, _ = await asyncio.wait({group}, timeout=self.grace_s)
                if not done:
                    log.warning("graph did not drain within %.1f s; cancelling it", self.grace_s)
                    group.cancel()
            return await self._outcome(group)
        finally:
            stop.cancel()
            for sig in installed:
                loop.remove_signal_handler(sig)
            self.graph.close()

    async def _run_group(self) -> None:
        async with asyncio.TaskGroup() as group:
            for node in self.graph.nodes:
                task = group.create_task(self._guard(node), name=node.name)
                if node.role is Role.SOURCE:
                    self._sources.append(task)
            self.graph.bus.start()

    @staticmethod
    async def _guard(node: Node) -> None:
        try:
            await node.run()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            raise NodeFailedError(node.name, exc) from exc

    async def _outcome(self, group: asyncio.Task[None]) -> int:
        try:
            await group
        except asyncio.CancelledError:
            return self._degraded()  # cancelled after a stop request that did not drain in time
        except BaseExceptionGroup as failures:
            for failure in _leaves(failures):
                if isinstance(failure, NodeFailedError):
                    # the traceback worth showing is the node's, not this handler's
                    log.error("%s", failure, exc_info=failure.cause)  # noqa: TRY400
                else:
                    log.error("graph failed: %r", failure, exc_info=failure)  # noqa: TRY400
            return 1
        return self._degraded()

    def _degraded(self) -> int:
        """1 when a node failed on its own while the rest ran on (a recording that broke)."""
        failed = [(n.name, n.failure()) for n in self.graph.nodes if n.failure is not None]
        failed = [(name, exc) for name, exc in failed if exc is not None]
        for name, exc in failed:
            log.error("%s failed during the run: %s", name, exc)
        return 1 if failed else 0


def _leaves(group: BaseExceptionGroup[BaseException]) -> list[BaseException]:
    leaves: list[BaseException] = []
    for exc in group.exceptions:
        if isinstance(exc, BaseExceptionGroup):
            leaves.extend(_leaves(exc))
        else:
            leaves.append(exc)
    return leaves


async def run(config: Config, options: Options) -> int:
    """Build the graph for ``options`` and supervise it; the process exit code."""
    graph = build_graph(config, options)
    supervisor = Supervisor(graph)
    if options.duration_s is not None and options.mode == "robot":
        asyncio.get_running_loop().call_later(
            options.duration_s, supervisor.request_stop, f"--duration {options.duration_s:g} s"
        )
    with suppress(KeyboardInterrupt):
        return await supervisor.run()
    return 0
