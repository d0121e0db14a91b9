"""``augbot replay A.mcap B.mcap ... --out-dir DIR``: side by side, one process per core, each
output the replay of that file alone; a file that fails is named and stops nothing."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import pytest

from augbot.cli import main
from augbot.core import once
from augbot.runtime import batch
from tests.conftest import estimates_by_topic


def sim(path: Path, seed: int, seconds: int = 8) -> Path:
    assert main(["run", "--mode", "sim", "--speed", "max", "--duration", str(seconds),
                 "--seed", str(seed), "--record", str(path), "--no-progress"]) == 0  # fmt: skip
    return path


def test_several_recordings_replay_side_by_side_each_as_alone(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sources = [sim(tmp_path / f"run{seed}.mcap", seed) for seed in (1, 2, 3)]
    alone = []
    for source in sources:
        out = tmp_path / f"alone_{source.name}"
        assert main(["replay", str(source), "--record", str(out), "--no-progress"]) == 0
        alone.append(out)
    folder = tmp_path / "many"
    folder.mkdir()
    with caplog.at_level(logging.INFO, logger="augbot"):
        code = main(["replay", *map(str, sources), "--out-dir", str(folder), "--workers", "2",
                     "--no-progress"])  # fmt: skip
    assert code == 0
    for source, out in zip(sources, alone, strict=True):
        replayed = estimates_by_topic(folder / source.name)
        assert replayed == estimates_by_topic(out)
        assert sum(map(len, replayed.values())) > 300
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("replay ")]
    assert [m.split(",")[0] for m in said if "files" in m] == [
        "replay 1/3 files", "replay 2/3 files", "replay 3/3 files"]  # fmt: skip
    assert said[-1].endswith(" done") and "100% of" in said[-1]


def test_a_failing_recording_is_named_and_the_others_replay(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    good = sim(tmp_path / "good.mcap", 5, seconds=4)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(good.read_bytes()[:8])  # the magic, then nothing
    folder = tmp_path / "out"
    folder.mkdir()
    with caplog.at_level(logging.INFO, logger="augbot"):
        code = main(["replay", str(good), str(broken), "--out-dir", str(folder),
                     "--no-progress"])  # fmt: skip
    assert code == 2
    assert estimates_by_topic(folder / "good.mcap")
    assert not (folder / "broken.mcap").exists()
    failed = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert any("broken.mcap" in m and "nothing to replay" in m for m in failed), failed


@pytest.mark.parametrize(("extra", "message"), [
    ([], "say where their replays go with --out-dir DIR"),
    (["--out-dir", "{tmp}", "--record", "{tmp}/x.mcap"], "--record replays one recording"),
    (["--out-dir", "{tmp}/nowhere"], "no such folder"),
    (["--out-dir", "{tmp}", "--workers", "0"], "--workers 0: at least 1"),
])  # fmt: skip
def test_replays_of_several_are_refused_when_they_cannot_go_anywhere(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    a = sim(tmp_path / "a.mcap", 1, seconds=1)
    b = sim(tmp_path / "b.mcap", 2, seconds=1)
    out = tmp_path / "o"
    out.mkdir()
    args = [x.replace("{tmp}", str(out)) for x in extra]
    assert main(["replay", str(a), str(b), *args, "--no-progress"]) == 2
    assert message in capsys.readouterr().err


def test_a_temporary_directory_too_long_for_the_forkserver_spawns_the_workers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The forkserver's socket lives in the temporary directory; past about 75 bytes of path
    (a deep CI or container TMPDIR) it cannot bind ("AF_UNIX path too long") and no worker
    starts. Then the workers are spawned instead, said once, and the replays run."""
    deep = tmp_path / ("d" * 40) / ("e" * 40)
    deep.mkdir(parents=True)
    monkeypatch.setattr(tempfile, "tempdir", str(deep))
    monkeypatch.setattr(once, "_said", set())
    sources = [sim(tmp_path / f"run{seed}.mcap", seed, seconds=4) for seed in (1, 2)]
    folder = tmp_path / "many"
    folder.mkdir()
    with caplog.at_level(logging.INFO, logger="augbot"):
        assert batch.pool_context().get_start_method() == "spawn"
        code = main(["replay", *map(str, sources), "--out-dir", str(folder), "--workers", "2",
                     "--no-progress"])  # fmt: skip
    assert code == 0
    assert all(estimates_by_topic(folder / source.name) for source in sources)
    said = [r.getMessage() for r in caplog.records if "too long" in r.getMessage()]
    assert len(said) == 1 and str(deep) in said[0]
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path.anchor) + "tmp")
    assert batch.pool_context().get_start_method() == "forkserver"
