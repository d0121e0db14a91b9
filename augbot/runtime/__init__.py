"""The runtime: the bus, the generic adapters, the assembly of a run's parts and its supervisor.

Nothing here knows a particular source, estimator or sink: parts describe themselves and are found
through their registries (:mod:`augbot.sources`, :mod:`augbot.estimators`, :mod:`augbot.sinks`).

The names below are imported on first use (PEP 562), so that a part importing
:mod:`augbot.runtime.parts` or :mod:`augbot.runtime.bus` does not pull in the assembly, which
imports the parts' registries in turn.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from augbot.runtime.adapters import run_estimator, run_sink, run_source
    from augbot.runtime.assembly import build_graph, check_writable, run
    from augbot.runtime.bus import Bus, Overflow, Publisher, Subscription
    from augbot.runtime.parts import Options, RunContext
    from augbot.runtime.supervisor import Graph, Node, NodeFailedError, Role, Supervisor

_EXPORTS = {
    "run_estimator": "adapters",
    "run_sink": "adapters",
    "run_source": "adapters",
    "build_graph": "assembly",
    "check_writable": "assembly",
    "run": "assembly",
    "Bus": "bus",
    "Overflow": "bus",
    "Publisher": "bus",
    "Subscription": "bus",
    "Options": "parts",
    "RunContext": "parts",
    "Graph": "supervisor",
    "Node": "supervisor",
    "NodeFailedError": "supervisor",
    "Role": "supervisor",
    "Supervisor": "supervisor",
}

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


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'augbot.runtime' has no attribute {name!r}")
    return getattr(importlib.import_module(f"augbot.runtime.{module}"), name)
