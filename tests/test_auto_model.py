"""Right without being told: the EKF's motion model, the dimensions and the range noise found
from the data (``motion_model = "auto"``, ``dimensions = "auto"``, ``learn_noise``)."""

from __future__ import annotations

import logging
import math
import random

import pytest

from augbot.config import load_config
from augbot.core import once
from augbot.estimators.differential_drive import OFFSET
from augbot.estimators.dimensions import choose
from augbot.estimators.ekf import Ekf
from augbot.estimators.kalman.noise import RangeNoise
from augbot.estimators.least_squares import LeastSquares
from augbot.estimators.multiple_model import DIFFERENTIAL_DRIVE, HOLONOMIC
from augbot.estimators.smoother import EkfSmoothed
from augbot.messages import AnchorRange, Estimate, ImuSample, Point, Quaternion, UwbFrame, Vector3
from tests.conftest import CONFIGS

MS = 1_000_000
ROOM = [(0.0, 0.0, 2.0), (12.0, 0.0, 2.2), (12.0, 10.0, 2.0), (0.0, 10.0, 2.4), (6.0, -1.0, 2.1)]
HEIGHT = 0.15


#: Uncalibrated links: each anchor's ranges this much long (m), about an antenna delay.
LONG = (0.12, 0.28, 0.20, 0.15, 0.25)


def frame(
    stamp: int,
    x: float,
    y: float,
    rng: random.Random,
    sigma: float = 0.05,
    long: tuple[float, ...] = (0.0,) * len(ROOM),
) -> UwbFrame:
    ranges = tuple(
        AnchorRange(f"A{i}", Point(*a), math.dist(a, (x, y, HEIGHT)) + b + rng.gauss(0.0, sigma))
        for i, (a, b) in enumerate(zip(ROOM, long, strict=True))
    )
    return UwbFrame(stamp, "t", ranges)


def compass(stamp: int, yaw: float) -> ImuSample:
    q = Quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    return ImuSample(stamp, "t", q, Vector3(0.0, 0.0, 0.0), Vector3(0.0, 0.0, 9.80665))


def run(
    ekf: Ekf,
    facing: float | None,
    seconds: float = 40.0,
    seed: int = 1,
    long: tuple[float, ...] = (0.0,) * len(ROOM),
    start_s: float = 0.0,
) -> list[tuple[Estimate, float]]:
    """A tag driven round a circle of 3 m at 0.5 m/s, its compass ``facing`` off its travel
    (0: a robot on two wheels; π/2: carried sideways; None: no IMU), its ranges ``long``, from
    ``start_s`` for ``seconds``; each estimate beside its error."""
    rng = random.Random(seed)
    out = []
    first = round(start_s * 50)
    for k in range(first, first + int(seconds * 50)):
        t = k * 20 * MS
        angle = 0.5 * t / 1e9 / 3.0
        x, y = 6.0 + 3.0 * math.cos(angle), 5.0 + 3.0 * math.sin(angle)
        travel = angle + math.pi / 2
        if facing is not None:
            ekf.update(compass(t, travel + facing + rng.gauss(0.0, math.radians(2))))
        if k % 5 == 0:
            for e in ekf.update(frame(t, x, y, rng, long=long)):
                out.append((e, math.hypot(e.position.x - x, e.position.y - y)))
    return out


def rms(errors: list[float]) -> float:
    return math.sqrt(sum(e * e for e in errors) / len(errors))


def config(*overrides: str):  # type: ignore[no-untyped-def]
    return load_config(None, [f"tag.height_m={HEIGHT}", "estimators.range_std_m=0.05",
                              "tag.height_std_m=0.02", *overrides])  # fmt: skip


@pytest.mark.parametrize(("facing", "right"), [(0.0, DIFFERENTIAL_DRIVE), (math.pi / 2, HOLONOMIC)])
def test_auto_finds_the_platforms_model_and_is_as_good_as_it(facing: float, right: str) -> None:
    auto = run(Ekf.from_config(config()), facing)
    alone = run(Ekf.from_config(config(f"estimators.ekf.motion_model='{right}'")), facing)
    settled = [e for e, _ in auto[100:]]
    share = sum(max(e.model_probabilities or {}, key=(e.model_probabilities or {}).get) == right
                for e in settled) / len(settled)  # fmt: skip
    assert share > 0.9
    assert all(e.model_probabilities is not None and
               sum(e.model_probabilities.values()) == pytest.approx(1.0, abs=1e-3)
               for e in settled)  # fmt: skip
    assert rms([err for _, err in auto[100:]]) <= 1.1 * rms([err for _, err in alone[100:]])
    # a heading only while the differential-drive model leads
    assert all((e.yaw_rad is not None) == (right == DIFFERENTIAL_DRIVE) for e in settled[-50:])


def test_a_robot_with_uncalibrated_ranges_is_still_taken_for_what_it_is() -> None:
    """Ranges 0.12-0.28 m long, as an uncalibrated tag's: both models carry the ranges' common
    offset, so the odds are of the motion. Before, only the holonomic model had the offset, and
    a robot on two wheels was taken as holonomic (and published no heading)."""
    auto = run(Ekf.from_config(config()), 0.0, long=LONG)
    settled = [e for e, _ in auto[100:]]
    share = sum((e.model_probabilities or {}).get(DIFFERENTIAL_DRIVE, 0.0) > 0.5
                for e in settled) / len(settled)  # fmt: skip
    assert share > 0.9
    assert sum(e.yaw_rad is not None for e in settled) > 0.9 * len(settled)
    # the common part learnt by the differential-drive filter too (their mean is 0.2 m)
    ekf = Ekf.from_config(config("estimators.ekf.motion_model='differential_drive'"))
    alone = run(ekf, 0.0, long=LONG)
    f = ekf.bank.current("t")
    assert f is not None and f.state[OFFSET] == pytest.approx(0.2, abs=0.05)
    plain = config("estimators.ekf.motion_model='differential_drive'",
                   "estimators.ekf.range_offset=false")  # fmt: skip
    without = run(Ekf.from_config(plain), 0.0, long=LONG)
    # measured: 0.085 m with it (what is left is each link's own bias), 0.148 m without
    assert rms([err for _, err in alone[100:]]) < 0.7 * rms([err for _, err in without[100:]])


def test_a_compass_mounted_off_is_learnt_and_the_robot_still_found() -> None:
    """A compass that reads 12° more than the heading (mounted turned, a field bent indoors):
    the differential-drive filter carries the compass's offset as a state and finds it from the
    direction of travel the ranges give. Before, the compass pulled its heading 12° off the
    travel, its ranges fitted worse than the holonomic model's, and the robot was taken as
    holonomic (``sim.toml`` with ``sim.imu.heading_offset_deg=10``: 98% of the time, ``ekf``
    0.166 -> 0.232 m)."""
    turned = math.radians(12)
    auto = run(Ekf.from_config(config()), turned, seconds=60)
    settled = [e for e, _ in auto[150:]]
    share = sum((e.model_probabilities or {}).get(DIFFERENTIAL_DRIVE, 0.0) > 0.5
                for e in settled) / len(settled)  # fmt: skip
    assert share > 0.9
    travel = [0.5 * e.stamp_ns / 1e9 / 3.0 + math.pi / 2 for e in settled]
    off = [abs(math.remainder(e.yaw_rad - t, math.tau))
           for e, t in zip(settled, travel, strict=True) if e.yaw_rad is not None]  # fmt: skip
    assert len(off) > 0.9 * len(settled) and max(off) < math.radians(4)
    forced = Ekf.from_config(config("estimators.ekf.motion_model='differential_drive'"))
    run(forced, turned, seconds=60)
    f = forced.bank.current("t")
    assert f is not None and f.state[-1] == pytest.approx(turned, abs=math.radians(2))
    # calibrated ranges carry no range offset: the compass's is the sixth state
    calibrated = Ekf.from_config(config("estimators.ekf.motion_model='differential_drive'",
                                        "estimators.range_bias_m={A0 = 0.0}"))  # fmt: skip
    run(calibrated, turned, seconds=60)
    f = calibrated.bank.current("t")
    assert f is not None and len(f.state) == 6
    assert f.state[-1] == pytest.approx(turned, abs=math.radians(2))


def test_a_restart_keeps_what_the_filter_learnt_of_the_offsets() -> None:
    """A burst of frames the filter must refuse (every range 3 m long) restarts it from a fix.
    The ranges' common offset and the compass's are not in a fix: they go on (before, both
    started again from zero, and the robot lost its heading's correction for a minute), and the
    heading taken from the compass is the compass less its offset."""
    turned = math.radians(12)
    ekf = Ekf.from_config(config("estimators.ekf.motion_model='differential_drive'"))
    run(ekf, turned, seconds=60, long=LONG)
    before = ekf.bank.current("t")
    assert before is not None
    learnt = (before.state[OFFSET], before.state[-1])
    assert learnt[1] == pytest.approx(turned, abs=math.radians(2))
    run(ekf, turned, seconds=0.3, seed=9, long=tuple(b + 3.0 for b in LONG), start_s=60)  # 3 frames
    run(ekf, turned, seconds=0.7, seed=10, long=LONG, start_s=60.3)
    assert ekf.rejected["filter_restarted"] == 1
    after = ekf.bank.current("t")
    assert after is not None and after is not before
    assert after.state[OFFSET] == pytest.approx(learnt[0], abs=0.02)
    assert after.state[-1] == pytest.approx(learnt[1], abs=math.radians(1))
    travel = 0.5 * after.stamp_ns / 1e9 / 3.0 + math.pi / 2
    assert abs(math.remainder(after.state[2] - travel, math.tau)) < math.radians(5)


def test_without_a_compass_the_differential_drive_heading_is_not_published() -> None:
    """No IMU, a tag standing still: the differential-drive model is the likelier (no speed
    across its heading to allow for), but its heading is then anything, and in motion only the
    direction of travel (a trolley pushed sideways or back faces elsewhere): the mixture does
    not publish it, forward or smoothed. Forced to that model, the user says it is the way the
    platform faces. Before, the mixture published it: a random heading for a tag at rest."""

    def still(estimator: Ekf | EkfSmoothed) -> list[Estimate]:
        rng = random.Random(3)
        return [e for k in range(400) for e in estimator.update(frame(k * 100 * MS, 5, 4, rng))]

    auto = still(Ekf.from_config(config()))[50:]
    assert sum((e.model_probabilities or {}).get(DIFFERENTIAL_DRIVE, 0.0) > 0.9
               for e in auto) > 0.9 * len(auto)  # fmt: skip
    assert all(e.yaw_rad is None for e in auto)
    smoother = EkfSmoothed.from_config(config())
    smoothed = still(smoother) + smoother.finish()
    assert len(smoothed) == 400 and all(e.yaw_rad is None for e in smoothed)
    forced = still(Ekf.from_config(config("estimators.ekf.motion_model='differential_drive'")))
    assert all(e.yaw_rad is not None for e in forced)
    # with a compass the heading is published as before (the circle above: a robot)
    driven = [e for e, _ in run(Ekf.from_config(config()), 0.0)[100:]]
    assert all(e.yaw_rad is not None for e in driven[-50:])


def test_each_models_counters_are_its_own() -> None:
    ekf = Ekf.from_config(config())
    ekf.update(frame(1_000 * MS, 3.0, 3.0, random.Random(1)))
    assert ekf.update(frame(500 * MS, 3.0, 3.0, random.Random(1))) == []  # from its past
    counts = ekf.counters
    assert counts["differential_drive.out_of_order"] == counts["holonomic.out_of_order"] == 1


def test_the_smoother_mixes_each_models_smoothed_estimate() -> None:
    smoother = EkfSmoothed.from_config(config())
    forward = Ekf.from_config(config())
    rng = random.Random(2)
    out: list[Estimate] = []
    filtered: list[Estimate] = []
    for k in range(400):
        f = frame(k * 100 * MS, 3.0 + 0.05 * k, 3.0, rng)
        out += smoother.update(f)
        filtered += forward.update(f)
    out += smoother.finish()
    assert [e.stamp_ns for e in out] == [e.stamp_ns for e in filtered]
    assert all(e.estimator == "ekf_smoothed" and e.model_probabilities for e in out)
    # each carries its forward mixture's anchors' dilution (before: none, once the models left
    # their own dilutions to the mixture)
    assert all(e.gdop is not None and e.gdop > 0 for e in out)
    truth = {e.stamp_ns: 3.0 + 0.05 * e.stamp_ns / (100 * MS) for e in filtered}
    smoothed_error = rms([e.position.x - truth[e.stamp_ns] for e in out[20:]])
    filtered_error = rms([e.position.x - truth[e.stamp_ns] for e in filtered[20:]])
    assert smoothed_error < filtered_error


def test_dimensions_follow_what_the_anchors_tell_of_height() -> None:
    drone = load_config(CONFIGS / "sim_drone.toml")
    anchors = [a.position for a in drone.anchors]
    assert choose(anchors, 1.15, 0.6, 0.1)[0] == 3  # 1.5 m below the anchors: z is measured
    # the trolley: tags 7 cm below the anchors' plane: ranges say nothing of height
    level = [(x, y, 1.04) for x, y, _ in anchors]
    dimensions, why = choose(level, 0.97, 0.5, 0.1)
    assert dimensions == 2 and "vertical dilution" in why
    # the AlphaBot2 of sim.toml: ranges of 0.5 m tell z worse than the prior
    square = load_config(CONFIGS / "sim.toml")
    assert choose([a.position for a in square.anchors], 0.15, 0.5, 0.5)[0] == 2
    assert choose(anchors[:3], 1.15, 0.6, 0.1) == (2, "3 anchors (3D needs 4)")
    # anchors at two heights are a 3D installation: the default 0.5 m (the filters' margin for
    # NLoS) is not what the geometry can fix, a line-of-sight tag's 0.1 m is
    two = [(x, y, 2.2 * (i % 2)) for i, (x, y, _) in enumerate(anchors)]
    dimensions, why = choose(two, 0.15, 0.5, 0.5)
    assert dimensions == 3 and "ranges of ±0.10 m (a line-of-sight tag's" in why
    assert choose(two, 0.15, 0.5, 0.05)[1].count("±0.05 m (estimators.range_std_m)") == 1
    # four anchors keep the configured noise: a 3D fix from them has no range to spare
    assert choose(two[:4], 0.15, 0.5, 0.5)[0] == 2
    # a 20 m hall: z from its middle is worse than the prior's even so
    wide = [(2 * x, 2 * y, z) for x, y, z in two]
    assert choose(wide, 1.0, 0.5, 0.5)[0] == 2


def test_least_squares_says_once_how_it_decided_and_marks_a_prior_height(
    caplog: pytest.LogCaptureFixture,
) -> None:
    once._said.clear()
    with caplog.at_level(logging.INFO, logger="augbot.estimators.dimensions"):
        ls = LeastSquares.from_config(load_config(None, ["tag.height_m=0.15"]))
        LeastSquares.from_config(load_config(None, ["tag.height_m=0.15"]))
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 1 and said[0].startswith("dimensions = 2 (auto): ")
    [e] = ls.update(frame(1, 5.0, 5.0, random.Random(3)))
    assert e.z_from_prior and e.position.z == 0.15
    drone = load_config(CONFIGS / "sim_drone.toml")
    ls3 = LeastSquares.from_config(drone)
    anchors = [a.position for a in drone.anchors]
    truth = (4.0, 3.0, 0.6)
    ranges = tuple(
        AnchorRange(f"A{i}", Point(*a), math.dist(a, truth)) for i, a in enumerate(anchors)
    )
    [e3] = ls3.update(UwbFrame(1, "d", ranges))
    assert not e3.z_from_prior and e3.position.z == pytest.approx(0.6, abs=0.05)


def test_the_learnt_noise_finds_the_ranges_spread_and_shrugs_off_an_outlier() -> None:
    rng = random.Random(4)
    noise = RangeNoise(0.05**2, 0.05**2)  # configured 5 cm; the ranges spread 20 cm about it
    for _ in range(2000):
        noise.observe(rng.gauss(0.0, 0.2), 0.001)
    assert math.sqrt(noise.var) == pytest.approx(0.2, rel=0.2)
    before = noise.var
    noise.observe(5.0, 0.001)  # one NLoS range, metres off
    assert noise.var < 1.2 * before


def test_the_planar_filter_learns_the_ranges_common_offset() -> None:
    """Every range 0.25 m long (an uncalibrated antenna delay): with the offset a state the
    holonomic filter finds it and the positions lose the bias; without, they keep it."""
    rng = random.Random(5)
    forced = ("estimators.ekf.motion_model='holonomic'",)
    with_offset = Ekf.from_config(config(*forced))
    without = Ekf.from_config(config(*forced, "estimators.ekf.range_offset=false"))
    errors: dict[str, list[float]] = {"with": [], "without": []}
    for k in range(600):
        angle = 0.05 * k
        x, y = 4.0 + 1.5 * math.cos(angle), 6.0 + 1.5 * math.sin(angle)
        clean = frame(k * 100 * MS, x, y, rng)
        long = tuple(AnchorRange(r.anchor_id, r.position, r.range_m + 0.25) for r in clean.ranges)
        late = UwbFrame(clean.stamp_ns, "t", long)
        for name, ekf in (("with", with_offset), ("without", without)):
            for e in ekf.update(late):
                if k >= 200:
                    errors[name].append(math.hypot(e.position.x - x, e.position.y - y))
    # measured: 0.035 m with it (5 anchors, 5 cm noise), 0.16 m without
    assert rms(errors["with"]) < 0.05 and rms(errors["without"]) > 0.1
    f = with_offset.bank.current("t")
    assert f is not None and f.state[-1] == pytest.approx(0.25, abs=0.03)


def test_the_smoothed_model_probabilities_are_the_exact_posterior_given_every_frame() -> None:
    """Against every model sequence enumerated: P(model at t | all frames) of a two-state
    Markov chain with the forward pass's switching, each frame's scores its likelihoods."""
    import itertools  # noqa: PLC0415

    from augbot.estimators.multiple_model import (  # noqa: PLC0415
        PRIOR,
        SWITCH_S,
        Evidence,
        smoothed_probabilities,
    )

    rng = random.Random(3)
    models = list(PRIOR)
    stamps = [0, 1_000_000_000, 40_000_000_000, 41_000_000_000, 300_000_000_000]
    scores = [{m: rng.uniform(-3, 1) for m in models} for _ in stamps]
    scores[2] = {models[0]: None, models[1]: -1.0}  # a model that scored nothing: no say

    def likelihood(k: int, m: str) -> float:
        s = scores[k]
        return 1.0 if any(v is None for v in s.values()) else math.exp(s[m])  # type: ignore[arg-type]

    def moves(k: int, a: str, b: str) -> float:
        stay = math.exp(-(stamps[k] - stamps[k - 1]) / 1e9 / SWITCH_S)
        return stay if a == b else 1 - stay

    joint = {}
    for path in itertools.product(models, repeat=len(stamps)):
        p = PRIOR[path[0]] * likelihood(0, path[0])
        for k in range(1, len(stamps)):
            p *= moves(k, path[k - 1], path[k]) * likelihood(k, path[k])
        joint[path] = p
    total = sum(joint.values())
    exact = [{m: sum(p for path, p in joint.items() if path[k] == m) / total for m in models}
             for k in range(len(stamps))]  # fmt: skip
    # the forward probabilities, as the filter carries them (no floor reached here)
    forward, belief = [], dict(PRIOR)
    for k in range(len(stamps)):
        if k:
            belief = {b: sum(belief[a] * moves(k, a, b) for a in models) for b in models}
        belief = {m: belief[m] * likelihood(k, m) for m in models}
        norm = sum(belief.values())
        belief = {m: v / norm for m, v in belief.items()}
        forward.append(Evidence(stamps[k], belief, scores[k]))
    got = smoothed_probabilities(forward)
    for want, have in zip(exact, got, strict=True):
        assert have == pytest.approx(want, rel=1e-12)
    assert got[-1] == pytest.approx(forward[-1].probability)  # nothing after the last frame


def test_the_smoothed_mixture_weights_the_model_the_whole_run_favours_from_its_start() -> None:
    """Before: a walker's smoothed estimate mixed the models with the forward probabilities,
    about even at the start, so the differential-drive model's smoothed track, bent to a
    heading the walker did not walk, was half of its first seconds (``sim_handheld.toml`` with
    3 cm ranges: 0.46 m off, where the forward estimate was 0.08 m)."""
    config = load_config(None, [f"estimators.range_std_m={0.05}"])
    smoother = EkfSmoothed.from_config(config)
    rng = random.Random(4)
    truth: dict[int, tuple[float, float]] = {}
    smoothed: list[Estimate] = []
    for k in range(40 * 50):  # 40 s: carried sideways round the circle, looking about
        t = k * 20 * MS
        angle = 0.5 * t / 1e9 / 3.0
        x, y = 6.0 + 3.0 * math.cos(angle), 5.0 + 3.0 * math.sin(angle)
        look = angle + math.pi / 2 + 1.2 * math.sin(t / 1e9)
        smoother.update(compass(t, look))
        if k % 5 == 0:
            truth[t] = (x, y)
            mine = frame(t, x, y, rng, sigma=0.03)
            smoothed += smoother.update(mine)
    smoothed += smoother.finish()
    errors = [math.dist((e.position.x, e.position.y), truth[e.stamp_ns]) for e in smoothed]
    start = [d for e, d in zip(smoothed, errors, strict=True) if e.stamp_ns < 2_000_000_000]
    assert len(smoothed) == len(truth)
    assert max(start) < 0.05  # 0.018 (0.10 before)
    first = smoothed[0].model_probabilities
    assert first is not None and first[HOLONOMIC] > 0.95
