"""Shared fixtures: the leak check every test passes through, and small helpers."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from augbot.core.bus import open_subscriptions

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"


#: The modules that take longest (minutes, most of it a simulated run or a broker's timeout),
#: started first: the workers (pytest-xdist, one module each at a time) then finish together
#: instead of one waiting on a long module picked up last.
SLOW_FIRST = (
    "test_report_many_laps",
    "test_serial_sources",
    "test_live",
    "test_mqtt",
    "test_cli",
    "test_recording_tools",
    "test_report",
    "test_survey",
    "test_import",
    "test_rigid_body",
)


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: one worker more than the cores. Many tests spend most of their time waiting
    (a broker's timeout, a run paced at real time, a device's reconnection), and a third worker
    on two cores runs a simulation while the other two wait."""
    return (os.cpu_count() or 1) + 1


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The slow modules first, the rest in their usual order (the sort is stable); and the tests
    that share a module's fixture (a simulated run built once, say) kept on one worker
    (``--dist loadgroup``), every other test going to whichever worker is free."""
    rank = {name: k for k, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        module = item.nodeid.split("::")[0]
        shared = info is not None and any(
            definition.scope != "function" and definition.baseid == module
            for definitions in info.name2fixturedefs.values()
            for definition in definitions
        )
        if shared:
            item.add_marker(pytest.mark.xdist_group(item.path.stem))


@pytest.fixture(autouse=True)
def _no_leaks() -> Iterator[None]:
    """After each test: no bus subscription left open, no stray thread left running."""
    threads_before = set(threading.enumerate())
    yield
    leaked = open_subscriptions()
    for subscription in leaked:
        subscription.close()
    assert not leaked, f"subscriptions left open: {[s.name for s in leaked]}"
    stray = [
        t
        for t in threading.enumerate()
        if t not in threads_before and t.is_alive() and not t.daemon
    ]
    assert not stray, f"threads left running: {stray}"


def only_estimators(*names: str) -> list[str]:
    """``--set`` flags that turn off every estimator but ``names`` (for a run whose test reads
    only those: the others, the EKFs above all, are most of a run's time)."""
    return [arg for setting in estimators_off_but(*names) for arg in ("--set", setting)]


def estimators_off_but(*names: str) -> list[str]:
    """The settings (``KEY=VALUE``, as ``load_config`` takes them) of :func:`only_estimators`."""
    from augbot.estimators import ESTIMATORS  # noqa: PLC0415

    return [f"estimators.{name}.enabled=false" for name in ESTIMATORS if name not in names]


def augbot_process(
    *args: str, extra_env: dict[str, str] | None = None, **popen: Any
) -> subprocess.Popen[str]:
    """``python -m augbot ARGS`` from this checkout as a real process (for signal tests), with
    ``extra_env`` added to its environment."""
    env = {**os.environ, "PYTHONPATH": str(REPO), **(extra_env or {})}
    return subprocess.Popen([sys.executable, "-m", "augbot", *args], env=env, text=True, **popen)


def copy_recording(
    source: Path, target: Path, change: Callable[[str, Any], Any | None], **options: Any
) -> None:
    """A copy of ``source`` (its metadata included) with each message through ``change(topic,
    message)``: what it returns is written, None leaves the message out. ``options`` go to the
    :class:`~augbot.recording.RecordingWriter` (``chunk_size``, say)."""
    from augbot.recording import RecordingReader, RecordingWriter  # noqa: PLC0415

    reader = RecordingReader(source)
    with RecordingWriter(target, **options) as writer:
        first = True
        for item in reader.messages():
            if first:
                for name, data in reader.metadata.items():
                    writer.add_metadata(name, data)
                first = False
            changed = change(item.topic, item.message)
            if changed is not None:
                writer.write(item.topic, changed)


def estimates_by_topic(path: Path) -> dict[str, list[Any]]:
    """Every ``/estimate/*`` message of a recording, by topic, in recorded order."""
    from augbot.recording import RecordingReader  # noqa: PLC0415

    out: dict[str, list[Any]] = {}
    for item in RecordingReader(path).messages():
        if item.topic.startswith("/estimate/"):
            out.setdefault(item.topic, []).append(item.message)
    return out


@pytest.fixture(scope="session")
def trolley_cut_replayed(
    tmp_path_factory: pytest.TempPathFactory, worker_id: str
) -> tuple[Path, dict[str, Any]]:
    """The repository's cut of the shared trolley (``tests/data/lias_planar_cut``) imported with
    the shipped spec, replayed with every default estimator, and its ``eval --json``: made once
    per test run, whichever worker asks first (the others wait on a lock and read it), for the
    modules that score it (``test_import``, ``test_estimates_unchanged``)."""
    import contextlib  # noqa: PLC0415
    import fcntl  # noqa: PLC0415
    import io  # noqa: PLC0415
    import json  # noqa: PLC0415

    from augbot.cli import main  # noqa: PLC0415

    root = tmp_path_factory.getbasetemp()
    if worker_id != "master":  # every worker's folder is in the run's own
        root = root.parent
    folder = root / "trolley_cut"
    done = folder / "eval.json"
    with (root / "trolley_cut.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            folder.mkdir(exist_ok=True)
            imported, replayed = folder / "imported.mcap", folder / "replayed.mcap"
            assert main(["--log-level", "warning", "import-csv",
                         str(CONFIGS / "import" / "lias_planar.toml"),
                         "--data", str(REPO / "tests" / "data" / "lias_planar_cut"),
                         "--out", str(imported)]) == 0  # fmt: skip
            assert main(["--log-level", "warning", "replay", str(imported), "--no-progress",
                         "--record", str(replayed)]) == 0  # fmt: skip
            printed = io.StringIO()
            with contextlib.redirect_stdout(printed):
                assert main(["--log-level", "warning", "eval", str(replayed), "--json"]) == 0
            done.write_text(printed.getvalue())  # last: its being there says the rest is
    return folder / "replayed.mcap", json.loads(done.read_text())
