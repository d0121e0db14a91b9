"""The runtime: the bus, the generic adapters, the assembly of a run's parts and its supervisor.

Nothing here knows a particular source, estimator or sink: parts describe themselves and are found
through their registries (:mod:`augbot.sources`, :mod:`augbot.estimators`, :mod:`augbot.sinks`).
"""

from augbot.runtime.adapters import run_estimator, run_sink, run_source
from augbot.runtime.assembly import build_graph, check_writable, run
from augbot.runtime.bus import Bus, Overflow, Publisher, Subscription
from augbot.runtime.parts import Options, RunContext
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
