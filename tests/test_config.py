"""Config: the shipped scenarios, overrides, and errors that name the file and the key."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from pydantic import ValidationError

from augbot.cli import main
from augbot.config import Config, config_keys, load_config, parse_override
from augbot.errors import ConfigError
from augbot.estimators import enabled_estimators
from tests.conftest import CONFIGS


def test_sim_toml_is_the_built_in_default_as_a_simulation_runs_it() -> None:
    assert load_config(CONFIGS / "sim.toml") == Config().simulated()


def test_dead_reckoning_runs_only_where_its_start_and_speed_are_configured() -> None:
    """Before, 0.7 m/s from (0, 0) ran everywhere: on the robot, on imported trolley data."""
    off = Config().estimators
    assert not off.dead_reckoning.active and not off.dead_reckoning_acc.active
    assert off.dead_reckoning.speed_m_s is None and off.dead_reckoning.start is None
    assert "dead_reckoning" not in enabled_estimators(Config())
    # the simulated square knows both, from its own section
    on = Config.model_validate({"sim": {"square": {"speed_m_s": 0.4, "start": [1, 2]}}})
    simulated = on.simulated().estimators
    assert simulated.dead_reckoning.speed_m_s == 0.4
    assert simulated.dead_reckoning_sp.start == (1.0, 2.0)
    assert simulated.dead_reckoning_acc.start == (1.0, 2.0) and simulated.dead_reckoning_acc.active
    # a line follower's speed nobody knows: off
    track = {"controller": "line_follow", "track": {"points": [[0, 0], [1, 0], [1, 1]]}}
    follower = Config.model_validate({"sim": track, "drive": {"loop_ms": 20}})
    assert not follower.simulated().estimators.dead_reckoning.active
    # configured by hand, on anywhere; disabled by hand, off even in the square
    given = {"estimators": {"dead_reckoning": {"speed_m_s": 0.15, "start": [0, -1.5]}}}
    assert Config.model_validate(given).estimators.dead_reckoning.active
    disabled = Config.model_validate({"estimators": {"dead_reckoning": {"enabled": False}}})
    assert not disabled.simulated().estimators.dead_reckoning.active
    with pytest.raises(ValidationError, match="enabled = true needs start and speed_m_s"):
        Config.model_validate({"estimators": {"dead_reckoning": {"enabled": True}}})


def test_sim_toml_has_the_originals_numbers() -> None:
    config = load_config(CONFIGS / "sim.toml")
    assert [a.position for a in config.anchors] == [
        (-1, 2, 2), (2, -6, 2), (-2, -12, 2), (-12, -12, 2), (-12, -2, 2),
    ]  # fmt: skip
    assert config.sim.controller == "square"
    assert config.sim.square.start == (0, 0)
    assert config.sim.square.path == [(0, -10), (-10, -10), (-10, 0), (0, 0)]
    assert (config.sim.square.speed_m_s, config.sim.laps) == (0.7, 5)
    assert (config.sim.uwb.rate_hz, config.sim.imu.rate_hz, config.sim.ground_truth_hz) == (
        10,
        50,
        50,
    )
    assert (config.sim.uwb.noise_mean, config.sim.uwb.noise_std) == (0.0, 0.5)
    assert config.sim.imu.heading_noise_std_deg == 4.0


def test_robot_toml_has_the_originals_set_up() -> None:
    config = load_config(CONFIGS / "robot.toml")
    assert (config.uwb[0].port, config.uwb[0].baud) == ("/dev/ttyACM1", 115200)
    assert (config.imu.port, config.imu.baud, config.imu.heading_offset_deg) == (
        "/dev/ttyACM0",
        115200,
        10.0,
    )
    assert (config.drive.kp, config.drive.ki, config.drive.kd, config.drive.max_power) == (
        0.6,
        0.00005,
        0.0,
        35.0,
    )
    assert config.drive.loop_ms == 10.0
    assert {c.name: c.position for c in config.control_points} == {
        "A": (0, -1.5), "B": (0, -3.5), "C": (-4, -3.25), "D": (-4, -1.75),
    }  # fmt: skip


def test_overrides_are_typed_like_toml() -> None:
    config = load_config(None, ["sim.uwb.noise_std=0", "tag.id=robot7", "sim.square.start=[1, 2]"])
    assert config.sim.uwb.noise_std == 0.0
    assert config.tag.id == "robot7"
    assert config.sim.square.start == (1.0, 2.0)
    assert parse_override('a.b = "x=y"') == (["a", "b"], "x=y")


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("sim.uwb.noise_sd=0", "unknown key 'sim.uwb.noise_sd'"),
        (
            "sim.uwb.noise_std=loud",
            "sim.uwb.noise_std: Input should be a valid number (got 'loud')",
        ),
        ("sim.laps=2.5", "sim.laps: Input should be a valid integer"),
        ("sim.uwb.noise_std=-1", "sim.uwb.noise_std: Input should be greater than or equal to 0"),
        ("sim.uwb.rate_hz=7", "sim.uwb.rate_hz=7 must divide sim.physics_hz=50"),
        ("sim.uwb.noise_std=nan", "not a finite number"),
        ("tag.id.x=1", "tag.id: Input should be a valid string"),
        ("nonsense", "expected section.key=value"),
    ],
)
def test_bad_overrides_name_the_key(override: str, expected: str) -> None:
    with pytest.raises(ConfigError) as error:
        load_config(None, [override])
    assert expected in str(error.value)


def test_bad_file_names_the_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[sim.uwb]\nnoise_std = "high"\n')
    with pytest.raises(
        ConfigError, match=r"bad\.toml: sim\.uwb\.noise_std: Input should be a valid number"
    ):
        load_config(path)
    path.write_text("[sim]\nlapz = 3\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: unknown key 'sim\.lapz'"):
        load_config(path)
    path.write_text("[sim\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: invalid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml")


def test_sim_room_toml_is_the_originals_room() -> None:
    config = load_config(CONFIGS / "sim_room.toml")
    assert config.sim.controller == "line_follow"
    assert {c.name: c.position for c in config.control_points} == {
        "A": (0, -1.5), "B": (0, -3.5), "C": (-4, -3.25), "D": (-4, -1.75),
    }  # fmt: skip
    assert len(config.anchors) == 5
    assert all(a.position[2] == 2.0 for a in config.anchors)
    assert sum("table" in o.name for o in config.sim.obstacles) == 2
    assert (config.drive.kp, config.drive.ki, config.drive.max_power) == (0.6, 0.00005, 35.0)


def test_cross_checks(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"sim\.uwb\.anchors: no anchor with id ZZ"):
        load_config(None, ["sim.uwb.anchors.ZZ.bias_m=0.1"])
    with pytest.raises(ConfigError, match=r"needs sim\.track\.points"):
        load_config(None, ["sim.controller='line_follow'"])
    with pytest.raises(ConfigError, match=r"drive\.loop_ms=15\.0 must be a multiple"):
        load_config(
            CONFIGS / "sim_room.toml",
            [
                "drive.loop_ms=15",
                "sim.physics_hz=50",
                "sim.ground_truth_hz=50",
                "sim.imu.rate_hz=50",
            ],
        )


def test_duplicate_anchor_ids_are_rejected(tmp_path: Path) -> None:
    path = tmp_path / "dup.toml"
    path.write_text(
        '[[anchors]]\nid = "X"\nposition = [0, 0, 2]\n[[anchors]]\nid = "X"\nposition = [1, 0, 2]\n'
    )
    with pytest.raises(ConfigError, match="anchors: ids must be unique"):
        load_config(path)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--set", "sim.uwb.noise_sd=0"], "unknown key 'sim.uwb.noise_sd'"),
        (["--set", "sim.laps=many"], "sim.laps"),
    ],
)
def test_cli_exits_2_naming_the_key_and_starts_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], expected: str
) -> None:
    record = tmp_path / "never.mcap"
    code = main(["run", "--mode", "sim", "--speed", "max", "--record", str(record), *argv])
    assert code == 2
    assert expected in capsys.readouterr().err
    assert not record.exists()


def test_cli_bad_config_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "typo.toml"
    path.write_text("[estimators.least_squares]\nenabeld = true\n")
    assert main(["run", "--mode", "sim", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "typo.toml" in err
    assert "unknown key 'estimators.least_squares.enabeld'" in err


def test_config_keys_lists_nested_keys() -> None:
    keys = config_keys()
    assert "sim.uwb.noise_std" in keys
    assert "estimators.least_squares.enabled" in keys


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ('[[anchors]]\nid = "A"\nposition = [nan, 0, 2]\n', "anchors.0.position.0"),
        ('[[anchors]]\nid = "A"\nposition = [0, 0, inf]\n', "anchors.0.position.2"),
        ('[[control_points]]\nname = "P"\nposition = [1, -inf]\n', "control_points.0.position.1"),
        (
            '[[sim.obstacles]]\nname = "t"\npoints = [[0, 0], [nan, 1]]\n',
            "sim.obstacles.0.points.1.0",
        ),
        ("[sim.square]\nstart = [inf, 0]\n", "sim.square.start.0"),
        ("[estimators.dead_reckoning]\nstart = [0, nan]\n", "estimators.dead_reckoning.start.1"),
    ],
)
def test_nan_and_inf_coordinates_are_refused_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], toml: str, key: str
) -> None:
    path = tmp_path / "nan.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError, match=rf"nan\.toml: {re.escape(key)}: .*finite"):
        load_config(path)
    assert main(["run", "--mode", "sim", "--speed", "max", "--config", str(path)]) == 2
    assert key in capsys.readouterr().err


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("anchors=[{id='A', position=[nan, 0, 2]}]", "anchors.0.position.0"),
        ("control_points=[{name='P', position=[0, inf]}]", "control_points.0.position.1"),
        ("sim.square.path=[[0, -10], [nan, 0]]", "sim.square.path.1.0"),
    ],
)
def test_nan_coordinates_in_set_are_refused_naming_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"--set .*{re.escape(key)}: .*finite"):
        load_config(None, [override])


SEVERAL_TAGS = """
[tag]
id = "front"
[body]
id = "robot"
lever_arms = { front = [0.1, 0.0], rear = [-0.1, 0.0] }
[[uwb]]
port = "/dev/augbot-uwb-front"
tag_id = "front"
[[uwb]]
port = "/dev/augbot-uwb-rear"
tag_id = "rear"
stream = "les"
"""


def test_several_uwb_sources_each_with_its_port_and_tag(tmp_path: Path) -> None:
    path = tmp_path / "two.toml"
    path.write_text(SEVERAL_TAGS, encoding="utf-8")
    config = load_config(path)
    assert [(tag, u.port, u.stream) for tag, u in config.uwb_tags()] == [
        ("front", "/dev/augbot-uwb-front", "lec"), ("rear", "/dev/augbot-uwb-rear", "les"),
    ]  # fmt: skip
    assert config.body.lever_arms == {"front": (0.1, 0.0), "rear": (-0.1, 0.0)}
    assert "rigid_body" in enabled_estimators(config)
    # one of them changed from the command line, by its place in the list
    again = load_config(path, ["uwb.1.baud=921600"])
    assert [u.baud for u in again.uwb] == [115200, 921600]
    with pytest.raises(ConfigError, match=r"--set uwb\.5\.baud=9600: uwb\.5: there are 2 entries"):
        load_config(path, ["uwb.5.baud=9600"])
    # one [uwb] table is the one tag it always was, carrying tag.id
    single = load_config(None, ["uwb.port='/dev/ttyUSB0'"])
    assert [(tag, u.port) for tag, u in single.uwb_tags()] == [("tag0", "/dev/ttyUSB0")]
    assert "rigid_body" not in enabled_estimators(single)


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ('tag_id = "rear"\n', "uwb: each \\[\\[uwb\\]\\] source needs its own tag_id"),
        ('port = "/dev/augbot-uwb-rear"\ntag_id = "spare"\n', "needs its own port"),
        (None, "with several \\[\\[uwb\\]\\] sources each needs its own tag_id"),
    ],
    ids=["same tag", "same port", "no tag id"],
)
def test_several_uwb_sources_that_clash_are_refused(
    tmp_path: Path, change: str | None, expected: str
) -> None:
    text = SEVERAL_TAGS.replace('port = "/dev/augbot-uwb-front"\ntag_id = "front"\n',
                                change if change is not None else 'port = "/dev/x"\n')  # fmt: skip
    path = tmp_path / "clash.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=expected):
        load_config(path)


def test_a_body_must_carry_the_tag_the_imu_goes_with() -> None:
    with pytest.raises(ConfigError, match=r"tag\.id 'tag0' is neither one of body\.lever_arms"):
        load_config(None, ["body.lever_arms={left=[0.0, 0.1], right=[0.0, -0.1]}"])
    with pytest.raises(ConfigError, match=r"body\.id 'left' is also a tag"):
        load_config(None, ["tag.id='left'", "body.id='left'", "body.lever_arms={left=[0, 0.1]}"])


RLO = "\u202e"  # RIGHT-TO-LEFT OVERRIDE: "tag\u202e0gat" displays as "tagtag0"


@pytest.mark.parametrize(("override", "key"), [
    (f'tag.id="tag{RLO}0gat"', "tag.id"),
    (f'uwb.tag_id="tag{RLO}0gat"', "uwb.0.tag_id"),
    (f"estimators.range_bias_m.tag{RLO}0gat=0.1", "estimators.range_bias_m"),
    (f'body.id="tag{RLO}0gat"', "body.id"),
])  # fmt: skip
def test_an_id_with_a_bidirectional_control_is_refused_naming_the_character(
    override: str, key: str
) -> None:
    """Before: any Unicode was taken, a right-to-left override included (only the robot id was
    checked)."""
    with pytest.raises(ConfigError) as raised:
        load_config(None, [override])
    message = str(raised.value)
    assert key in message
    if key != "body.id":  # body.id keeps its stricter pattern (it is a topic's tag too)
        assert "U+202E (RIGHT-TO-LEFT OVERRIDE) at position 3 is not printable" in message


def test_ids_follow_one_rule_in_files_set_and_mqtt(tmp_path: Path) -> None:
    from augbot.core.settings import MqttConfig  # noqa: PLC0415
    from augbot.sinks.mqtt import validate_layout  # noqa: PLC0415

    config = tmp_path / "anchors.toml"
    config.write_text(f'[[anchors]]\nid = "A{RLO}1"\nposition = [0, 0, 2]\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"anchors\.0\.id: .*U\+202E"):
        load_config(config)
    for bad, what in ((f"A{RLO}1", "U+202E"), ("A\u200b1", "U+200B (ZERO WIDTH SPACE)"),
                      ("A\n1", "U+000A"), (" A1", "start or end with a space"),
                      ("A" * 65, "at most 64")):  # fmt: skip
        layout = {"anchors": [{"id": bad, "position": [0, 0, 2]},
                              {"id": "B", "position": [5, 0, 2]},
                              {"id": "C", "position": [0, 5, 2]}]}  # fmt: skip
        with pytest.raises(ValueError, match=re.escape(what)):
            validate_layout(json.dumps(layout).encode(), MqttConfig())
    # what the rule lets through: any printable id, in any script
    good = {
        "anchors": [
            {"id": i, "position": p}
            for i, p in (("Anker-1", [0, 0, 2]), ("مرساة.2", [5, 0, 2]), ("1151", [0, 5, 2]))
        ]
    }
    assert [a.anchor_id for a in validate_layout(json.dumps(good).encode(), MqttConfig())] == [
        "Anker-1", "مرساة.2", "1151"]  # fmt: skip
    assert load_config(None, ["tag.id='Tag 7'"]).tag.id == "Tag 7"
