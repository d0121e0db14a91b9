"""The simulator as a source: the pymunk world stepped in simulated time, paced as asked."""

from __future__ import annotations

import itertools
import logging
import math
from collections import deque
from typing import Self

from augbot.core import forking
from augbot.core.bus import Subscription
from augbot.core.pacing import Pacer
from augbot.core.parts import RunContext
from augbot.core.progress import Progress
from augbot.core.settings import BaseConfig, SimConfig
from augbot.sim.world import Output, World
from augbot.sources import Source
from augbot.sources.world_process import WorldProcess
from augbot.topics import (
    ANCHOR_CONFIG,
    ANCHOR_CONFIG_SET,
    GROUND_TRUTH,
    IMU,
    SYNC_POINT,
    UWB,
)

log = logging.getLogger(__name__)


class SimSource(Source):
    """Steps a :class:`~augbot.sim.world.World` and yields its messages.

    Ends when the scripted laps are done or after ``duration_s`` simulated seconds, whichever is
    first. With ``speed=inf`` the world runs as fast as the CPU allows.
    """

    topics = (ANCHOR_CONFIG, GROUND_TRUTH, IMU, UWB, SYNC_POINT)
    #: Requests the simulator takes: anchor layout changes.
    inputs = (ANCHOR_CONFIG_SET,)
    requests: Subscription | None

    @classmethod
    def for_run(cls, settings: SimConfig, run: RunContext) -> list[Self]:
        """The world of the run's whole configuration (the scenario), paced and seeded as asked."""
        options = run.options
        progress = None
        if options.progress:
            progress = Progress("sim", expected_duration_s(run.config, options.duration_s))
        source = cls(
            run.config,
            seed=options.seed,
            pacer=Pacer(options.speed),
            duration_s=options.duration_s,
            progress=progress,
            process=forking.worth_a_child(settings.process, options.speed),
        )
        return [source]

    def take_inputs(self, requests: Subscription) -> None:
        """Anchor change requests, applied between physics steps."""
        self.requests = requests

    def __init__(
        self,
        config: BaseConfig,
        *,
        seed: int,
        pacer: Pacer,
        duration_s: float | None = None,
        progress: Progress | None = None,
        requests: Subscription | None = None,
        process: bool = False,
    ) -> None:
        self.world = World(config, seed)
        self.requests = requests
        self.pacer = pacer
        self.end_ns = None if duration_s is None else round(duration_s * 1e9)
        self.progress = progress
        self._next_report_ns = 0
        self._pending: deque[Output] = deque(self.world.start())
        self._closed = False
        #: Step the world in a child (``sim.process``), where that is safe: decided at the
        #: first message, once the run's graph is complete (whether anchors may move is known).
        self._process: bool | None = process
        #: The child stepping the world, while it does (:mod:`~augbot.sources.world_process`).
        self.child: WorldProcess | None = None
        #: The world's time and laps done, as of its last step taken.
        self._at = (0, 0.0)

    async def aclose(self) -> None:
        """Stop the simulation; later iteration ends at once. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._pending.clear()
        self._process = None  # closed before its first message: no child to fork any more
        if self.child is not None:
            self.child.close()
        if self.requests is not None:
            self.requests.close()
        if self.progress is not None:
            self._report(self.progress)
            self.progress.close()

    async def __anext__(self) -> Output:
        pending = self._pending
        if self._process is not None:  # decided once, at the first message
            self.child, self._process = self._forked(), None
        while not pending:
            stamp_ns, out = self._step()
            if out:
                await self.pacer.wait_until(stamp_ns)
                pending.extend(out)
                if self.progress is not None and stamp_ns >= self._next_report_ns:
                    self._next_report_ns = stamp_ns + 100_000_000  # every 0.1 s simulated
                    self._report(self.progress)
        return pending.popleft()

    def _step(self) -> tuple[int, list[Output]]:
        """The world's next step: its time and its messages (often none); from the child that
        steps it, if one does (only steps with messages). StopAsyncIteration at the end."""
        child = self.child
        if child is not None:
            step = None if self._closed else child.next_step()
            if step is None:
                raise StopAsyncIteration
            stamp_ns, laps, out = step
            self._at = (stamp_ns, laps)
            return stamp_ns, out
        world = self.world
        if self._closed or world.over(self.end_ns):
            raise StopAsyncIteration
        if self.requests is not None:
            self._apply_requests(self.requests)
        out = world.step()
        return world.time_ns, out

    def _forked(self) -> WorldProcess | None:
        """The world handed to a child, if asked (``sim.process``) and nothing can move its
        anchors while running; None (the world stays here) otherwise."""
        if not self._process:
            return None
        if self.requests is not None and not self.requests.ended:
            log.debug("sim.process: the world stays in the run's process (anchors may move)")
            return None
        topics = {topic.name: topic for topic in self.topics}
        try:
            child = WorldProcess.fork(self.world, self.end_ns, self.progress is not None, topics)
        except OSError as exc:  # no process to be had (a limit reached): it steps here
            log.warning("sim.process: cannot fork the world's process (%s); it steps here", exc)
            return None
        log.debug("sim.process: the world %s", "forked" if child else "stays here (no fork)")
        return child

    def _report(self, progress: Progress) -> None:
        """The share of the run done: of its laps, or of its duration if that ends it first."""
        world = self.world
        if self.child is None:
            self._at = (world.time_ns, world.laps_done)
        elif self.child.end is not None:
            self._at = self.child.end
        time_ns, laps = self._at
        share = laps / max(world.laps, 1)
        if self.end_ns is not None:
            share = max(share, time_ns / self.end_ns)
        progress.update(time_ns / 1e9, fraction=share,
                        detail=f"lap {min(laps, world.laps):.1f} of {world.laps}")  # fmt: skip

    def _apply_requests(self, requests: Subscription) -> None:
        """Apply anchor changes that arrived since the last step, announcing each layout."""
        while (delivery := requests.poll()) is not None:
            _, request = delivery
            layout = self.world.set_anchors(request.anchors)
            log.info(
                "anchors changed at %.2f s: %s",
                layout.stamp_ns / 1e9,
                ", ".join(a.anchor_id for a in layout.anchors) or "none",
            )
            self._pending.append((ANCHOR_CONFIG, layout))


def expected_duration_s(config: BaseConfig, duration_s: float | None) -> float:
    """Simulated seconds a run will last, roughly: ``duration_s``, or the laps' length."""
    sim = config.sim
    if sim.controller == "line_follow":
        points = [*sim.track.points, sim.track.points[0]]
        speed = sim.robot.max_wheel_speed_m_s * config.drive.max_power / 100
    elif sim.controller == "holonomic":
        points = [sim.holonomic.path[-1], *sim.holonomic.path]
        speed = sim.holonomic.speed_m_s
    else:
        points = [sim.square.path[-1], *sim.square.path]
        speed = sim.square.speed_m_s
    lap_m = sum(math.dist(a, b) for a, b in itertools.pairwise(points))
    scripted = sim.laps * lap_m / speed
    return scripted if duration_s is None else min(duration_s, scripted)
