"""The assembly of one augbot process: the parts a config and a mode ask for, wired on one bus.

:func:`build_graph` reads the registries (:data:`~augbot.sources.SOURCES`,
:data:`~augbot.estimators.ESTIMATORS`, :data:`~augbot.sinks.SINKS`) as a table: every entry for
the run's mode is asked, with its own config section, which parts it brings to this run; each
part's declared topics become its publisher and subscription, and the generic adapters of
:mod:`augbot.runtime.adapters` become its node. The :class:`~augbot.runtime.supervisor.Supervisor`
then runs the nodes. Neither knows a particular part.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Callable, Coroutine
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from augbot.config import Config
from augbot.core.bus import Bus, Overflow, Publisher, Subscription
from augbot.core.parts import Options, RunContext
from augbot.errors import AugbotError, ConfigError
from augbot.estimators import ESTIMATORS, Estimator, enabled_estimators
from augbot.runtime.adapters import Tuning, run_estimator, run_sink, run_source
from augbot.runtime.supervisor import Graph, Node, Role, Supervisor
from augbot.sinks import SINKS, Sink
from augbot.sources import SOURCES, Source
from augbot.topics import (
    ANCHOR_CONFIG,
    DIAGNOSTICS,
    ESTIMATOR_CONFIG,
    ESTIMATOR_CONFIG_SET,
    GROUND_TRUTH,
    IMU,
    SYNC_POINT,
    UWB,
    Topic,
    estimate_topic,
)

log = logging.getLogger(__name__)

#: The topics estimators may read when they do not say: never ground truth, which only
#: evaluation may see.
ESTIMATOR_INPUTS = (UWB, IMU, SYNC_POINT, ANCHOR_CONFIG)
#: Topics no estimator may read, whatever it declares: the reference it is scored against.
REFERENCE_ONLY = frozenset({GROUND_TRUTH.name})
#: A source's requests are few and must hold no one up: a small queue that drops the oldest.
REQUEST_QUEUE = 64


def build_graph(config: Config, options: Options) -> Graph:
    """The nodes for ``options.mode``: its sources, the enabled estimators, its sinks. A
    simulation runs (and records) its config as :meth:`Config.simulated` completes it."""
    if options.mode == "sim":
        config = config.simulated()
    graph = Graph(Bus())
    run = RunContext.of(config, options)
    graph.resources = run.closers  # hardware made by the parts, closed after every node
    try:
        _add_nodes(graph, config, options, run)
    except BaseException:
        graph.close()  # a part that could not be made: release what the others opened
        raise
    return graph


def _add_nodes(graph: Graph, config: Config, options: Options, run: RunContext) -> None:
    # Live sensors must never wait on a slow consumer; sim and replay must never lose a message.
    policy = Overflow.DROP_OLDEST if run.live else Overflow.BLOCK
    size = config.bus.queue_size

    for name, entry in SOURCES.items():
        if options.mode in entry.modes:
            for source in entry.load().for_run(entry.settings(config), run):
                _add_source(graph, source, name, run)

    # settings changed while running come in beside the data and keep nothing going: the
    # requests, live (what was taken is published), or in a replay what was taken then
    replay = options.mode == "replay"
    settings = ESTIMATOR_CONFIG if replay else ESTIMATOR_CONFIG_SET
    made: list[_Made] = []
    for name in enabled_estimators(config, options.mode):
        entry = ESTIMATORS[name]
        tuning = Tuning(entry, config)
        estimator = tuning.create()
        node_name = f"estimator:{name}"
        wanted = estimator.inputs or ESTIMATOR_INPUTS
        if peeking := sorted(REFERENCE_ONLY & {t.name for t in wanted}):
            raise AugbotError(
                f"{node_name} declares {', '.join(peeking)} as an input: only evaluation may read "
                "the ground truth, never an estimator"
            )
        subscription = graph.subscribe(*(t.name for t in wanted), maxsize=size, policy=policy,
                                       name=node_name, side=(settings.name,))  # fmt: skip
        answers = () if replay else (ESTIMATOR_CONFIG,)
        publisher = graph.publisher(estimate_topic(name), DIAGNOSTICS, *answers, name=node_name)
        made.append(_Made(name, estimator, subscription, publisher, tuning))
    at = len(graph.nodes)

    for name, entry in SINKS.items():
        if options.mode in entry.modes:
            for sink in entry.load().for_run(entry.settings(config), run):
                _add_sink(graph, sink, name, policy, size)

    if not run.live:
        _share_forward(graph, made, settings)
    graph.nodes[at:at] = [
        Node(f"estimator:{m.name}", Role.ESTIMATOR,
             _bind(run_estimator, m.estimator, m.subscription, m.publisher, m.tuning.create,
                   m.tuning))
        for m in made
    ]  # fmt: skip


@dataclass(slots=True)
class _Made:
    """An estimator node's parts, before the node is made."""

    name: str
    estimator: Estimator
    subscription: Subscription
    publisher: Publisher
    tuning: Tuning


def _share_forward(graph: Graph, made: list[_Made], settings: Topic[Any]) -> None:
    """``ekf`` and ``ekf_smoothed`` on one filter (:mod:`augbot.estimators.shared_forward`)
    where both run and read the same inputs in the same order: one source publishes the UWB
    and IMU they read, and any settings message they read comes from it too."""
    by_name = {m.name: m for m in made}
    ekf, smoothed = by_name.get("ekf"), by_name.get("ekf_smoothed")
    if ekf is None or smoothed is None:
        return
    if ekf.subscription.patterns != smoothed.subscription.patterns:
        return
    inputs = set(ekf.subscription.patterns)
    feeding = [p for p in graph.publishers if inputs & p.topics]
    if len(feeding) != 1:
        return
    if any(settings.name in p.topics for p in graph.publishers if p is not feeding[0]):
        return  # a viewer's or MQTT's settings could fall at different places in each input
    from augbot.estimators.shared_forward import SharedForward  # noqa: PLC0415 - when shared
    from augbot.estimators.smoother import EkfSmoothed  # noqa: PLC0415

    if not isinstance(smoothed.estimator, EkfSmoothed):
        return
    # the smoother built for the node computes for both; the ekf built for its node is unused
    ekf.estimator, smoothed.estimator = SharedForward(smoothed.estimator).ports()
    log.debug("ekf and ekf_smoothed share one forward filter")


def _add_source(graph: Graph, source: Source, name: str, run: RunContext) -> None:
    node_name = f"source:{source.label or name}"
    if source.inputs:
        source.take_inputs(
            graph.subscribe(
                *(t.name for t in source.inputs),
                maxsize=REQUEST_QUEUE,
                policy=Overflow.DROP_OLDEST,
                name=f"{node_name} requests",
            )
        )
    publisher = graph.publisher(*source.topics, name=node_name)
    graph.nodes.append(
        Node(
            node_name,
            Role.SOURCE,
            _bind(run_source, source, publisher, run.message_clock),
            stops_first=True,
        )
    )


def _add_sink(graph: Graph, sink: Sink, name: str, policy: Overflow, size: int) -> None:
    node_name = f"sink:{sink.label or name}"
    subscription = None
    if sink.subscribes:
        subscription = graph.subscribe(
            *sink.subscribes, maxsize=size, policy=sink.overflow or policy, name=node_name
        )
    publisher = graph.publisher(*sink.publishes, name=node_name) if sink.publishes else None
    graph.nodes.append(
        Node(
            node_name,
            Role.SINK,
            _bind(run_sink, sink, subscription, publisher),
            failure=lambda: sink.failure,
            stops_first=sink.stops_with_sources,
        )
    )


def check_writable(path: Path, flag: str) -> None:
    """Refuse, before anything starts, a recording path that cannot be created."""
    folder = path.resolve().parent
    if not folder.is_dir():
        raise ConfigError(f"{flag} {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise ConfigError(f"{flag} {path}: folder {folder} is not writable")
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: is a folder")


def _bind(
    function: Callable[..., Coroutine[Any, Any, None]], *args: Any
) -> Callable[[], Coroutine[Any, Any, None]]:
    return lambda: function(*args)


async def run(config: Config, options: Options) -> int:
    """Build the graph for ``options`` and supervise it; the process exit code."""
    graph = build_graph(config, options)
    supervisor = Supervisor(graph, signals=options.stop_on_signals)
    if options.duration_s is not None and options.mode == "robot":
        asyncio.get_running_loop().call_later(
            options.duration_s, supervisor.request_stop, f"--duration {options.duration_s:g} s"
        )
    with suppress(KeyboardInterrupt):
        return await supervisor.run()
    return 0
