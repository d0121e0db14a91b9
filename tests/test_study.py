"""``augbot study``: every number in its table is ``eval --json`` of that case run alone; a rerun
takes everything from the cache and a changed setting recomputes only its cases; a failing case
stops nothing; the shipped studies expand and run."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest

from augbot.cli import main
from augbot.study import load_study
from augbot.study.cases import CASE_FOLDER, sweep_case_folders
from augbot.study.spec import cases
from tests.conftest import CONFIGS, REPO, augbot_process

SQUARE = CONFIGS / "sim.toml"
GATE = "estimators.ekf.gate_sigma=3.0"
STATS = ("n", "rmse_m", "median_m", "mean_m", "p95_m", "max_m")


def study_text(recording: Path, gate_variant: str = GATE) -> str:
    return f"""
name = "tiny"
[[recordings]]
path = "{recording}"
name = "square"
[[scenarios]]
name = "room"
config = "{CONFIGS / "sim_room.toml"}"
seeds = [2]
duration_s = 12
[[variants]]
name = "default"
[[variants]]
name = "gate3"
set = ['{gate_variant}']
[score]
estimators = ["least_squares", "ekf", "ekf_smoothed"]
from_s = 2
"""


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A recording and a scenario under two variants (4 cases), run once into ``out``."""
    folder = tmp_path_factory.mktemp("study")
    recording = folder / "square.mcap"
    assert (
        main(
            [
                "run",
                "--mode",
                "sim",
                "--config",
                str(SQUARE),
                "--duration",
                "12",
                "--seed",
                "1",
                "--speed",
                "max",
                "--record",
                str(recording),
                "--no-progress",
            ]
        )
        == 0
    )
    path = folder / "tiny.toml"
    path.write_text(study_text(recording))
    out = folder / "out"
    assert main(["study", str(path), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    return path, out, recording


def table(out: Path) -> list[dict[str, str]]:
    with (out / "cases.csv").open() as stream:
        return list(csv.DictReader(stream))


def alone(
    command: list[str],
    record: Path,
    capsys: pytest.CaptureFixture[str],
    window: tuple[str, ...] | list[str] = ("--from", "2"),
) -> Any:
    """``eval --json`` of ``command`` run alone, recorded to ``record``."""
    assert main([*command, "--record", str(record), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["eval", str(record), "--json", *window]) == 0
    return json.loads(capsys.readouterr().out)


def test_every_number_in_the_table_is_eval_of_that_case_alone(
    study: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, out, recording = study
    rows = table(out)
    by_case: dict[str, list[dict[str, str]]] = {}
    for row in rows:
        by_case.setdefault(row["case"], []).append(row)
    assert sorted(by_case) == [
        "room.seed2/default",
        "room.seed2/gate3",
        "square/default",
        "square/gate3",
    ]
    room = [
        "run",
        "--mode",
        "sim",
        "--config",
        str(CONFIGS / "sim_room.toml"),
        "--seed",
        "2",
        "--duration",
        "12",
        "--speed",
        "max",
    ]
    commands = {
        "square/default": ["replay", str(recording)],
        "square/gate3": ["replay", str(recording), "--set", GATE],
        "room.seed2/default": room,
        "room.seed2/gate3": [*room, "--set", GATE],
    }
    checked = 0
    for case, command in commands.items():
        result = alone(command, tmp_path / f"{case.replace('/', '_')}.mcap", capsys)
        assert {r["estimator"] for r in by_case[case]} == {"least_squares", "ekf", "ekf_smoothed"}
        for row in by_case[case]:
            expected = result["estimators"][row["estimator"]]
            for field in ("n", "rmse_m", "median_m", "mean_m", "p95_m", "max_m"):
                assert float(row[field]) == expected[field], (case, row["estimator"], field)
                checked += 1
            refused = result.get("refused", {}).get(row["estimator"])
            if refused and "frames_in" in refused:
                assert int(row["refused"]) == refused["frames_without_estimate"]
                assert int(row["frames_in"]) == refused["frames_in"]
            assert row["study"] == "tiny" and row["augbot"].startswith("0.")
    assert checked == 4 * 3 * 6
    # the gate changed the EKF's figures, and nothing else's
    square = {r["estimator"]: r for r in by_case["square/default"]}
    gated = {r["estimator"]: r for r in by_case["square/gate3"]}
    assert square["least_squares"]["rmse_m"] == gated["least_squares"]["rmse_m"]


def test_the_leaderboard_ranks_within_each_input(study: tuple[Path, Path, Path]) -> None:
    _, out, _ = study
    rows = [r for r in table(out) if not r["tag"]]
    with (out / "leaderboard.csv").open() as stream:
        board = list(csv.DictReader(stream))
    assert len(board) == 3 * 2  # each estimator under each variant
    for standing in board:
        mine = [
            float(r["rmse_m"])
            for r in rows
            if (r["estimator"], r["variant"]) == (standing["estimator"], standing["variant"])
        ]
        assert int(standing["inputs"]) == 2
        assert float(standing["worst_rmse_m"]) == max(mine)
        assert math.isclose(float(standing["median_rmse_m"]), sum(mine) / 2)
    wins = {}
    for name in ("square", "room.seed2"):
        best = min((r for r in rows if r["input"] == name), key=lambda r: float(r["rmse_m"]))
        wins[(best["estimator"], best["variant"])] = (
            wins.get((best["estimator"], best["variant"]), 0) + 1
        )
    assert {(s["estimator"], s["variant"]): int(s["wins"]) for s in board if int(s["wins"])} == wins
    ranks = [float(s["mean_rank"]) for s in board]
    assert ranks == sorted(ranks) and sum(ranks) == pytest.approx(2 * sum(range(1, 7)) / 2)
    summary = (out / "study.md").read_text()
    assert "## Leaderboard" in summary and "```toml" in summary and 'name = "tiny"' in summary
    for name in ("grid", "cdf_square", "cdf_room_seed2"):
        assert (out / f"{name}.png").stat().st_size > 10_000
        assert (out / f"{name}.svg").read_text().lstrip().startswith("<?xml")
    data = json.loads((out / "study.json").read_text())
    assert data["study"]["text"] == (out.parent / "tiny.toml").read_text()
    assert data["augbot"] == rows[0]["augbot"] and len(data["cases"]) == 4
    assert all(len(c["cdf"]["ekf"]) == 201 for c in data["cases"])


def test_a_rerun_is_all_cache_and_a_changed_setting_reruns_only_its_cases(
    study: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    path, out, recording = study
    before = table(out)
    capsys.readouterr()
    assert main(["study", str(path), "--out", str(out), "--no-figures", "--no-progress"]) == 0
    assert "4 cases: 0 computed, 4 from the cache, 0 failed" in capsys.readouterr().out
    assert [{**r, "cached": ""} for r in table(out)] == [{**r, "cached": ""} for r in before]

    path.write_text(study_text(recording, "estimators.ekf.gate_sigma=4.0"))
    assert (
        main(["study", str(path), "--out", str(out), "--no-figures", "--no-progress", "--json"])
        == 0
    )
    data = json.loads(capsys.readouterr().out)
    assert data["counts"] == {"cases": 4, "computed": 2, "cached": 2, "failed": 0, "missing": 0}
    assert {c["case"]: c["cached"] for c in data["cases"]} == {
        "square/default": True,
        "square/gate3": False,
        "room.seed2/default": True,
        "room.seed2/gate3": False,
    }
    path.write_text(study_text(recording))  # as the other tests of the module expect it


def test_a_failing_case_is_reported_and_stops_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.mcap"
    assert (
        main(
            [
                "run",
                "--mode",
                "sim",
                "--duration",
                "6",
                "--speed",
                "max",
                "--record",
                str(good),
                "--no-progress",
            ]
        )
        == 0
    )
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(good.read_bytes()[:8])  # the magic, then nothing
    path = tmp_path / "s.toml"
    path.write_text(f'name = "s"\n[[recordings]]\npath = "{tmp_path}/*.mcap"\n')
    capsys.readouterr()
    code = main(
        [
            "study",
            str(path),
            "--out",
            str(tmp_path / "out"),
            "--no-figures",
            "--no-progress",
            "--json",
        ]
    )
    assert code == 1
    data = json.loads(capsys.readouterr().out)
    assert data["counts"]["computed"] == 1 and data["counts"]["failed"] == 1
    (failed,) = [c for c in data["cases"] if c["error"]]
    assert failed["case"] == "broken/default" and "broken.mcap" in failed["error"]
    rows = table(tmp_path / "out")
    assert [r["error"] != "" for r in rows if r["case"] == "broken/default"] == [True]
    assert {r["estimator"] for r in rows if r["case"] == "good/default"} >= {"ekf"}


@pytest.mark.parametrize("name", ["platforms", "trolley", "defaults"])
def test_the_shipped_studies_expand_into_their_cases(name: str) -> None:
    study = load_study(CONFIGS / "studies" / f"{name}.toml")
    found = cases(study)
    if name == "defaults":
        assert len(found) == 8 * 3
        assert {c.input.name for c in found} == {
            "alphabot2.seed4", "alphabot2.seed5", "room.seed4", "two_tags.seed4",
            "handheld.seed4", "handheld.seed5", "drone.seed4", "drone_two_heights.seed4",
        }  # fmt: skip
    elif name == "platforms":
        assert len(found) == 3 * 3 * 3
        assert {c.input.name for c in found} == {
            f"{p}.seed{s}" for p in ("alphabot2", "handheld", "drone") for s in (1, 2, 3)
        }
    else:
        assert [c.label for c in found] == ["trolley/uncalibrated", "trolley/calibrated"]
        assert found[1].calibrate is not None and found[1].calibrate.name == "trolley_first_66s"


def test_the_shipped_platform_study_runs_and_writes_its_outputs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = CONFIGS / "studies" / "platforms.toml"
    code = main(
        [
            "study",
            str(study),
            "--out",
            str(tmp_path),
            "--only",
            "*.seed1/default",
            "--set",
            "sim.laps=1",
            "--no-progress",
        ]
    )
    assert code == 0
    rows = [r for r in table(tmp_path) if not r["tag"]]
    assert {r["input"] for r in rows} == {"alphabot2.seed1", "handheld.seed1", "drone.seed1"}
    ekf = {r["input"]: float(r["rmse_m"]) for r in rows if r["estimator"] == "ekf"}
    ls = {r["input"]: float(r["rmse_m"]) for r in rows if r["estimator"] == "least_squares"}
    assert all(ekf[k] < ls[k] for k in ekf)
    for name in ("grid", "cdf_alphabot2_seed1", "cdf_drone_seed1"):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000
    drone = ["run", "--mode", "sim", "--config", str(CONFIGS / "sim_drone.toml"), "--seed", "1",
             "--set", "sim.laps=1", "--speed", "max"]  # fmt: skip
    result = alone(drone, tmp_path / "drone.mcap", capsys, window=[])
    for row in (r for r in rows if r["input"] == "drone.seed1"):
        expected = result["estimators"][row["estimator"]]
        assert [float(row[k]) for k in STATS] == [expected[k] for k in STATS], row["estimator"]


@pytest.mark.timeout(300)  # 35-50 s beside the rest of the suite on 2 cores
def test_the_shipped_trolley_study_runs_on_a_window_and_calibration_helps(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The shipped file on the first 20 s (calibrated on the first 10, scored on the rest)."""
    text = (CONFIGS / "studies" / "trolley.toml").read_text()
    text = text.replace(
        '[[imports]]\nname = "trolley"\n', '[[imports]]\nname = "trolley"\nto_s = 20\n'
    )
    text = text.replace("to_s = 66", "to_s = 10").replace("from_s = 66", "from_s = 10")
    text = text.replace('"../../tests/', f'"{REPO}/tests/').replace(
        '"../import/', f'"{CONFIGS}/import/'
    )
    path = tmp_path / "trolley.toml"
    path.write_text(text)
    assert "to_s = 20" in text and "from_s = 10" in text
    capsys.readouterr()
    assert main(["study", str(path), "--out", str(tmp_path / "out"), "--no-figures",
                 "--no-progress", "--json",
                 "--set", "estimators.ekf_smoothed.enabled=false"]) == 0  # fmt: skip
    data = json.loads(capsys.readouterr().out)
    assert data["counts"]["computed"] == 2
    rmse = {(r["variant"], r["estimator"]): float(r["rmse_m"]) for r in data["table"]
            if not r["tag"]}  # fmt: skip
    for name in ("least_squares", "ekf", "rigid_body"):
        assert rmse[("calibrated", name)] < rmse[("uncalibrated", name)], name
    assert rmse[("calibrated", "rigid_body")] < 0.06


def test_study_errors_name_the_file_and_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.toml"
    for text, said in [
        ('name = "x"\n[[scenarios]]\nconfig = "nope.toml"\n', "nope.toml: no such config file"),
        ('name = "x"\nscenario = 1\n', "scenario"),
        ('name = "x"\n[[recordings]]\npath = "none/*.mcap"\n', "no such recording"),
        (
            f'name = "x"\n[[scenarios]]\nconfig = "{SQUARE}"\n[[variants]]\nname = "c"\n'
            'calibrate = "nothing"\n',
            "calibrate",
        ),
        (
            f'name = "x"\n[[scenarios]]\nconfig = "{SQUARE}"\n[grid]\n"estimators.ekf.gate" = []\n',
            "no values",
        ),
    ]:
        path.write_text(text)
        assert main(["study", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert said in err and "augbot: error:" in err, (text, err)


@pytest.mark.parametrize(("stop", "code"), [
    ("ctrl-c", 130),  # SIGINT to the process group, workers included
    ("sigterm", 143),  # to the study alone, as systemd or a batch scheduler stops it
])  # fmt: skip
def test_ctrl_c_keeps_what_was_done_and_a_rerun_finishes_the_rest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], stop: str, code: int
) -> None:
    path = tmp_path / "s.toml"
    path.write_text(f'name = "s"\n[[scenarios]]\nconfig = "{SQUARE}"\n'
                    "seeds = [1, 2, 3, 4, 5, 6, 7, 8]\nduration_s = 30\n"
                    '[score]\nestimators = ["least_squares"]\n')  # fmt: skip
    out = tmp_path / "out"
    # its own session: the signal goes to its process group, workers included, as Ctrl-C does
    process = augbot_process("study", str(path), "--out", str(out), "--workers", "2",
                             "--no-progress", start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    cases = out / "cache" / "cases"
    deadline = time.monotonic() + 120
    while not (cases.is_dir() and any(cases.glob("*.json"))) and process.poll() is None:
        assert time.monotonic() < deadline, "no case finished in 2 minutes"
        time.sleep(0.05)
    if stop == "ctrl-c":
        os.killpg(process.pid, signal.SIGINT)
    else:
        process.terminate()
    _, err = process.communicate(timeout=120)  # its stderr ends once every worker has ended
    assert process.returncode == code, err
    kept = len(list(cases.glob("*.json")))
    assert 1 <= kept < 8
    # what it says is what is on disk: the cached results a rerun takes
    assert f"{kept} of 8 cases have a result" in err and "the same command again" in err, err
    assert "Traceback" not in err, err  # the workers' runs stopped quietly too

    capsys.readouterr()
    assert main(["study", str(path), "--out", str(out), "--no-figures", "--no-progress",
                 "--json"]) == 0  # fmt: skip
    data = json.loads(capsys.readouterr().out)
    assert data["counts"]["cached"] == kept and data["counts"]["computed"] == 8 - kept
    # nothing cut short was kept: every case scored its whole 30 s
    assert {c["eval"]["estimators"]["least_squares"]["n"] for c in data["cases"]} == {300}


def test_a_worker_stopped_alone_loses_its_case_not_the_study(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """SIGTERM to one worker (systemd, a user's kill): its case is not scored as if whole, the
    pool is started again, and every case ends scored in full; the stopped case's folder is
    removed, not left in the temporary directory."""
    path = tmp_path / "s.toml"
    path.write_text(f'name = "s"\n[[scenarios]]\nconfig = "{SQUARE}"\nseeds = [1, 2, 3, 4, 5, 6]\n'
                    'duration_s = 30\n[score]\nestimators = ["least_squares"]\n')  # fmt: skip
    out = tmp_path / "out"
    scratch = tmp_path / "tmp"  # the study's own temporary directory: nothing else in it
    scratch.mkdir()
    process = augbot_process("study", str(path), "--out", str(out), "--workers", "2", "--json",
                             "--no-figures", "--no-progress", stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE,
                             extra_env={"TMPDIR": str(scratch)})  # fmt: skip
    deadline = time.monotonic() + 120
    running: list[Path] = []
    while process.poll() is None and not running:
        assert time.monotonic() < deadline, "no worker running a case in 2 minutes"
        # a case's folder is named by its worker's pid; its recording there: the case runs
        running = list(scratch.glob(f"{CASE_FOLDER}*-*/case.mcap"))
        time.sleep(0.05)
    assert running, f"the study ended before a case was seen running: {process.stderr.read()}"
    worker = int(running[0].parent.name[len(CASE_FOLDER) :].split("-")[0])
    os.kill(worker, signal.SIGTERM)
    stdout, err = process.communicate(timeout=180)
    assert process.returncode == 0, err
    assert "a worker process died" in err
    data = json.loads(stdout)
    assert data["counts"] == {"cases": 6, "computed": 6, "cached": 0, "failed": 0, "missing": 0}
    assert not [p.name for p in scratch.glob("augbot-case-*")]
    assert {c["eval"]["estimators"]["least_squares"]["n"] for c in data["cases"]} == {300}


def test_the_folders_of_a_worker_killed_outright_are_removed_by_the_next_case(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SIGKILL leaves a worker no time to clean up: its case folder (a half-written recording)
    is removed by the next case on the machine, once no process has its pid; a running
    process's folder, and anything else, is left alone."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    gone = subprocess.Popen(["true"])
    gone.wait()
    dead = tmp_path / f"{CASE_FOLDER}{gone.pid}-abc"
    alive = tmp_path / f"{CASE_FOLDER}{os.getppid()}-def"
    other = tmp_path / "augbot-case-notapid"
    for folder in (dead, alive, other):
        folder.mkdir()
        (folder / "case.mcap").write_bytes(b"half")
    assert sweep_case_folders() == [dead]
    assert not dead.exists() and alive.exists() and other.exists()


def test_a_glob_takes_nothing_from_the_study_s_own_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: ``**/*.mcap`` over a folder holding ``--out`` took the imports cached there for
    inputs, and a rerun had more cases than the first run."""
    good = tmp_path / "good.mcap"
    assert main(["run", "--mode", "sim", "--duration", "4", "--speed", "max", "--record",
                 str(good), "--no-progress"]) == 0  # fmt: skip
    out = tmp_path / "out"
    (out / "cache" / "imports").mkdir(parents=True)
    (out / "cache" / "imports" / "cached.mcap").write_bytes(good.read_bytes())
    path = tmp_path / "s.toml"
    path.write_text('name = "s"\n[[recordings]]\npath = "**/*.mcap"\n'
                    '[score]\nestimators = ["least_squares"]\n')  # fmt: skip
    capsys.readouterr()
    assert main(["study", str(path), "--out", str(out), "--no-figures", "--no-progress",
                 "--json"]) == 0  # fmt: skip
    data = json.loads(capsys.readouterr().out)
    assert [c["case"] for c in data["cases"]] == ["good/default"]


def test_the_time_left_is_said_in_whole_minutes_and_seconds(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Before: 90 s left read "2 min 30 s" (the minutes rounded, not floored)."""
    from augbot.cli import study as cli_study  # noqa: PLC0415

    class Run:
        outcomes = [object()] * 4

        @staticmethod
        def count(what: str) -> int:
            return 0

    class Engine:
        @staticmethod
        def slots() -> int:
            return 2

    now = [0.0]
    monkeypatch.setattr(cli_study.time, "monotonic", lambda: now[0])
    line = cli_study._progress("s", Engine())
    line(Run(), 4)
    now[0] = 90.0
    line(Run(), 2)  # 2 finished in 90 s, 2 left
    assert line.line._detail.endswith(", 1 min 30 s left")
    line.close()


def test_a_case_records_no_foxglove_scene_for_its_score_alone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A case's recording is scratch, read once for its score: the scene would cost a quarter
    of a simulation's time, and change nothing the study reports."""
    import importlib  # noqa: PLC0415

    from mcap.reader import make_reader  # noqa: PLC0415

    case_module = importlib.import_module("augbot.study.cases")  # augbot.study.cases: a function

    seen: list[set[str]] = []
    score = case_module.score

    def spying(path: Path, spec: Any) -> dict[str, Any]:
        with path.open("rb") as stream:
            summary = make_reader(stream).get_summary()
        assert summary is not None
        seen.append({c.topic for c in summary.channels.values()})
        return score(path, spec)

    monkeypatch.setattr(case_module, "score", spying)
    config = case_module.effective_config("sim", configs=(CONFIGS / "sim.toml",))
    assert config["record"]["foxglove"] is True  # the scenario's own: the key is unchanged
    task = case_module.CaseTask("key", "square", "sim", config, case_module.ScoreSpec(),
                                seed=1, duration_s=8.0)  # fmt: skip
    result = case_module.run_case(task)
    assert result["eval"]["estimators"]["ekf"]["n"] > 50
    (topics,) = seen
    assert "/estimate/ekf" in topics
    assert not [t for t in topics if t.startswith("/foxglove")]


def test_a_recording_other_than_the_study_s_is_refused_not_scored_as_it(tmp_path: Path) -> None:
    """The key holds the recording's SHA-256; a worker that reads other bytes at its path (a
    cluster machine's stale copy, a file replaced while the study runs) would have had its
    score cached and tabled as the study's recording's. Before: scored."""
    import importlib  # noqa: PLC0415

    from augbot.errors import RecordingError  # noqa: PLC0415

    case_module = importlib.import_module("augbot.study.cases")  # augbot.study.cases: a function

    theirs, ours = tmp_path / "copy.mcap", tmp_path / "study.mcap"
    for path, seed in ((theirs, 1), (ours, 2)):
        assert main(["run", "--mode", "sim", "--speed", "max", "--duration", "2", "--seed",
                     str(seed), "--record", str(path), "--no-progress"]) == 0  # fmt: skip
    config = case_module.effective_config("recording", recording=theirs)
    task = case_module.CaseTask("key", "r", "recording", config, case_module.ScoreSpec(),
                                recording=theirs,
                                recording_sha256=case_module.file_sha256(ours))  # fmt: skip
    for sent in (None, theirs.read_bytes()):  # read at its path, or its bytes sent
        with pytest.raises(RecordingError, match=r"copy\.mcap on .* is not the study's recording"):
            case_module.run_case(task, sent)
    fine = case_module.CaseTask("key", "r", "recording", config, case_module.ScoreSpec(),
                                recording=theirs,
                                recording_sha256=case_module.file_sha256(theirs))  # fmt: skip
    assert case_module.run_case(fine)["eval"]["estimators"]["least_squares"]["n"] > 10


INTERRUPTED_WORKER = """
import importlib, os, signal, sys, threading
cases = importlib.import_module("augbot.study.cases")  # the package names a function so

config = cases.effective_config("sim", configs=(sys.argv[1],))
task = cases.CaseTask("key", "square", "sim", config, cases.ScoreSpec(), seed=1, duration_s=2.0)
for delay_ms in map(int, sys.argv[2:]):  # Ctrl-C at its setting up, its loop's making, its run
    timer = threading.Timer(delay_ms / 1000, os.kill, (os.getpid(), signal.SIGINT))
    try:
        timer.start()
        cases.run_case(task)
        print("finished")
    except KeyboardInterrupt:
        print("interrupted")
"""


def test_a_case_interrupted_anywhere_ends_without_a_word() -> None:
    """Ctrl-C reaches a study's workers too, at any point of a case. Before: landing in the
    making of the run's event loop, it left a task of the run pending and its coroutine never
    awaited, which asyncio said as the worker ended (seen on a loaded machine in
    ``test_ctrl_c_keeps_what_was_done_and_a_rerun_finishes_the_rest``), or a half-made loop
    that printed a traceback when collected (seen in ``augbot replay --out-dir``'s)."""
    delays = ["0", "1", "2", "3", "5", "8", "13", "21", "34", "55", "89", "144", "233"]
    command = [sys.executable, "-c", INTERRUPTED_WORKER, str(CONFIGS / "sim.toml"), *delays]
    done = subprocess.run(command, capture_output=True, text=True, cwd=REPO, timeout=300,
                          check=False)  # fmt: skip
    assert done.stdout.split() == ["interrupted"] * len(delays), done.stderr
    for word in ("destroyed", "never awaited", "Traceback", "Exception ignored"):
        assert word not in done.stderr, done.stderr
