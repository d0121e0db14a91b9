"""Device line codecs: pure functions from one device line to augbot records, no I/O.

The serial sources, the simulator (which produces its IMU through the micro:bit conversion) and
the importers all use these, so a line means the same thing wherever it comes from. A line that
is not a valid reading raises :class:`LineError` with the reason.
"""

from __future__ import annotations

from augbot.errors import AugbotError


class LineError(AugbotError, ValueError):
    """A line from a device is not a valid reading; the message says why."""
