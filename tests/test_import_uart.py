"""import-uart on terminal captures of a DWM1001, and the parser's plausibility limits."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from augbot.cli import main
from augbot.codecs import LineError
from augbot.codecs.dwm1001 import Limits, Parsed, decode, parse_line
from augbot.recording import RecordingReader

LEC = ("DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,0.00,8.00,2.25,6.50,AN2,111C,5.00,0.00,2.25,"
       "3.24,AN3,1150,0.00,0.00,2.25,3.19,POS,2.55,2.01,1.71,98")  # fmt: skip
LEC_NO_QF = ("DIST,3,AN0,8182,7.18,0.30,0.00,0.83,AN1,1C13,0.00,3.80,0.00,3.41,"
             "AN2,CA14,6.87,4.18,0.00,6.10,POS,0.83,0.52,0.00")  # fmt: skip
LES = ("1151[5.00,8.00,2.25]=6.48 0CA8[0.00,8.00,2.25]=6.51 111C[5.00,0.00,2.25]=3.18 "
       "1150[0.00,0.00,2.25]=3.16 le_us=2576 est[2.57,1.98,1.68,100]")  # fmt: skip
LEP = "POS,2.57,2.00,1.67,97"

#: A screen log: the reset banner, the double return, prompts and echoes, log lines, a corrupt
#: line, a range of 0.00 (the module's "none"), lec with and without a quality factor, les, lep.
SESSION = [
    "DWM1001 TWR Real Time Location System",
    "Copyright :  2016-2019 LEAPS and Decawave",
    "dwm> ",
    "dwm> lec",
    LEC,
    "[000045.290 INF] uwb: tag rx",
    LEC.replace(",6.50,", ",0.00,"),
    "DIST,4,AN0,1151,5.00,8.0\x13,2.25",
    LEC_NO_QF,
    "dwm> lec",
    "dwm> les",
    LES,
    LES,
    "dwm> les",
    "dwm> lep",
    LEP,
    "dwm> ",
]


def run_import(
    tmp_path: Path, lines: list[str], *extra: str, ending: str = "\r\n"
) -> tuple[Path, str]:
    capture = tmp_path / "capture.log"
    capture.write_bytes(ending.join(lines).encode("latin-1") + ending.encode())
    out = tmp_path / "capture.mcap"
    assert main(["import-uart", str(capture), "--out", str(out), *extra]) == 0
    return out, ""


def test_a_screen_capture_keeps_every_valid_range(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = run_import(tmp_path, SESSION)
    printed = capsys.readouterr().out
    frames = [i.message for i in RecordingReader(out).messages() if i.topic == "/uwb"]
    assert [len(f.ranges) for f in frames] == [4, 3, 3, 4, 4, 0]
    assert sum(len(f.ranges) for f in frames) == 4 + 3 + 3 + 4 + 4  # every valid range kept
    assert frames[2].firmware is not None and frames[2].firmware.quality is None
    assert frames[5].firmware is not None and frames[5].firmware.quality == 97
    assert [f.stamp_ns for f in frames] == [k * 100_000_000 for k in range(6)]  # untimed: 10 Hz
    for line in ("frames: 6", "rejected: 1", "ranges_dropped: 1", "skipped_log: 1",
                 "skipped_banner: 2", "timed by: nothing"):  # fmt: skip
        assert line in printed
    diagnostics = [i.message for i in RecordingReader(out).messages() if i.topic == "/diagnostics"]
    assert {c.name: c.value for c in diagnostics[-1].counters}["frames"] == 6
    layouts = [i.message for i in RecordingReader(out).messages() if i.topic == "/anchor_config"]
    assert {a.anchor_id for a in layouts[-1].anchors} == {
        "1151", "0CA8", "111C", "1150", "8182", "1C13", "CA14"
    }  # fmt: skip


def test_a_grabserial_capture_keeps_its_times(tmp_path: Path) -> None:
    lines = [f"[{0.5 + 0.1 * k:.6f} 0.100000] {LEC}" for k in range(5)]
    lines.insert(2, "[0.650000 0.050000] dwm> ")
    out, _ = run_import(tmp_path, lines, ending="\n")
    frames = [i.message for i in RecordingReader(out).messages() if i.topic == "/uwb"]
    assert [f.stamp_ns for f in frames] == [round((0.5 + 0.1 * k) * 1e9) for k in range(5)]


def test_a_listener_capture_with_three_tags_gives_three_tags(tmp_path: Path) -> None:
    tags = ["14E2", "0A31", "5F15"]
    lines = ["dwm> lec"]
    for k in range(10):
        for i, tag in enumerate(tags):
            lines.append(f"POS,{i},{tag},{1.0 + k * 0.1:.2f},{2.0 + i:.2f},0.50,{70 + i},x0D")
    out, _ = run_import(tmp_path, lines)
    frames = [i.message for i in RecordingReader(out).messages() if i.topic == "/uwb"]
    assert Counter(f.tag_id for f in frames) == dict.fromkeys(tags, 10)
    first = {f.tag_id: f for f in frames[:3]}
    assert first["0A31"].firmware is not None and first["0A31"].firmware.position.y == 3.0
    # untimed: the three tags of one epoch share its time, epochs 0.1 s apart
    assert [f.stamp_ns for f in frames[:6]] == [0, 0, 0, 10**8, 10**8, 10**8]


def test_a_capture_without_a_frame_exits_2_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    capture = tmp_path / "empty.log"
    capture.write_text("dwm> \r\ndwm> help\r\nnonsense\r\n")
    out = tmp_path / "x.mcap"
    assert main(["import-uart", str(capture), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "empty.log: no DWM1001 frame in" in err and "rejected 1" in err
    assert not out.exists() and list(tmp_path.iterdir()) == [capture]


def test_plausibility_limits_refuse_and_count() -> None:
    counts: Counter[str] = Counter()
    limits = Limits(max_range_m=10.0, max_coordinate_m=50.0)
    far = LEC.replace(",6.44,", ",1e11,")
    frame = decode(far, 1, "t", counts, limits)
    assert frame is not None and len(frame.ranges) == 3  # the 1e11 m range dropped
    assert counts["implausible"] == 1
    with pytest.raises(LineError, match="0CA8 appears twice"):
        parse_line(LEC.replace("AN2,111C", "AN2,0CA8"))
    with pytest.raises(LineError, match=r"beyond ±50 m"):
        parse_line(LEC.replace("5.00,8.00,2.25", "5.00,1e29,2.25"), limits)
    parsed = parse_line(LEC.replace("POS,2.55,2.01", "POS,2.55,9e9"), limits)
    assert isinstance(parsed, Parsed) and parsed.firmware is None and parsed.implausible == 1
    assert len(parsed.ranges) == 4
    # a range of 1e308 m (it overflowed least squares' cost) never reaches an estimator
    huge = parse_line(LEC.replace(",6.44,", ",1e308,"))
    assert isinstance(huge, Parsed) and [r.anchor_id for r in huge.ranges] == [
        "0CA8",
        "111C",
        "1150",
    ]
    assert huge.implausible == 1
