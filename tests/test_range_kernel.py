"""The EKF's hot path, written out and compiled for speed, is the same to the last bit as its
parts.

:func:`augbot.estimators.kalman.range.apply_ranges` inlines the gate
(:meth:`RobustGate.noise`), the learnt noise (:meth:`RangeNoise.observe`) and the scalar update
(:func:`scalar_update`), and unrolls the planar four- to seven-state filters and the six-state 3D
one. Here each random frame goes through both it and those parts range by range, and every
number must be equal. The compiled loop (``_kernel.c``) is held to the same parts the same way,
and the compiled predictions of both motion models to the Python ones.
"""

from __future__ import annotations

import copy
import math
import random
from array import array
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pytest

from augbot.cli import main
from augbot.config import load_config
from augbot.core import once
from augbot.estimators import Common, smoother
from augbot.estimators.differential_drive import (
    COMPASS_BIAS_MAX,
    CompassCheck,
    DifferentialDriveFilters,
    _jacobian,
)
from augbot.estimators.ekf import Ekf, EkfConfig
from augbot.estimators.filter_bank import Filter as BankFilter
from augbot.estimators.filter_bank import Step, packed_matrix
from augbot.estimators.holonomic import HolonomicFilters
from augbot.estimators.kalman import compiled
from augbot.estimators.kalman import range as range_model
from augbot.estimators.kalman.noise import RangeNoise
from augbot.estimators.kalman.update import RobustGate, scalar_update, spreads, update_rows
from augbot.messages import ImuSample, Quaternion, Vector3
from tests.conftest import CONFIGS
from tests.test_cli import estimates


@dataclass
class Filter:
    state: list[float]
    cov: list[list[float]]


def plain_update(f: Filter, ph: list[float], variance: float, innovation: float) -> None:
    """The scalar update as written before any unrolling: x + K ν, P − K (P Hᵀ)ᵀ."""
    gain = [v / variance for v in ph]
    f.state = [x + g * innovation for x, g in zip(f.state, gain, strict=True)]
    f.cov = [[v - g * w for v, w in zip(row, ph, strict=True)]
             for row, g in zip(f.cov, gain, strict=True)]  # fmt: skip


def reference(f, ranges, *, noise, gate, height, z_index, learnt, offset_index):
    """The range model as it was, one range at a time through the gate, the noise and the
    scalar update."""
    applied = []
    for ax, ay, az, measured in ranges:
        s = f.state
        dx, dy = s[0] - ax, s[1] - ay
        dz = (height if z_index is None else s[z_index]) - az
        predicted = math.sqrt(dx * dx + dy * dy + dz * dz)
        if predicted < 1e-6:
            applied.append(True)
            continue
        h0, h1 = dx / predicted, dy / predicted
        if z_index is None:
            ph = [r[0] * h0 + r[1] * h1 for r in f.cov]
            spread = h0 * ph[0] + h1 * ph[1]
        else:
            h2 = dz / predicted
            ph = [r[0] * h0 + r[1] * h1 + r[z_index] * h2 for r in f.cov]
            spread = h0 * ph[0] + h1 * ph[1] + h2 * ph[z_index]
        if offset_index is not None:
            o = offset_index
            column = [r[o] for r in f.cov]
            spread += 2 * ph[o] + column[o]
            ph = [v + c for v, c in zip(ph, column, strict=True)]
            predicted += s[o]
        innovation = measured - predicted
        var = noise
        if learnt is not None:
            var = learnt.var
            learnt.observe(innovation, spread)
        weighted = gate.noise(innovation, spread, var)
        if weighted is None:
            applied.append(False)
            continue
        plain_update(f, ph, spread + weighted, innovation)
        applied.append(True)
    return applied


def random_filter(rng: random.Random, n: int) -> Filter:
    a = [[rng.gauss(0, 0.3) for _ in range(n)] for _ in range(n)]
    cov = [[sum(a[i][k] * a[j][k] for k in range(n)) + (0.05 if i == j else 0.0) for j in range(n)]
           for i in range(n)]  # fmt: skip
    position = [rng.uniform(-5, 5), rng.uniform(-5, 5)]
    return Filter(position + [rng.gauss(0, 1) for _ in range(n - 2)], cov)


@pytest.mark.parametrize(
    ("n", "z_index", "offset_index"),
    [
        (5, None, None),
        (4, None, None),
        (5, None, 4),
        (6, None, 5),  # the differential-drive filter with the offset
        (7, None, 5),  # ... and the compass's offset
        (6, None, None),
        (6, 2, None),
        (6, 4, None),
        (7, None, 6),
        (7, 2, 6),
    ],
)
@pytest.mark.parametrize("learn", [False, True])
@pytest.mark.parametrize("kernel", ["python", "c"])
def test_the_written_out_loop_is_its_parts_to_the_last_bit(
    n, z_index, offset_index, learn, kernel, monkeypatch
):
    monkeypatch.setattr(compiled, "KERNEL", kernel)
    rng = random.Random(n * 100 + (z_index or 0) * 10 + (offset_index or 0) + learn)
    counts = Counter[str]()
    for trial in range(300):
        f = random_filter(rng, n)
        g = copy.deepcopy(f)
        ranges = []
        for _ in range(rng.randint(0, 8)):
            ax, ay, az = rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(0, 3)
            if rng.random() < 0.05:  # on the anchor
                ax, ay, az = f.state[0], f.state[1], 0.3 if z_index is None else f.state[z_index]
            true = math.dist((ax, ay, az), (f.state[0], f.state[1], 0.3))
            error = rng.choice([rng.gauss(0, 0.1), rng.gauss(0, 0.5), rng.expovariate(0.5)])
            ranges.append((ax, ay, az, true + error))
        gates = [RobustGate(rng.choice([9.0, 16.0, 100.0]), rng.choice([1.5, 3.0, math.inf]),
                            Counter(), scoring=trial % 2 == 0) for _ in range(2)]  # fmt: skip
        gates[1] = copy.deepcopy(gates[0])
        var = rng.choice([0.01, 0.25])
        learnt = [RangeNoise(var * rng.uniform(0.1, 10), var) if learn else None for _ in range(2)]
        learnt[1] = copy.deepcopy(learnt[0])
        settings = {"noise": var, "height": 0.3, "z_index": z_index, "offset_index": offset_index}
        got = range_model.apply_ranges(f, ranges, gate=gates[0], learnt=learnt[0], **settings)
        want = reference(g, ranges, gate=gates[1], learnt=learnt[1], **settings)
        assert got == want
        assert f.state == g.state
        assert f.cov == g.cov
        assert (gates[0].loglik, gates[0].scored) == (gates[1].loglik, gates[1].scored)
        assert list(gates[0].rejected.items()) == list(gates[1].rejected.items())
        assert learnt[0] == learnt[1]
        counts.update(gates[0].rejected)
        counts["applied"] += sum(got)
    # every branch was taken: applied, gated, down-weighted
    assert counts["applied"] > 300
    assert counts["gated"] > 30
    assert counts["downweighted"] > 30


def test_the_development_install_built_the_compiled_loop() -> None:
    """``./install.sh`` installs a C compiler and Python's headers, so the suite holds the
    compiled loop to the Python one above; a build that failed quietly fails here."""
    assert compiled.kernel is not None
    assert compiled.choice() == "c"


def test_the_compiled_loop_raises_where_python_raises(monkeypatch) -> None:
    """A zero variance is Python's ZeroDivisionError in both loops, not an infinity."""
    for kernel in ("python", "c"):
        monkeypatch.setattr(compiled, "KERNEL", kernel)
        f = Filter([0.0, 0.0, 0.0, 0.0], [[0.0] * 4 for _ in range(4)])
        gate = RobustGate(9.0, 3.0, Counter())
        with pytest.raises(ZeroDivisionError):
            range_model.apply_ranges(f, [(3.0, 4.0, 0.3, 5.5)], noise=0.0, gate=gate, height=0.3)
        assert f.state == [0.0] * 4


@pytest.mark.parametrize("n", [3, 4, 5, 6, 7, 8])
@pytest.mark.parametrize("kernel", ["python", "c"])
def test_the_unrolled_scalar_update_is_the_plain_one_to_the_last_bit(
    n: int, kernel: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """:func:`scalar_update` (the compass, the height prior) through the unrolled updates, and
    compiled."""
    monkeypatch.setattr(compiled, "KERNEL", kernel)
    rng = random.Random(n)
    for _ in range(200):
        f = random_filter(rng, n)
        g = copy.deepcopy(f)
        index = rng.randrange(n)
        ph = [r[index] for r in f.cov]
        variance, innovation = ph[index] + rng.uniform(0.01, 1), rng.gauss(0, 1)
        scalar_update(f, ph, variance, innovation)
        plain_update(g, ph, variance, innovation)
        assert f.state == g.state and f.cov == g.cov


def lever_arm_like_rows(rng: random.Random, n: int, m: int) -> list[list[float]]:
    """``m`` rows as a tag on a body's lever arm gives them: x, y, yaw, and now and then the
    ranges' common offset, zero elsewhere; a zero row now and then (a tag on its anchor)."""
    rows = []
    for _ in range(m):
        row = [0.0] * n
        if rng.random() > 0.1:
            bearing = rng.uniform(-math.pi, math.pi)
            row[0], row[1], row[2] = math.cos(bearing), math.sin(bearing), rng.gauss(0, 0.2)
            if n > 6 and rng.random() < 0.5:
                row[n - 1] = 1.0
        rows.append(row)
    return rows


@pytest.mark.parametrize("n", [5, 6, 7])
@pytest.mark.parametrize("kernel", ["python", "c"])
def test_a_frame_s_rows_one_after_another_are_their_joint_update(
    n: int, kernel: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The rigid body's update (:func:`update_rows`): each row in turn at the covariance the
    last left, its innovation carried forward, against the joint update of them all with the
    matrix inverse (numpy, as ``rigid_body`` did it before, in Joseph form)."""
    monkeypatch.setattr(compiled, "KERNEL", kernel)
    rng = random.Random(f"rows{n}")
    for _ in range(200):
        f = random_filter(rng, n)
        m = rng.randint(1, 8)
        rows = lever_arm_like_rows(rng, n, m)
        innovations = [rng.gauss(0, 0.3) for _ in range(m)]
        variances = [rng.uniform(0.001, 0.1) for _ in range(m)]
        p, h, r = np.array(f.cov), np.array(rows), np.array(variances)
        ph = p @ h.T
        gain = np.linalg.solve(h @ ph + np.diag(r), ph.T).T
        a = np.eye(n) - gain @ h
        joint_state = np.array(f.state) + gain @ np.array(innovations)
        joint_cov = a @ p @ a.T + (gain * r) @ gain.T
        assert spreads(f.cov, rows) == pytest.approx(np.einsum("ij,jk,ik->i", h, p, h), abs=1e-12)
        update_rows(f, rows, innovations, variances)
        assert np.array(f.state) == pytest.approx(joint_state, abs=1e-9)
        assert np.array(f.cov) == pytest.approx(joint_cov, abs=1e-9)


def test_the_compiled_rows_update_is_the_python_one_to_the_last_bit(monkeypatch) -> None:
    """:func:`update_rows` and :func:`spreads` compiled and in Python: the same numbers on
    filters like the rigid body's, and on infinities, NaN and the extremes, or the same
    exception (a zero variance, a row not the state's length)."""
    rng = random.Random(12)

    def value() -> float:
        return rng.choice(WEIRD) if rng.random() < 0.05 else rng.gauss(0, 3)

    def rows_updated(state, cov, rows, innovations, variances) -> tuple:
        f = _fresh(state, cov)
        update_rows(f, rows, innovations, variances)
        return f.state, f.cov

    def spread(cov, rows) -> tuple:
        return (spreads(cov, rows),)

    outcomes = Counter[str]()
    for trial in range(3000):
        n = rng.randint(3, 9)
        m = rng.randint(0, 8)
        if trial % 2:
            f = random_filter(rng, n)
            state, cov = f.state, f.cov
            rows = lever_arm_like_rows(rng, n, m)
            variances = [rng.uniform(0.001, 0.1) for _ in range(m)]
        else:
            state = [value() for _ in range(n)]
            cov = [[value() for _ in range(n)] for _ in range(n)]
            rows = [[value() if rng.random() < 0.5 else 0.0 for _ in range(n)] for _ in range(m)]
            variances = [rng.choice([0.0, value()]) for _ in range(m)]
        if m and rng.random() < 0.02:
            rows[rng.randrange(m)].append(1.0)  # one row too long
        innovations = [value() for _ in range(m)]
        for call, args in (
            (rows_updated, (state, cov, rows, innovations, variances)),
            (spread, (cov, rows)),
        ):
            python, c = _both(monkeypatch, call, *args)
            assert _same(python, c), (call.__name__, python[:2], c[:2])
            outcomes[python[0]] += 1
    assert outcomes["raised"] > 30  # the exceptions were reached, not only the numbers
    assert outcomes["returned"] > 5000


def _banks(kind: str, offset: bool, extra: bool):
    """A differential-drive bank (``extra``: the compass's offset) or a holonomic one
    (``extra``: 3D), with the ranges' offset when ``offset``."""

    config = load_config(None, [])
    settings = EkfConfig.model_validate(
        {"range_offset": offset, "compass_bias": extra, "use_accel": True}
    )
    common = Common.of(config)
    if kind == "drive":
        return DifferentialDriveFilters(settings, common, "ekf", Counter())
    bank = HolonomicFilters(settings, common, "ekf", Counter())
    bank._dimensions(3 if extra else 2)
    return bank


@pytest.mark.parametrize("kind", ["drive", "holonomic"])
@pytest.mark.parametrize("offset", [False, True])
@pytest.mark.parametrize("extra", [False, True])
def test_the_compiled_predictions_are_the_python_ones_to_the_last_bit(
    kind, offset, extra, monkeypatch
):

    bank = _banks(kind, offset, extra)
    # the holonomic model has no offset in 3D
    expected_n = {"drive": 5 + offset + extra, "holonomic": 6 if extra else 4 + offset}[kind]
    assert bank.n == expected_n
    rng = random.Random(f"{kind}{offset}{extra}")
    for _ in range(300):
        start = random_filter(rng, bank.n)
        start.state[2] = rng.uniform(-10, 10)  # a heading anywhere, wrapped by the prediction
        dt_ns = rng.choice([1, 1000, 10_000_000, 100_000_000, 2_000_000_000])
        accel = rng.choice([None, rng.gauss(0, 1)])
        out = []
        for kernel in ("python", "c"):
            monkeypatch.setattr(compiled, "KERNEL", kernel)
            f = BankFilter(list(start.state), [list(r) for r in start.cov], 1_000_000_000)
            if kind == "drive":
                assert bank._predict(f, f.stamp_ns + dt_ns, accel)
            else:
                bank._predict(f, f.stamp_ns + dt_ns)
            out.append((f.state, f.cov, f.stamp_ns))
        assert out[0] == out[1]
        assert out[0][1] != start.cov  # it did predict


@pytest.mark.parametrize("config", ["sim.toml", "sim_drone.toml"])
def test_a_run_gives_the_same_estimates_to_the_bit_with_either(config, tmp_path, monkeypatch):
    """Every estimate of a simulated run (the auto EKF and its smoother; 3D for the drone),
    compared as values, not to a tolerance: the compiled hot path changes nothing."""
    runs = {}
    for kernel in ("python", "c"):
        monkeypatch.setattr(compiled, "KERNEL", kernel)
        path = tmp_path / f"{kernel}.mcap"
        assert main(["--log-level", "warning", "run", "--mode", "sim", "--config",
                     str(CONFIGS / config), "--duration", "20", "--speed", "max", "--seed", "4",
                     "--no-progress", "--record", str(path)]) == 0  # fmt: skip
        runs[kernel] = estimates(path)
    fused = [e for e in runs["c"] if e.estimator.startswith("ekf")]
    assert len(fused) > 200
    assert runs["python"] == runs["c"]


@pytest.mark.parametrize("n", [5, 6, 7])
def test_the_compiled_jacobian_and_the_smoothers_arrays_are_the_python_ones(n, monkeypatch):
    """The differential-drive transition the smoother's trace keeps, and the trace as arrays."""
    assert compiled.kernel is not None
    rng = random.Random(n)
    for _ in range(200):
        c, s, speed, dt = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.gauss(0, 1), rng.random()
        assert compiled.kernel.drive_jacobian(c, s, speed, dt, n) == _jacobian(c, s, speed, dt, n)
    matrices = [random_filter(rng, n).cov for _ in range(50)]
    matrices.append(_jacobian(0.5, 0.5, 1.0, 0.1, n))  # ints among the floats
    packs = {}
    for kernel in ("python", "c"):
        monkeypatch.setattr(compiled, "KERNEL", kernel)
        packs[kernel] = [packed_matrix(m) for m in matrices]
    assert packs["python"] == packs["c"]
    arrays = smoother._stacked(packs["c"], n, n)
    assert arrays.flags.writeable
    assert arrays.tolist() == [[[float(v) for v in row] for row in m] for m in matrices]


def test_which_hot_path_runs_is_said_once(monkeypatch, caplog):
    """A user whose install built no C is told so, once: the estimates are the same, slower."""
    monkeypatch.setattr(once, "_said", set())
    monkeypatch.setattr(compiled, "kernel", None)
    monkeypatch.setattr(compiled, "KERNEL", "python")
    config = load_config(None, [])
    with caplog.at_level("INFO", logger="augbot.estimators.kalman.compiled"):
        Ekf.from_config(config)
        Ekf.from_config(config)
    said = [r.getMessage() for r in caplog.records if r.name.endswith("compiled")]
    assert len(said) == 1
    assert "was not built" in said[0] and "install.sh" in said[0]


def random_trace(rng: np.random.Generator, steps: int, n: int, angles: tuple[int, ...]):
    """A trace of ``steps`` steps of an ``n``-state filter: random, covariances symmetric
    positive definite, states (and so angles) well past pi."""

    def spd(count):
        a = rng.normal(0.0, 1.0, (count, n, n))
        return a @ np.transpose(a, (0, 2, 1)) + np.eye(n)

    x, p = rng.normal(0.0, 5.0, (steps, n)), spd(steps)
    f = np.eye(n) + rng.normal(0.0, 0.1, (steps - 1, n, n))
    # a filter's prediction: F P Fᵀ + Q, so the gains shrink what they carry
    pred_x, pred_p = rng.normal(0.0, 5.0, (steps - 1, n)), f @ p[:-1] @ np.transpose(f, (0, 2, 1))
    pred_p += spd(steps - 1)
    gains = p[:-1] @ np.transpose(f, (0, 2, 1)) @ np.linalg.inv(pred_p)
    return compiled.Trace(gains, x, p, pred_x, pred_p, angles)


@pytest.mark.parametrize(("n", "angles"), [(4, ()), (5, (2,)), (6, ()), (7, (2,)), (7, (2, 5))])
def test_the_compiled_backward_pass_is_numpys_to_the_last_bit(n, angles):
    """The smoother's backward pass in C calls numpy's own BLAS as numpy's matmul does: the
    same smoothed states and covariances, every bit, over long traces."""
    backward = compiled.compiled_backward(smoother.backward_python)
    assert backward is not None  # numpy's wheels carry an OpenBLAS augbot can call
    rng = np.random.default_rng(n)
    for steps in (1, 2, 3, 600):
        trace = random_trace(rng, steps, n, angles)
        expected, got = smoother.backward_python(trace), backward(trace)
        assert [a.tobytes() for a in got] == [a.tobytes() for a in expected]
        assert got[0].shape == (steps, n) and got[1].shape == (steps, n, n)


def test_the_compiled_backward_pass_raises_where_numpy_raises_and_keeps_nan():
    """An infinite angle: math.remainder's ValueError from both; NaN goes through both alike;
    arrays of another type or size are refused, never read past."""
    backward = compiled.compiled_backward(smoother.backward_python)
    assert backward is not None
    rng = np.random.default_rng(1)
    trace = random_trace(rng, 5, 7, (2,))
    trace.x[1, 2] = math.inf
    for run in (smoother.backward_python, backward):
        with pytest.raises(ValueError, match="math domain error"):
            run(trace)
    trace.x[1, 2] = math.nan
    got, expected = backward(trace), smoother.backward_python(trace)
    assert [a.tobytes() for a in got] == [a.tobytes() for a in expected]
    assert math.isnan(got[0][0, 0])
    assert compiled.kernel is not None
    with pytest.raises(TypeError, match="x is not of doubles"):
        compiled.kernel.smooth_backward(
            *trace[:1], trace.x.astype(np.float32), *trace[2:5], 5, 7, (2,)
        )
    with pytest.raises(ValueError, match="pred_x holds"):
        compiled.kernel.smooth_backward(*trace[:3], trace.pred_x[1:], trace.pred_p, 5, 7, (2,))


def test_without_numpys_blas_the_backward_pass_stays_in_numpy_and_says_so(monkeypatch, caplog):
    """Where numpy's BLAS cannot be found (a numpy built without one, another BLAS), or gives
    other bits than numpy's matmul, the numpy pass runs, said once at INFO."""
    monkeypatch.setattr(once, "_said", set())
    compiled._checked.cache_clear()
    monkeypatch.setattr(compiled, "numpy_blas", lambda: None)
    try:
        with caplog.at_level("INFO", logger="augbot.estimators.kalman.compiled"):
            assert compiled.compiled_backward(smoother.backward_python) is None
        assert any("backward pass runs in numpy" in r.getMessage() for r in caplog.records)
        compiled._checked.cache_clear()
        monkeypatch.undo()

        def other_bits(trace):
            states, covariances = smoother.backward_python(trace)
            return states + 1e-16, covariances

        assert compiled.compiled_backward(other_bits) is None
    finally:
        compiled._checked.cache_clear()


WEIRD = [0.0, -0.0, math.inf, -math.inf, math.nan, 1e308, -1e308, 5e-324]


def _same(a, b) -> bool:
    """Equal to the bit: NaN as NaN, -0.0 apart from 0.0."""
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b and math.copysign(1, a) == math.copysign(1, b)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _both(monkeypatch, call, *args):
    """``call(*args)`` with the Python and with the compiled kernel: what each returned (or the
    exception's type)."""
    out = []
    for kernel in ("python", "c"):
        monkeypatch.setattr(compiled, "KERNEL", kernel)
        try:
            out.append(("returned", *call(*args)))
        except (ArithmeticError, ValueError) as exc:
            out.append(("raised", type(exc).__name__))
    return out


def _fresh(state, cov) -> BankFilter:
    return BankFilter(list(state), [list(r) for r in cov], 0)


def _predicted(bank, state, cov, dt, accel) -> tuple:
    f = _fresh(state, cov)
    if isinstance(bank, DifferentialDriveFilters):
        bank._predict(f, dt, accel)
    else:
        bank._predict(f, dt)
    return f.state, f.cov


def _applied(bank, state, cov, ranges, gate2, learn) -> tuple:
    f = _fresh(state, cov)
    gate = RobustGate(gate2, 3.0, Counter(), scoring=True)
    learnt = RangeNoise(0.04, 0.01) if learn else None
    applied = range_model.apply_ranges(f, ranges, noise=0.01, gate=gate, height=0.3,
                                       z_index=bank.z_index, learnt=learnt,
                                       offset_index=bank.offset_index)  # fmt: skip
    learnt_var = None if learnt is None else learnt.var
    return applied, f.state, f.cov, gate.loglik, gate.scored, dict(gate.rejected), learnt_var


def _updated(state, cov, ph, variance, innovation) -> tuple:
    f = _fresh(state, cov)
    scalar_update(f, ph, variance, innovation)
    return f.state, f.cov


def test_on_non_finite_and_extreme_values_the_compiled_kernel_is_the_python_one(monkeypatch):
    """Infinities, NaN, the largest and the smallest doubles in the state, the covariance and
    the ranges: the same numbers, or the same exception (Python's math refuses cos(inf), a
    zero variance, an overflowing **), in the range loop, both predictions and the update."""
    rng = random.Random(11)

    def value() -> float:
        return rng.choice(WEIRD) if rng.random() < 0.05 else rng.gauss(0, 3)

    banks = [_banks(kind, offset, extra) for kind in ("drive", "holonomic")
             for offset in (False, True) for extra in (False, True)]  # fmt: skip
    outcomes = Counter[str]()
    for trial in range(3000):
        bank = banks[trial % len(banks)]
        n = bank.n
        state = [value() for _ in range(n)]
        cov = [[value() for _ in range(n)] for _ in range(n)]
        dt, accel = rng.choice([1, 10**8, 10**9, 10**30]), rng.choice([None, value()])
        ranges = [(value(), value(), value(), value()) for _ in range(rng.randint(0, 5))]
        ph, variance = [value() for _ in range(n)], rng.choice([0.0, value()])
        for call, args in (
            (_predicted, (bank, state, cov, dt, accel)),
            (_applied, (bank, state, cov, ranges, rng.choice([9.0, math.inf]), trial % 2 == 0)),
            (_updated, (state, cov, ph, variance, value())),
        ):
            python, c = _both(monkeypatch, call, *args)
            assert _same(python, c), (call.__name__, python[:2], c[:2])
            outcomes[python[0]] += 1
    assert outcomes["raised"] > 100  # the exceptions were reached, not only the numbers
    assert outcomes["returned"] > 5000


def _imu_step(bank, state, cov, trace, trusted, dt_ns, yaw, accel) -> tuple:
    """One IMU sample through the differential-drive bank's ``_imu`` (the compass trusted or
    not, the filter traced or not): the filter, its trace, the old state list (predicted in
    place) and the counters after it."""
    for kept in (bank._filters, bank._compass, bank._last_yaw, bank.rejected):
        kept.clear()
    f = BankFilter(list(state), [list(r) for r in cov], 10**9, trace=copy.deepcopy(trace))
    bank._filters["t"] = f
    check = CompassCheck()
    check.trusted = trusted
    bank._compass["t"] = check
    old = f.state
    turned = Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    sample = ImuSample(10**9 + dt_ns, "t", turned, Vector3(0, 0, 0), Vector3(accel, 0, 0))
    bank._imu(sample)
    # the packed doubles as numbers (a NaN's sign is not arithmetic: C and Python may differ)
    steps = [[s.stamp_ns, *(None if b is None else array("d", b).tolist() for b in (
              s.transition, s.predicted_state, s.predicted_cov, s.state, s.cov))]
             for s in f.trace or ()]  # fmt: skip
    return f.state, f.cov, f.stamp_ns, steps, list(old), dict(bank.rejected)


def test_the_compiled_imu_step_is_the_python_one_to_the_last_bit(monkeypatch):
    """The differential-drive model's IMU sample in one compiled call (prediction, the smoother's
    trace, the compass's update and its offset's bound) against the Python's steps: the same
    filter, trace and counters, or the same exception, on ordinary and on extreme values."""
    rng = random.Random(12)
    banks = [_banks("drive", offset, extra) for offset in (False, True) for extra in (False, True)]
    outcomes = Counter[str]()

    def value(weird: float) -> float:
        return rng.choice(WEIRD) if rng.random() < weird else rng.gauss(0, 2)

    for trial in range(1200):
        bank = banks[trial % len(banks)]
        weird = 0.0 if trial % 3 else 0.03
        start = random_filter(rng, bank.n)
        state = [v if rng.random() >= weird else rng.choice(WEIRD) for v in start.state]
        state[2] = rng.uniform(-10, 10) if rng.random() >= weird else rng.choice(WEIRD)
        cov = [[v if rng.random() >= weird else rng.choice(WEIRD) for v in row]
               for row in start.cov]  # fmt: skip
        if bank.bias_index is not None and trial % 5 == 0:
            state[bank.bias_index] = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 1.0)  # held
        trace = rng.choice([None, [], [Step(b"", b"", b"", 10**9)]])
        dt_ns = rng.choice([0, 1, 20_000_000, 100_000_000, 2_000_000_000, -1_000])
        yaw = value(weird) if trial % 7 else rng.choice(WEIRD)
        args = (bank, state, cov, trace, trial % 4 != 0, dt_ns, yaw, value(weird))
        python, c = _both(monkeypatch, _imu_step, *args)
        # repr: each float to the bit (-0.0 apart from 0.0), a NaN as NaN; and quick
        assert repr(python) == repr(c), (trial, python[:4], c[:4])
        outcomes[python[0]] += 1
        if python[0] == "returned":
            outcomes["traced"] += bool(python[4])
            outcomes["held"] += any(abs(v) == COMPASS_BIAS_MAX for v in python[1][5:])
    assert outcomes["raised"] > 15
    assert outcomes["returned"] > 1000
    assert outcomes["traced"] > 250
    assert outcomes["held"] > 10
