"""The one compiled part: the EKF's hot path (augbot/estimators/kalman/_kernel.c).

It is optional: where no C compiler or Python headers are found, the build goes on without it
and augbot runs the same loop in Python (the same results to the last bit, about ten times
slower). ``augbot bench`` says which one ran (``ekf_kernel``).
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
        )
    ]
)
