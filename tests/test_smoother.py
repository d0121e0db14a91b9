"""``ekf_smoothed``: the Rauch–Tung–Striebel smoother over the EKF, offline only."""

from __future__ import annotations

import contextlib
import io
import json
import math
import random
from pathlib import Path

import pytest

from augbot.cli import main
from augbot.config import load_config
from augbot.estimators import enabled_estimators
from augbot.estimators.ekf import Ekf
from augbot.estimators.filter_bank import packed, packed_matrix
from augbot.estimators.smoother import EkfSmoothed
from augbot.messages import Estimate
from tests.conftest import CONFIGS
from tests.test_estimators import ANCHORS_2D, frame

MS = 1_000_000


def walk(seed: int, *, restart_at: int | None = None) -> list:  # type: ignore[type-arg]
    """A tag walking a slow arc at 10 Hz, ranges with 0.3 m noise; optionally one frame far off."""
    rng = random.Random(seed)
    frames = []
    for k in range(300):
        t = k / 10
        x, y = -5 + 3 * math.cos(0.1 * t), -5 + 3 * math.sin(0.1 * t)
        errors = {i: rng.gauss(0, 0.3) for i in range(len(ANCHORS_2D))}
        if restart_at is not None and restart_at <= k < restart_at + 3:
            errors = dict.fromkeys(range(len(ANCHORS_2D)), 8.0)  # lost: the filter restarts
        frames.append((frame(x, y, stamp=k * 100 * MS, errors=errors), (x, y)))
    return frames


def holonomic():  # type: ignore[no-untyped-def]
    return load_config(
        None,
        ["tag.height_m=0.15", "estimators.range_std_m=0.3",
         "estimators.ekf.motion_model='holonomic'", "estimators.ekf.accel_noise=0.2"],
    )  # fmt: skip


def rmse(estimates: list[Estimate], truth: dict[int, tuple[float, float]]) -> float:
    errors = [math.dist((e.position.x, e.position.y), truth[e.stamp_ns]) ** 2 for e in estimates]
    return math.sqrt(sum(errors) / len(errors))


def test_smoothing_beats_filtering_and_ends_where_the_filter_ends() -> None:
    config = holonomic()
    forward, smoother = Ekf.from_config(config), EkfSmoothed.from_config(config)
    frames = walk(1)
    truth = {f.stamp_ns: xy for f, xy in frames}
    filtered = [e for f, _ in frames for e in forward.update(f)]
    early = [e for f, _ in frames for e in smoother.update(f)]
    # published 10 s behind its input: the first 20 s by now, the rest when the input ends
    assert early and max(e.stamp_ns for e in early) <= frames[-1][0].stamp_ns - 10 * 10**9
    smoothed = early + smoother.finish()
    assert [e.stamp_ns for e in smoothed] == [e.stamp_ns for e in filtered]
    assert {e.estimator for e in smoothed} == {"ekf_smoothed"}
    assert rmse(smoothed, truth) < 0.8 * rmse(filtered, truth)
    # at the last step there is nothing after it: the smoothed estimate is the filtered one
    assert smoothed[-1].position.x == pytest.approx(filtered[-1].position.x, abs=1e-9)
    assert smoothed[-1].covariance == pytest.approx(filtered[-1].covariance, abs=1e-12)
    # and everywhere else it is more certain
    assert smoothed[100].covariance[0] < filtered[100].covariance[0]
    assert smoother.finish() == []  # the traces went with the first call


def test_a_restarted_filter_is_smoothed_on_its_own() -> None:
    config = holonomic()
    forward, smoother = Ekf.from_config(config), EkfSmoothed.from_config(config)
    frames = walk(2, restart_at=150)
    filtered = [e for f, _ in frames for e in forward.update(f)]
    smoothed = [e for f, _ in frames for e in smoother.update(f)]
    smoothed = sorted(smoothed + smoother.finish(), key=lambda e: e.stamp_ns)
    assert forward.rejected["filter_restarted"] >= 1
    assert len(smoother.bank.traces or {}) == 0
    assert [e.stamp_ns for e in smoothed] == [e.stamp_ns for e in filtered]
    truth = {f.stamp_ns: xy for f, xy in frames}
    late = [e for e in smoothed if e.stamp_ns >= 170 * 100 * MS]
    late_filtered = [e for e in filtered if e.stamp_ns >= 170 * 100 * MS]
    assert rmse(late, truth) < rmse(late_filtered, truth)


def test_the_smoother_runs_in_sim_and_replay_never_on_the_robot() -> None:
    config = load_config(CONFIGS / "sim.toml")
    assert "ekf_smoothed" in enabled_estimators(config, "sim")
    assert "ekf_smoothed" in enabled_estimators(config, "replay")
    assert "ekf_smoothed" not in enabled_estimators(config, "robot")
    off = load_config(CONFIGS / "sim.toml", ["estimators.ekf_smoothed.enabled=false"])
    assert "ekf_smoothed" not in enabled_estimators(off, "replay")


def test_on_the_simulated_square_the_smoother_halves_the_ekf_error(tmp_path: Path) -> None:
    path = tmp_path / "square.mcap"
    assert main(["run", "--mode", "sim", "--config", str(CONFIGS / "sim.toml"), "--seed", "1",
                 "--duration", "240", "--speed", "max", "--record", str(path),
                 "--no-progress"]) == 0  # fmt: skip
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["eval", str(path), "--json"]) == 0
    result = json.loads(out.getvalue())
    stats = result["estimators"]
    assert stats["ekf_smoothed"]["n"] == stats["ekf"]["n"] > 2000
    # the AlphaBot2 goes where its compass points: the compass stays trusted
    assert "compass_disagrees" not in result["refused"]["ekf"]
    assert stats["ekf_smoothed"]["rmse_m"] <= 0.8 * stats["ekf"]["rmse_m"]


def test_a_fixed_lag_smoother_equals_the_whole_recording_one_and_holds_little(
    tmp_path: Path,
) -> None:
    """Before: the whole trace was kept to the end (about 1 GB for an hour's replay)."""
    path = tmp_path / "square.mcap"
    assert main(["run", "--mode", "sim", "--config", str(CONFIGS / "sim.toml"), "--seed", "2",
                 "--duration", "120", "--speed", "max", "--record", str(path),
                 "--no-progress"]) == 0  # fmt: skip
    from augbot.recording import RecordingReader  # noqa: PLC0415

    inputs = [i.message for i in RecordingReader(path).messages() if i.topic in ("/uwb", "/imu")]
    config = load_config(CONFIGS / "sim.toml")
    whole = EkfSmoothed.from_config(
        load_config(CONFIGS / "sim.toml", ["estimators.ekf_smoothed.lag_s=100000"])
    )
    lagged = EkfSmoothed.from_config(config)
    early: list[Estimate] = []
    longest = 0
    for message in inputs:
        assert whole.update(message) == []
        early += lagged.update(message)
        held = max(  # each model's filters (auto: two of them) hold their own
            sum(len(t) for ts in (smoother.bank.traces or {}).values() for t in ts)
            for smoother in lagged.smoothers.values()
        )
        longest = max(longest, held)
    everything = whole.finish()
    lagged_all = early + lagged.finish()
    assert len(early) > 0.7 * len(lagged_all)  # published as it goes, 10 s behind
    assert [e.stamp_ns for e in sorted(lagged_all, key=lambda e: e.stamp_ns)] == [
        e.stamp_ns for e in everything
    ]
    by_stamp = {e.stamp_ns: e for e in everything}
    start = everything[0].stamp_ns
    apart = [
        (math.hypot(e.position.x - by_stamp[e.stamp_ns].position.x,
                    e.position.y - by_stamp[e.stamp_ns].position.y), e.stamp_ns - start)
        for e in lagged_all
    ]  # fmt: skip
    # the differential-drive filter's states that barely drift (the ranges' common offset, the
    # compass's own) are what input past the lag still tells of: measured 1.2 cm apart once the
    # compass's offset is learnt, 3.1 cm in the first 40 s (0.95 cm before both were states)
    assert max(d for d, t in apart if t > 40e9) < 0.015
    assert max(d for d, _ in apart) < 0.04
    assert longest <= 2 * 10 * 60 + 60  # 2 lags of 50 Hz IMU + 10 Hz UWB steps, and a margin


def test_a_trace_that_cannot_be_smoothed_is_counted_not_dropped_quietly() -> None:
    config = holonomic()
    smoother = EkfSmoothed.from_config(config)
    frames = walk(4)[:50]  # 5 s: all still held at the end
    for f, _ in frames:
        assert smoother.update(f) == []
    (trace,) = (smoother.bank.traces or {})["t"]
    # singular (all zeros, as packed doubles): no gain to compute
    trace[10].predicted_cov = bytes(len(trace[10].predicted_cov))
    assert smoother.finish() == []
    assert smoother.rejected["unsmoothed"] == 50  # every forward estimate, said


def test_each_gain_is_computed_once_and_kept_gains_smooth_to_the_same_bits(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A step the fixed-lag smoother holds is in two passes; its gain needs no smoothed value,
    so it is computed in the first and kept (before: inverted and multiplied in both)."""
    import numpy as np  # noqa: PLC0415

    config = holonomic()
    smoother = EkfSmoothed.from_config(config)
    frames = walk(5)[:150]  # 15 s: under two lags, all still held
    for f, _ in frames[:100]:
        assert smoother.update(f) == []
    (part,) = smoother.smoothers.values()
    (trace,) = (part.bank.traces or {})["t"]

    def as_a_flush_has_it() -> None:  # the step being filtered: its values so far
        live = part.bank.current("t")
        assert live is not None
        trace[-1].state, trace[-1].cov = packed(live.state), packed_matrix(live.cov)

    as_a_flush_has_it()
    inverted: list[int] = []
    inverse = np.linalg.inv

    def counted(a: np.ndarray) -> np.ndarray:
        inverted.append(len(a))
        return inverse(a)

    monkeypatch.setattr(np.linalg, "inv", counted)
    first = part._smoothed(list(trace))
    assert inverted == [len(trace) - 1]
    assert all(s.gain is not None for s in trace[:-1]) and trace[-1].gain is None
    again = part._smoothed(list(trace))
    assert inverted == [len(trace) - 1]  # nothing inverted anew
    for s in trace:
        s.gain = None
    assert part._smoothed(list(trace)) == again == first  # the same estimates, exactly

    held = len(trace)
    trace[-1].state = trace[-1].cov = None
    for f, _ in frames[100:]:
        assert smoother.update(f) == []
    as_a_flush_has_it()
    later = part._smoothed(list(trace))
    assert inverted[-1] == len(trace) - held  # only the steps traced since
    for s in trace:
        s.gain = None
    assert part._smoothed(list(trace)) == later
