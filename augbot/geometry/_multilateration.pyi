# The range solvers compiled (_multilateration.c); see augbot/geometry/multilateration.py.

from collections.abc import Sequence

def solve_2d(
    rows: Sequence[Sequence[float]],
    x: float,
    y: float,
    max_iterations: int,
    robust: float,
    converged_step: float,
    small_step: float,
    max_halvings: int,
    /,
) -> tuple[float, float, float, tuple[float, ...], int, float] | str: ...
def solve_3d(
    rows: Sequence[Sequence[float]],
    x: float,
    y: float,
    z: float,
    max_iterations: int,
    robust: float,
    has_prior: bool,
    height: float,
    weight: float,
    converged_step: float,
    small_step: float,
    max_halvings: int,
    /,
) -> tuple[float, float, float, tuple[float, ...], int, float] | str: ...
