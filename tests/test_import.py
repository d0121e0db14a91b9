"""import-csv on real data (a cut of the LIAS planar dataset), on long logs, and on bad input."""

from __future__ import annotations

import json
import math
import shutil
from collections import Counter
from pathlib import Path

import pytest

from augbot.cli import main
from augbot.recording import RecordingReader
from tests.conftest import CONFIGS, only_estimators

CUT = Path(__file__).resolve().parent / "data" / "lias_planar_cut"
SPEC = CONFIGS / "import" / "lias_planar.toml"


def import_cut(tmp_path: Path, *extra: str, data: Path = CUT) -> Path:
    out = tmp_path / "lias.mcap"
    assert main(["import-csv", str(SPEC), "--data", str(data), "--out", str(out), *extra]) == 0
    return out


def eval_json(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:  # type: ignore[type-arg]
    capsys.readouterr()
    assert main(["eval", str(path), "--json"]) == 0
    result: dict = json.loads(capsys.readouterr().out)  # type: ignore[type-arg]
    return result


@pytest.fixture
def replayed_cut(trolley_cut_replayed: tuple[Path, dict]) -> tuple[Path, dict]:  # type: ignore[type-arg]
    """The cut imported with the shipped spec, replayed, and its ``eval --json`` (made once per
    run: :func:`tests.conftest.trolley_cut_replayed`)."""
    return trolley_cut_replayed


def test_the_dataset_imports_as_three_tags_each_with_its_own_truth(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = import_cut(tmp_path)
    printed = capsys.readouterr().out
    assert "tags: t0, t1, t2" in printed
    assert "left out: 3 range blank" in printed  # the cut has three blank cells
    items = list(RecordingReader(out).messages())
    frames = [i.message for i in items if i.topic == "/uwb"]
    assert {f.tag_id for f in frames} == {"t0", "t1", "t2"}
    assert len(frames) == 3 * 3000
    assert sum(len(f.ranges) for f in frames) == 3000 * 24 - 3
    first = frames[0]
    assert first.tag_id == "t0" and [r.range_m for r in first.ranges][:3] == [4.09, 1.46, 3.72]
    assert [r.anchor_id for r in first.ranges] == [f"a{i}" for i in range(8)]
    stamps = [i.message.stamp_ns for i in items]
    assert stamps == sorted(stamps)  # written in time order
    truth = [i.message for i in items if i.topic == "/ground_truth"]
    by_tag = {t: [g for g in truth if g.tag_id == t] for t in ("t0", "t1", "t2")}
    assert len(by_tag["t0"]) == len(by_tag["t1"]) == len(by_tag["t2"]) > 3000
    # each tag at its lever arm: t0 and t1 stand 0.2826 m apart on the trolley
    for a, b in zip(by_tag["t0"][::500], by_tag["t1"][::500], strict=True):
        assert math.hypot(a.x - b.x, a.y - b.y) == pytest.approx(0.2826, abs=1e-4)
    # 2022-08-15 9:37:27.039 in Shenzhen (+08:00)
    assert frames[0].stamp_ns == 1_660_527_447_039_000_000


def test_least_squares_scores_each_tag_within_a_quarter_metre_and_calibration_helps(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    replayed_cut: tuple[Path, dict],  # type: ignore[type-arg]
) -> None:
    result = json.loads(json.dumps(replayed_cut[1]))  # a copy: the test pops from it
    # real data: the bound takes each anchor's noise from its measured spread about its per-link
    # bias, never from the simulator's section (0.5 m there would give about 0.48 m)
    assert result["crlb_noise"] == "measured_residuals"
    assert 0.01 < result["crlb_rmse_m"] < 0.06
    assert set(result["refused"]) == {"least_squares", "ekf", "ekf_smoothed", "rigid_body"}
    assert all(r["frames_without_estimate"] <= 0.01 * r["frames_in"]
               for name, r in result["refused"].items() if name != "ekf_smoothed")  # fmt: skip
    assert "frames_in" not in result["refused"]["ekf_smoothed"]  # it answers at the end
    assert set(result["tags"]) == {"t0", "t1", "t2", "trolley"}  # no decawave here
    trolley = result["tags"].pop("trolley")
    assert set(trolley) == {"rigid_body"}  # the body's own estimator, the body's own truth
    assert trolley["rigid_body"]["rmse_m"] < 0.25
    for tag, stats in result["tags"].items():
        assert 0.05 < stats["least_squares"]["rmse_m"] < 0.25, tag
        # the spec's holonomic EKF is no worse than least squares on a trolley pushed sideways
        assert stats["ekf"]["rmse_m"] <= stats["least_squares"]["rmse_m"], tag
    # calibrated on the first half, replayed on the second
    first, second = tmp_path / "h1.mcap", tmp_path / "h2.mcap"
    for flags, path in ((["--to", "15"], first), (["--from", "15"], second)):
        arguments = ["import-csv", str(SPEC), "--data", str(CUT), "--out", str(path), *flags]
        assert main(arguments) == 0
    fragment = tmp_path / "h1.calibration.toml"
    assert main(["calibrate", str(first), "--out", str(fragment)]) == 0
    calibrated = tmp_path / "h2_calibrated.mcap"
    # the two it scores: the EKFs (the costly part) are held to least squares above
    scored = only_estimators("least_squares", "rigid_body")
    assert main(["replay", str(second), "--config", str(fragment), "--record", str(calibrated),
                 "--no-progress", *scored]) == 0  # fmt: skip
    after = eval_json(calibrated, capsys)
    assert after["tags"].pop("trolley")["rigid_body"]["rmse_m"] < 0.10
    for tag, stats in after["tags"].items():
        assert stats["least_squares"]["rmse_m"] < 0.10, tag


def test_invalid_ground_truth_rows_are_kept_and_not_scored(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    replayed_cut: tuple[Path, dict],  # type: ignore[type-arg]
) -> None:
    data = tmp_path / "data"
    shutil.copytree(CUT, data)
    mocap = data / "motion_capture_dynamic_exp_mid.csv"
    lines = mocap.read_text().splitlines()
    for k in range(1000, 1250):  # two seconds of dropout: the body lost by the cameras
        fields = lines[k].split(",")
        lines[k] = ",".join([fields[0], "nan", "nan", "nan", *fields[4:]])
    mocap.write_text("\n".join(lines) + "\n")
    out = import_cut(tmp_path, data=data)
    assert "left out: 250 ground truth rows invalid (kept, not scored)" in capsys.readouterr().out
    replayed = tmp_path / "replayed.mcap"
    assert main(["replay", str(out), "--record", str(replayed), "--no-progress",
                 *only_estimators("least_squares")]) == 0  # fmt: skip
    gapped = eval_json(replayed, capsys)["estimators"]["least_squares"]
    full = replayed_cut[1]["estimators"]["least_squares"]  # the same cut, its truth whole
    missing = full["n"] - gapped["n"]
    assert 3 * 190 <= missing <= 3 * 215  # about 2 s of 100 Hz frames for 3 tags


def test_a_long_log_groups_ranges_into_epochs(tmp_path: Path) -> None:
    anchors = {"A": (0.0, 0.0, 2.0), "B": (10.0, 0.0, 2.0), "C": (0.0, 10.0, 2.0)}
    rows = ["time_ms,tag,anchor,range_mm"]
    for k in range(20):
        t = 1000 + 100 * k
        for offset, anchor in zip((0, 3, 7), anchors, strict=True):
            rows.append(f"{t + offset},robot,{anchor},{5000 + k}")
    rows.append(f"{1000 + 100 * 19 + 9},robot,A,5100")  # a second range of A in the last epoch
    rows.append(f"{1000 + 100 * 19 + 11},robot,B,")  # a blank one
    (tmp_path / "ranges.csv").write_text("\n".join(rows) + "\n")
    spec = tmp_path / "long.toml"
    spec.write_text(
        '[ranges]\nfile = "ranges.csv"\nlayout = "long"\nunit = "mm"\n'
        'time = { column = "time_ms", format = "ms" }\n'
        'long = { tag = "tag", anchor = "anchor", range = "range_mm", epoch_window_ms = 20 }\n'
        + "".join(f'[[anchors]]\nid = "{a}"\nposition = {list(p)}\n' for a, p in anchors.items())
    )
    out = tmp_path / "long.mcap"
    assert main(["import-csv", str(spec), "--out", str(out)]) == 0
    frames = [i.message for i in RecordingReader(out).messages() if i.topic == "/uwb"]
    assert len(frames) == 20
    assert {f.tag_id for f in frames} == {"robot"}
    assert [f.stamp_ns for f in frames] == [(1000 + 100 * k) * 1_000_000 for k in range(20)]
    assert all([r.anchor_id for r in f.ranges] == ["A", "B", "C"] for f in frames)
    assert frames[3].ranges[0].range_m == pytest.approx(5.003)


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (("UWB_dynamic_exp_mid.csv", 5, "yesterday-ish"), "row 6, time column 1: 'yesterday-ish'"),
        (("spec", 'layout = "wide"', 'layout = "diagonal"'), "ranges.layout"),
        (("spec", 'column = "time"', 'column = "clock"'), "has no column 'clock'"),
        (("spec", "max_range_m = 30.0", "max_range_m = 30.0\nmax_rang_m = 1"), "max_rang_m"),
    ],
)
def test_bad_input_exits_2_naming_file_row_and_field_and_writes_nothing(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    change: tuple[str, object, str],
    expected: str,
) -> None:
    data = tmp_path / "data"
    shutil.copytree(CUT, data)
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC.read_text())
    target, where, what = change
    if target == "spec":
        spec.write_text(spec.read_text().replace(str(where), what, 1))
    else:
        path = data / target
        lines = path.read_text().splitlines()
        assert isinstance(where, int)
        lines[where] = what + lines[where][lines[where].index(",") :]
        path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out.mcap"
    capsys.readouterr()
    assert main(["import-csv", str(spec), "--data", str(data), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert expected in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists() and not (tmp_path / "out.mcap.partial").exists()


def test_info_says_what_a_recording_holds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = import_cut(tmp_path)
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    truth = Counter(
        i.message.tag_id for i in RecordingReader(out).messages() if i.topic == "/ground_truth"
    )
    assert truth["t0"] > 3700
    # each tag's frames and truth, and the trolley's own truth (the spec's ground_truth.body)
    assert summary["tags"] == {
        **{tag: 3000 + truth[tag] for tag in ("t0", "t1", "t2")},
        "trolley": truth["t0"],
    }
    assert summary["topics"]["/uwb"]["count"] == 9000
    assert summary["topics"]["/uwb"]["rate_hz"] == pytest.approx(300, rel=0.01)
    assert summary["duration_s"] == pytest.approx(31.0, abs=0.1)  # the truth runs 1 s past
    assert summary["data_mode"] == "import" and not summary["truncated"]
    assert summary["config"]["tag"]["height_m"] == 0.97
    assert sorted(summary["config"]["anchors"]) == [f"a{i}" for i in range(8)]
    # cut short: info says so, and still counts what was read
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(out.read_bytes()[: out.stat().st_size // 2])
    assert main(["info", str(cut)]) == 0
    text = capsys.readouterr().out
    assert "TRUNCATED" in text and "/uwb" in text


def test_imu_columns_import_in_si_units_beside_one_tags_wide_ranges(tmp_path: Path) -> None:
    anchors = {"A": (0.0, 0.0, 2.0), "B": (10.0, 0.0, 2.0), "C": (0.0, 10.0, 2.0)}
    (tmp_path / "ranges.csv").write_text(
        "t,rA,rB,rC\n" + "".join(f"{k * 0.1:.1f},5.0,6.0,7.0\n" for k in range(10))
    )
    (tmp_path / "imu.csv").write_text(
        "t_ms,ax,ay,az,gx,gy,gz,qx,qy,qz,qw\n"
        + "".join(f"{k * 20},0.1,0.0,1.0,0,0,90,0,0,0.7071068,0.7071068\n" for k in range(50))
        + "1000,nan,0,1,0,0,0,0,0,0,1\n"
    )
    spec = tmp_path / "imu.toml"
    spec.write_text(
        '[ranges]\nfile = "ranges.csv"\nlayout = "wide"\ntags = ["cart"]\n'
        'time = { column = "t", format = "s" }\n'
        'wide = { columns = { A = "rA", B = "rB", C = "rC" } }\n'
        + "".join(f'[[anchors]]\nid = "{a}"\nposition = {list(p)}\n' for a, p in anchors.items())
        + '[imu]\nfile = "imu.csv"\ntime = { column = "t_ms", format = "ms" }\n'
        'accel = ["ax", "ay", "az"]\naccel_unit = "g"\ngyro = ["gx", "gy", "gz"]\n'
        'gyro_unit = "deg/s"\n'
        'orientation = { columns = ["qx", "qy", "qz", "qw"], order = "xyzw" }\n'
    )
    out = tmp_path / "imu.mcap"
    assert main(["import-csv", str(spec), "--out", str(out)]) == 0
    items = list(RecordingReader(out).messages())
    frames = [i.message for i in items if i.topic == "/uwb"]
    samples = [i.message for i in items if i.topic == "/imu"]
    assert len(frames) == 10 and {f.tag_id for f in frames} == {"cart"}
    assert [r.range_m for r in frames[0].ranges] == [5.0, 6.0, 7.0]
    assert len(samples) == 50  # the row with a nan is left out (and counted)
    first = samples[0]
    assert first.tag_id == "cart"
    assert first.linear_acceleration.x == pytest.approx(0.980665)
    assert first.linear_acceleration.z == pytest.approx(9.80665)
    assert first.angular_velocity.z == pytest.approx(math.pi / 2)
    assert (first.orientation.z, first.orientation.w) == pytest.approx((0.7071068, 0.7071068))
    assert samples[1].stamp_ns - samples[0].stamp_ns == 20_000_000


def test_an_import_does_not_write_over_a_file_unless_told(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """As ``run`` and ``replay`` refuse an existing --record without --overwrite."""
    out = tmp_path / "taken.mcap"
    out.write_bytes(b"someone's file")
    arguments = ["import-csv", str(SPEC), "--data", str(CUT), "--out", str(out), "--to", "2"]
    assert main(arguments) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"someone's file"
    assert main([*arguments, "--overwrite"]) == 0
    assert sum(1 for _ in RecordingReader(out).messages(["/uwb"])) > 100
