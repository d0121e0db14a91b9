"""README matches the program: every flag of every command is in its synopsis, and the config
table names every key of the config model with its default."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from augbot.cli import COMMANDS, build_parser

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
    parser = build_parser()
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


def test_the_config_table_is_the_one_the_config_model_makes() -> None:
    """Regenerate it with `python -m augbot.config_docs README.md` after changing config.py."""
    from augbot.config_docs import rewrite  # noqa: PLC0415

    assert rewrite(README) == README


def test_every_config_key_has_a_default_and_a_meaning_in_the_table() -> None:
    from augbot.config_docs import rows  # noqa: PLC0415

    missing = [row.key for row in rows() if not row.meaning]
    assert not missing, f"give these keys a #: comment in augbot/config.py: {missing}"
    keys = [row.key for row in rows()]
    assert "mqtt.flush_interval_s" in keys and "estimators.ekf_smoothed.lag_s" in keys
    assert len(keys) == len(set(keys)) > 150
    assert "| `estimators.range_bias_m` | `none` |" in README  # not `{ A0 = 0.12 }`
