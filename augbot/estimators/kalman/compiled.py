"""The EKF's hot path compiled (``_kernel.c``): the range loop and both motion models'
predictions, where ``pip install`` found a C compiler to build it.

Each compiled function does the same operations in the same order as the Python it stands for,
on IEEE doubles rounded one operation at a time, with the same libm functions: the same results
to the last bit (``tests/test_range_kernel.py`` holds them to it), several times faster. Where
it was not built, the Python runs; with ``AUGBOT_KERNEL=python`` in the environment too.
:data:`KERNEL` says which runs, the first EKF of a process says it at INFO (:func:`say`), and
``augbot bench`` reports it (``ekf_kernel_compiled``).
"""

from __future__ import annotations

import logging
import os

from augbot.core.once import info_once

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

log = logging.getLogger(__name__)


def say() -> str:
    """Which runs, said once per process at INFO (the first EKF says it): the Python is the
    same estimates, slower, and a user whose install did not build the C should know."""
    if KERNEL == "c":
        said = "the EKF's compiled hot path runs"
    elif kernel is not None:
        said = "the EKF's hot path runs in Python (AUGBOT_KERNEL=python): the same estimates"
    else:
        said = (
            "the EKF's hot path runs in Python: its compiled one was not built (no C compiler or "
            "Python headers when augbot was installed; ./install.sh installs them): the same "
            "estimates, about 2.5 times slower"
        )
    info_once(log, said)
    return said
