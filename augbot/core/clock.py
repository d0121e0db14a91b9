"""Live time you can trust: the wall clock read once, then the monotonic clock.

A live run stamps every measurement with :func:`now_ns`: the wall-clock time at the process's
first call (its anchor), plus the monotonic time elapsed since. An NTP step, a manual ``date`` or
a daylight change moves the wall clock, never these stamps: the estimators' time never runs
backwards or jumps by hours in a live run. The anchor is recorded in each recording's
``augbot.run`` metadata (``clock_wall_anchor_ns``), so its stamps can be related to wall time.

A simulation or a replay has no live time: its time is its messages'. :class:`MessageClock` is
that time (the latest stamp its sources have published), and what arrives from outside during
such a run (an MQTT layout, a viewer's setting) is stamped with it, so every stamp of the run,
in its recording too, lies within the run's own span.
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


class MessageClock:
    """A simulation's or a replay's time: the newest stamp its sources have published (ns),
    ``start_ns`` before the first. Called like :func:`now_ns`."""

    __slots__ = ("latest_ns",)

    def __init__(self, start_ns: int = 0) -> None:
        self.latest_ns = start_ns

    def __call__(self) -> int:
        return self.latest_ns

    def saw(self, stamp_ns: int) -> None:
        """A source published a message stamped ``stamp_ns``."""
        self.latest_ns = max(self.latest_ns, stamp_ns)
