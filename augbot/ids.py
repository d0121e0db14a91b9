"""The one rule for ids (robot, tag, anchor, body, control point), wherever they come from.

An id is 1 to 64 characters, every one printable (:meth:`str.isprintable`: no control
character, no format character such as a bidirectional override or a zero-width space, no line
break), with no space at either end. Config files, ``--set``, MQTT layouts and the live view's
``set_anchors`` all hold ids to it, and a refusal names the offending character, so an id that
displays as one thing and is another cannot get in.
"""

from __future__ import annotations

import unicodedata
from typing import Final

MAX_ID: Final = 64


def id_problem(value: str) -> str | None:
    """What is wrong with ``value`` as an id, or None."""
    if not value:
        return "an id cannot be empty"
    if len(value) > MAX_ID:
        return f"an id is at most {MAX_ID} characters (this one has {len(value)})"
    for position, character in enumerate(value):
        if not character.isprintable():
            name = unicodedata.name(character, "unnamed")
            return (f"character U+{ord(character):04X} ({name}) at position {position} is not "
                    "printable")  # fmt: skip
    if value != value.strip():
        return "an id cannot start or end with a space"
    return None


def checked_id(value: str) -> str:
    """``value``, or ValueError saying what is wrong with it as an id (a pydantic validator)."""
    problem = id_problem(value)
    if problem is not None:
        raise ValueError(f"{value!r}: {problem}")
    return value
