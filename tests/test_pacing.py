"""Pacing by stamps with an injected clock: no real waiting in the tests."""

from __future__ import annotations

import asyncio
import math

import pytest

from augbot.core.pacing import YIELD_EVERY, Pacer, parse_speed
from augbot.errors import ConfigError


class FakeTime:
    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.now

    async def sleep(self, delay: float) -> None:
        self.sleeps.append(delay)
        self.now += delay


@pytest.mark.parametrize(("speed", "expected"), [(1.0, [0.0, 1.0, 2.5]), (5.0, [0.0, 0.2, 0.5])])
def test_waits_until_each_stamp_is_due(speed: float, expected: list[float]) -> None:
    fake = FakeTime()
    pacer = Pacer(speed, clock=fake.clock, sleep=fake.sleep)

    async def scenario() -> list[float]:
        due = []
        for stamp in (10_000_000_000, 11_000_000_000, 12_500_000_000):
            await pacer.wait_until(stamp)
            due.append(fake.now - 100.0)
        return due

    assert asyncio.run(scenario()) == pytest.approx(expected)


def test_late_messages_are_not_delayed_further() -> None:
    fake = FakeTime()
    pacer = Pacer(1.0, clock=fake.clock, sleep=fake.sleep)

    async def scenario() -> None:
        await pacer.wait_until(0)
        fake.now += 3.0  # the consumer was slow
        await pacer.wait_until(1_000_000_000)

    asyncio.run(scenario())
    assert fake.sleeps == []


def test_max_speed_never_sleeps_but_yields_to_other_tasks() -> None:
    fake = FakeTime()
    pacer = Pacer(math.inf, clock=fake.clock, sleep=fake.sleep)

    async def scenario() -> None:
        for stamp in range(YIELD_EVERY * 3):
            await pacer.wait_until(stamp * 1_000_000_000)

    asyncio.run(scenario())
    assert fake.sleeps == [0, 0, 0]


def test_parse_speed() -> None:
    assert parse_speed("max") == math.inf
    assert parse_speed("2.5") == 2.5
    for bad in ("0", "-1", "fast", "nan", "inf"):
        with pytest.raises(ConfigError, match="--speed"):
            parse_speed(bad)
