"""least_squares: exact on clean data, refuses what it cannot solve, keeps tags apart."""

from __future__ import annotations

import math
import random
from collections import Counter
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from augbot.config import load_config
from augbot.estimators.least_squares import LeastSquares
from augbot.geometry import multilateration
from augbot.geometry.multilateration import NoFix
from augbot.messages import AnchorRange, ImuSample, Point, Quaternion, UwbFrame, Vector3

ANCHORS = [
    (-1.0, 2.0, 2.0),
    (2.0, -6.0, 2.0),
    (-2.0, -12.0, 2.0),
    (-12.0, -12.0, 2.0),
    (-12.0, -2.0, 2.0),
]
HEIGHT = 0.15


def frame(
    x: float,
    y: float,
    anchors: list[tuple[float, float, float]] = ANCHORS,
    *,
    tag: str = "t",
    stamp: int = 1,
    noise: list[float] | None = None,
) -> UwbFrame:
    ranges = []
    for i, (ax, ay, az) in enumerate(anchors):
        r = math.sqrt((ax - x) ** 2 + (ay - y) ** 2 + (az - HEIGHT) ** 2)
        ranges.append(AnchorRange(f"A{i}", Point(ax, ay, az), r + (noise[i] if noise else 0.0)))
    return UwbFrame(stamp, tag, tuple(ranges))


def estimator(range_std: float = 0.5) -> LeastSquares:
    return LeastSquares.from_config(
        load_config(
            None,
            [
                f"tag.height_m={HEIGHT}",
                f"estimators.range_std_m={range_std}",
                "estimators.least_squares.dimensions=2",
            ],
        )
    )


def test_noise_free_fix_is_exact_with_covariance() -> None:
    ls = estimator()
    [estimate] = ls.update(frame(-3.2, -7.9))
    assert estimate.position.x == pytest.approx(-3.2, abs=1e-6)
    assert estimate.position.y == pytest.approx(-7.9, abs=1e-6)
    assert estimate.position.z == HEIGHT
    assert estimate.estimator == "least_squares"
    assert estimate.stamp_ns == 1
    cov = estimate.covariance
    assert cov is not None and len(cov) == 9
    assert cov[0] > 0 and cov[4] > 0 and cov[1] == cov[3]
    assert cov[0] * cov[4] > cov[1] ** 2  # positive definite


def test_warm_start_follows_a_moving_tag_per_tag_id() -> None:
    ls = estimator()
    for step in range(50):
        a = ls.update(frame(-step * 0.1, -1.0, tag="a", stamp=step))
        b = ls.update(frame(-9.0, -step * 0.2, tag="b", stamp=step))
        assert a[0].tag_id == "a" and b[0].tag_id == "b"
        assert a[0].position.x == pytest.approx(-step * 0.1, abs=1e-6)
        assert b[0].position.y == pytest.approx(-step * 0.2, abs=1e-6)
    assert not ls.rejected


def test_too_few_ranges_and_bad_ranges_give_no_estimate() -> None:
    ls = estimator()
    assert ls.update(frame(0, 0, ANCHORS[:2])) == []
    bad = frame(0, 0, ANCHORS[:3], noise=[0.0, math.nan, 0.0])
    assert ls.update(bad) == []
    zero = UwbFrame(
        2, "t", tuple(AnchorRange(r.anchor_id, r.position, 0.0) for r in frame(0, 0).ranges)
    )
    assert ls.update(zero) == []
    assert ls.rejected["too_few_ranges"] == 3


def test_collinear_anchors_give_no_estimate() -> None:
    ls = estimator()
    line = [(0.0, 0.0, 2.0), (5.0, 0.0, 2.0), (10.0, 1e-5, 2.0), (15.0, 0.0, 2.0)]
    assert ls.update(frame(3.0, 4.0, line)) == []
    assert ls.rejected["collinear_anchors"] == 1


def test_ignores_other_messages() -> None:
    imu = ImuSample(1, "t", Quaternion(0, 0, 0, 1), Vector3(0, 0, 0), Vector3(0, 0, 9.8))
    assert estimator().update(imu) == []


coords = st.floats(min_value=-30, max_value=30, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    anchors=st.lists(st.tuples(coords, coords, st.floats(0.5, 4.0)), min_size=3, max_size=8),
    x=coords,
    y=coords,
)
def test_property_noise_free_recovery_or_a_counted_refusal(
    anchors: list[tuple[float, float, float]], x: float, y: float
) -> None:
    xs = [a[0] for a in anchors]
    ys = [a[1] for a in anchors]
    assume(max(xs) - min(xs) > 1.0 and max(ys) - min(ys) > 1.0)
    ls = estimator()
    out = ls.update(frame(x, y, anchors))
    # Either an exact fix, or a refusal with a reason: never an exception, never a wild answer.
    if out:
        assert out[0].position.x == pytest.approx(x, abs=1e-3)
        assert out[0].position.y == pytest.approx(y, abs=1e-3)
    else:
        assert sum(ls.rejected.values()) == 1


@settings(max_examples=200, deadline=None)
@given(
    anchors=st.lists(st.tuples(coords, coords, st.floats(0.5, 4.0)), min_size=4, max_size=8),
    start=st.tuples(coords, coords),
    x=coords,
    y=coords,
)
def test_property_recovers_from_a_far_warm_start(
    anchors: list[tuple[float, float, float]], start: tuple[float, float], x: float, y: float
) -> None:
    xs = [a[0] for a in anchors]
    ys = [a[1] for a in anchors]
    assume(max(xs) - min(xs) > 5.0 and max(ys) - min(ys) > 5.0)
    ls = estimator(range_std=0.001)  # told the ranges are exact, it must not settle for less
    ls.update(frame(*start, anchors))
    out = ls.update(frame(x, y, anchors, stamp=2))
    if out:
        assert out[0].position.x == pytest.approx(x, abs=1e-3)
        assert out[0].position.y == pytest.approx(y, abs=1e-3)
    else:
        assert ls.rejected


NEAR_LINE = [(0.0, 0.0, 2.0), (5.0, 0.05, 2.0), (10.0, -0.03, 2.0), (15.0, 0.07, 2.0)]


def noisy_frames(x: float, y: float, anchors: list[tuple[float, float, float]], n: int) -> list:  # type: ignore[type-arg]
    import math  # noqa: PLC0415
    import random  # noqa: PLC0415

    rng = random.Random(1)
    return [
        UwbFrame(k, "t", tuple(
            AnchorRange(f"A{i}", Point(*a), math.dist(a, (x, y, 0.15)) + rng.gauss(0, 0.05))
            for i, a in enumerate(anchors)
        ))
        for k in range(n)
    ]  # fmt: skip


@pytest.mark.parametrize("truth", [(3.0, 1.0), (7.0, 4.0), (7.0, -4.0), (7.0, 0.5)])
def test_near_collinear_anchors_never_give_a_fix_on_the_wrong_side(
    truth: tuple[float, float],
) -> None:
    """Anchors within 7 cm of one line: a fix and its mirror image fit almost equally well.
    Before, a tag at (3, 1) was placed at its mirror (3, -1) in 50 frames of 50, with a 0.1 m
    covariance; now a fix is given only when the mirror fits clearly worse, and the rest are
    counted as ambiguous."""
    import math  # noqa: PLC0415

    from augbot.estimators.ekf import Ekf  # noqa: PLC0415

    cfg = load_config(None, ["tag.height_m=0.15", "estimators.range_std_m=0.05"])
    holonomic = load_config(
        None,
        ["tag.height_m=0.15", "estimators.range_std_m=0.05",
         "estimators.ekf.motion_model='holonomic'"],
    )  # fmt: skip
    ls, ekf, ekf_h = (
        LeastSquares.from_config(cfg),
        Ekf.from_config(cfg),
        Ekf.from_config(holonomic),
    )
    frames = noisy_frames(*truth, NEAR_LINE, 50)
    for estimator in (ls, ekf, ekf_h):
        out = [e for f in frames for e in estimator.update(f)]
        wrong = [e for e in out if math.hypot(e.position.x - truth[0], e.position.y - truth[1]) > 1]
        assert wrong == [], type(estimator).__name__
    assert ls.rejected["ambiguous_geometry"] >= 1


def test_coincident_and_two_anchor_layouts_give_no_estimate() -> None:
    cfg = load_config(None, ["tag.height_m=0.15"])
    same = [(1.0, 1.0, 2.0)] * 4
    two = [(0.0, 0.0, 2.0), (10.0, 0.0, 2.0)]
    ls = LeastSquares.from_config(cfg)
    assert [e for f in noisy_frames(3.0, 1.0, same, 5) for e in ls.update(f)] == []
    assert [e for f in noisy_frames(3.0, 1.0, two, 5) for e in ls.update(f)] == []
    assert ls.rejected == {"collinear_anchors": 5, "too_few_ranges": 5}


LINE = [(0.0, 0.0, 2.0), (5.0, 0.0, 2.0), (10.0, 0.0, 2.0), (15.0, 0.0, 2.0)]
DEGENERATE = {
    "collinear": LINE,
    "near_collinear": NEAR_LINE,
    "coincident": [(1.0, 1.0, 2.0)] * 4,
    "two_anchors": [(0.0, 0.0, 2.0), (10.0, 0.0, 2.0)],
}
SETUPS = {
    "least_squares_2d": ("least_squares", []),
    "least_squares_3d": ("least_squares", ["estimators.least_squares.dimensions=3"]),
    "ekf": ("ekf", []),
    "ekf_holonomic": ("ekf", ["estimators.ekf.motion_model='holonomic'"]),
    "ekf_3d": ("ekf", ["estimators.ekf.motion_model='holonomic'", "estimators.ekf.dimensions=3"]),
    "ekf_smoothed": ("ekf_smoothed", ["estimators.ekf.motion_model='holonomic'"]),
}


@pytest.mark.parametrize("layout", sorted(DEGENERATE))
@pytest.mark.parametrize("setup", sorted(SETUPS))
def test_degenerate_layouts_give_no_estimate_with_a_confident_covariance(
    layout: str, setup: str
) -> None:
    """Every estimator on anchors in a line, near one, at one point, or only two: it gives no
    estimate, or one whose covariance covers its error (3 sigma), never a confident wrong one;
    each estimate names its anchors and their dilution of precision."""
    from augbot.estimators import create_estimator  # noqa: PLC0415

    name, overrides = SETUPS[setup]
    cfg = load_config(None, ["tag.height_m=0.15", "estimators.range_std_m=0.05", *overrides])
    est = create_estimator(name, cfg)
    truth = (3.0, 1.0)
    frames = noisy_frames(*truth, DEGENERATE[layout], 40)
    out = [e for f in frames for e in est.update(f)] + est.finish()
    for e in out:
        assert e.covariance is not None
        sigma = math.sqrt(e.covariance[0] + e.covariance[4])
        error = math.hypot(e.position.x - truth[0], e.position.y - truth[1])
        assert error <= 3 * sigma + 0.05, (e, error, sigma)
        assert e.anchors and e.gdop is not None
    if layout != "near_collinear":
        assert out == []  # nothing at all can be fixed from these
        assert sum(est.counters.values()) >= len(frames)


def test_every_fix_names_its_anchors_and_their_dilution() -> None:
    ls = estimator(0.1)
    anchors = [(0.0, 0.0, 2.0), (10.0, 0.0, 2.0), (10.0, 10.0, 2.0), (0.0, 10.0, 2.0)]
    good = frame(5.0, 5.0, anchors)
    bad = UwbFrame(
        2, "t", (*good.ranges[:3], AnchorRange("A3", good.ranges[3].position, float("nan")))
    )
    [centre] = ls.update(good)
    assert centre.anchors == ("A0", "A1", "A2", "A3")
    assert centre.gdop == pytest.approx(1.0, abs=0.1)  # four anchors round the tag: ideal
    [three] = ls.update(bad)
    assert three.anchors == ("A0", "A1", "A2")  # the unusable range is not claimed
    assert three.gdop is not None and three.gdop > centre.gdop
    # far outside the anchors, their directions nearly coincide: a poor figure, or a refusal
    far = ls.update(frame(400.0, 5.0, anchors))
    assert far == [] and ls.rejected["poor_geometry"] == 1


#: Values at the edges of what a double holds, for the compiled solver's twin test.
WEIRD = [0.0, -0.0, math.inf, -math.inf, math.nan, 1e308, -1e308, 5e-324, 1e154, 1e-154]


def _same(a: object, b: object) -> bool:
    """Equal to the bit: NaN as NaN, -0.0 apart from 0.0."""
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b and math.copysign(1, a) == math.copysign(1, b)
    if isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple))
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _outcome(solver: Any, *args: Any) -> tuple[Any, ...]:
    try:
        fix = solver(*args)
    except NoFix as why:
        return ("no_fix", why.reason)
    except (ArithmeticError, ValueError) as exc:
        return ("raised", type(exc).__name__, str(exc))
    return ("fix", fix.x, fix.y, fix.z, fix.unit_covariance, fix.iterations, fix.cost)


def test_the_development_install_built_the_compiled_solver() -> None:
    """``./install.sh`` installs a C compiler and Python's headers; a build that failed
    quietly (least squares then runs in Python, the same fixes, slower) fails here."""
    assert multilateration.solver() == "c"


def _held_to_python(python: Any, c: Any, cases: Iterator[tuple[Any, ...]]) -> Counter[str]:
    """Each case through both solvers: the same outcome to the bit, or the test fails; how
    often each way out (a fix, each NoFix reason, an exception) was reached."""
    outcomes: Counter[str] = Counter()
    for args in cases:
        expected, got = _outcome(python, *args), _outcome(c, *args)
        assert _same(expected, got), (args, expected, got)
        outcomes[expected[0] if expected[0] != "no_fix" else expected[1]] += 1
    return outcomes


def _rooms(dimensions: int, count: int, seed: int) -> Iterator[tuple[Any, ...]]:
    """``count`` solver calls: two in three in a room of 3 (4 in 3D) to 8 anchors, noisy ranges
    now and then delayed, a start near the tag; one in three wild (infinities, NaN, the largest
    and smallest doubles anywhere). In 3D, anchors at two heights or in one plane, with the z
    prior or without."""
    rng = random.Random(seed)

    def value() -> float:
        return rng.choice(WEIRD) if rng.random() < 0.05 else rng.gauss(0, 10)

    for trial in range(count):
        wild = trial % 3 == 0
        n = rng.randint(0 if wild else dimensions + 1, 8)
        tag = (rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(0, 3))
        plane = rng.random() < 0.3
        rows = []
        for _ in range(n):
            if wild:
                rows.append((value(), value(), abs(value()) if dimensions == 2 else value(),
                             value()))  # fmt: skip
                continue
            ax, ay = rng.uniform(-15, 15), rng.uniform(-15, 15)
            az = 2.5 if plane else rng.choice([0.2, 2.8]) + rng.gauss(0, 0.1)
            d2 = (ax - tag[0]) ** 2 + (ay - tag[1]) ** 2 + (az - tag[2]) ** 2
            r = math.sqrt(d2) + rng.gauss(0, 0.1) + rng.choice([0.0] * 8 + [rng.uniform(0, 5)])
            rows.append((ax, ay, (az - tag[2]) ** 2 if dimensions == 2 else az, r))
        spread = (3.0, 3.0, 1.0)[:dimensions]
        near = tuple(t + rng.gauss(0, s) for t, s in zip(tag, spread, strict=False))
        start = tuple(value() for _ in range(dimensions)) if wild else near
        iterations = rng.choice([0, 1, 3, 20, 20, 20, 20, 50])
        robust = rng.choice([math.inf, 0.3, 1.0])
        if dimensions == 2:
            yield rows, start, iterations, robust
        else:
            priors = [None, (1.0, 0.5), (tag[2], 25.0)] + ([(value(), value())] if wild else [])
            yield rows, start, iterations, robust, rng.choice(priors)


@pytest.mark.parametrize("dimensions", [2, 3])
def test_the_compiled_solver_is_the_python_one_to_the_last_bit(dimensions: int) -> None:
    """The same fix to the bit, the same NoFix reason, or the same exception with the same
    words, on 2,000 calls each: rooms and wild frames, plain and Huber."""
    m = multilateration
    python, c = {2: (m.solve_2d_python, m.solve_2d), 3: (m.solve_3d_python, m.solve_3d)}[dimensions]
    outcomes = _held_to_python(python, c, _rooms(dimensions, 2000, seed=dimensions))
    # each way out was reached, not only the fixes
    assert outcomes["fix"] > 600
    assert outcomes["singular"] > 50 and outcomes["no_convergence"] > 50
    assert outcomes["raised"] > 20


def test_without_the_compiled_solver_least_squares_gives_the_same_estimates(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A frame after another, each warm-started from the last fix (the path the EKF's start and
    side checks take too), with the compiled solver and without: the same estimates."""
    rng = random.Random(8)
    frames = [
        frame(rng.uniform(-11, 1), rng.uniform(-11, 1), stamp=k,
              noise=[rng.gauss(0, 0.05) for _ in ANCHORS])
        for k in range(1, 300)
    ]  # fmt: skip
    solver = estimator(0.05)
    compiled = [e for f in frames for e in solver.update(f)]
    monkeypatch.setattr(multilateration, "_compiled", None)
    solver = estimator(0.05)
    python = [e for f in frames for e in solver.update(f)]
    assert len(compiled) == len(frames)
    assert compiled == python
