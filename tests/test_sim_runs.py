"""Whole simulated runs through the runtime: repeatable files, clean fixes, live anchor changes."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest

from augbot import runtime
from augbot.cli import main
from augbot.config import load_config
from augbot.core.bus import Overflow
from augbot.messages import Anchor, AnchorConfig, Point
from augbot.recording import RecordingReader
from augbot.topics import ANCHOR_CONFIG_SET
from tests.conftest import CONFIGS

ROOM = str(CONFIGS / "sim_room.toml")
NOISE_OFF = [
    "--set", "sim.uwb.noise_std=0", "--set", "sim.uwb.nlos.enabled=false",
    "--set", "sim.uwb.resolution_m=0", "--set", "sim.imu.heading_noise_std_deg=0",
]  # fmt: skip


def test_same_seed_and_config_give_byte_identical_recordings(tmp_path: Path) -> None:
    files = []
    for name in ("one", "two"):
        path = tmp_path / f"{name}.mcap"
        argv = ["run", "--mode", "sim", "--config", ROOM, "--duration", "30", "--speed", "max",
                "--seed", "5", "--record", str(path), "--no-progress"]  # fmt: skip
        assert main(argv) == 0
        files.append(path.read_bytes())
    assert files[0] == files[1]
    other = tmp_path / "other.mcap"
    assert main(["run", "--mode", "sim", "--config", ROOM, "--duration", "30", "--speed", "max",
                 "--seed", "6", "--record", str(other), "--no-progress"]) == 0  # fmt: skip
    assert other.read_bytes() != files[0]


@pytest.mark.parametrize(
    ("config", "extra"),
    [([], ["--duration", "120"]), (["--config", ROOM], ["--set", "sim.laps=1"])],
    ids=["square", "room"],
)
def test_noise_free_least_squares_is_within_a_centimetre(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], config: list[str], extra: list[str]
) -> None:
    path = tmp_path / "clean.mcap"
    argv = ["run", "--mode", "sim", *config, *NOISE_OFF, *extra, "--speed", "max",
            "--record", str(path), "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    assert main(["eval", str(path), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)["estimators"]["least_squares"]
    assert stats["n"] > 500
    assert stats["rmse_m"] < 0.01


def test_anchor_changes_from_the_bus_reach_the_simulated_ranges(tmp_path: Path) -> None:
    record = tmp_path / "moved.mcap"
    config = load_config(None, ["sim.uwb.noise_std=0"])
    options = runtime.Options(
        mode="sim", record=record, speed=float("inf"), duration_s=30, progress=False
    )
    graph = runtime.build_graph(config, options)
    new_layout = (
        Anchor("A0", Point(3.0, 3.0, 2.0)),
        Anchor("B9", Point(-5.0, -5.0, 1.0)),
        Anchor("A3", Point(-12.0, -12.0, 2.0)),
    )
    watch = graph.subscribe(
        "/ground_truth", maxsize=4, policy=Overflow.DROP_OLDEST, name="operator"
    )
    operator = graph.publisher(ANCHOR_CONFIG_SET, name="operator")

    async def move_anchors_at_ten_seconds() -> None:
        with watch, operator:
            async for _, truth in watch:
                if truth.stamp_ns >= 10_000_000_000:
                    await operator.publish(ANCHOR_CONFIG_SET, AnchorConfig(0, new_layout))
                    return

    graph.nodes.append(runtime.Node("operator", runtime.Role.SOURCE, move_anchors_at_ten_seconds))
    assert asyncio.run(runtime.Supervisor(graph).run()) == 0

    items = list(RecordingReader(record).messages())
    layouts = [i.message for i in items if i.topic == "/anchor_config"]
    assert len(layouts) == 2
    assert layouts[1].anchors == new_layout
    changed_at = layouts[1].stamp_ns
    assert changed_at >= 10_000_000_000
    for item in items:
        if item.topic == "/uwb":
            ids = [r.anchor_id for r in item.message.ranges]
            if item.message.stamp_ns <= changed_at:
                assert ids == ["A0", "A1", "A2", "A3", "A4"]
            else:
                assert ids == ["A0", "B9", "A3"]
                assert item.message.ranges[0].position == Point(3.0, 3.0, 2.0)
    requests = [i for i in items if i.topic == "/anchor_config/set"]
    assert len(requests) == 1


def test_a_run_cancelled_from_outside_stops_its_nodes_before_their_bus_closes(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A study's worker given Ctrl-C: asyncio cancels the run. Its nodes stop, none of them
    fails publishing on a bus that closed under it, and nothing is left for the interpreter to
    report at exit (it printed every node's traceback before)."""
    config = load_config(None, [])
    options = runtime.Options(mode="sim", duration_s=3600, speed=float("inf"), progress=False,
                              stop_on_signals=False)  # fmt: skip
    graph = runtime.build_graph(config, options)
    supervisor = runtime.Supervisor(graph, signals=False)
    left: list[asyncio.Task[object]] = []

    async def scenario() -> None:
        run = asyncio.create_task(supervisor.run())
        await asyncio.sleep(0.5)  # well into the hour
        run.cancel()
        with pytest.raises(asyncio.CancelledError):
            await run
        left.extend(t for t in asyncio.all_tasks() if t is not asyncio.current_task())

    asyncio.run(scenario())
    assert left == []  # every node's task ended with the run
    assert "failed" not in caplog.text and "closed; cannot publish" not in caplog.text
