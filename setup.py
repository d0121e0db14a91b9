"""The compiled parts: the EKF's hot path (augbot/estimators/kalman/_kernel.c) and the range
solvers of least squares (augbot/geometry/_multilateration.c).

Both are optional: where no C compiler or Python headers are found, the build goes on without
them and augbot runs the same loops in Python (the same results to the last bit, several times
slower). ``augbot bench`` says which ran (``ekf_kernel_compiled``, ``ls_solver_compiled``).
"""

from setuptools import Extension, setup

#: No fused multiply-add (aarch64 would contract a * b + c): every product rounded on its own,
#: as Python rounds it; libm's own pow, sqrt, exp, as Python calls them: so that the results
#: are Python's to the bit.
PYTHON_FLOAT_FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math", "-fno-builtin"]


def compiled(name: str, source: str) -> Extension:
    """An optional extension built with :data:`PYTHON_FLOAT_FLAGS` and ``_python_float.h``."""
    return Extension(name, [source], include_dirs=["augbot"], depends=["augbot/_python_float.h"],
                     extra_compile_args=PYTHON_FLOAT_FLAGS, optional=True)  # fmt: skip


setup(
    ext_modules=[
        compiled("augbot.estimators.kalman._kernel", "augbot/estimators/kalman/_kernel.c"),
        compiled("augbot.geometry._multilateration", "augbot/geometry/_multilateration.c"),
    ]
)
