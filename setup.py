"""The compiled parts: the EKF's hot path (augbot/estimators/kalman/_kernel.c) and the 2D range
solver of least squares (augbot/geometry/_multilateration.c).

Both are optional: where no C compiler or Python headers are found, the build goes on without
them and augbot runs the same loops in Python (the same results to the last bit, several times
slower). ``augbot bench`` says which ran (``ekf_kernel_compiled``, ``ls_solver_compiled``).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "augbot.estimators.kalman._kernel",
            ["augbot/estimators/kalman/_kernel.c"],
            # no fused multiply-add (aarch64 would contract a * b + c): every product rounded
            # on its own, as Python rounds it; libm's own pow, sqrt, exp, as Python calls them:
            # so that the results are Python's to the bit
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math", "-fno-builtin"],
            optional=True,
        ),
        Extension(
            "augbot.geometry._multilateration",
            ["augbot/geometry/_multilateration.c"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math", "-fno-builtin"],
            optional=True,
        ),
    ]
)
