"""import-csv on the layouts public datasets use, each written here by the test: a file per
anchor with the anchors in YAML and 3D truth on every row (a drone's); space-separated mixed
rows carrying each anchor's position and no tag (a wheeled robot's log). Each imports, replays,
and its least squares fixes equal a scipy solve of the same frames; what cannot make a
recording worth replaying is exit 2 with what is missing."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares

from augbot.cli import main
from augbot.errors import RecordingError
from augbot.importers.tables import read_anchors_file
from augbot.messages import Estimate, UwbFrame
from augbot.recording import RecordingReader

DRONE_ANCHORS = {
    "0": (0.0, 0.0, 0.0), "1": (6.0, 0.0, 2.2), "2": (6.0, 6.0, 0.0), "3": (0.0, 6.0, 2.2),
    "4": (3.0, -0.5, 2.2), "5": (6.5, 3.0, 0.0), "6": (3.0, 6.5, 2.2), "7": (-0.5, 3.0, 0.0),
}  # fmt: skip
T0 = 1_700_000_000.0  # the drone's log is in Unix seconds


def drone_pose(t: float) -> tuple[float, float, float]:
    """A slow circle at 1 m, rising and falling by 30 cm."""
    return (3 + 1.5 * math.cos(0.3 * t), 3 + 1.5 * math.sin(0.3 * t), 1.0 + 0.3 * math.sin(0.5 * t))


def write_drone(folder: Path, seconds: float = 20.0) -> None:
    """``anchor_<id>.csv`` per anchor: t, range, and the true x, y, z on every row, each anchor
    5 ms after the last in a 10 Hz cycle; the anchors in ``anchors.yaml``."""
    rng = np.random.default_rng(3)
    folder.mkdir(parents=True, exist_ok=True)
    for k, (anchor, position) in enumerate(DRONE_ANCHORS.items()):
        rows = ["t,range,x,y,z"]
        for j in range(int(seconds * 10)):
            t = 0.1 * j + 0.005 * k
            x, y, z = drone_pose(t)
            r = math.dist(position, (x, y, z)) + rng.normal(0, 0.01)
            rows.append(f"{T0 + t:.4f},{r:.4f},{x:.4f},{y:.4f},{z:.4f}")
        (folder / f"anchor_{anchor}.csv").write_text("\n".join(rows) + "\n")
    text = "".join(f"'{a}': [{p[0]}, {p[1]}, {p[2]}]\n" for a, p in DRONE_ANCHORS.items())
    (folder / "anchors.yaml").write_text(text)


DRONE_SPEC = """
name = "a drone, a file per anchor"
anchors_file = "anchors.yaml"

[ranges]
file = "anchor_*.csv"
anchor_from_name = "anchor_(\\\\w+)\\\\.csv"
layout = "long"
time = { column = "t", format = "s" }
long = { range = "range", epoch_window_ms = 50 }
tags = ["drone"]

[ground_truth]
file = "anchor_*.csv"
time = { column = "t", format = "s" }
position = ["x", "y", "z"]

[config.estimators.least_squares]
dimensions = 3
robust = "none"
"""


def run_quietly(arguments: list[str]) -> tuple[int, str]:
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(arguments)
    return code, printed.getvalue()


def import_and_replay(spec: Path, data: Path, folder: Path) -> tuple[Path, str]:
    imported, replayed = folder / "imported.mcap", folder / "replayed.mcap"
    code, printed = run_quietly(["import-csv", str(spec), "--data", str(data),
                                 "--out", str(imported)])  # fmt: skip
    assert code == 0
    assert main(["replay", str(imported), "--record", str(replayed), "--no-progress"]) == 0
    return replayed, printed


def scipy_fix(frame: UwbFrame, start: np.ndarray, fixed_z: float | None = None) -> np.ndarray:
    """The same frame solved by scipy (3D, or in the plane at ``fixed_z``)."""
    anchors = np.array([[r.position.x, r.position.y, r.position.z] for r in frame.ranges])
    measured = np.array([r.range_m for r in frame.ranges])

    def residuals(p: np.ndarray) -> np.ndarray:
        point = p if fixed_z is None else np.array([p[0], p[1], fixed_z])
        return np.linalg.norm(anchors - point, axis=1) - measured

    guess = start if fixed_z is None else start[:2]
    return least_squares(residuals, guess, xtol=1e-12, ftol=1e-12, gtol=1e-12).x  # type: ignore[no-any-return]


def fixes_and_frames(path: Path) -> tuple[list[Estimate], dict[tuple[int, str], UwbFrame]]:
    items = list(RecordingReader(path).messages())
    frames = {(i.message.stamp_ns, i.message.tag_id): i.message for i in items if i.topic == "/uwb"}
    fixes = [i.message for i in items if i.topic == "/estimate/least_squares"]
    return fixes, frames


def eval_json(path: Path) -> dict:  # type: ignore[type-arg]
    code, printed = run_quietly(["eval", str(path), "--json"])
    assert code == 0
    result: dict = json.loads(printed)  # type: ignore[type-arg]
    return result


def test_a_drone_s_file_per_anchor_with_yaml_anchors_and_3d_truth(tmp_path: Path) -> None:
    data = tmp_path / "drone"
    write_drone(data)
    spec = tmp_path / "drone.toml"
    spec.write_text(DRONE_SPEC)
    replayed, printed = import_and_replay(spec, data, tmp_path)
    assert "read: 8 range file(s), 8 ground truth file(s)" in printed
    assert "frames per tag: drone 200" in printed
    assert "ranges per anchor: 0 200, 1 200, 2 200, 3 200, 4 200, 5 200, 6 200, 7 200" in printed
    fixes, frames = fixes_and_frames(replayed)
    assert len(frames) == 200
    assert all(len(f.ranges) == 8 for f in frames.values())
    assert len(fixes) >= 195
    for fix in fixes:
        frame = frames[(fix.stamp_ns, fix.tag_id)]
        solved = scipy_fix(frame, np.array([3.0, 3.0, 1.0]))
        found = np.array([fix.position.x, fix.position.y, fix.position.z])
        assert np.linalg.norm(found - solved) < 0.001, fix.stamp_ns
    result = eval_json(replayed)
    # the truth's z was kept: a 3D score, and it is the drone's real error, not the plane's
    assert result["estimators_3d"]["least_squares"]["rmse_m"] < 0.05
    assert result["estimators"]["least_squares"]["rmse_m"] < 0.03


WHEELED_ANCHORS = [(0.0, 0.0, 1.8), (8.0, 0.0, 2.0), (8.0, 6.0, 1.9), (0.0, 6.0, 2.1)]


def write_wheeled(folder: Path, seconds: float = 20.0) -> None:
    """One space-separated log: ``UWB t range ax ay az`` rows (one anchor each, round robin at
    40 Hz), ``ODOM t x y yaw`` rows between them, ``GT t x y`` rows at 20 Hz; no tag column."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = []
    for j in range(int(seconds * 40)):
        t = 0.025 * j
        x, y = 4 + 2 * math.cos(0.2 * t), 3 + 2 * math.sin(0.2 * t)
        a = WHEELED_ANCHORS[j % 4]
        r = math.dist(a, (x, y, 0.2))
        lines.append(f"UWB  {t:.3f}  {r:.4f}  {a[0]:.2f} {a[1]:.2f} {a[2]:.2f}")
        lines.append(f"ODOM {t:.3f} {x:.3f} {y:.3f} 0.0")
        if j % 2 == 0:
            lines.append(f"GT {t:.3f} {x:.4f} {y:.4f}")
    (folder / "log.txt").write_text("\n".join(lines) + "\n")


WHEELED_SPEC = """
name = "a wheeled robot's log"

[ranges]
file = "log.txt"
header = false
delimiter = "whitespace"
select = { column = 1, equals = "UWB" }
layout = "long"
time = { column = 2, format = "s", offset_s = 1000.0 }
# four anchors in turn, one every 25 ms: one epoch is a whole turn
long = { range = 3, anchor_position = [4, 5, 6], epoch_window_ms = 90 }

[ground_truth]
file = "log.txt"
header = false
delimiter = "whitespace"
select = { column = 1, equals = "GT" }
time = { column = 2, format = "s", offset_s = 1000.0 }
position = [3, 4]

[config.tag]
height_m = 0.2
"""


def test_space_separated_mixed_rows_with_each_anchor_s_position_and_no_tag(
    tmp_path: Path,
) -> None:
    data = tmp_path / "robot"
    write_wheeled(data)
    spec = tmp_path / "wheeled.toml"
    spec.write_text(WHEELED_SPEC)
    replayed, printed = import_and_replay(spec, data, tmp_path)
    assert "ranges: 1200 row(s) of other kinds passed over (select)" in printed  # ODOM, GT
    assert "ranges per anchor: A1 200, A2 200, A3 200, A4 200" in printed
    assert "frames per tag: tag0 200" in printed
    layout = next(i.message for i in RecordingReader(replayed).messages()
                  if i.topic == "/anchor_config")  # fmt: skip
    positions = [(a.position.x, a.position.y, a.position.z) for a in layout.anchors]
    assert positions == WHEELED_ANCHORS  # named by first appearance, placed as their rows say
    fixes, frames = fixes_and_frames(replayed)
    assert len(fixes) >= 195
    for fix in fixes:
        frame = frames[(fix.stamp_ns, fix.tag_id)]
        solved = scipy_fix(frame, np.array([4.0, 3.0, 0.2]), fixed_z=0.2)
        assert math.dist((fix.position.x, fix.position.y), solved) < 0.001, fix.stamp_ns
    result = eval_json(replayed)
    # the epoch's four ranges span 75 ms of a 0.4 m/s drive: a centimetre or so of error
    assert result["estimators"]["least_squares"]["rmse_m"] < 0.05


def one_line_error(arguments: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    capsys.readouterr()
    assert main(arguments) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        # one file of a file-per-anchor set: not a one-sided recording
        ('file = "anchor_*.csv"', 'file = "anchor_3.csv"',
         ["ranges from 1 anchor(s) only (3)", "a list or a glob"]),
        ('"anchor_*.csv"', '"uwb_*.csv"', ["ranges.file: 'uwb_*.csv' matches no file in"]),
        # the tag column pointed at a number: every row is of a tag not listed
        ('long = { range = "range"', 'long = { tag = "z", range = "range"',
         ["no usable range", "range of a tag not in ranges.tags ('1.0000')"]),
        ('position = ["x", "y", "z"]', "position = [10, 11, 12]",
         ["ground_truth: no valid sample in anchor_*.csv", "240 row(s) read"]),
        ('time = { column = "t", format = "s" }\nposition',
         'time = { column = "t", format = "ms" }\nposition',
         ["do not overlap in time", "time.offset_s"]),
        ('position = ["x", "y", "z"]', 'position = ["x", "y", "z"]\nvalid_column = "nothing"',
         ["has no column 'nothing'"]),
    ],
)  # fmt: skip
def test_a_spec_that_cannot_make_a_recording_worth_replaying_is_exit_2_saying_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, expected: list[str]
) -> None:
    data = tmp_path / "drone"
    write_drone(data, seconds=3)
    spec = tmp_path / "spec.toml"
    assert old in DRONE_SPEC
    spec.write_text(DRONE_SPEC.replace(old, new, 1))
    out = tmp_path / "x.mcap"
    err = one_line_error(["import-csv", str(spec), "--data", str(data), "--out", str(out)], capsys)
    for text in expected:
        assert text in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("a.yaml", "a0: [0, 0, 2]\na1: {x: 5, y: 0, z: 2}\na2: {position: [0, 5, 2.5]}\n"),
        ("a.yml", "nodes:\n  - {name: a0, x: 0, y: 0, z: 2}\n  - {id: a1, pos: [5, 0, 2]}\n"
                  "  - {label: a2, X: 0, Y: 5, Z: 2.5}\n"),
        ("a.json", '{"anchors": [{"anchor_id": "a0", "position": [0, 0, 2]},'
                   '{"id": "a1", "x": 5, "y": 0, "z": 2}, {"id": "a2", "xyz": [0, 5, 2.5]}]}'),
        ("a.csv", "name,Z,X,Y\na0,2,0,0\na1,2,5,0\na2,2.5,0,5\n"),
        ("b.csv", "a0,0,0,2\na1,5,0,2\na2,0,5,2.5\n"),
    ],
)  # fmt: skip
def test_anchors_files_in_the_shapes_datasets_use(tmp_path: Path, name: str, text: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    found = read_anchors_file(path)
    assert {a: (p.x, p.y, p.z) for a, p in found.items()} == {
        "a0": (0.0, 0.0, 2.0), "a1": (5.0, 0.0, 2.0), "a2": (0.0, 5.0, 2.5)
    }  # fmt: skip


@pytest.mark.parametrize(
    ("name", "text", "expected"),
    [
        ("a.yaml", "a0: [0, 0]\n", "anchor a0: expected its x, y, z"),
        ("a.yaml", "- {x: 1, y: 2, z: 3}\n", "anchor 1: no id"),
        ("a.yaml", "a0: [0, 0, 1\n", "not valid YAML"),
        ("a.csv", "name,east,north,up\na0,1,2,3\n", "its header needs an id column"),
        ("a.csv", "a0,1,2,three\n", "row 1: an anchor needs an id and x, y, z"),
    ],
)
def test_an_anchors_file_that_cannot_be_read_names_the_anchor(
    tmp_path: Path, name: str, text: str, expected: str
) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(RecordingError, match=expected):
        read_anchors_file(path)


def test_eval_of_a_replay_without_estimates_says_why_each_estimator_gave_none(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from augbot.estimators import ESTIMATORS  # noqa: PLC0415

    data = tmp_path / "robot"
    write_wheeled(data, seconds=3)
    spec = tmp_path / "wheeled.toml"
    spec.write_text(WHEELED_SPEC)
    imported, replayed = tmp_path / "imported.mcap", tmp_path / "replayed.mcap"
    code, _ = run_quietly(["import-csv", str(spec), "--data", str(data), "--out", str(imported)])
    assert code == 0
    off = [f"estimators.{name}.enabled=false" for name in ESTIMATORS if name != "decawave"]
    sets = [a for o in off for a in ("--set", o)]
    assert main(["replay", str(imported), "--record", str(replayed), "--no-progress",
                 "--set", "estimators.decawave.enabled=true", *sets]) == 0  # fmt: skip
    err = one_line_error(["eval", str(replayed)], capsys)
    assert "it is the recording of a replay" in err
    assert "decawave: 30 UWB frame(s) in, no_firmware_estimate 30" in err
    assert "replay it to compute" not in err


def test_a_log_s_date_times_read_as_strptime_reads_them() -> None:
    """The date-times ISO 8601 does not take (``2022-08-15 9:37:27.039``, the trolley's) are read
    without ``strptime`` (a fifth of a large import's time): every one of thousands, valid or not,
    gives the datetime ``strptime`` gives, or the same refusal."""
    import datetime  # noqa: PLC0415
    import random  # noqa: PLC0415

    from augbot.importers.tables import _datetime  # noqa: PLC0415 - the parser itself

    def strptime(text: str) -> datetime.datetime | None:
        for pattern in ("%Y-%m-%d %H:%M:%S.%f", "%Y-%m-%d %H:%M:%S", "%Y/%m/%d %H:%M:%S.%f"):
            with contextlib.suppress(ValueError):
                return datetime.datetime.strptime(text, pattern)
        return None

    rng = random.Random(7)

    def field(low: int, high: int) -> str:
        value = str(rng.randint(low, high))
        return value.zfill(2) if rng.random() < 0.5 else value

    texts = [
        "2022-08-15 9:37:27.039", "2022-08-15 9:37:27", "2022-8-5 0:0:0.5",
        "2024-02-29 23:59:59.999999", "2023-02-29 1:2:3", "2022-08-15 24:00:00",
        "2022-08-15 9:60:00", "2022-08-15 9:37:60", "2022-08-15 9:37:27.1234567",
        "2022-08-15  9:37:27", "2022-08-15 9:37:27.", "2022/08/15 9:37:27.5", "22-08-15 9:37:27",
        "2022-13-01 1:00:00", "2022-00-10 1:00:00", "2022-08-00 1:00:00",
    ]  # fmt: skip
    for _ in range(4000):
        fraction = (
            "." + str(rng.randint(0, 10**6 - 1)).zfill(rng.randint(1, 7))
            if rng.random() < 0.7
            else ""
        )
        texts.append(f"{rng.randint(1990, 2040)}-{field(0, 13)}-{field(0, 32)} {field(0, 25)}:"
                     f"{field(0, 61)}:{field(0, 62)}{fraction}")  # fmt: skip
    read = 0
    for text in texts:
        expected = strptime(text)
        refusal = ""
        try:
            got: datetime.datetime | None = _datetime(text)
        except ValueError as exc:
            got, refusal = None, str(exc)
        assert got is not None or refusal == f"{text!r} is not a date-time"
        if got is not None and expected is None:  # ISO 8601 where strptime refuses: its own way
            assert got == datetime.datetime.fromisoformat(text), text
            continue
        assert got == expected, text
        read += got is not None
    assert read > 1000  # the valid ones are many
