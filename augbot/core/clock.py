"""Live time you can trust: the wall clock read once, then the monotonic clock.

A live run stamps every measurement with :func:`now_ns`: the wall-clock time at the process's
first call (its anchor), plus the monotonic time elapsed since. An NTP step, a manual ``date`` or
a daylight change moves the wall clock, never these stamps: the estimators' time never runs
backwards or jumps by hours in a live run. The anchor is recorded in each recording's
``augbot.run`` metadata (``clock_wall_anchor_ns``), so its stamps can be related to wall time.
"""

from __future__ import annotations

import time

_anchor: tuple[int, int] | None = None


def anchor() -> tuple[int, int]:
    """(wall-clock ns, monotonic ns) at the process's first reading of live time."""
    global _anchor  # noqa: PLW0603 - one anchor per process, by design
    if _anchor is None:
        _anchor = (time.time_ns(), time.monotonic_ns())
    return _anchor


def now_ns() -> int:
    """The live stamp now: the anchored wall time plus the monotonic time since."""
    wall, mono = anchor()
    return wall + (time.monotonic_ns() - mono)
