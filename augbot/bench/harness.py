"""What every benchmark shares: quiet logs, medians, best-of runs."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Coroutine, Iterator
from typing import Any


def p50_us(samples: list[float]) -> float:
    """The median of ``samples`` (seconds), in microseconds."""
    samples.sort()
    return samples[len(samples) // 2] * 1e6


def p99(samples: list[float]) -> float:
    """The 99th percentile of ``samples``, in their own unit."""
    ordered = sorted(samples)
    return ordered[int(len(ordered) * 0.99) - 1]


def best_of(runs: int, bench: Callable[[], Coroutine[Any, Any, float]]) -> float:
    """The highest of ``runs`` runs of an async benchmark (this machine is shared and noisy)."""
    return max(asyncio.run(bench()) for _ in range(runs))


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """augbot's own INFO lines off while a benchmark runs."""
    logger = logging.getLogger("augbot")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)
