"""The EKF's hot path compiled (``_kernel.c``): the range loop and both motion models'
predictions, where ``pip install`` found a C compiler to build it.

Each compiled function does the same operations in the same order as the Python it stands for,
on IEEE doubles rounded one operation at a time, with the same libm functions: the same results
to the last bit (``tests/test_range_kernel.py`` and ``tests/test_compiled_predictions.py`` hold
them to it), several times faster. Where it was not built, the Python runs; with
``AUGBOT_KERNEL=python`` in the environment too. :data:`KERNEL` says which runs, and ``augbot
bench`` reports it (``ekf_kernel``).
"""

from __future__ import annotations

import os

try:
    from augbot.estimators.kalman import _kernel
except ImportError:  # built without a C compiler: the Python
    _kernel = None  # type: ignore[assignment]
#: The compiled module (None where it was not built).
kernel = _kernel

#: The compiled functions' largest state.
MAX_STATES = 16


def choice() -> str:
    """Which runs: ``"c"`` (compiled) or ``"python"`` (not built, or ``AUGBOT_KERNEL=python``)."""
    return "c" if kernel is not None and os.environ.get("AUGBOT_KERNEL") != "python" else "python"


#: Which runs in this process (:func:`choice` at import).
KERNEL = choice()
