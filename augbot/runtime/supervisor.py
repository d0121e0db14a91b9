"""The supervisor: every node of a graph in one :class:`asyncio.TaskGroup`, until the end.

* end of data: sources finish, their publishers close, estimators drain and finish, sinks write
  the last message and close — in that order, because each subscription ends only when every
  publisher it listens to has gone;
* SIGINT/SIGTERM: the sources (and the nodes that stop with them: the drive) are cancelled and the
  same drain follows; whatever has not drained after ``grace_s`` is cancelled (sinks still close
  their files) and the process exits 0;
* a node that raises: the group cancels the rest, sinks close, the failure is reported with the
  node's name, and the exit code is 1.

It knows nodes, never particular parts.
"""

from __future__ import annotations

import asyncio
import logging
import signal
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from augbot.core.bus import Bus, Overflow, Publisher, Subscription
from augbot.errors import AugbotError
from augbot.topics import Topic

log = logging.getLogger(__name__)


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
    #: Cancelled first on a stop request: the sources, and what must stop with them.
    stops_first: bool = False


@dataclass
class Graph:
    """The bus and the nodes that use it; :meth:`close` releases whatever a node left open."""

    bus: Bus
    nodes: list[Node] = field(default_factory=list)
    subscriptions: list[Subscription] = field(default_factory=list)
    publishers: list[Publisher] = field(default_factory=list)
    #: Closed after every node has finished (hardware: the motors are left off).
    resources: list[Callable[[], None]] = field(default_factory=list)

    def subscribe(
        self,
        *patterns: str,
        maxsize: int,
        policy: Overflow,
        name: str,
        side: tuple[str, ...] = (),
    ) -> Subscription:
        """A subscription the graph will close at the end of the run."""
        subscription = self.bus.subscribe(
            *patterns, maxsize=maxsize, policy=policy, name=name, side=side
        )
        self.subscriptions.append(subscription)
        return subscription

    def publisher(self, *owned: Topic[Any], name: str) -> Publisher:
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


class NodeFailedError(AugbotError):
    """A node of the graph raised; carries the node's name."""

    def __init__(self, node: str, cause: BaseException) -> None:
        super().__init__(f"task {node!r} failed: {type(cause).__name__}: {cause}")
        self.node = node
        self.cause = cause


class Supervisor:
    """Runs a :class:`Graph` to completion, to a stop request, or to the first failure."""

    def __init__(self, graph: Graph, *, grace_s: float = 1.5, signals: bool = True) -> None:
        self.graph = graph
        self.grace_s = grace_s
        #: Stop cleanly on SIGINT/SIGTERM (a run's own process); False leaves them to Python
        #: (a case of a study or batch, whose partial output must not pass for a whole one).
        self.signals = signals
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
        for sig in (signal.SIGINT, signal.SIGTERM) if self.signals else ():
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
            if not group.done():
                # cancelled from outside (a study's worker given Ctrl-C): the nodes stop before
                # their bus closes, or each would fail publishing on it, and the failures come
                # out as a traceback at the interpreter's exit
                group.cancel()
                await asyncio.gather(group, return_exceptions=True)
            self.graph.close()

    async def _run_group(self) -> None:
        async with asyncio.TaskGroup() as group:
            for node in self.graph.nodes:
                task = group.create_task(self._guard(node), name=node.name)
                if node.stops_first:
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
