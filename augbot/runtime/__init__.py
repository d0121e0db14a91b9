"""A run: the graph of parts built from the registries, the generic adapters that connect each
part to the bus, and the supervisor that runs them.

Nothing here knows a particular source, estimator or sink: parts describe themselves and are found
through their registries (:mod:`augbot.sources`, :mod:`augbot.estimators`, :mod:`augbot.sinks`).
It stands above the parts; what the parts themselves use (the bus, the part base class, the
clock) is :mod:`augbot.core`, below them, re-exported here for the callers of a run.
"""

from __future__ import annotations

from augbot.core.bus import Bus, Overflow, Publisher, Subscription
from augbot.core.parts import Options, RunContext
from augbot.runtime.adapters import run_estimator, run_sink, run_source
from augbot.runtime.assembly import build_graph, check_writable, run
from augbot.runtime.supervisor import Graph, Node, NodeFailedError, Role, Supervisor

__all__ = [
    "Bus",
    "Graph",
    "Node",
    "NodeFailedError",
    "Options",
    "Overflow",
    "Publisher",
    "Role",
    "RunContext",
    "Subscription",
    "Supervisor",
    "build_graph",
    "check_writable",
    "run",
    "run_estimator",
    "run_sink",
    "run_source",
]
