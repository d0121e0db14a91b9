"""Every estimator on hand-made inputs, then the whole set against the Cramér–Rao bound."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from augbot.analysis.evaluation import crlb_rmse
from augbot.cli import main
from augbot.config import load_config
from augbot.estimators import ESTIMATORS, create_estimator, enabled_estimators
from augbot.estimators.dead_reckoning import DeadReckoning, DeadReckoningAcc, DeadReckoningSp
from augbot.estimators.decawave import Decawave
from augbot.estimators.ekf import Ekf
from augbot.estimators.least_squares import THIN, LeastSquares
from augbot.estimators.least_squares_ma import LeastSquaresMovingAverage
from augbot.geometry.multilateration import LevelPlanes
from augbot.messages import (
    AnchorRange,
    Estimate,
    FirmwareEstimate,
    GroundTruth,
    ImuSample,
    Point,
    Quaternion,
    SyncPoint,
    UwbFrame,
    Vector3,
)
from tests.conftest import only_estimators

HEIGHT = 0.15
ANCHORS_3D = [
    (0.0, 0.0, 0.3),
    (10.0, 0.0, 2.5),
    (10.0, 10.0, 0.5),
    (0.0, 10.0, 3.0),
    (5.0, 5.0, 4.0),
]
ANCHORS_2D = [
    (-1.0, 2.0, 2.0),
    (2.0, -6.0, 2.0),
    (-2.0, -12.0, 2.0),
    (-12.0, -12.0, 2.0),
    (-12.0, -2.0, 2.0),
]


def frame(
    x: float,
    y: float,
    anchors: list[tuple[float, float, float]] = ANCHORS_2D,
    *,
    z: float = HEIGHT,
    tag: str = "t",
    stamp: int = 1,
    errors: dict[int, float] | None = None,
    firmware: FirmwareEstimate | None = None,
) -> UwbFrame:
    ranges = []
    for i, (ax, ay, az) in enumerate(anchors):
        r = math.sqrt((ax - x) ** 2 + (ay - y) ** 2 + (az - z) ** 2) + (errors or {}).get(i, 0.0)
        ranges.append(AnchorRange(f"A{i}", Point(ax, ay, az), r))
    return UwbFrame(stamp, tag, tuple(ranges), firmware)


def imu(stamp: int, yaw_deg: float, *, tag: str = "t", forward: float = 0.0) -> ImuSample:
    yaw = math.radians(yaw_deg)
    return ImuSample(stamp, tag, Quaternion(0, 0, math.sin(yaw / 2), math.cos(yaw / 2)),
                     Vector3(0, 0, 0), Vector3(forward, 0, 9.80665))  # fmt: skip


def config(*overrides: str):  # type: ignore[no-untyped-def]
    return load_config(None, [f"tag.height_m={HEIGHT}", *overrides])


#: The EKF's differential-drive model alone, every range at the configured noise: what the tests
#: of its gate, its restarts and its counters drive (``auto`` runs it beside the holonomic one).
DD = ("estimators.ekf.motion_model='differential_drive'", "estimators.ekf.learn_noise=false")


def test_every_estimator_is_registered_enabled_and_named() -> None:
    assert set(ESTIMATORS) == {
        "decawave", "least_squares", "least_squares_ma", "dead_reckoning", "dead_reckoning_sp",
        "dead_reckoning_acc", "ekf", "ekf_smoothed", "rigid_body",
    }  # fmt: skip
    simulated = config().simulated()  # the dead reckonings need the square's start and speed
    # rigid_body needs a body carrying tags
    assert enabled_estimators(simulated) == [n for n in ESTIMATORS if n != "rigid_body"]
    on_a_body = config("tag.id='front'", "body.lever_arms={front=[0.1, 0.0], rear=[-0.1, 0.0]}")
    assert enabled_estimators(on_a_body.simulated()) == list(ESTIMATORS)
    for name in ESTIMATORS:
        assert create_estimator(name, on_a_body.simulated()).name == name


# -- decawave ---------------------------------------------------------------------------------


def test_decawave_passes_the_firmware_fix_through() -> None:
    deca = Decawave.from_config(config("estimators.decawave.min_quality=50"))
    good = FirmwareEstimate(Point(2.57, 1.98, 1.68), 100, valid=True, le_us=2576)
    [estimate] = deca.update(frame(0, 0, firmware=good, tag="x"))
    assert (estimate.position, estimate.tag_id, estimate.estimator) == (
        good.position,
        "x",
        "decawave",
    )
    assert deca.update(frame(0, 0)) == []
    assert deca.update(frame(0, 0, firmware=FirmwareEstimate(Point(0, 0), 100, valid=False))) == []
    assert deca.update(frame(0, 0, firmware=FirmwareEstimate(Point(0, 0), 40, valid=True))) == []
    assert deca.rejected == {"no_firmware_estimate": 1, "invalid": 1, "low_quality": 1}


# -- least squares ----------------------------------------------------------------------------


def test_3d_recovers_height_and_needs_four_anchors_off_one_plane() -> None:
    ls = LeastSquares.from_config(config("estimators.least_squares.dimensions=3"))
    [estimate] = ls.update(frame(3.0, 4.0, ANCHORS_3D, z=1.2))
    assert (estimate.position.x, estimate.position.y, estimate.position.z) == pytest.approx(
        (3.0, 4.0, 1.2), abs=1e-5
    )
    assert estimate.covariance is not None and estimate.covariance[8] > 0
    assert ls.update(frame(3.0, 4.0, ANCHORS_3D[:3], z=1.2)) == []
    assert ls.rejected == {"too_few_ranges": 1}


def test_3d_with_anchors_in_one_plane_holds_z_by_the_height_prior() -> None:
    """Before: coplanar anchors gave no 3D fix at all (868 of 1,011 frames refused, silently)."""
    flat = [(x, y, 2.0) for x, y, _ in ANCHORS_3D]
    precise = config("estimators.least_squares.dimensions=3", "estimators.range_std_m=0.05")
    ls = LeastSquares.from_config(precise)
    [fix] = ls.update(frame(3.0, 4.0, flat, z=1.2))
    # the plane cannot tell 1.2 m from its mirror 2.8 m: the prior (0.15 m ± 0.5) picks below,
    # and precise ranges then carry z most of the way
    assert (fix.position.x, fix.position.y) == pytest.approx((3.0, 4.0), abs=0.02)
    assert fix.position.z == pytest.approx(1.2, abs=0.1)
    assert ls.counters == {"z_prior": 1} and not ls.rejected
    # noisy ranges say little about z: the prior dominates, and the covariance says so
    noisy = LeastSquares.from_config(config("estimators.least_squares.dimensions=3"))
    [vague] = noisy.update(frame(3.0, 4.0, flat, z=1.2))
    assert vague.covariance is not None and fix.covariance is not None
    assert 0.15 < vague.position.z < 1.2
    assert vague.covariance[8] > 10 * fix.covariance[8]
    assert vague.covariance[8] < 0.5**2  # never less certain than the prior alone


def test_huber_loss_resists_one_nlos_range() -> None:
    outlier = frame(-4.0, -5.0, errors={1: 3.0})
    plain = (
        LeastSquares.from_config(config("estimators.range_std_m=0.1")).update(outlier)[0].position
    )
    robust = (
        LeastSquares.from_config(
            config("estimators.range_std_m=0.1", "estimators.least_squares.robust='huber'")
        )
        .update(outlier)[0]
        .position
    )
    plain_error = math.hypot(plain.x + 4, plain.y + 5)
    robust_error = math.hypot(robust.x + 4, robust.y + 5)
    assert plain_error > 0.5
    assert robust_error < plain_error / 3


def test_range_bias_correction_from_config() -> None:
    biased = frame(-6.0, -3.0, errors={2: 0.4, 4: -0.2})
    raw = LeastSquares.from_config(config()).update(biased)[0].position
    fixed = (
        LeastSquares.from_config(config("estimators.range_bias_m={A2 = 0.4, A4 = -0.2}"))
        .update(biased)[0]
        .position
    )
    assert math.hypot(raw.x + 6, raw.y + 3) > 0.05
    assert (fixed.x, fixed.y) == pytest.approx((-6.0, -3.0), abs=1e-5)


coords = st.floats(min_value=-20, max_value=20, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    anchors=st.lists(st.tuples(coords, coords, st.floats(-3.0, 6.0)), min_size=4, max_size=8),
    x=coords,
    y=coords,
    z=st.floats(0.0, 3.0),
)
# found by this test: anchors thin but not flat, the tag 0.5 m over one; Gauss-Newton stopped in
# a local minimum 6-12 cm off every range, published as a fix (now started again off the plane)
@example(anchors=[(0.0, 0.0, 1.5), (0.0, 3.0, 0.0), (2.0, 0.0, 0.0), (6.0, 0.0, 0.0)],
         x=0.0, y=0.0, z=2.0)  # fmt: skip
def test_property_3d_noise_free_recovery_or_a_counted_refusal(
    anchors: list[tuple[float, float, float]], x: float, y: float, z: float
) -> None:
    zs = [a[2] for a in anchors]
    assume(max(zs) - min(zs) > 1.0)
    ls = LeastSquares.from_config(
        config("estimators.least_squares.dimensions=3", "estimators.range_std_m=0.001")
    )
    given = frame(x, y, anchors, z=z)
    out = ls.update(given)
    if not out:
        assert sum(ls.rejected.values()) == 1
        return
    p = out[0].position
    used = [(r.position.x, r.position.y, r.position.z) for r in given.ranges if r.range_m > 0]
    if LevelPlanes(THIN).of(tuple(used)) is not None:
        # anchors in a level plane: above and below it fit exact ranges equally, and the height
        # prior picks the side; the fix reproduces every range, wherever the prior put it
        assert ls.counters["z_prior"] == 1
        for r in given.ranges:
            a = r.position
            assert math.dist((a.x, a.y, a.z), (p.x, p.y, p.z)) == pytest.approx(r.range_m, abs=0.02)
    else:
        # a mirror image through the anchors' best plane fits exact ranges equally well only when
        # they are (nearly) coplanar, which the refusal catches; otherwise the fix is the point
        assert (p.x, p.y, p.z) == pytest.approx((x, y, z), abs=1e-3)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.tuples(coords, coords, st.floats(0.5, 4)), min_size=0, max_size=8), coords, coords
)
def test_property_collinear_or_too_few_never_raise(
    anchors: list[tuple[float, float, float]], x: float, y: float
) -> None:
    line = [(a[0], 2.0 * a[0] + 1.0, a[2]) for a in anchors]  # all on y = 2x + 1
    for dims in ("2", "3"):
        ls = LeastSquares.from_config(config(f"estimators.least_squares.dimensions={dims}"))
        assert ls.update(frame(x, y, line)) == []
        assert sum(ls.rejected.values()) == 1


@pytest.mark.parametrize("least_squares_on", [True, False])
def test_moving_average_of_the_last_ten_fixes(least_squares_on: bool) -> None:
    cfg = config(f"estimators.least_squares.enabled={str(least_squares_on).lower()}")
    ma = LeastSquaresMovingAverage.from_config(cfg)
    ls = LeastSquares.from_config(cfg)
    assert [t.name for t in ma.inputs] == (
        ["/estimate/least_squares"] if least_squares_on else ["/uwb"]
    )

    def feed(f: UwbFrame) -> list[Estimate]:
        # with least_squares running, its estimates are the input; otherwise the frames are
        return (
            [out for e in ls.update(f) for out in ma.update(e)]
            if least_squares_on
            else ma.update(f)
        )

    outs = [feed(frame(-float(i), -1.0, stamp=i))[0] for i in range(15)]
    assert outs[0].position.x == pytest.approx(0.0, abs=1e-6)
    assert outs[4].position.x == pytest.approx(-2.0, abs=1e-6)  # mean of 0..-4
    assert outs[14].position.x == pytest.approx(-9.5, abs=1e-6)  # mean of -5..-14
    assert outs[14].stamp_ns == 14
    assert {o.estimator for o in outs} == {"least_squares_ma"}
    other = feed(frame(-3.0, -3.0, tag="other"))[0]
    assert other.position.x == pytest.approx(-3.0, abs=1e-6)
    assert ma.update(imu(1, 0.0)) == []


def test_the_moving_average_window_is_in_seconds_too() -> None:
    """At 2 Hz, ten fixes are five seconds of lag; the 1 s window keeps two."""
    ma = LeastSquaresMovingAverage.from_config(config())
    ls = LeastSquares.from_config(config())
    outs = []
    for i in range(12):  # a tag stepping 1 m every 0.5 s
        [fix] = ls.update(frame(-float(i), -1.0, stamp=i * 500 * MS))
        outs.extend(ma.update(fix))
    assert outs[11].position.x == pytest.approx(-10.5, abs=1e-6)  # mean of -10 and -11
    ten_hz = LeastSquaresMovingAverage.from_config(config())
    for i in range(30):
        [fix] = ls.update(frame(-float(i), -1.0, tag="fast", stamp=i * 100 * MS))
        [last] = ten_hz.update(fix)
    assert last.position.x == pytest.approx(-24.5, abs=1e-6)  # the last ten, as the original


# -- dead reckoning ---------------------------------------------------------------------------

MS = 1_000_000


def test_dead_reckoning_runs_at_constant_speed_along_the_heading() -> None:
    dr = DeadReckoning.from_config(
        config(
            "estimators.dead_reckoning.speed_m_s=0.5",
            "estimators.dead_reckoning.start=[1, 2]",
            "estimators.heading_offset_deg=90",
        )
    )
    published = []
    for k in range(101):  # 2 s at 50 Hz, heading 0 + 90° offset: north
        published += dr.update(imu(k * 20 * MS, 0.0))
    assert [e.stamp_ns for e in published] == [k * 100 * MS for k in range(21)]  # 10 Hz
    last = published[-1]
    assert (last.position.x, last.position.y) == pytest.approx((1.0, 3.0), abs=1e-9)
    assert last.yaw_rad == pytest.approx(math.pi / 2)
    # another tag starts from the start, unaffected
    assert dr.update(imu(2000 * MS, 0.0, tag="b"))[0].position == Point(1.0, 2.0, HEIGHT)
    # a sample from the recent past is dropped and counted
    assert dr.update(imu(1500 * MS, 0.0)) == []
    assert dr.rejected == {"out_of_order": 1}
    # a clock stepped back further: it goes on from where it is, on the new timeline
    assert dr.update(imu(10 * MS, 0.0))[0].position.y == pytest.approx(3.0)
    assert dr.rejected == {"out_of_order": 1, "time_went_back": 1}
    # a gap longer than estimators.max_gap_s is not integrated across
    [after_gap] = dr.update(imu(60_000 * MS, 0.0))
    assert after_gap.position.y == pytest.approx(3.0)
    assert dr.rejected["time_gap"] == 1


def test_dead_reckoning_sp_resets_at_its_control_point() -> None:
    cfg = config(
        "estimators.dead_reckoning_sp.speed_m_s=1.0",
        "estimators.dead_reckoning_sp.start=[0, 0]",
        "estimators.dead_reckoning_sp.reset_point='P2'",
    )
    sp = DeadReckoningSp.from_config(cfg)
    for k in range(50):
        sp.update(imu(k * 20 * MS, 0.0))
    sp.update(SyncPoint(990 * MS, "t", 0, "P1", None))  # not the reset point
    sp.update(SyncPoint(995 * MS, "t", 1, "P2", 3.0))
    out = sp.update(imu(1000 * MS, 0.0))
    assert sp.resets == 1
    assert (out[0].position.x, out[0].position.y) == pytest.approx((-10.0 + 0.02, -10.0))
    custom = DeadReckoningSp.from_config(
        config(
            "estimators.dead_reckoning_sp.reset_point='P2'",
            "estimators.dead_reckoning_sp.reset_position=[5, 5]",
        ).simulated()
    )
    custom.update(SyncPoint(1, "t", 1, "P2", None))
    assert custom.update(imu(2, 0.0))[0].position == Point(5.0, 5.0, HEIGHT)


def test_dead_reckoning_acc_integrates_twice() -> None:
    acc = DeadReckoningAcc.from_config(config("estimators.dead_reckoning_acc.start=[0, 0]"))
    out = []
    for k in range(101):
        out += acc.update(imu(k * 20 * MS, 90.0, forward=0.5))  # 0.5 m/s² northwards for 2 s
    p = out[-1].position
    assert (p.x, p.y) == pytest.approx((0.0, 0.5 * 0.5 * 2.0**2), abs=1e-9)


def test_unknown_reset_point_is_a_config_error() -> None:
    with pytest.raises(ValueError, match="no control point named 'Z'"):
        config("estimators.dead_reckoning_sp.reset_point='Z'")


# -- ekf --------------------------------------------------------------------------------------


def drive(
    ekf: Ekf, seconds: float, *, errors: dict[int, float] | None = None
) -> list[tuple[float, float, float, float]]:
    """A tag going east at 0.5 m/s along y = -5, IMU at 50 Hz, UWB at 10 Hz; (t, error, x, y)."""
    out = []
    for k in range(int(seconds * 50) + 1):
        t = k * 20 * MS
        x = -10.0 + 0.5 * t / 1e9
        ekf.update(imu(t, 0.0))
        if k % 5 == 0:
            for e in ekf.update(frame(x, -5.0, stamp=t, errors=errors)):
                out.append(
                    (
                        t / 1e9,
                        math.hypot(e.position.x - x, e.position.y + 5.0),
                        e.position.x,
                        e.position.y,
                    )
                )
    return out


def test_ekf_converges_on_clean_data_and_publishes_its_covariance() -> None:
    ekf = Ekf.from_config(config("estimators.range_std_m=0.05"))
    track = drive(ekf, 20)
    assert len(track) == 201  # 20 s of 10 Hz frames
    assert max(error for t, error, _, _ in track if t > 5) < 0.02
    [estimate] = ekf.update(frame(0.0, -5.0, stamp=21_000 * MS))
    cov = estimate.covariance
    assert cov is not None and 0 < cov[0] < 0.05**2 and cov[0] * cov[4] > cov[1] ** 2
    assert estimate.yaw_rad == pytest.approx(0.0, abs=0.05)


def test_ekf_gates_an_nlos_anchor_and_counts_it() -> None:
    ekf = Ekf.from_config(config(*DD, "estimators.range_std_m=0.05"))
    drive(ekf, 5)
    start = 5.0  # keep going from 5 s on, with one anchor's ranges 2 m long
    out = []
    for k in range(1, 251):
        t = int((start + k * 0.02) * 1e9)
        x = -10.0 + 0.5 * t / 1e9
        ekf.update(imu(t, 0.0))
        if k % 5 == 0:
            for e in ekf.update(frame(x, -5.0, stamp=t, errors={3: 2.0})):
                out.append(math.hypot(e.position.x - x, e.position.y + 5.0))
    assert ekf.rejected["gated"] >= 40
    assert max(out) < 0.1


def test_ekf_drops_measurements_from_its_past() -> None:
    ekf = Ekf.from_config(config(*DD))
    ekf.update(frame(0.0, -5.0, stamp=1_000 * MS))
    assert ekf.update(frame(0.0, -5.0, stamp=500 * MS)) == []
    ekf.update(imu(900 * MS, 0.0))
    assert ekf.rejected["out_of_order"] == 2


def test_ekf_restarts_after_frames_in_a_row_that_contradict_it() -> None:
    """Carried 6 m away unseen (a kidnapped tag): the gate rejects every range of the new place;
    after ``restart_after_bad_frames`` such frames the filter restarts from that frame's fix."""
    ekf = Ekf.from_config(
        config(*DD, "estimators.range_std_m=0.05", "estimators.ekf.restart_after_bad_frames=3")
    )
    drive(ekf, 5)  # ends near (-7.5, -5)
    assert ekf.rejected["filter_restarted"] == 0
    out = []
    for k in range(1, 6):
        t = (5_000 + k * 100) * MS
        out.append(ekf.update(frame(-7.5, -11.0, stamp=t))[0])
    assert ekf.rejected["filter_restarted"] == 1
    assert ekf.rejected["gated"] >= 2 * 5  # two frames of five ranges, all refused
    # the two contradicting frames before the restart leave the filter where it was...
    assert all(math.hypot(e.position.x + 7.5, e.position.y + 5.0) < 0.1 for e in out[:2])
    # ...the third restarts it on the new place, which later frames confirm
    assert all(math.hypot(e.position.x + 7.5, e.position.y + 11.0) < 0.01 for e in out[2:])


def test_ekf_restarts_when_its_position_variance_passes_the_limit() -> None:
    """A frame after a long silence with no range to correct it: the prediction's variance is
    past the limit, so the filter is dropped and restarts at the next fix, never publishing a
    position it no longer knows."""
    ekf = Ekf.from_config(config(*DD, "estimators.range_std_m=0.05", "estimators.max_gap_s=10000"))
    drive(ekf, 2)
    empty = UwbFrame(1_000_000 * MS, "t", ())  # 1,000 s later, no anchor heard
    assert ekf.update(empty) == []
    assert ekf.rejected["filter_restarted"] == 1
    assert ekf.rejected["waiting_for_first_fix"] == 1  # the empty frame gives no new start
    [estimate] = ekf.update(frame(3.0, -4.0, stamp=1_000_100 * MS))
    assert (estimate.position.x, estimate.position.y) == pytest.approx((3.0, -4.0), abs=1e-6)
    assert estimate.covariance is not None and estimate.covariance[0] < 0.05**2
    assert ekf.rejected["filter_restarted"] == 1


def sideways(ekf: Ekf, seconds: float, seed: int = 3) -> list[float]:
    """A tag carried sideways along y = -5 + 0.5 t while the compass says it faces +x; errors."""
    import random  # noqa: PLC0415

    rng = random.Random(seed)
    out = []
    for k in range(int(seconds * 50) + 1):
        t = k * 20 * MS
        y = -8.0 + 0.5 * t / 1e9
        ekf.update(imu(t, 0.0))
        if k % 5 == 0:
            noise = {i: rng.gauss(0.0, 0.05) for i in range(5)}
            for e in ekf.update(frame(-6.0, y, stamp=t, errors=noise)):
                out.append(math.hypot(e.position.x + 6.0, e.position.y - y))
    return out


def test_the_holonomic_model_follows_a_tag_moving_sideways() -> None:
    """The differential-drive model takes the compass heading as the direction of travel: a tag
    carried sideways drags it off; the holonomic model does not care where the tag faces."""
    base = ("estimators.range_std_m=0.05",)
    drive = sideways(Ekf.from_config(config(*base)), 20)
    holonomic = sideways(
        Ekf.from_config(config(*base, "estimators.ekf.motion_model='holonomic'")), 20
    )
    ls = LeastSquares.from_config(config(*base))
    import random  # noqa: PLC0415

    rng = random.Random(3)
    ls_errors = []
    for k in range(0, 1001, 5):
        t = k * 20 * MS
        y = -8.0 + 0.5 * t / 1e9
        noise = {i: rng.gauss(0.0, 0.05) for i in range(5)}
        [e] = ls.update(frame(-6.0, y, stamp=t, errors=noise))
        ls_errors.append(math.hypot(e.position.x + 6.0, e.position.y - y))

    def rms(values: list[float]) -> float:
        return math.sqrt(sum(v * v for v in values) / len(values))

    settled = slice(20, None)  # after 2 s
    assert rms(holonomic[settled]) < 0.8 * rms(ls_errors[settled])
    assert rms(holonomic[settled]) < rms(drive[settled])


def test_huber_down_weights_a_biased_range_instead_of_dropping_it() -> None:
    robust = Ekf.from_config(
        config(
            "estimators.range_std_m=0.05",
            "estimators.ekf.motion_model='holonomic'",
            "estimators.ekf.learn_noise=false",
            "estimators.ekf.robust='huber'",
            "estimators.ekf.gate_sigma=10",
        )
    )
    plain = Ekf.from_config(
        config(
            "estimators.range_std_m=0.05",
            "estimators.ekf.motion_model='holonomic'",
            "estimators.ekf.learn_noise=false",
            "estimators.ekf.gate_sigma=10",
        )
    )
    for ekf in (robust, plain):
        for k in range(20):
            ekf.update(frame(-4.0, -5.0, stamp=k * 100 * MS))
    biased = frame(-4.0, -5.0, stamp=2_000 * MS, errors={2: 0.4})  # 8 sigmas long
    [r] = robust.update(biased)
    [p] = plain.update(biased)
    assert robust.rejected["downweighted"] == 1 and robust.rejected["gated"] == 0
    assert plain.rejected["downweighted"] == 0
    pulled_robust = math.hypot(r.position.x + 4.0, r.position.y + 5.0)
    pulled_plain = math.hypot(p.position.x + 4.0, p.position.y + 5.0)
    assert 0 < pulled_robust < 0.5 * pulled_plain  # it still counts, a good deal less


def test_ekf_keeps_tags_apart() -> None:
    ekf = Ekf.from_config(config("estimators.range_std_m=0.05"))
    a = ekf.update(frame(-3.0, -3.0, tag="a"))[0]
    b = ekf.update(frame(-9.0, -9.0, tag="b"))[0]
    assert (a.position.x, b.position.x) == pytest.approx((-3.0, -9.0), abs=1e-4)


# -- the Cramér–Rao bound ---------------------------------------------------------------------


def test_crlb_of_four_anchors_around_the_tag_is_sigma() -> None:
    # anchors at the tag's height, one on each side: J = 2/σ² I, so sqrt(trace(J⁻¹)) = σ
    anchors = [(5.0, 0.0, HEIGHT), (-5.0, 0.0, HEIGHT), (0.0, 5.0, HEIGHT), (0.0, -5.0, HEIGHT)]
    frames = {"t": [frame(0.0, 0.0, anchors, stamp=0)]}
    truth = {"t": [GroundTruth(0, "t", 0.0, 0.0, 0.0), GroundTruth(5, "t", 0.0, 0.0, 0.0)]}
    assert crlb_rmse(truth, frames, lambda _: 0.3, HEIGHT) == pytest.approx(0.3)
    assert crlb_rmse(truth, {"t": [frame(0.0, 0.0, anchors[:2])]}, lambda _: 0.3, HEIGHT) is None


# -- the whole set, as the issue measures it --------------------------------------------------


@pytest.fixture(scope="module")
def square_eval(tmp_path_factory: pytest.TempPathFactory) -> dict:  # type: ignore[type-arg]
    path = tmp_path_factory.mktemp("est") / "square.mcap"
    assert (
        main(
            [
                "run",
                "--mode",
                "sim",
                "--speed",
                "max",
                "--seed",
                "1",
                "--record",
                str(path),
                "--no-progress",
            ]
        )
        == 0
    )
    return _eval(path)


def _eval(path: Path) -> dict:  # type: ignore[type-arg]
    import contextlib  # noqa: PLC0415
    import io  # noqa: PLC0415

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["eval", str(path), "--json"]) == 0
    result: dict = json.loads(out.getvalue())  # type: ignore[type-arg]
    return result


def test_every_estimator_reports_on_the_square(square_eval: dict) -> None:  # type: ignore[type-arg]
    assert set(square_eval["estimators"]) == set(ESTIMATORS) - {"rigid_body"}  # no body
    assert square_eval["crlb_rmse_m"] == pytest.approx(0.48, abs=0.05)


def test_least_squares_is_at_the_cramer_rao_bound(square_eval: dict) -> None:  # type: ignore[type-arg]
    ls = square_eval["estimators"]["least_squares"]["rmse_m"]
    assert ls <= 1.10 * square_eval["crlb_rmse_m"]


def test_ekf_beats_the_per_epoch_bound_and_the_moving_average(square_eval: dict) -> None:  # type: ignore[type-arg]
    stats = square_eval["estimators"]
    assert stats["ekf"]["rmse_m"] <= 0.5 * square_eval["crlb_rmse_m"]
    assert stats["ekf"]["rmse_m"] <= 0.7 * stats["least_squares_ma"]["rmse_m"]


def test_ekf_rides_out_nlos(tmp_path: Path) -> None:
    path = tmp_path / "nlos.mcap"
    argv = [
        *("run", "--mode", "sim", "--speed", "max", "--seed", "2", "--no-progress"),
        *("--record", str(path), "--set", "sim.uwb.nlos.delay_m=1.0"),
        *("--set", "sim.obstacles=[{name='metal cabinet', points=[[1.0, -9.0], [1.0, -3.0]]}]"),
        *only_estimators("ekf", "least_squares"),  # the two it compares
    ]
    assert main(argv) == 0
    stats = _eval(path)["estimators"]
    assert stats["ekf"]["rmse_m"] <= 0.6 * stats["least_squares"]["rmse_m"]


def test_the_differential_drive_ekf_can_down_weight_instead_of_gating() -> None:
    """Huber in the AlphaBot2 model too: a biased range is used with less weight, not dropped."""
    plain = Ekf.from_config(config(*DD, "estimators.range_std_m=0.05"))
    robust = Ekf.from_config(
        config(*DD, "estimators.range_std_m=0.05", "estimators.ekf.robust='huber'")
    )
    for ekf in (plain, robust):
        drive(ekf, 2)
    biased = frame(-8.95, -5.0, stamp=2_100 * MS, errors={1: 0.12})  # about 2.4 sigma off
    plain.update(biased)
    robust.update(biased)
    assert robust.rejected["downweighted"] >= 1 and "downweighted" not in plain.rejected
    assert robust.rejected["gated"] == plain.rejected["gated"]
