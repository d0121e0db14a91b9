"""What ships for the robot: the systemd unit, the udev rules, the micro:bit program."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from augbot.cli import expand_time, main
from augbot.config import load_config
from augbot.sources.microbit import parse_line
from tests.conftest import CONFIGS, REPO


def unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read_string((CONFIGS / "systemd" / "augbot.service").read_text())
    return parser


def test_the_service_runs_unprivileged_hardened_and_restarts() -> None:
    service = unit()["Service"]
    assert service["User"] == "augbot"
    assert set(service["SupplementaryGroups"].split()) == {"dialout", "gpio"}
    assert service["Restart"] == "on-failure"
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert service[key] == "true"
    assert service["ProtectSystem"] == "strict"
    assert service["ReadWritePaths"] == "/var/lib/augbot/recordings"
    assert service["KillSignal"] == "SIGTERM"
    command = service["ExecStart"].replace("\\\n", " ")
    assert "run --mode robot" in command
    assert "--record /var/lib/augbot/recordings/" in command
    assert unit()["Install"]["WantedBy"] == "multi-user.target"


def test_the_unit_waits_for_the_clock() -> None:
    """Live stamps anchor to the system clock: the service starts once it is synchronised."""
    unit_section = unit()["Unit"]
    assert "time-sync.target" in unit_section["After"]
    assert "time-sync.target" in unit_section["Wants"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_the_unit_is_rated_ok_by_systemd_analyze_security() -> None:
    """Before: 7.6 EXPOSED."""
    result = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes",
         str(CONFIGS / "systemd" / "augbot.service")],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    found = re.search(r"Overall exposure level for augbot.service: ([0-9.]+)", result.stdout)
    assert found is not None, result.stdout + result.stderr
    assert float(found.group(1)) <= 2.0


def test_the_service_config_layers_load() -> None:
    config = load_config([CONFIGS / "robot.toml", CONFIGS / "systemd" / "local.toml"])
    assert (config.uwb[0].port, config.imu.port) == ("/dev/augbot-uwb", "/dev/augbot-imu")
    assert config.drive.kp == 0.6


def test_udev_rules_name_both_devices() -> None:
    rules = [
        line for line in (CONFIGS / "udev" / "99-augbot.rules").read_text().splitlines()
        if line and not line.startswith("#")
    ]  # fmt: skip
    links = {}
    for rule in rules:
        vendor = re.search(r'ATTRS\{idVendor\}=="([0-9a-f]{4})"', rule)
        product = re.search(r'ATTRS\{idProduct\}=="([0-9a-f]{4})"', rule)
        link = re.search(r'SYMLINK\+="([a-z-]+)"', rule)
        assert vendor and product and link and 'SUBSYSTEM=="tty"' in rule
        links[link.group(1)] = (vendor.group(1), product.group(1))
    assert links == {"augbot-uwb": ("1366", "0105"), "augbot-imu": ("0d28", "0204")}


def test_the_microbit_program_prints_what_the_source_parses() -> None:
    program = (REPO / "firmware" / "microbit_imu.py").read_text()
    template = re.search(r"^LINE = '(.+)'$", program, re.MULTILINE)
    assert template
    line = template.group(1) % (271, -12, 4, 1021, 81234)
    reading = parse_line(line)
    assert (reading.heading_deg, reading.accel_z_mg, reading.timestamp_ms) == (271.0, 1021.0, 81234)
    assert "compass.calibrate()" in program
    assert "PERIOD_MS = 20" in program


def test_time_in_a_recording_name(tmp_path: Path) -> None:
    expanded = expand_time(tmp_path / "robot-{time}.mcap")
    assert expanded is not None
    assert re.fullmatch(r"robot-\d{8}T\d{6}Z\.mcap", expanded.name)
    assert main(["run", "--mode", "sim", "--duration", "1", "--speed", "max", "--no-progress",
                 "--record", str(tmp_path / "sim-{time}.mcap")]) == 0  # fmt: skip
    assert len(list(tmp_path.glob("sim-*Z.mcap"))) == 1
