"""The EKF's hot path compiled (``_kernel.c``): the range loop and both motion models'
predictions, the smoother's backward pass, the rigid body's rows of ranges, where ``pip install``
found a C compiler to build it.

Each compiled function does the same operations in the same order as the Python it stands for,
on IEEE doubles rounded one operation at a time, with the same libm functions: the same results
to the last bit (``tests/test_range_kernel.py`` holds them to it), several times faster. Where
it was not built, the Python runs; with ``AUGBOT_KERNEL=python`` in the environment too.
:data:`KERNEL` says which runs, the first EKF of a process says it at INFO (:func:`say`), and
``augbot bench`` reports it (``ekf_kernel_compiled``).
"""

from __future__ import annotations

import ctypes
import functools
import logging
import os
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

from augbot.core.once import info_once
from augbot.geometry.multilateration import compiled_solver

if TYPE_CHECKING:
    import numpy as np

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


#: Which runs in this process (:func:`choice` at import); least squares' solvers with it.
KERNEL = choice()
compiled_solver(KERNEL == "c")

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


#: The names numpy's matmul may call its BLAS's dgemv and dgemm by: the 64-bit-integer
#: OpenBLAS numpy's wheels carry (scipy-openblas64), its 32-bit sibling, a plain CBLAS.
BLAS_NAMES = (
    ("scipy_cblas_dgemv64_", "scipy_cblas_dgemm64_"),
    ("cblas_dgemv64_", "cblas_dgemm64_"),
    ("scipy_cblas_dgemv", "scipy_cblas_dgemm"),
    ("cblas_dgemv", "cblas_dgemm"),
)


class Trace(NamedTuple):
    """What the smoother's backward pass reads, stacked along a first axis by step: the gains
    C_k and the predictions of every step after the first, the filtered states and covariances
    of every step, and which states are angles."""

    gains: np.ndarray
    x: np.ndarray
    p: np.ndarray
    pred_x: np.ndarray
    pred_p: np.ndarray
    angles: tuple[int, ...]


#: A backward pass: each step's smoothed state and covariance, in step order.
Backward = Callable[[Trace], tuple["np.ndarray", "np.ndarray"]]


def numpy_blas() -> tuple[int, int] | None:
    """The addresses of the dgemv and dgemm numpy's matmul calls (None where numpy has no BLAS
    that augbot can find: then the smoother's backward pass stays in numpy)."""
    import numpy as np  # noqa: PLC0415 - only the smoother needs it

    core = getattr(np, "_core", None) or np.core
    try:
        library = ctypes.CDLL(core._multiarray_umath.__file__)  # its BLAS is loaded with it
    except OSError:
        return None
    for gemv, gemm in BLAS_NAMES:
        try:
            found = (getattr(library, gemv), getattr(library, gemm))
        except AttributeError:
            continue
        addresses = [ctypes.cast(f, ctypes.c_void_p).value for f in found]
        if all(addresses):
            return addresses[0] or 0, addresses[1] or 0
    return None


def compiled_backward(python: Backward) -> Backward | None:
    """The smoother's backward pass compiled (``_kernel.smooth_backward``), where the kernel
    runs and calls numpy's own BLAS, and gives ``python``'s results to the bit on test traces
    (checked once per process); None otherwise, said at INFO: the same estimates, slower."""
    if KERNEL != "c" or kernel is None:
        return None
    return _checked(python)


@functools.cache
def _checked(python: Backward) -> Backward | None:
    assert kernel is not None
    blas = numpy_blas()
    if blas is not None:
        kernel.set_blas(*blas)
        if _same_as(python):
            return _compiled
    said = "the smoother's backward pass runs in numpy: the same estimates, slower"
    info_once(log, f"{said} (numpy's BLAS could not be called as numpy calls it, to its bits)")
    return None


def _compiled(trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    import numpy as np  # noqa: PLC0415

    assert kernel is not None
    steps, n = trace.x.shape
    states, covariances = kernel.smooth_backward(*trace[:5], steps, n, trace.angles)
    return (np.frombuffer(states).reshape(steps, n),
            np.frombuffer(covariances).reshape(steps, n, n))  # fmt: skip


def _same_as(python: Backward) -> bool:
    """Whether the compiled pass gives ``python``'s bits on random traces: angles past pi, a
    state with an angle and one without, the sizes of both motion models' filters."""
    import numpy as np  # noqa: PLC0415

    rng = np.random.default_rng(25)
    for n, angles in ((7, (2,)), (5, ())):
        steps = 40
        x = rng.normal(0.0, 3.0, (steps, n))
        p = rng.normal(0.0, 1.0, (steps, n, n))
        pred_x = rng.normal(0.0, 3.0, (steps - 1, n))
        pred_p = rng.normal(0.0, 1.0, (steps - 1, n, n))
        gains = rng.normal(0.0, 0.7, (steps - 1, n, n))
        trace = Trace(gains, x, p, pred_x, pred_p, angles)
        expected, got = python(trace), _compiled(trace)
        if any(a.tobytes() != b.tobytes() for a, b in zip(expected, got, strict=True)):
            return False
    return True
