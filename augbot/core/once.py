"""Things said once per process: a decision or a default that every estimator, run or pool
would otherwise repeat."""

from __future__ import annotations

import logging

_said: set[str] = set()


def info_once(log: logging.Logger, message: str) -> bool:
    """``message`` at INFO on ``log`` the first time this process says it; whether it was said
    now."""
    if message in _said:
        return False
    _said.add(message)
    log.info("%s", message)
    return True
