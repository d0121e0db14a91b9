"""Robot mode's footprint: ``augbot run --mode robot`` as its own process, fed by a DWM1001 at
10 Hz and a micro:bit at 50 Hz on pseudo-terminals, with MQTT and the recorder on, beside the
same run with neither.

The devices are written from a thread of the benchmark process, so their cost is not the
robot's; the robot's CPU is read from ``/proc/<pid>/stat`` over a window that starts after its
start-up (imports, opening ports: until its log says data flows from both devices) and a short
settling, and its RSS from ``/proc/<pid>/status`` at the window's end.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from augbot.bench.broker import Mosquitto, free_port, mosquitto_binary

ROBOT_SECONDS = 60.0
#: The start-up (imports, opening ports: 2-3 s on a Pi, far longer on a loaded machine) is left
#: out of the window by waiting for both devices' ``data flowing``, at most this long.
START_UP_S = 120.0
#: After which the first connections (MQTT, the recorder's file) settle for this long, never
#: longer than the window itself (``bench --quick``: 3 s).
SETTLE_S = 2.0
UWB_HZ = 10.0
IMU_HZ = 50.0
_ANCHORS = [("1151", 5.0, 8.0, 2.25), ("0CA8", 0.0, 8.0, 2.25), ("111C", 5.0, 0.0, 2.25),
            ("1150", 0.0, 0.0, 2.25)]  # fmt: skip


def robot_figures(seconds: float) -> dict[str, float | None]:
    """``robot_cpu_pct`` and ``robot_rss_mb`` (MQTT and recorder on) beside
    ``robot_cpu_pct_no_sinks`` and ``robot_rss_mb_no_sinks``; None each without Mosquitto."""
    if mosquitto_binary() is None:
        return dict.fromkeys(("robot_cpu_pct", "robot_rss_mb", "robot_cpu_pct_no_sinks",
                              "robot_rss_mb_no_sinks", "viz_cpu_pct"))  # fmt: skip
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        with Mosquitto(folder) as broker:
            cpu, rss = robot_footprint(folder, seconds, mqtt_url=broker.url)
            viz_cpu = _viz_cpu(folder, seconds, broker.url)
        bare_cpu, bare_rss = robot_footprint(folder, seconds, mqtt_url=None)
    return {"robot_cpu_pct": cpu, "robot_rss_mb": rss,
            "robot_cpu_pct_no_sinks": bare_cpu, "robot_rss_mb_no_sinks": bare_rss,
            "viz_cpu_pct": viz_cpu}  # fmt: skip


def _viz_cpu(folder: Path, seconds: float, mqtt_url: str) -> float | None:
    """``robot_cpu_pct``'s run with the live view and one client; None without the SDK."""
    if importlib.util.find_spec("foxglove") is None:
        return None
    return robot_footprint(folder, seconds, mqtt_url=mqtt_url, live=True)[0]


def robot_footprint(
    folder: Path, seconds: float, *, mqtt_url: str | None, live: bool = False
) -> tuple[float, float]:
    """Percent of one core and RSS (MiB) of robot mode over ``seconds`` after its warm-up; with
    ``mqtt_url`` it publishes there and records to MCAP, without it does neither; ``live`` adds
    the live view with one client that subscribes to everything."""
    with _pty() as (uwb_master, uwb_path), _pty() as (imu_master, imu_path):
        stop = threading.Event()
        feeders = [
            threading.Thread(target=_feed, args=(uwb_master, UWB_HZ, _dwm_line, stop), daemon=True),
            threading.Thread(target=_feed, args=(imu_master, IMU_HZ, _microbit_line, stop),
                             daemon=True),
        ]  # fmt: skip
        for feeder in feeders:
            feeder.start()
        settle = min(SETTLE_S, seconds)
        # stopped by SIGTERM once measured (as systemd stops it); the duration only bounds it
        command = [sys.executable, "-m", "augbot", "--log-level", "info", "run",
                   "--mode", "robot", "--duration", str(START_UP_S + settle + seconds + 60.0),
                   "--no-progress", "--set", "drive.enabled=false",
                   "--set", f"uwb.port='{uwb_path}'",
                   "--set", f"imu.port='{imu_path}'"]  # fmt: skip
        if mqtt_url is not None:
            record = folder / "robot.mcap"
            record.unlink(missing_ok=True)
            command += ["--set", f"mqtt.url='{mqtt_url}'", "--record", str(record)]
        client = None
        if live:
            port = free_port()
            command += ["--live", "--set", f"viz.port={port}"]
            client = FoxgloveClient(port)
        log_path = folder / "robot.log"
        log_file = log_path.open("wb")  # a file, not a pipe: a full pipe would stall the run
        process = subprocess.Popen(  # noqa: S603 - our own interpreter and module
            command, stdout=subprocess.DEVNULL, stderr=log_file
        )
        if client is not None:
            client.start()
        try:
            _await_flow(log_path, process, (uwb_path, imu_path))
            time.sleep(settle)
            start_cpu, start = _cpu_s(process.pid), time.monotonic()
            time.sleep(seconds)
            cpu, elapsed = _cpu_s(process.pid) - start_cpu, time.monotonic() - start
            rss = _rss_mb(process.pid)
            process.terminate()
            process.wait(timeout=60)
        finally:
            log_file.close()
            stop.set()
            if client is not None:
                client.stop()
            if process.poll() is None:
                process.kill()
                process.wait()
        for feeder in feeders:
            feeder.join()
    errors = log_path.read_text(errors="replace")
    if process.returncode != 0:
        raise RuntimeError(
            f"robot benchmark run failed with exit code {process.returncode}: {errors[-2000:]}"
        )
    _check_flow(errors, elapsed)
    return 100.0 * cpu / elapsed, rss


def _await_flow(log_path: Path, process: subprocess.Popen[bytes], ports: tuple[str, ...]) -> None:
    """Until robot mode's log says data flows from every one of ``ports``; a run that ends or
    takes :data:`START_UP_S` first fails the benchmark with its log."""
    deadline = time.monotonic() + START_UP_S
    wanted = [f"{port}: data flowing" for port in ports]
    while True:
        log = log_path.read_text(errors="replace")
        if all(line in log for line in wanted):
            return
        if process.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"robot benchmark: no data flowed from {', '.join(ports)}: "
                               f"{log[-2000:]}")  # fmt: skip
        time.sleep(0.05)  # the log is a file (a pipe could stall the run): read it again


#: A CPU figure counts only if at least this share of the frames and samples the devices sent
#: over the measurement became estimates and filter inputs.
FLOW_SHARE = 0.9


def _check_flow(log: str, seconds: float) -> None:
    """The run's own end-of-run counts (``estimator:<name>: N estimates from M inputs``) say
    the data flowed: least squares answered at least :data:`FLOW_SHARE` of the UWB frames of
    ``seconds`` at :data:`UWB_HZ`, and the EKF took as many of its frames and IMU samples. A
    figure measured on a run where they did not (a port that never opened, a parser that
    refused every line) would be a figure of an idle process: the bench run fails instead."""
    found = {m["name"]: (int(m["estimates"]), int(m["inputs"]))
             for m in re.finditer(r"estimator:(?P<name>\w+): (?P<estimates>\d+) estimates "
                                  r"from (?P<inputs>\d+) inputs", log)}  # fmt: skip
    frames = FLOW_SHARE * UWB_HZ * seconds
    samples = FLOW_SHARE * (UWB_HZ + IMU_HZ) * seconds
    estimates = found.get("least_squares", (0, 0))[0]
    inputs = found.get("ekf", (0, 0))[1]
    if estimates < frames or inputs < samples:
        raise RuntimeError(
            f"robot benchmark: too little flowed to measure ({estimates} least_squares estimates, "
            f"at least {frames:.0f} expected; {inputs} ekf inputs, at least {samples:.0f}): "
            f"{log[-2000:]}"
        )


@contextlib.contextmanager
def _pty() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


def _feed(master: int, rate_hz: float, line: Callable[[int], bytes], stop: threading.Event) -> None:
    """Write ``line(k)`` every 1/rate_hz seconds, on a fixed schedule, until ``stop``."""
    period, k = 1.0 / rate_hz, 0
    next_at = time.monotonic()
    while not stop.is_set():
        with contextlib.suppress(OSError):  # nobody reading yet: a real UART drops it too
            os.write(master, line(k))
        k += 1
        next_at += period
        stop.wait(max(0.0, next_at - time.monotonic()))


def _dwm_line(k: int) -> bytes:
    """A ``lec`` line of a tag going round a 1.5 m circle once a minute, ranges to 1 cm."""
    angle = 2 * math.pi * k / (60 * UWB_HZ)
    x, y, z = 2.5 + 1.5 * math.cos(angle), 4.0 + 1.5 * math.sin(angle), 0.15
    parts = [f"DIST,{len(_ANCHORS)}"]
    for i, (anchor, ax, ay, az) in enumerate(_ANCHORS):
        r = math.dist((ax, ay, az), (x, y, z))
        parts.append(f"AN{i},{anchor},{ax:.2f},{ay:.2f},{az:.2f},{r:.2f}")
    return (",".join(parts) + f",POS,{x:.2f},{y:.2f},{z:.2f},95\r\n").encode()


def _microbit_line(k: int) -> bytes:
    reading = {"heading": (k // 5) % 360, "accel_x": -12, "accel_y": 4, "accel_z": 1021,
               "timestamp": k * 20}  # fmt: skip
    return json.dumps(reading).encode() + b"\r\n"


def _cpu_s(pid: int) -> float:
    """User plus system CPU seconds of ``pid`` so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int) -> float:
    for row in Path(f"/proc/{pid}/status").read_text().splitlines():
        if row.startswith("VmRSS:"):
            return int(row.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


class FoxgloveClient:
    """A minimal Foxglove WebSocket client on a plain socket (the bench needs no WebSocket
    package): it subscribes to every channel advertised and reads everything, in a thread."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.frames = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        import base64  # noqa: PLC0415
        import socket  # noqa: PLC0415

        for _ in range(500):
            try:
                sock = socket.create_connection(("127.0.0.1", self.port), timeout=1)
                break
            except OSError:
                if self._stop.wait(0.02):
                    return
        else:
            return
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall(
            (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{self.port}\r\nUpgrade: websocket\r\n"
             f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
             "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode()
        )  # fmt: skip
        stream = sock.makefile("rb")
        while stream.readline() not in (b"\r\n", b""):
            pass  # the upgrade's headers
        subscribed = 0
        with sock, stream:
            while not self._stop.is_set():
                try:
                    opcode, payload = _read_frame(stream)
                except (OSError, ValueError):
                    return
                self.frames += 1
                if opcode == 1:
                    message = json.loads(payload)
                    if message.get("op") == "advertise":
                        wanted = []
                        for channel in message["channels"]:
                            subscribed += 1
                            wanted.append({"id": subscribed, "channelId": channel["id"]})
                        text = json.dumps({"op": "subscribe", "subscriptions": wanted})
                        sock.sendall(_masked_frame(text.encode()))


def _read_frame(stream: Any) -> tuple[int, bytes]:
    head = stream.read(2)
    if len(head) < 2:
        raise ValueError("closed")
    opcode, length = head[0] & 0x0F, head[1] & 0x7F
    if length == 126:
        length = int.from_bytes(stream.read(2), "big")
    elif length == 127:
        length = int.from_bytes(stream.read(8), "big")
    return opcode, stream.read(length)


def _masked_frame(payload: bytes) -> bytes:
    mask = os.urandom(4)
    size = len(payload)
    head = bytes([0x81])
    if size < 126:
        head += bytes([0x80 | size])
    elif size < 65536:
        head += bytes([0x80 | 126]) + size.to_bytes(2, "big")
    else:
        head += bytes([0x80 | 127]) + size.to_bytes(8, "big")
    return head + mask + bytes(b ^ mask[k % 4] for k, b in enumerate(payload))
