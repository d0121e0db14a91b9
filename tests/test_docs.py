"""The docs match the program: the reference pages are the ones the code generates, every flag of
every command and every config key is in them, README is short and every path the docs name
exists."""

from __future__ import annotations

import argparse
import re

import pytest

from augbot.cli import COMMANDS, build_parser
from augbot.cli.reference import PAGES
from tests.conftest import REPO

DOCS = REPO / "docs"
README = (REPO / "README.md").read_text(encoding="utf-8")


def page(name: str) -> str:
    return (DOCS / name).read_text(encoding="utf-8")


@pytest.mark.parametrize("name", sorted(PAGES))
def test_each_reference_page_is_the_one_the_code_makes(name: str) -> None:
    """Regenerate with `python -m augbot.cli.reference docs` after changing what it reads."""
    assert page(f"reference/{name}") == PAGES[name](), f"docs/reference/{name} is stale"


def flags(command: str) -> set[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {
        option
        for action in sub.choices[command]._actions
        for option in action.option_strings
        if option.startswith("--") and option != "--help"
    }


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_flag_of_every_command_is_in_the_commands_reference(command: str) -> None:
    text = page("reference/commands.md")
    assert f"## `augbot {command}`" in text
    section = text.split(f"## `augbot {command}`", 1)[1].split("\n## ", 1)[0]
    missing = {f for f in flags(command) if f"`{f}" not in section}
    assert not missing, f"the reference of `augbot {command}` lacks {sorted(missing)}"


def test_every_config_key_has_a_default_and_a_meaning_in_the_reference() -> None:
    from augbot.config_docs import rows  # noqa: PLC0415

    missing = [row.key for row in rows() if not row.meaning]
    assert not missing, f"give these keys a #: comment in augbot/config.py: {missing}"
    keys = [row.key for row in rows()]
    assert "mqtt.flush_interval_s" in keys and "estimators.ekf_smoothed.lag_s" in keys
    assert len(keys) == len(set(keys)) > 150
    text = page("reference/config.md")
    assert all(f"| `{key}` |" in text for key in keys)
    assert "| `estimators.range_bias_m` | `none` |" in text  # not `{ A0 = 0.12 }`


def test_every_message_and_topic_is_in_the_messages_reference() -> None:
    from augbot import topics  # noqa: PLC0415

    text = page("reference/messages.md")
    for topic in topics.FIXED_TOPICS:
        assert f"| `{topic.name}` | `{topic.kind.__name__}` |" in text
        assert f"### `{topic.kind.__name__}`" in text
    assert "| `pose_covariance` |" in text  # an optional field added later, listed too


def test_readme_is_short_and_points_into_the_docs() -> None:
    assert len(README.splitlines()) <= 200
    links = re.findall(r"\]\((docs/[^)#]+)", README)
    assert len(links) >= 15
    missing = [link for link in links if not (REPO / link).is_file()]
    assert not missing, missing


def test_every_docs_page_is_in_the_site_and_every_site_page_exists() -> None:
    nav = re.findall(r":\s*([\w/.-]+\.md)\s*$", (REPO / "mkdocs.yml").read_text(), re.MULTILINE)
    pages = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md"))
    assert sorted(nav) == pages


#: A path into the repository as the docs write it: `augbot/...`, `configs/...`, `tests/...`.
REPO_PATH = re.compile(r"`((?:augbot|configs|tests|firmware)/[\w./-]*\w)`")


def test_every_file_the_docs_name_exists() -> None:
    """The design page and the guides name files (`augbot/core/bus.py`, `configs/sim.toml`): a
    file moved or renamed fails here, not in a reader's checkout."""
    named: dict[str, str] = {}
    for path in [*DOCS.rglob("*.md"), REPO / "README.md"]:
        for found in REPO_PATH.findall(path.read_text(encoding="utf-8")):
            named.setdefault(found.split("::")[0], path.relative_to(REPO).as_posix())
    assert len(named) > 20
    missing = {name: where for name, where in named.items() if not (REPO / name).exists()}
    assert not missing, missing
