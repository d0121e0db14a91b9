"""The scene that recordings and the live view share: the room (walls, tables, taped track), each
estimator's trail and 95 % covariance ellipse, each tag's latest ranges as circles, each
estimate's error against ground truth; its records have the fields of Foxglove's own."""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from augbot import messages
from augbot.analysis.evaluation import Track, load
from augbot.cli import main
from augbot.config import load_config
from augbot.messages import AnchorRange, Estimate, GroundTruth, Point, UwbFrame
from augbot.recording import RecordingReader
from augbot.recording import foxglove as fx
from tests.conftest import CONFIGS

ROOM = CONFIGS / "sim_room.toml"
#: χ²₂(0.95): a point on the 95 % ellipse is this far from its centre in Mahalanobis terms.
CHI2_95 = 5.991464547107979

Records = dict[str, list[tuple[int, Any]]]


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Records]:
    """A 30-s run of the room, and its Foxglove records by topic: (log time, decoded JSON)."""
    path = tmp_path_factory.mktemp("scene") / "room.mcap"
    assert main(["run", "--mode", "sim", "--config", str(ROOM), "--speed", "max", "--seed", "4",
                 "--duration", "30", "--no-progress", "--record", str(path)]) == 0  # fmt: skip
    records: Records = defaultdict(list)
    with path.open("rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            if channel.topic.startswith("/foxglove/"):
                records[channel.topic].append((message.log_time, json.loads(message.data)))
    return path, records


def sdk_fields(name: str) -> set[str]:
    messages = pytest.importorskip("foxglove.messages")
    return set(inspect.signature(getattr(messages, name)).parameters)


@pytest.mark.parametrize(
    ("record", "sdk_name"),
    [(fx.Time, "Timestamp"), (fx.Duration, "Duration"), (fx.Vector3, "Vector3"),
     (fx.Point3, "Point3"), (fx.Quaternion, "Quaternion"), (fx.Pose, "Pose"),
     (fx.Color, "Color"), (fx.PoseInFrame, "PoseInFrame"),
     (fx.FrameTransform, "FrameTransform"), (fx.SpherePrimitive, "SpherePrimitive"),
     (fx.CubePrimitive, "CubePrimitive"), (fx.TextPrimitive, "TextPrimitive"),
     (fx.ArrowPrimitive, "ArrowPrimitive"),
     (fx.LinePrimitive, "LinePrimitive"), (fx.TriangleListPrimitive, "TriangleListPrimitive"),
     (fx.SceneEntity, "SceneEntity"), (fx.SceneEntityDeletion, "SceneEntityDeletion"),
     (fx.SceneUpdate, "SceneUpdate")],
)  # fmt: skip
def test_each_record_has_the_fields_of_foxglove_s_own_schema(record: type, sdk_name: str) -> None:
    """Foxglove's 3D panel reads the JSON by these names; a misspelt one would be ignored."""
    assert {f.name for f in dataclasses.fields(record)} == sdk_fields(sdk_name)


def test_the_room_shows_its_walls_tables_and_taped_track(
    recording: tuple[Path, Records],
) -> None:
    config = load_config(ROOM)
    (_, room), *others = recording[1]["/foxglove/room"]
    assert not others  # drawn once, at the start
    entities = {e["id"]: e for e in room["entities"]}
    assert len(entities) == len(config.sim.obstacles) + 1
    for k, obstacle in enumerate(config.sim.obstacles):
        entity = entities[f"obstacle/{k}/{obstacle.name}"]
        corners = [[p["x"], p["y"]] for p in (entity["lines"][0]["points"])]
        assert corners == [list(p) for p in obstacle.points]
        if len(obstacle.points) == 2:  # a wall: a line as thick as the wall
            assert entity["lines"][0]["thickness"] == obstacle.thickness_m
            assert not entity["triangles"]
        else:  # a table: filled, its triangles covering exactly its area
            (fill,) = entity["triangles"]
            points = [(p["x"], p["y"]) for p in fill["points"]]
            triangles = [points[i : i + 3] for i in range(0, len(points), 3)]
            area = sum(abs((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])) / 2
                       for a, b, c in triangles)  # fmt: skip
            xs, ys = zip(*obstacle.points, strict=True)
            shoelace = abs(sum(xs[i] * ys[i - 1] - xs[i - 1] * ys[i] for i in range(len(xs)))) / 2
            assert area == pytest.approx(shoelace)
    tape = entities["track"]["lines"][0]
    assert tape["type"] == 1  # a closed loop
    assert [[p["x"], p["y"]] for p in tape["points"]] == [list(p) for p in config.sim.track.points]


def test_each_estimator_has_its_trail_and_its_95_percent_ellipse(
    recording: tuple[Path, Records],
) -> None:
    path, records = recording
    estimates = {e.stamp_ns: e for e in load(path).estimates["ekf"]["tag0"]}
    scenes = records["/foxglove/estimate/ekf"]
    # two a second of message time (viz.scene_hz), from the first estimate on
    assert len(scenes) == pytest.approx(2 * 30, abs=2)
    drawn: list[tuple[float, float]] = []
    unheaded = 0
    for stamp, scene in scenes:
        (entity,) = scene["entities"]
        assert entity["id"] == "ekf/tag0" and entity["frame_id"] == "room"
        estimate = estimates[stamp]
        drawn.append((round(estimate.position.x, 3), round(estimate.position.y, 3)))
        # the trail: the positions drawn over the last 5 s (viz.trail_s), to the current one
        if len(drawn) >= 2:
            trail = [(p["x"], p["y"]) for p in entity["lines"][0]["points"]]
            assert trail == drawn[-11:]
        # the ellipse: a flat sphere whose semi-axes' ends are at χ²₂(0.95) of the covariance
        (sphere,) = entity["spheres"]
        centre = sphere["pose"]["position"]
        assert (centre["x"], centre["y"]) == (estimate.position.x, estimate.position.y)
        q = sphere["pose"]["orientation"]
        angle = 2 * math.atan2(q["z"], q["w"])
        assert estimate.covariance is not None
        c = np.array(estimate.covariance).reshape(3, 3)[:2, :2]
        along = np.array([math.cos(angle), math.sin(angle)])
        across = np.array([-math.sin(angle), math.cos(angle)])
        for axis, size in ((along, sphere["size"]["x"]), (across, sphere["size"]["y"])):
            end = axis * size / 2
            assert end @ np.linalg.solve(c, end) == pytest.approx(CHI2_95, rel=1e-9)
        # the heading: an arrow from the estimate's position, turned by its yaw (the auto EKF
        # gives one while the differential-drive model is 90% probable: nearly always here)
        if estimate.yaw_rad is None:
            assert not entity["arrows"]
            unheaded += 1
            continue
        (arrow,) = entity["arrows"]
        start = arrow["pose"]["position"]
        assert (start["x"], start["y"]) == (estimate.position.x, estimate.position.y)
        q = arrow["pose"]["orientation"]
        turned = math.remainder(2 * math.atan2(q["z"], q["w"]) - estimate.yaw_rad, math.tau)
        assert turned == pytest.approx(0.0, abs=1e-9)
    assert unheaded <= 0.2 * len(scenes)
    # an estimator without a heading draws none
    assert all(not scene["entities"][0]["arrows"]
               for _, scene in records["/foxglove/estimate/least_squares"])  # fmt: skip


def test_the_latest_ranges_are_circles_about_their_anchors_at_the_tag_s_height(
    recording: tuple[Path, Records],
) -> None:
    path, records = recording
    frames = {f.stamp_ns: f for f in load(path).frames["tag0"]}
    height = load_config(ROOM).tag.height_m
    scenes = records["/foxglove/ranges"]
    assert len(scenes) == pytest.approx(2 * 30, abs=2)
    for stamp, scene in scenes:
        (entity,) = scene["entities"]
        frame = frames[stamp]
        assert len(entity["lines"]) == len(frame.ranges)
        for circle, r in zip(entity["lines"], frame.ranges, strict=True):
            a = r.position
            radius = math.sqrt(r.range_m**2 - (a.z - height) ** 2)
            for p in circle["points"]:
                assert math.hypot(p["x"] - a.x, p["y"] - a.y) == pytest.approx(radius, abs=1e-3)
                assert p["z"] == height


def test_each_estimate_s_error_is_the_one_eval_scores(recording: tuple[Path, Records]) -> None:
    path, records = recording
    data = load(path)
    track = Track(data.truth["tag0"])
    for name, by_tag in data.estimates.items():
        scored = track.errors(by_tag["tag0"])
        errors = [e["error_m"] for _, e in sorted(records[f"/foxglove/error/{name}"],
                                                   key=lambda r: r[0])]  # fmt: skip
        assert len(errors) == len(scored) > 200, name
        assert errors == pytest.approx(list(scored), abs=1e-9), name


def test_the_error_is_left_out_where_the_truth_does_not_cover_the_estimate() -> None:
    view = fx.FoxgloveView(fx.Room(), ground_truth_hz=10.0)
    for stamp, x, valid in ((0, 0.0, True), (100, 1.0, True), (200, 2.0, False), (300, 3.0, True)):
        view.convert("/ground_truth", GroundTruth(stamp, "t", x, 0.0, 0.0, valid=valid))

    def error(stamp: int) -> list[float]:
        estimate = Estimate(stamp, "t", "e", Point(0.0, 1.0, 0.0))
        return [json.loads(r)["error_m"] for topic, r, _ in view.convert("/estimate/e", estimate)
                if topic == "/foxglove/error/e"]  # fmt: skip

    assert error(50) == [pytest.approx(math.hypot(0.5, 1.0))]
    assert error(100) == [pytest.approx(math.hypot(1.0, 1.0))]
    assert error(150) == []  # next to a dropout
    assert error(301) == []  # after the last sample
    assert error(1000) == []


@pytest.mark.parametrize(
    "covariance",
    [None, (1.0,) * 3, (1.0, 1.0, 0, 1.0, 1.0, 0, 0, 0, 1.0), (math.nan, 0, 0, 0, 1, 0, 0, 0, 1)],
)
def test_no_ellipse_without_a_proper_covariance(covariance: tuple[float, ...] | None) -> None:
    """Missing, not 3×3, singular (a line, not an ellipse), not finite."""
    assert fx.covariance_ellipse(covariance) is None


# -- the shipped layout -----------------------------------------------------------------------

LAYOUT = CONFIGS / "foxglove" / "augbot.json"


def layout_references(node: Any) -> tuple[set[str], set[str]]:
    """The topics a layout's panels read, and the /diagnostics components its filters name."""
    topics: set[str] = set()
    components: set[str] = set()

    def walk(item: Any) -> None:
        if isinstance(item, dict):
            if item.get("panelType") == "ThreeDee":
                topics.update(item["config"]["topics"])
            for key in ("value", "topicPath"):
                path = item.get(key)
                if isinstance(path, str) and path.startswith("/"):
                    topics.add(path.split("{")[0].split(".")[0])
                    if '{component=="' in path:
                        components.add(path.split('{component=="')[1].split('"')[0])
            for value in item.values():
                walk(value)
        elif isinstance(item, list):
            for value in item:
                walk(value)

    walk(node)
    return topics, components


def test_the_shipped_layout_is_current() -> None:
    """Regenerate with python -m augbot.analysis.layout configs/foxglove/augbot.json."""
    from augbot.analysis.layout import build_layout  # noqa: PLC0415

    pytest.importorskip("foxglove.layouts")
    assert json.loads(LAYOUT.read_text()) == json.loads(build_layout())


def test_the_layout_reads_topics_a_recording_has(recording: tuple[Path, Records]) -> None:
    """A misspelt topic or component would leave a panel empty, silently."""
    path, records = recording
    layout = json.loads(LAYOUT.read_text())
    topics, components = layout_references(layout)
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    recorded = {c.topic for c in summary.channels.values()}
    # the room's robot carries one tag: rigid_body (a body of several) does not run there, and
    # its panels are named as every other estimator's
    bodiless = {f"/foxglove/{kind}/rigid_body" for kind in ("estimate", "pose", "error")}
    assert topics - recorded == bodiless
    ran = {item.message.component for item in RecordingReader(path).messages(["/diagnostics"])}
    ran_estimators = {f"estimator:{name}" for name in load(path).estimates}
    assert components == ran_estimators | {"estimator:rigid_body"}
    # every estimator that reported counters has its tab (one that counted nothing reports none)
    reported = {c for c in ran if c.startswith("estimator:")}
    assert reported and reported <= components
    # the 3D panel shows every estimator's pose and scene, the ranges, the room and the anchors
    for name in records_names(records):
        assert {f"/foxglove/pose/{name}", f"/foxglove/estimate/{name}"} <= topics
    assert {"/foxglove/ranges", "/foxglove/room", "/foxglove/anchors"} <= topics


def records_names(records: Records) -> set[str]:
    return {t.removeprefix("/foxglove/estimate/") for t in records
            if t.startswith("/foxglove/estimate/")}  # fmt: skip


def _frames(seed: int, count: int) -> list[UwbFrame]:
    """Frames of every kind a recording may hold: anchors near and far, above and below the tag,
    ranges short of the height, zero, huge, not finite; numpy's floats (as a simulation's);
    tags with characters JSON escapes."""
    rng = np.random.default_rng(seed)
    odd = [0.0, 1e-9, 3e-5, 1e20, math.inf, math.nan, -1.0]
    frames = []
    for k in range(count):
        ranges = []
        for j in range(int(rng.integers(0, 7))):
            x, y = rng.uniform(-25, 25, 2)  # numpy's
            where = Point(x, y, float(rng.choice([0.0, 2.0, 9.5])))
            if k % 3:
                where = Point(float(x), float(y), where.z)
            r = float(rng.uniform(0, 40)) if rng.random() < 0.8 else float(rng.choice(odd))
            ranges.append(AnchorRange(f"a{j}", where, r))
        tag = ["tag0", 'b\u00e9"\\n'][k % 2]
        frames.append(UwbFrame(int(rng.integers(0, 10**13)), tag, tuple(ranges)))
    return frames


@pytest.mark.parametrize("height", [0.15, 0.0, 2.0, -0.5, 3e-5, 1e16])
def test_the_range_circles_written_out_are_the_records_own_bytes(height: float) -> None:
    """The scene writes the range circles' JSON out (the records cost five times as much): the
    same bytes as the records it stands for, to the byte, whatever the frame."""
    view = fx.FoxgloveView(fx.Room(tag_height_m=height), ground_truth_hz=10.0)
    written = 0
    for frame in _frames(int(height * 1000) % 97, 400):
        fast = view._ranges(frame)
        got = bytes(fast) if isinstance(fast, bytes) else messages.encode(fast)
        assert got == messages.encode(view._ranges_records(frame))
        written += isinstance(fast, fx.EncodedScene)
    assert written > (300 if fx._plain(height) is not None else -1)


def test_each_error_written_out_is_the_record_s_own_bytes(tmp_path: Path) -> None:
    """One error record per estimate, written out: the bytes of :class:`EstimateError`; one
    whose number takes an exponent is the record itself (and a file takes both on one topic)."""
    view = fx.FoxgloveView(fx.Room(), ground_truth_hz=10.0)
    for stamp in (0, 10**8):
        view.convert("/ground_truth", GroundTruth(stamp, 'b\u00e9"', 0.0, 0.0, 0.0))
    out = []
    for dy in (0.3, 0.0, 2e-7, 1e16, 1234.5678):
        estimate = Estimate(5 * 10**7, 'b\u00e9"', "e", Point(0.0, dy, 0.0))
        [error] = [
            r for t, r, _ in view.convert("/estimate/e", estimate) if t.startswith(fx.ERROR_PREFIX)
        ]
        record = fx.EstimateError(fx.Time.of(estimate.stamp_ns), estimate.tag_id, abs(dy))
        if isinstance(error, bytes):
            assert bytes(error) == messages.encode(record)
        else:
            assert error == record
        out.append(error)
    assert [isinstance(e, bytes) for e in out] == [True, True, False, False, True]
    from augbot.recording import RecordingWriter  # noqa: PLC0415

    with RecordingWriter(tmp_path / "both.mcap") as writer:
        for first in (out[2], *out):  # the record first: the topic then takes both
            writer.write_record(fx.ERROR_PREFIX + "e", first, 5 * 10**7)
    with (tmp_path / "both.mcap").open("rb") as stream:
        read = [json.loads(m.data)["error_m"] for _, _, m in make_reader(stream).iter_messages()]
    assert read == [2e-7, 0.3, 0.0, 2e-7, 1e16, 1234.5678]
