"""Shared fixtures: the leak check every test passes through, and small helpers."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from augbot import bus

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"


@pytest.fixture(autouse=True)
def _no_leaks() -> Iterator[None]:
    """After each test: no bus subscription left open, no stray thread left running."""
    threads_before = set(threading.enumerate())
    yield
    leaked = bus.open_subscriptions()
    for subscription in leaked:
        subscription.close()
    assert not leaked, f"subscriptions left open: {[s.name for s in leaked]}"
    stray = [
        t
        for t in threading.enumerate()
        if t not in threads_before and t.is_alive() and not t.daemon
    ]
    assert not stray, f"threads left running: {stray}"
