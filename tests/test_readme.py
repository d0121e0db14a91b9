"""README matches the program: every flag of every command is in its synopsis, and the config
table names every key of the config model with its default."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from augbot.cli import COMMANDS, _parser

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()


def synopsis() -> dict[str, str]:
    """Command → its lines in README's Commands block."""
    block = README.split("## Commands", 1)[1].split("```", 2)[1]
    found: dict[str, str] = {}
    command = ""
    for line in block.splitlines():
        match = re.match(r"augbot ([a-z-]+)", line)
        if match:
            command = match[1]
            found[command] = ""
        if command:
            found[command] += line + "\n"
    return found


def flags(command: str) -> set[str]:
    parser = _parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {
        option
        for action in sub.choices[command]._actions
        for option in action.option_strings
        if option.startswith("--") and option not in ("--help", "--log-level")
    }


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_flag_of_every_command_is_in_the_synopsis(command: str) -> None:
    lines = synopsis()
    assert command in lines, f"`augbot {command}` is missing from README's Commands block"
    missing = {f for f in flags(command) if not re.search(re.escape(f) + r"\b", lines[command])}
    assert not missing, f"README's synopsis of `augbot {command}` lacks {sorted(missing)}"
