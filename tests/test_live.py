"""The live view: a real WebSocket client speaking the Foxglove protocol against `--live`."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import socket
import struct
import subprocess
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from augbot.recording import RecordingReader
from tests.broker import free_port
from tests.conftest import CONFIGS, augbot_process, estimates_by_topic

websockets = pytest.importorskip("websockets")
SUBPROTOCOL = "foxglove.sdk.v1"


async def connect(port: int, **options: Any) -> Any:
    """A client connection to the live view on ``port``, retrying while its server starts."""
    for _ in range(1500):
        try:
            return await websockets.connect(
                f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None, **options
            )
        except OSError:
            await asyncio.sleep(0.02)
    raise AssertionError(f"no live view on port {port}")


async def frames(connection: Any, seconds: float) -> AsyncIterator[Any]:
    """Each frame the server sends for ``seconds`` (or until it closes the connection)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        try:
            yield await asyncio.wait_for(connection.recv(), max(end - loop.time(), 0.01))
        except (TimeoutError, websockets.ConnectionClosed):
            return


async def watch(
    port: int,
    topics: set[str],
    seconds: float,
    late_s: float = 0.0,
    until: Callable[[list[Any]], bool] | None = None,
) -> tuple[dict[str, Any], list[Any]]:
    """Connect (retrying while the server starts; ``late_s`` after it has), subscribe to
    ``topics``, collect until the server goes (at the end of the run) or ``until(received)``
    holds, for ``seconds`` at most (a guard, never the test's measure): the advertised channels
    by topic, and (topic, log time, payload) received."""
    connection = await connect(port)
    if late_s:
        await connection.close()
        await asyncio.sleep(late_s)
        connection = await connect(port)
    channels: dict[str, Any] = {}
    by_subscription: dict[int, str] = {}
    received: list[tuple[str, int, bytes]] = []
    async with connection:
        async for frame in frames(connection, seconds):
            if isinstance(frame, str):
                message = json.loads(frame)
                if message.get("op") == "advertise":
                    wanted = []
                    for channel in message["channels"]:
                        channels[channel["topic"]] = channel
                        if channel["topic"] in topics:
                            sub = len(by_subscription) + 1
                            by_subscription[sub] = channel["topic"]
                            wanted.append({"id": sub, "channelId": channel["id"]})
                    if wanted:
                        await connection.send(json.dumps({"op": "subscribe",
                                                          "subscriptions": wanted}))  # fmt: skip
            elif frame[0] == 0x01:  # message data: subscription id, log time, payload
                sub, stamp = struct.unpack_from("<IQ", frame, 1)
                received.append((by_subscription[sub], stamp, bytes(frame[13:])))
                if until is not None and until(received):
                    break
    return channels, received


def assert_as_recorded(
    received: list[Any], record: Path, topics: set[str], same: Callable[[bytes], Any]
) -> None:
    """Each of ``topics`` was received, and each message received is the one the recording
    holds at its log time (compared as ``same`` makes them: ``bytes``, ``json.loads``)."""
    with record.open("rb") as stream:
        messages = make_reader(stream).iter_messages(topics=sorted(topics))
        stored = {(c.topic, m.log_time): m.data for _, c, m in messages}
    for topic in topics:
        live = [(stamp, payload) for t, stamp, payload in received if t == topic]
        assert live, topic
        for stamp, payload in live:
            assert same(payload) == same(stored[(topic, stamp)]), topic


def serving(port: int, record: Path, *args: str) -> subprocess.Popen[str]:
    """``augbot ARGS --live`` serving on ``port`` and recording to ``record``."""
    return augbot_process(*args, "--live", "--no-progress", "--set", f"viz.port={port}",
                          "--record", str(record), stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE)  # fmt: skip


def test_a_foxglove_client_sees_the_run_as_the_recording_has_it(tmp_path: Path) -> None:
    port = free_port()
    record = tmp_path / "live.mcap"
    process = serving(port, record, "run", "--mode", "sim", "--speed", "1", "--duration", "8",
                      "--config", str(CONFIGS / "sim_room.toml"))  # fmt: skip
    scene = {"/foxglove/anchors", "/foxglove/room", "/foxglove/tf", "/foxglove/estimate/ekf",
             "/foxglove/ranges", "/foxglove/error/ekf"}  # fmt: skip
    wanted = {"/estimate/ekf", "/foxglove/pose/ekf", "/uwb", *scene}
    try:
        # the whole 8 s run, until the server closes at its end
        channels, received = asyncio.run(watch(port, wanted, 120.0, late_s=1.5))
    finally:
        _, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    # every callback the SDK makes is answered (before: "Callback failed: AttributeError: ...
    # 'on_unsubscribe'" once per channel as the client left)
    assert "Callback failed" not in err, err[-2000:]
    # the channels advertised: augbot's topics and Foxglove's, with their schemas
    assert wanted <= set(channels)
    assert channels["/foxglove/pose/ekf"]["schemaName"] == "foxglove.PoseInFrame"
    assert channels["/foxglove/anchors"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["/estimate/ekf"]["encoding"] == "json"
    # what arrived is what the recording holds, message for message
    recorded: dict[tuple[str, int], bytes] = {}
    for item in RecordingReader(record).messages(["/estimate/ekf"]):
        recorded[(item.topic, item.message.stamp_ns)] = item.message
    estimates = [(t, s, p) for t, s, p in received if t == "/estimate/ekf"]
    assert len(estimates) >= 20  # 10 Hz for the seconds watched
    for topic, stamp, payload in estimates:
        live = json.loads(payload)
        mine = recorded[(topic, stamp)]
        assert live["position"]["x"] == pytest.approx(mine.position.x)
        assert live["position"]["y"] == pytest.approx(mine.position.y)
    poses = [json.loads(p) for t, _, p in received if t == "/foxglove/pose/ekf"]
    assert len(poses) >= 20 and all(p["frame_id"] == "room" for p in poses)
    # the scene as the recording has it, byte for byte; the frame, anchors and room (sent once,
    # at the start) reach a client that subscribed later too
    assert_as_recorded(received, record, scene, bytes)
    assert {t for t, s, _ in received if s == 0} >= {"/foxglove/anchors", "/foxglove/room",
                                                     "/foxglove/tf"}  # fmt: skip


def test_live_without_the_sdk_names_the_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import sys  # noqa: PLC0415

    from augbot.cli import main  # noqa: PLC0415

    monkeypatch.setitem(sys.modules, "foxglove", None)  # as if not installed: import fails
    assert main(["run", "--mode", "sim", "--duration", "1", "--live", "--no-progress"]) == 2
    assert "pip install 'augbot[live]'" in capsys.readouterr().err


def test_a_port_in_use_is_one_line_naming_it_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: the run started, the live view's task failed with a traceback, exit 1."""
    from augbot.cli import main  # noqa: PLC0415

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        record = tmp_path / "never.mcap"
        argv = ["run", "--mode", "sim", "--duration", "2", "--live", "--no-progress",
                "--set", f"viz.port={port}", "--record", str(record)]  # fmt: skip
        assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"viz: cannot serve on 127.0.0.1:{port}" in err and "Address already in use" in err
    assert "Traceback" not in err
    assert not record.exists() or RecordingReader(record).span_s() is None


async def call_services(port: int, calls: list[bytes], seconds: float) -> list[tuple[str, str]]:
    """Connect, call ``set_anchors`` with each payload in turn (waiting for each answer), stay
    connected for ``seconds``; each answer as ("ok", response) or ("error", message)."""
    connection = await connect(port)
    answers: list[tuple[str, str]] = []
    service: int | None = None
    pending = list(calls)
    async with connection:
        async for frame in frames(connection, seconds):
            if isinstance(frame, str):
                message = json.loads(frame)
                if message.get("op") == "advertiseServices":
                    service = next(s["id"] for s in message["services"]
                                   if s["name"] == "set_anchors")  # fmt: skip
                elif message.get("op") == "serviceCallFailure":
                    answers.append(("error", message["message"]))
            elif frame[0] == 0x03:  # a service call's response
                _, _, length = struct.unpack_from("<III", frame, 1)
                answers.append(("ok", bytes(frame[13 + length :]).decode()))
            if service is not None and pending and len(answers) == len(calls) - len(pending):
                payload = pending.pop(0)
                call_id = len(calls) - len(pending)
                encoding = b"json"
                await connection.send(struct.pack("<BIII", 0x02, service, call_id, len(encoding))
                                      + encoding + payload)  # fmt: skip
    return answers


def test_anchors_set_from_the_viewer_are_applied_and_a_degenerate_layout_refused(
    tmp_path: Path,
) -> None:
    """Through the same validation and bus topic as MQTT's inbound layouts."""
    port = free_port()
    record = tmp_path / "set.mcap"
    process = serving(port, record, "run", "--mode", "sim", "--speed", "2", "--duration", "16")
    good = {"anchors": [{"id": "L0", "position": [-11.0, 1.0, 2.0]},
                        {"id": "L1", "position": [1.0, 1.0, 2.0]},
                        {"id": "L2", "position": [1.0, -11.0, 2.0]},
                        {"id": "L3", "position": [-11.0, -11.0, 2.5]}]}  # fmt: skip
    collinear = {"anchors": [{"id": f"C{k}", "position": [k * 1.0, 0.0, 2.0]} for k in range(4)]}
    try:
        answers = asyncio.run(call_services(
            port, [json.dumps(good).encode(), json.dumps(collinear).encode()], 5.0))  # fmt: skip
    finally:
        _, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    assert answers[0] == ("ok", json.dumps({"applied": ["L0", "L1", "L2", "L3"]}))
    assert answers[1][0] == "error" and "line" in answers[1][1]
    layouts = [[a.anchor_id for a in item.message.anchors]
               for item in RecordingReader(record).messages(["/anchor_config"])]  # fmt: skip
    assert ["L0", "L1", "L2", "L3"] in layouts
    assert not any(ids and ids[0].startswith("C") for ids in layouts)
    frames = [item.message for item in RecordingReader(record).messages(["/uwb"])]
    assert {r.anchor_id for r in frames[-1].ranges} <= {"L0", "L1", "L2", "L3"}
    # and the estimates after it rest on the new anchors
    fixes = [item.message for item in RecordingReader(record).messages(["/estimate/least_squares"])]
    assert set(fixes[-1].anchors) <= {"L0", "L1", "L2", "L3"} and len(fixes[-1].anchors) >= 3


async def stalled_client(port: int, connected: asyncio.Event, hold_s: float) -> None:
    """A client that subscribes to every channel and then never reads again (with a small
    socket buffer, so that the server's queue for it fills, not the kernel's buffers)."""
    for _ in range(1500):  # while the server starts
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            sock.connect(("127.0.0.1", port))
            break
        except OSError:
            sock.close()
            await asyncio.sleep(0.02)
    else:
        raise AssertionError(f"no live view on port {port}")
    connection = await websockets.connect(
        f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_queue=1, sock=sock
    )
    subscribed = 0
    async with connection:
        # subscribe to every channel advertised in the first 2 s (the run's topics appear as
        # their first messages go out), then stop reading
        async for frame in frames(connection, 2.0):
            message = json.loads(frame) if isinstance(frame, str) else {}
            if message.get("op") == "advertise" and message["channels"]:
                wanted = [{"id": subscribed + k, "channelId": c["id"]}
                          for k, c in enumerate(message["channels"], 1)]  # fmt: skip
                subscribed += len(wanted)
                await connection.send(json.dumps({"op": "subscribe", "subscriptions": wanted}))
        assert subscribed >= 30
        connected.set()
        connection.transport.pause_reading()  # stop reading: the server's buffers fill
        await asyncio.sleep(hold_s)


@pytest.mark.timeout(300)  # 32 s of a paced run and its twin: about 50 s
def test_a_client_that_stops_reading_changes_no_estimate_and_no_recording(
    tmp_path: Path,
) -> None:
    """The same seed with and without a viewer that stops reading for 30 s gives the same
    estimates; its falling behind is logged and counted."""
    from augbot.cli import main  # noqa: PLC0415

    plain = tmp_path / "plain.mcap"
    assert main(["run", "--mode", "sim", "--speed", "max", "--duration", "64", "--seed", "3",
                 "--record", str(plain), "--no-progress"]) == 0  # fmt: skip
    port = free_port()
    watched = tmp_path / "watched.mcap"
    # 64 s of simulation at twice real time: the client reads nothing for the last 30 s, and
    # holds on until the run has ended (the end of the run must not wait for it)
    process = serving(port, watched, "run", "--mode", "sim", "--speed", "2", "--duration", "64",
                   "--seed", "3", "--set", "viz.client_queue=64")  # fmt: skip

    async def scenario() -> bool:
        connected = asyncio.Event()
        client = asyncio.create_task(stalled_client(port, connected, 120.0))
        await asyncio.wait_for(connected.wait(), 20)
        await asyncio.to_thread(process.wait, 120)
        still_stalled = not client.done()  # it read nothing until the run had ended
        client.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await client
        return still_stalled

    try:
        stalled_to_the_end = asyncio.run(scenario())
    finally:
        _, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    assert stalled_to_the_end
    assert "fell behind: its queue of 64 messages (viz.client_queue) is full" in err
    stopped = next(line for line in err.splitlines() if "live view stopped" in line)
    assert "0 dropped from its bus queue" in stopped
    assert int(stopped.split("clients fell behind ")[1].split()[0]) >= 1

    assert estimates_by_topic(watched) == estimates_by_topic(plain)


def test_a_replay_with_live_is_watched_as_it_replays(tmp_path: Path) -> None:
    from augbot.cli import main  # noqa: PLC0415

    source = tmp_path / "source.mcap"
    assert main(["run", "--mode", "sim", "--speed", "max", "--duration", "8", "--seed", "2",
                 "--record", str(source), "--no-progress"]) == 0  # fmt: skip
    port = free_port()
    again = tmp_path / "again.mcap"
    process = serving(port, again, "replay", str(source), "--speed", "1")
    try:
        _, received = asyncio.run(watch(port, {"/estimate/ekf", "/ground_truth"}, 120.0))
    finally:
        _, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    recorded = {item.message.stamp_ns: item.message
                for item in RecordingReader(again).messages(["/estimate/ekf"])}  # fmt: skip
    estimates = [(s, json.loads(p)) for t, s, p in received if t == "/estimate/ekf"]
    assert len(estimates) >= 20
    for stamp, live in estimates:
        assert live["position"]["x"] == pytest.approx(recorded[stamp].position.x)
    seen = collections.Counter(t for t, _, _ in received)
    assert seen["/ground_truth"], seen


def test_robot_mode_on_the_fake_devices_is_watched_as_it_runs(tmp_path: Path) -> None:
    """A DWM1001 and a micro:bit on real ptys, robot mode with the live view and a recorder,
    a client watching: what it receives is what the recording holds."""
    from augbot.config import load_config  # noqa: PLC0415
    from tests.devices import RobotRun  # noqa: PLC0415

    port = free_port()
    record = tmp_path / "robot.mcap"
    config = load_config(None, ["drive.enabled=false", f"uwb.port='{tmp_path / 'uwb'}'",
                                f"imu.port='{tmp_path / 'imu'}'", "viz.enabled=true",
                                f"viz.port={port}"])  # fmt: skip
    topics = {"/uwb", "/imu", "/estimate/least_squares", "/foxglove/pose/least_squares",
              "/foxglove/estimate/least_squares", "/foxglove/ranges", "/foxglove/tf"}  # fmt: skip

    wanted = {"/uwb": 30, "/imu": 150, "/estimate/least_squares": 30}  # 10 and 50 Hz, 3 s

    def enough(received: list[Any]) -> bool:
        counts = collections.Counter(r[0] for r in received)
        return all(counts[t] >= n for t, n in wanted.items()) and set(counts) == topics

    async def scenario() -> tuple[int, list[Any]]:
        async with RobotRun(config, tmp_path, record) as robot:
            _, received = await watch(port, topics, 120.0, until=enough)
            return await robot.stop("watched"), received

    code, received = asyncio.run(scenario())
    assert code == 0
    assert enough(received)
    assert_as_recorded(received, record, topics, json.loads)


async def tune(port: int, requests: list[list[dict[str, Any]]], seconds: float) -> list[Any]:
    """Connect, get every parameter, then send each ``setParameters`` request in turn (after
    the answer to the one before), staying ``seconds``: the server's parameterValues and status
    messages, in order."""
    connection = await connect(port)
    answers: list[Any] = []
    pending = list(requests)
    async with connection:
        await connection.send(json.dumps({"op": "getParameters", "parameterNames": [],
                                          "id": "all"}))  # fmt: skip
        async for frame in frames(connection, seconds):
            message = json.loads(frame) if isinstance(frame, str) else {}
            if message.get("op") in ("parameterValues", "status"):
                answers.append(message)
                if message["op"] == "parameterValues" and pending:
                    await asyncio.sleep(1.0)  # some data between one change and the next
                    request = {"op": "setParameters", "parameters": pending.pop(0),
                               "id": f"set{len(requests) - len(pending)}"}  # fmt: skip
                    await connection.send(json.dumps(request))
    return answers


def test_estimator_settings_from_the_viewer_are_taken_recorded_and_replayed(
    tmp_path: Path,
) -> None:
    """Foxglove parameters through /estimator_config/set, validated as a config file is; what
    each estimator took is on /estimator_config, and a replay takes it at the same point."""
    from augbot.cli import main  # noqa: PLC0415

    port = free_port()
    record = tmp_path / "tuned.mcap"
    process = serving(port, record, "run", "--mode", "sim", "--speed", "2", "--duration", "20",
                      "--seed", "4")  # fmt: skip
    window = "estimators.least_squares_ma.window"
    requests = [
        [{"name": window, "value": 3}],
        [{"name": "estimators.ekf.gate_sigma", "value": -1.0}],  # out of range
        [{"name": "estimators.ekf.motion_model", "value": 1.0}],  # not tunable
        [{"name": "estimators.ekf.gate_sigma", "value": 5.0}],
    ]
    try:
        answers = asyncio.run(tune(port, requests, 8.0))
    finally:
        _, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    values = [{p["name"]: p["value"] for p in a["parameters"]} for a in answers
              if a["op"] == "parameterValues"]  # fmt: skip
    assert values[0] == {
        "estimators.decawave.min_quality": 0, window: 10,
        "estimators.least_squares_ma.window_s": 1.0, "estimators.ekf.gate_sigma": 3.5,
        "estimators.ekf.heading_std_deg": 4.0, "estimators.ekf.accel_noise": 0.5,
        "estimators.ekf.angular_accel_noise": 2.0,
    }  # fmt: skip
    # each answer: the values in force of the parameters asked for (a refused one unchanged)
    assert values[1:] == [{window: 3}, {"estimators.ekf.gate_sigma": 3.5}, {},
                          {"estimators.ekf.gate_sigma": 5.0}]  # fmt: skip
    statuses = [a["message"] for a in answers if a["op"] == "status"]
    assert len(statuses) == 2
    assert "gate_sigma" in statuses[0] and "greater than 0" in statuses[0]
    assert "motion_model: not a setting estimators take while running" in statuses[1]
    # what each estimator took, and after which input, is recorded
    taken = [(item.message.estimator, [(s.key, s.value) for s in item.message.settings],
              item.message.stamp_ns)
             for item in RecordingReader(record).messages(["/estimator_config"])]  # fmt: skip
    assert [(e, s) for e, s, _ in taken] == [
        ("least_squares_ma", [(window, 3.0)]), ("ekf", [("estimators.ekf.gate_sigma", 5.0)])
    ]  # fmt: skip
    # the requests came from outside, stamped with the simulation's time (before: the wall's,
    # and `augbot info` gave the run a duration of decades)
    asked = RecordingReader(record).messages(["/estimator_config/set"])
    requests = [item.message.stamp_ns for item in asked]
    assert len(requests) == 2 and all(0 < s <= 20e9 for s in requests)
    assert main(["info", str(record), "--json"]) == 0
    # the moving average averages 3 fixes from then on: each estimate after the change is the
    # mean of the last 3 least-squares fixes
    fixes = [item.message for item in RecordingReader(record).messages(["/estimate/least_squares"])]
    averaged = [
        item.message for item in RecordingReader(record).messages(["/estimate/least_squares_ma"])
    ]
    after = taken[0][2]
    later = [m for m in averaged if m.stamp_ns > after]
    assert len(later) > 50
    for estimate in later:
        k = next(i for i, f in enumerate(fixes) if f.stamp_ns == estimate.stamp_ns)
        last3 = fixes[k - 2 : k + 1]
        assert estimate.position.x == pytest.approx(sum(f.position.x for f in last3) / 3)
    before = [m for m in averaged if 1e9 <= m.stamp_ns <= after]
    k = next(i for i, f in enumerate(fixes) if f.stamp_ns == before[-1].stamp_ns)
    assert before[-1].position.x == pytest.approx(
        sum(f.position.x for f in fixes[k - 9 : k + 1]) / 10
    )
    # a replay takes the same settings at the same points: every estimate the same
    again = tmp_path / "again.mcap"
    assert main(["replay", str(record), "--record", str(again), "--no-progress"]) == 0

    assert estimates_by_topic(again) == estimates_by_topic(record)


async def probe(port: int, seconds: float) -> list[Any]:
    """Connect, ask for every parameter, try to set one and to call service 1 (``set_anchors``
    when there is one): every text message the server sends, and each binary op's code."""
    connection = await connect(port)
    seen: list[Any] = []
    layout = json.dumps({"anchors": [{"id": f"X{k}", "position": [k * 3.0, k % 2 * 4.0, 2.0]}
                                     for k in range(4)]}).encode()  # fmt: skip
    async with connection:
        await connection.send(json.dumps({"op": "getParameters", "parameterNames": [],
                                          "id": "all"}))  # fmt: skip
        await connection.send(json.dumps({"op": "setParameters", "id": "set", "parameters": [
            {"name": "estimators.ekf.gate_sigma", "value": 0.1}]}))  # fmt: skip
        await connection.send(struct.pack("<BIII", 0x02, 1, 1, 4) + b"json" + layout)
        async for frame in frames(connection, seconds):
            seen.append(json.loads(frame) if isinstance(frame, str) else frame[0])
    return seen


def test_off_loopback_the_view_is_read_only_unless_control_is_enabled(tmp_path: Path) -> None:
    """Bound to 0.0.0.0 (reached here over loopback), a client can set neither the anchors nor
    an estimator's setting; with ``viz.control`` it can, and a WARNING names the address."""
    runs = {}
    # two ports drawn before either server binds: the second draw may hand back the first port,
    # free until its server starts (the second then failed: "Address already in use")
    ports: list[int] = []
    while len(ports) < 2:
        if (port := free_port()) not in ports:
            ports.append(port)
    for control, port in zip((False, True), ports, strict=True):
        record = tmp_path / f"control_{control}.mcap"
        process = serving(port, record, "run", "--mode", "sim", "--speed", "2", "--duration",
                          "12", "--set", "viz.host='0.0.0.0'", "--set",
                          f"viz.control={str(control).lower()}")  # fmt: skip
        runs[control] = (port, record, process)

    async def both() -> list[list[Any]]:
        return list(await asyncio.gather(*(probe(port, 4.0) for port, _, _ in runs.values())))

    try:
        seen = dict(zip(runs, asyncio.run(both()), strict=True))
    finally:
        errors = {control: process.communicate(timeout=60)[1]
                  for control, (_, _, process) in runs.items()}  # fmt: skip
    for control, (port, record, process) in runs.items():
        assert process.returncode == 0, errors[control]
        ops = [m.get("op") for m in seen[control] if isinstance(m, dict)]
        taken = {item.topic for item in RecordingReader(record).messages(
            ["/anchor_config", "/estimator_config"])}  # fmt: skip
        warned = f"the live view on 0.0.0.0:{port} lets any client" in errors[control]
        if control:
            assert "advertiseServices" in ops and "parameterValues" in ops
            assert 0x03 in seen[control]  # the service call was answered
            assert "/estimator_config" in taken  # the gate was set
            assert warned and "WARNING" in errors[control]
        else:
            assert "advertiseServices" not in ops and "parameterValues" not in ops
            assert 0x03 not in seen[control]
            assert "/estimator_config" not in taken
            layouts = [i.message for i in RecordingReader(record).messages(["/anchor_config"])]
            assert all(not a.anchor_id.startswith("X") for m in layouts for a in m.anchors)
            assert not warned and f"ws://0.0.0.0:{port}, read-only" in errors[control]
