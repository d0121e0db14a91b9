"""``augbot study --cluster``: a real Dask scheduler and two workers, each its own process on
loopback (Dask's own ``dask scheduler`` and ``dask worker`` commands); one worker killed while it
runs a case; the results identical to the same study run on the local process pool."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from augbot.cli import main
from augbot.errors import AugbotError
from augbot.study import DaskEngine, LocalEngine, StudyRun, load_study, run_study
from tests.conftest import CONFIGS

distributed = pytest.importorskip("distributed")

pytestmark = pytest.mark.timeout(300)
DASK = Path(sys.executable).parent / "dask"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[tuple[str, dict[str, subprocess.Popen[bytes]]]]:
    """A scheduler and two single-threaded workers without nannies (a killed worker stays dead),
    their logs in ``tmp_path``."""
    address = f"tcp://127.0.0.1:{free_port()}"
    logs = []

    def start(name: str, *args: str) -> subprocess.Popen[bytes]:
        log = (tmp_path / f"{name}.log").open("wb")
        logs.append(log)
        return subprocess.Popen([str(DASK), *args], stdout=log, stderr=subprocess.STDOUT,
                                cwd=tmp_path)  # fmt: skip

    port = address.rsplit(":", 1)[1]
    processes = {"scheduler": start("scheduler", "scheduler", "--host", "127.0.0.1", "--port",
                                    port, "--no-dashboard")}  # fmt: skip
    for name in ("w1", "w2"):
        processes[name] = start(name, "worker", address, "--name", name, "--nthreads", "1",
                                "--no-nanny", "--no-dashboard", "--host", "127.0.0.1")  # fmt: skip
    try:
        with distributed.Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address, processes
    finally:
        for process in processes.values():  # a worker closes gracefully for seconds: no need
            process.kill()
        for process in processes.values():
            process.wait()
        for log in logs:
            log.close()


def write_study(folder: Path, recording: Path) -> Path:
    path = folder / "cluster.toml"
    path.write_text(f"""
name = "cluster"
[[recordings]]
path = "{recording}"
name = "recorded"
[[scenarios]]
name = "square"
config = "{CONFIGS / "sim.toml"}"
seeds = [1, 2, 3, 4, 5, 6]
duration_s = 8
[[variants]]
name = "default"
[[variants]]
name = "gate3"
set = ["estimators.ekf.gate_sigma=3.0"]
[score]
estimators = ["least_squares", "ekf"]
""")
    return path


def results(run: StudyRun) -> dict[str, Any]:
    assert not [o.error for o in run.outcomes if o.error]
    return {o.case.label: (o.result or {}).get("eval") for o in run.outcomes}


def test_a_study_on_a_dask_cluster_survives_a_killed_worker_with_identical_results(
    cluster: tuple[str, dict[str, subprocess.Popen[bytes]]], tmp_path: Path
) -> None:
    address, processes = cluster
    recording = tmp_path / "recorded.mcap"
    assert main(["run", "--mode", "sim", "--duration", "8", "--seed", "9", "--speed", "max",
                 "--record", str(recording), "--no-progress"]) == 0  # fmt: skip
    study = load_study(write_study(tmp_path, recording))

    local = run_study(study, tmp_path / "local", LocalEngine(2))
    assert len(local.outcomes) == 14 and local.count("computed") == 14

    killed: dict[str, Any] = {}
    with distributed.Client(address, timeout="30s") as watcher:

        def kill_one_running(run: StudyRun, left: int) -> None:
            if killed or run.count("computed") < 1 or left < 4:
                return
            names = {a: w["name"] for a, w in watcher.scheduler_info()["workers"].items()}
            busy = [(names[a], keys) for a, keys in watcher.processing().items() if keys]
            if not busy:
                return
            name, keys = busy[0]
            killed.update(name=name, keys=set(keys), pid=processes[name].pid)
            os.kill(processes[name].pid, signal.SIGKILL)
            processes[name].wait(timeout=30)

        engine = DaskEngine(address, send_recordings=True)
        remote = run_study(study, tmp_path / "remote", engine, on_progress=kill_one_running)

    assert killed, "no case was running when the study was half done"
    failed = [(o.case.label, o.error) for o in remote.outcomes if o.error]
    assert remote.count("computed") == 14 and not failed, failed
    assert results(remote) == results(local)
    # the cases the dead worker held ran again elsewhere
    hosts = {f"augbot-case-{o.task.key}": o.result["host"] for o in remote.outcomes
             if o.task is not None and o.result is not None}  # fmt: skip
    rerun = [hosts[k] for k in killed["keys"] if k in hosts]
    assert rerun and all(not h.endswith(f":{killed['pid']}") for h in rerun)


def test_no_scheduler_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(f'name = "s"\n[[scenarios]]\nconfig = "{CONFIGS / "sim.toml"}"\n'
                    "duration_s = 2\n")  # fmt: skip
    address = f"tcp://127.0.0.1:{free_port()}"
    engine = DaskEngine(address, connect_timeout_s=1.0)
    with pytest.raises(AugbotError, match=f"--cluster {address}: no Dask scheduler answers"):
        run_study(load_study(path), tmp_path / "o", engine)
