"""Estimators: solve and update times per epoch, and multi-tag throughput."""

from __future__ import annotations

import time
from typing import Any

from augbot.bench.harness import p50_us


def uwb_frames(count: int, seed: int = 1, tags: int = 1) -> list[Any]:
    """UWB frames of the square scenario with the default noise, ``tags`` tags interleaved."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.messages import UwbFrame  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    world = World(Config(), seed)
    frames: list[UwbFrame] = []
    world.start()
    while len(frames) < max(count // tags, 1) and not world.finished:
        for topic, message in world.step():
            if topic.name == "/uwb":
                frames.append(message)
    if tags == 1:
        return frames[:count]
    return [
        UwbFrame(f.stamp_ns, f"tag{t}", f.ranges, f.firmware) for f in frames for t in range(tags)
    ]


def ls_solver_compiled() -> float:
    """1 when least squares' compiled solvers run, 0 when the Python ones do (not built,
    or ``AUGBOT_KERNEL=python``)."""
    from augbot.estimators.kalman import compiled  # noqa: PLC0415, F401 - which solver runs
    from augbot.geometry import multilateration  # noqa: PLC0415

    return 1.0 if multilateration.solver() == "c" else 0.0


def ls_solve_us(frames: list[Any], *, python: bool = False) -> float:
    """One warm-started 2D solve, as least_squares does it per epoch (median, µs); with
    ``python``, the Python solver the compiled one is to the bit."""
    from augbot.geometry.multilateration import (  # noqa: PLC0415
        linearised_2d,
        solve_2d,
        solve_2d_python,
    )

    solve = solve_2d_python if python else solve_2d

    z = 0.15
    rows = [
        [(r.position.x, r.position.y, (r.position.z - z) ** 2, r.range_m) for r in f.ranges]
        for f in frames
    ]
    last = linearised_2d(rows[0])
    clock = time.perf_counter
    times = []
    for epoch in rows:
        start = clock()
        fix = solve(epoch, last, 20)
        times.append(clock() - start)
        last = (fix.x, fix.y)
    return p50_us(times)


def ls_baseline_us(frames: list[Any]) -> float:
    """The original's method: scipy.optimize.least_squares on squared-range residuals, warm."""
    import numpy as np  # noqa: PLC0415
    from scipy.optimize import least_squares  # noqa: PLC0415

    z = 0.15
    clock = time.perf_counter
    times = []
    last = np.zeros(2)
    for frame in frames:
        anchors = np.array([(r.position.x, r.position.y, r.position.z) for r in frame.ranges])
        ranges = np.array([r.range_m for r in frame.ranges])

        def residuals(p: Any, anchors: Any = anchors, ranges: Any = ranges) -> Any:
            d2 = (
                (anchors[:, 0] - p[0]) ** 2 + (anchors[:, 1] - p[1]) ** 2 + (anchors[:, 2] - z) ** 2
            )
            return d2 - ranges**2

        start = clock()
        last = least_squares(residuals, last).x
        times.append(clock() - start)
    return p50_us(times)


def _frame_arrays(frame: Any) -> tuple[Any, Any]:
    import numpy as np  # noqa: PLC0415

    anchors = np.array([(r.position.x, r.position.y, r.position.z) for r in frame.ranges])
    return anchors, np.array([r.range_m for r in frame.ranges])


def _tuned_solve(anchors: Any, ranges: Any, start: Any, z: float) -> Any:
    """scipy's solve as a careful user tunes it: Levenberg–Marquardt (MINPACK) on the ranges
    themselves, with the analytic Jacobian, from the last fix."""
    import numpy as np  # noqa: PLC0415
    from scipy.optimize import least_squares  # noqa: PLC0415

    dz2 = (anchors[:, 2] - z) ** 2

    def residuals(p: Any) -> Any:
        return np.sqrt((anchors[:, 0] - p[0]) ** 2 + (anchors[:, 1] - p[1]) ** 2 + dz2) - ranges

    def jacobian(p: Any) -> Any:
        dx, dy = p[0] - anchors[:, 0], p[1] - anchors[:, 1]
        d = np.sqrt(dx**2 + dy**2 + dz2)
        return np.column_stack((dx / d, dy / d))

    return least_squares(residuals, start, jac=jacobian, method="lm").x


def ls_baseline_tuned_us(frames: list[Any]) -> float:
    """The strongest fair baseline for the bare solve: :func:`_tuned_solve`, warm (median, µs)."""
    import numpy as np  # noqa: PLC0415

    z = 0.15
    clock = time.perf_counter
    arrays = [_frame_arrays(f) for f in frames]
    last = np.mean(arrays[0][0][:, :2], axis=0)
    times = []
    for anchors, ranges in arrays:
        start = clock()
        last = _tuned_solve(anchors, ranges, last, z)
        times.append(clock() - start)
    return p50_us(times)


def ls_update_us(frames: list[Any]) -> float:
    """``LeastSquares.update`` on one frame, whole: its checks, the solve, the estimate."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.estimators.least_squares import LeastSquares  # noqa: PLC0415

    return _update_p50_us(LeastSquares.from_config(Config()), frames)


def ls_baseline_tuned_update_us(frames: list[Any]) -> float:
    """The same bookkeeping around the tuned scipy solve: the frame's ranges into arrays, the
    solve from the tag's last fix, an :class:`Estimate` made (median, µs)."""
    import numpy as np  # noqa: PLC0415

    from augbot.messages import Estimate, Point  # noqa: PLC0415

    z = 0.15
    clock = time.perf_counter
    last: dict[str, Any] = {}
    times = []
    for frame in frames:
        start = clock()
        anchors, ranges = _frame_arrays(frame)
        begin = last.get(frame.tag_id)
        if begin is None:
            begin = np.mean(anchors[:, :2], axis=0)
        fix = last[frame.tag_id] = _tuned_solve(anchors, ranges, begin, z)
        Estimate(frame.stamp_ns, frame.tag_id, "scipy", Point(float(fix[0]), float(fix[1]), z))
        times.append(clock() - start)
    return p50_us(times)


def ekf_update_us(
    frames: list[Any], motion_model: str = "auto", kernel: str | None = None
) -> float:
    """One EKF step on a frame of 5 ranges: predict to its stamp, gate and apply each range;
    with the default ``auto`` model, in both models' filters, scored and mixed. ``kernel``
    ``"python"`` runs the Python hot path even where the compiled one is built (the baseline)."""
    from augbot.config import load_config  # noqa: PLC0415
    from augbot.estimators.ekf import Ekf  # noqa: PLC0415
    from augbot.estimators.kalman import compiled  # noqa: PLC0415

    config = load_config(None, [f"estimators.ekf.motion_model='{motion_model}'"])
    chosen = compiled.KERNEL
    compiled.KERNEL = kernel or chosen
    try:
        return _update_p50_us(Ekf.from_config(config), frames)
    finally:
        compiled.KERNEL = chosen


def ekf_kernel_compiled() -> float:
    """1 when the EKF's compiled hot path runs, 0 when the Python one does (not built, or
    ``AUGBOT_KERNEL=python``)."""
    from augbot.estimators.kalman import compiled  # noqa: PLC0415

    return 1.0 if compiled.KERNEL == "c" else 0.0


def _update_p50_us(estimator: Any, frames: list[Any]) -> float:
    """The median time of ``estimator.update`` over ``frames`` after the first (which starts it)."""
    estimator.update(frames[0])
    clock = time.perf_counter
    times = []
    for frame in frames[1:]:
        start = clock()
        estimator.update(frame)
        times.append(clock() - start)
    return p50_us(times)


#: The drone of ``configs/sim_drone.toml``: 8 anchors near one height, z between 0.3 and 2 m.
DRONE: dict[str, Any] = {
    "tag": {"height_m": 1.15, "height_std_m": 0.6},
    "anchors": [
        {"id": f"A{i}", "position": p}
        for i, p in enumerate(
            [
                (-1.0, -1.0, 2.6),
                (4.5, -1.2, 2.4),
                (10.0, -1.0, 2.8),
                (10.2, 3.5, 2.5),
                (10.0, 8.0, 2.7),
                (4.5, 8.2, 2.4),
                (-1.0, 8.0, 2.6),
                (-1.2, 3.5, 2.8),
            ]
        )
    ],
    "sim": {
        "controller": "holonomic",
        "holonomic": {
            "heading": "spin",
            "height": [0.3, 2.0, 20.0],
            "start": [0.5, 0.5],
            "path": [[8.5, 0.5], [8.5, 6.5], [0.5, 6.5], [0.5, 0.5]],
        },
        "uwb": {"noise_std": 0.1},
    },
    "estimators": {
        "range_std_m": 0.1,
        "least_squares": {"dimensions": 3},
        "ekf": {"motion_model": "holonomic", "dimensions": 3, "accel_noise": 0.8},
    },
}


def ekf3d_update_us(count: int) -> float:
    """One 3D holonomic EKF step on a drone frame of 8 ranges (z in the state)."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.estimators.ekf import Ekf  # noqa: PLC0415
    from augbot.messages import UwbFrame  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    config = Config.model_validate(DRONE)
    world = World(config, 1)
    frames: list[UwbFrame] = []
    while len(frames) < count and not world.finished:
        frames += [m for topic, m in world.step() if topic.name == "/uwb"]
    return _update_p50_us(Ekf.from_config(config), frames)


#: Two tags 0.2 m apart on the square's robot (``configs/two_tags.toml``).
TWO_TAGS: dict[str, Any] = {
    "tag": {"id": "front"},
    "body": {"id": "robot", "lever_arms": {"front": [0.1, 0.0], "rear": [-0.1, 0.0]}},
    "estimators": {"rigid_body": {"motion_model": "differential_drive"}},
}


def rigid_body_update_us(count: int) -> float:
    """One rigid_body step on a frame of one of the square robot's two tags (5 ranges): predict
    to its stamp, gate the ranges, one update of the pose with them all."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.estimators.rigid_body import RigidBody  # noqa: PLC0415
    from augbot.messages import UwbFrame  # noqa: PLC0415
    from augbot.sim.world import World  # noqa: PLC0415

    config = Config.model_validate(TWO_TAGS)
    world = World(config, 1)
    frames: list[UwbFrame] = []
    while len(frames) < count and not world.finished:
        frames += [m for topic, m in world.step() if topic.name == "/uwb"]
    rigid = RigidBody.from_config(config)
    rigid.update(frames[0])  # the first tag's fix; the second starts the filter
    return _update_p50_us(rigid, frames[1:])


def multitag_epochs_per_s(tags: int, epochs_per_tag: int) -> float:
    """Frames of ``tags`` tags, interleaved, through least_squares and ekf on one core."""
    from augbot.config import Config  # noqa: PLC0415
    from augbot.estimators.ekf import Ekf  # noqa: PLC0415
    from augbot.estimators.least_squares import LeastSquares  # noqa: PLC0415

    epochs = uwb_frames(tags * epochs_per_tag, seed=2, tags=tags)
    config = Config()
    ls, ekf = LeastSquares.from_config(config), Ekf.from_config(config)
    start = time.perf_counter()
    for frame in epochs:
        ls.update(frame)
        ekf.update(frame)
    return len(epochs) / (time.perf_counter() - start)
