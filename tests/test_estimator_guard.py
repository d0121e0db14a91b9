"""An estimator that raises, or answers with NaN, costs its own state, never the process."""

from __future__ import annotations

import asyncio
import logging
import math
from collections import Counter
from typing import Any

import pytest

from augbot.core.bus import Bus, Overflow
from augbot.estimators import Common, Estimator
from augbot.messages import AnchorRange, Diagnostics, Estimate, Message, Point, UwbFrame
from augbot.runtime.adapters import run_estimator
from augbot.topics import DIAGNOSTICS, UWB, estimate_topic


class Fragile(Estimator):
    """Counts frames; raises on every 10th it has seen since it was built; NaN on every 7th."""

    name = "fragile"
    inputs = (UWB,)
    built = 0

    def __init__(self, settings: Any = None, common: Common | None = None) -> None:
        Fragile.built += 1
        self.seen = 0
        self.rejected: Counter[str] = Counter()

    def update(self, message: Message) -> list[Estimate]:
        assert isinstance(message, UwbFrame)
        self.seen += 1
        if self.seen % 10 == 0:
            raise OverflowError("math range error")
        x = math.nan if message.stamp_ns % 7 == 0 else float(self.seen)
        return [Estimate(message.stamp_ns, message.tag_id, self.name, Point(x, 0.0))]


def frame(stamp: int) -> UwbFrame:
    return UwbFrame(stamp, "t", (AnchorRange("A0", Point(0, 0, 2), 3.0),))


def test_a_raising_estimator_is_restarted_and_a_nan_never_published(
    caplog: pytest.LogCaptureFixture,
) -> None:
    Fragile.built = 0

    async def scenario() -> tuple[list[Estimate], list[Diagnostics]]:
        bus = Bus()
        source = bus.publisher(UWB, name="source")
        inputs = bus.subscribe(UWB.name, maxsize=64, policy=Overflow.BLOCK, name="fragile")
        out = bus.publisher(estimate_topic("fragile"), DIAGNOSTICS, name="fragile")
        seen = bus.subscribe("/estimate/fragile", DIAGNOSTICS.name, maxsize=1024,
                             policy=Overflow.BLOCK)  # fmt: skip
        bus.start()
        task = asyncio.create_task(run_estimator(Fragile(), inputs, out, Fragile))
        got: list[Any] = []

        async def collect() -> None:
            with seen:
                while batch := await seen.next_batch():
                    got.extend(m for _, m in batch)

        collector = asyncio.create_task(collect())
        with source:
            for k in range(1, 101):
                await source.publish(UWB, frame(k))
        await task
        await collector
        estimates = [m for m in got if isinstance(m, Estimate)]
        return estimates, [m for m in got if isinstance(m, Diagnostics)]

    with caplog.at_level(logging.ERROR):
        estimates, diagnostics = asyncio.run(scenario())
    # every 10th frame raised (and restarted it), every 7th answered NaN: the rest got through
    assert Fragile.built == 1 + 10  # frames 10, 20, ..., 100 raised
    nan_frames = {k for k in range(1, 101) if k % 7 == 0} - {70}  # frame 70 raised first
    assert all(math.isfinite(e.position.x) for e in estimates)
    assert len(estimates) == 100 - 10 - len(nan_frames)
    final = {c.name: c.value for c in diagnostics[-1].counters}
    assert final["restarted"] == 10
    assert final["non_finite_dropped"] == len(nan_frames)
    errors = [r for r in caplog.records if "raised OverflowError" in r.getMessage()]
    assert len(errors) == 10
    assert errors[0].exc_info is not None and errors[1].exc_info is None  # one traceback


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["estimators.least_squares.dimensions=3"],
        ["estimators.ekf.motion_model='holonomic'"],
        ["estimators.ekf.motion_model='holonomic'", "estimators.ekf.dimensions=3",
         "estimators.least_squares.dimensions=3"],
        ["estimators.least_squares.robust='huber'", "estimators.range_std_m=0.01"],
    ],
)  # fmt: skip
def test_any_plausible_input_never_raises_nor_gives_a_non_finite_estimate(
    overrides: list[str],
) -> None:
    """Frames the parsers let through (ranges up to 100 m, anchors within ±1000 m), wild ones
    included: every estimator answers with finite estimates or none."""
    import random  # noqa: PLC0415

    from augbot.config import load_config  # noqa: PLC0415
    from augbot.estimators import create_estimator, enabled_estimators  # noqa: PLC0415
    from augbot.messages import ImuSample, Quaternion, Vector3  # noqa: PLC0415

    config = load_config(None, overrides).simulated()
    names = enabled_estimators(config, "replay")
    estimators = [create_estimator(n, config) for n in names]
    rng = random.Random(5)
    stamp = 0
    for k in range(3000):
        stamp += rng.choice([0, 1, 10**6, 10**8, 10**9, 10**11])
        if k % 4 == 0:
            q = Quaternion(0.0, 0.0, rng.uniform(-1, 1), rng.uniform(-1, 1))
            a = Vector3(rng.uniform(-160, 160), rng.uniform(-160, 160), rng.uniform(-160, 160))
            message: Any = ImuSample(stamp, "t", q, Vector3(0, 0, 0), a)
        else:
            count = rng.randrange(0, 9)
            spread = rng.choice([1e-6, 0.01, 1.0, 10.0, 1000.0])
            ranges = tuple(
                AnchorRange(
                    f"A{rng.randrange(0, 4)}",
                    Point(rng.uniform(-spread, spread), rng.uniform(-spread, spread),
                          rng.uniform(-spread, spread)),
                    rng.choice([1e-9, 0.01, rng.uniform(0.01, 100.0), 100.0]),
                )
                for _ in range(count)
            )  # fmt: skip
            message = UwbFrame(stamp, "t", ranges)
        for estimator in estimators:
            for e in estimator.update(message):
                p = e.position
                assert math.isfinite(p.x + p.y + p.z), (estimator.name, e)
                assert e.covariance is None or all(map(math.isfinite, e.covariance))
    for estimator in estimators:
        for e in estimator.finish():
            assert math.isfinite(e.position.x + e.position.y + e.position.z)
