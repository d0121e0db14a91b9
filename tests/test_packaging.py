"""The set-up contract: README's two commands are the ones CI runs; packaging is complete."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib

from tests.conftest import REPO


def ci_commands() -> tuple[str, str]:
    text = (REPO / ".ci" / "run").read_text()
    install = re.search(r'^INSTALL="(.+)"$', text, re.MULTILINE)
    test = re.search(r'^TEST="(.+)"$', text, re.MULTILINE)
    assert install and test
    return install.group(1), test.group(1)


def test_readme_starts_with_the_commands_ci_runs() -> None:
    install, test = ci_commands()
    blocks = re.findall(r"```sh\n(.+?)\n```", (REPO / "README.md").read_text(), re.DOTALL)
    assert blocks[:2] == [install, test]


def test_ci_fails_when_no_tests_ran() -> None:
    text = (REPO / ".ci" / "run").read_text()
    assert '"$status" -eq 5' in text
    assert "set -euo pipefail" in text
    for tool in ("ruff check", "ruff format --check", "mypy"):
        assert tool in text


def test_pyproject_declares_the_command_and_extras() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["scripts"] == {"augbot": "augbot.cli:main"}
    assert project["requires-python"] == ">=3.11"
    dev = " ".join(project["optional-dependencies"]["dev"])
    for tool in ("pytest", "ruff", "mypy", "hypothesis"):
        assert tool in dev
    runtime = " ".join(project["dependencies"])
    for package in (
        "pyserial-asyncio",
        "numpy",
        "scipy",
        "aiomqtt",
        "pydantic",
        "mcap",
        "pymunk",
        "gpiozero",
    ):
        assert package in runtime
    assert (REPO / "augbot" / "py.typed").exists()


def test_dockerfile_runs_augbot_as_a_non_root_user() -> None:
    text = (REPO / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.1\d-slim", text, re.MULTILINE)
    assert re.search(r"^USER augbot$", text, re.MULTILINE)
    assert 'ENTRYPOINT ["augbot"]' in text


def test_sim_mode_does_not_import_hardware_libraries() -> None:
    code = (
        "import sys; from augbot.cli import main;"
        "main(['run','--mode','sim','--duration','1','--speed','max','--no-progress']);"
        "bad=[m for m in ('serial','serial_asyncio','gpiozero','aiomqtt') if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
