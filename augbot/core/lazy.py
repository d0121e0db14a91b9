"""A library imported on first use: what a part needs for its work, not to be configured.

The root config imports every estimator's module for its settings model; an estimator that needs
numpy only once it runs (the rigid body, the smoother) takes it from :func:`lazy_module`, so a run
without them (the robot's, by default) never loads numpy (about 13 MB).
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType


def lazy_module(name: str) -> ModuleType:
    """Module ``name``, imported when one of its attributes is first read (importlib's
    ``LazyLoader``); the module itself when it is already imported."""
    loaded = sys.modules.get(name)
    if loaded is not None:
        return loaded
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module
