"""``ekf`` and ``ekf_smoothed`` on one forward filter: each publishes what it would alone."""

from __future__ import annotations

import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from augbot import runtime
from augbot.cli import main
from augbot.config import Config, load_config
from augbot.core.parts import Options
from augbot.estimators import ESTIMATORS, Common
from augbot.estimators.ekf import Ekf
from augbot.estimators.shared_forward import EkfPort, SharedForward, SharingError, SmootherPort
from augbot.estimators.smoother import EkfSmoothed
from augbot.messages import EstimatorSettings, Message, Setting
from augbot.recording import RecordingReader
from augbot.runtime import assembly
from tests.conftest import CONFIGS, estimates_by_topic

RETUNE = EstimatorSettings(0, (Setting("estimators.ekf.gate_sigma", 5.0),), "ekf")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> list[Message]:
    """40 s of the room (UWB at 10 Hz, IMU at 50 Hz, NLoS behind its tables), in order."""
    path = tmp_path_factory.mktemp("shared") / "room.mcap"
    assert main(["run", "--mode", "sim", "--config", str(CONFIGS / "sim_room.toml"),
                 "--duration", "40", "--speed", "max", "--seed", "3", "--record", str(path),
                 "--no-progress"]) == 0  # fmt: skip
    return [item.message for item in RecordingReader(path).messages(["/uwb", "/imu"])]


def shared_ports(config: Config) -> tuple[EkfPort, SmootherPort]:
    return SharedForward(EkfSmoothed.from_config(config)).ports()


def interleave(n: int, order: str, seed: int = 0) -> list[str]:
    """Who comes to the next input, ``n`` times each: all of one node first, or at random with
    either up to 50 inputs ahead."""
    if order in ("ekf", "ekf_smoothed"):
        other = "ekf_smoothed" if order == "ekf" else "ekf"
        return [order] * n + [other] * n
    rng, done, out = random.Random(seed), {"ekf": 0, "ekf_smoothed": 0}, []
    while len(out) < 2 * n:
        lead = done["ekf"] - done["ekf_smoothed"]
        port = rng.choice(["ekf", "ekf_smoothed"])
        if done[port] == n or (port == "ekf" and lead >= 50) or (port != "ekf" and lead <= -50):
            port = "ekf_smoothed" if port == "ekf" else "ekf"
        done[port] += 1
        out.append(port)
    return out


def fed(
    ports: dict[str, Any], messages: list[Message], order: list[str],
    at: Callable[[str, Any, int], None] | None = None,
) -> dict[str, list[list[Any]]]:  # fmt: skip
    """Each port's estimates per input, fed in ``order``; ``at(port, estimator, k)`` before
    each input ``k``."""
    out: dict[str, list[list[Any]]] = {name: [] for name in ports}
    for name in order:
        k = len(out[name])
        if at is not None:
            at(name, ports[name], k)
        out[name].append(ports[name].update(messages[k]))
    return out


@pytest.mark.parametrize("order", ["ekf", "ekf_smoothed", "random"])
def test_each_node_gets_what_it_computes_alone_whoever_comes_first(
    inputs: list[Message], order: str
) -> None:
    config = load_config(CONFIGS / "sim_room.toml")
    ekf, smoother = Ekf.from_config(config), EkfSmoothed.from_config(config)
    alone = {"ekf": [ekf.update(m) for m in inputs],
             "ekf_smoothed": [smoother.update(m) for m in inputs]}  # fmt: skip
    port_ekf, port_smoother = shared_ports(config)
    got = fed({"ekf": port_ekf, "ekf_smoothed": port_smoother}, inputs,
              interleave(len(inputs), order))  # fmt: skip
    assert sum(map(len, alone["ekf"])) > 300 and sum(map(len, alone["ekf_smoothed"])) > 100
    assert got == alone  # to the bit, input by input
    assert port_smoother.finish() == smoother.finish()
    assert dict(port_ekf.counters) == dict(ekf.counters)
    assert dict(port_smoother.counters) == dict(smoother.counters)
    assert "unsmoothed" not in port_ekf.counters  # the smoother's own, not the filter's


@pytest.mark.parametrize("first", ["ekf", "ekf_smoothed"])
def test_settings_for_the_ekf_leave_the_smoother_s_filter_as_it_was(
    inputs: list[Message], first: str
) -> None:
    """As when run apart: the EKF retuned from the message on, the smoother's copy not, whichever
    node comes to the message first."""
    config = load_config(CONFIGS / "sim_room.toml")
    retuned = load_config(CONFIGS / "sim_room.toml", ["estimators.ekf.gate_sigma=5.0"])
    at = len(inputs) // 2
    ekf, smoother = Ekf.from_config(config), EkfSmoothed.from_config(config)
    alone: dict[str, list[Any]] = {"ekf": [], "ekf_smoothed": []}
    for k, message in enumerate(inputs):
        if k == at:
            ekf.retune(ESTIMATORS["ekf"].settings(retuned), Common.of(retuned))
        alone["ekf"].append(ekf.update(message))
        alone["ekf_smoothed"].append(smoother.update(message))

    def arrive(name: str, port: Any, k: int) -> None:
        if k == at:
            port.settings_arrived(RETUNE)
            if name == "ekf":  # the runtime retunes the estimator the settings name
                port.retune(ESTIMATORS["ekf"].settings(retuned), Common.of(retuned))

    port_ekf, port_smoother = shared_ports(config)
    got = fed({"ekf": port_ekf, "ekf_smoothed": port_smoother}, inputs,
              interleave(len(inputs), first), arrive)  # fmt: skip
    assert port_ekf.alone is not None  # it went on alone
    assert got == alone
    assert port_smoother.finish() == smoother.finish()
    # the retuned gate lets more through than the smoother's filter does
    gated = "differential_drive.gated"
    assert 0 < port_ekf.counters[gated] < port_smoother.counters[gated]


def test_inputs_that_differ_raise_in_the_node_behind_and_the_other_goes_on(
    inputs: list[Message],
) -> None:
    config = load_config(CONFIGS / "sim_room.toml")
    port_ekf, port_smoother = shared_ports(config)
    ekf = Ekf.from_config(config)
    for message in inputs[:100]:
        assert port_ekf.update(message) == ekf.update(message)
    port_smoother.update(inputs[0])
    with pytest.raises(SharingError, match="inputs differ"):
        port_smoother.update(inputs[5])  # not the input the EKF saw second
    for message in inputs[100:200]:  # the EKF goes on, nothing queued for the one let go
        assert port_ekf.update(message) == ekf.update(message)
    assert not port_ekf.shared._waiting["ekf_smoothed"]


def test_a_shared_filter_that_raises_raises_in_both_nodes_at_that_input(
    inputs: list[Message], monkeypatch: pytest.MonkeyPatch
) -> None:
    config = load_config(CONFIGS / "sim_room.toml")
    port_ekf, port_smoother = shared_ports(config)
    engine = port_ekf.shared.engine
    step = engine.step

    def failing(message: Message) -> Any:
        if message is inputs[30]:
            raise ValueError("a bug")
        return step(message)

    monkeypatch.setattr(engine, "step", failing)
    for message in inputs[:30]:
        port_ekf.update(message)
    with pytest.raises(ValueError, match="a bug"):
        port_ekf.update(inputs[30])
    for message in inputs[:30]:
        port_smoother.update(message)  # what the EKF computed for it
    with pytest.raises(SharingError, match="raised on this input"):
        port_smoother.update(inputs[30])


def estimators_of(
    monkeypatch: pytest.MonkeyPatch, config: Config, mode: str, **options: Any
) -> dict[str, Any]:
    """The estimators of the ``ekf`` and ``ekf_smoothed`` nodes of a run, built, not run."""
    bound: list[tuple[Any, ...]] = []
    monkeypatch.setattr(assembly, "_bind", lambda function, *args: bound.append(args))
    graph = runtime.build_graph(config, Options(mode=mode, progress=False, **options))
    graph.close()
    made = {args[0].name: args[0] for args in bound if hasattr(args[0], "holds_back")}
    return {name: made[name] for name in ("ekf", "ekf_smoothed") if name in made}


def test_a_run_shares_only_where_both_nodes_read_one_source_s_inputs(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    recording = tmp_path / "short.mcap"
    assert main(["run", "--mode", "sim", "--duration", "2", "--speed", "max", "--record",
                 str(recording), "--no-progress"]) == 0  # fmt: skip
    sim = estimators_of(monkeypatch, load_config(None), "sim", duration_s=1.0)
    assert isinstance(sim["ekf"], EkfPort) and isinstance(sim["ekf_smoothed"], SmootherPort)
    assert sim["ekf"].shared is sim["ekf_smoothed"].shared
    # a replay too: its recorded settings come from the source of its inputs, in their order
    replay = estimators_of(monkeypatch, load_config(None), "replay", replay=recording)
    assert isinstance(replay["ekf"], EkfPort) and isinstance(replay["ekf_smoothed"], SmootherPort)
    # a viewer may send settings: they would fall at different places in the two inputs
    watched = load_config(None, ["viz.enabled=true", "viz.port=0"])
    apart = estimators_of(monkeypatch, watched, "sim", duration_s=1.0)
    assert isinstance(apart["ekf"], Ekf) and isinstance(apart["ekf_smoothed"], EkfSmoothed)
    # without the smoother there is nothing to share
    alone = load_config(None, ["estimators.ekf_smoothed.enabled=false"])
    assert set(estimators_of(monkeypatch, alone, "sim", duration_s=1.0)) == {"ekf"}


def test_a_simulation_and_its_replay_are_the_same_shared_or_not(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    room = str(CONFIGS / "sim_room.toml")
    runs = {}
    for shared in (True, False):
        if not shared:
            monkeypatch.setattr(assembly, "_share_forward", lambda *_: None)
        sim, replay = tmp_path / f"sim_{shared}.mcap", tmp_path / f"replay_{shared}.mcap"
        assert main(["run", "--mode", "sim", "--config", room, "--duration", "60", "--speed",
                     "max", "--seed", "5", "--record", str(sim), "--no-progress"]) == 0  # fmt: skip
        assert main(["replay", str(sim), "--record", str(replay), "--no-progress"]) == 0
        runs[shared] = (estimates_by_topic(sim), estimates_by_topic(replay))
    assert len(runs[True][0]["/estimate/ekf_smoothed"]) > 500
    assert runs[True] == runs[False]
