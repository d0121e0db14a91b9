"""A real Mosquitto broker on a free loopback port, with its own configuration.

The one launcher the test suite and ``augbot bench`` share. Tooling, not product: nothing in a
run imports it.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Self


def mosquitto_binary() -> str | None:
    """The broker's path, or None when it is not installed."""
    return shutil.which("mosquitto") or (
        "/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").exists() else None
    )


def free_port() -> int:
    """A loopback TCP port nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Tls:
    """A broker's TLS files: the CA, its certificate and key, and a client's."""

    ca: Path
    cert: Path
    key: Path
    client_cert: Path
    client_key: Path


class Mosquitto:
    """One broker process with its own configuration in ``folder``; :meth:`stop` and
    :meth:`start` again keep the same port. Usable as a context manager (started, then stopped).
    """

    def __init__(
        self,
        folder: Path,
        *,
        tls: Tls | None = None,
        users: dict[str, str] | None = None,
        persistence: bool = False,
        acl: Path | None = None,
        max_packet_size: int | None = None,
    ) -> None:
        found = mosquitto_binary()
        if found is None:
            raise FileNotFoundError("mosquitto is not installed (apt-get install mosquitto)")
        self.binary = found
        self.folder = folder
        self.port = free_port()
        self.tls = tls
        self.users = users or {}
        self.persistence = persistence
        self.acl = acl
        self.max_packet_size = max_packet_size
        self.process: subprocess.Popen[bytes] | None = None
        self.config = folder / "mosquitto.conf"
        self.log = folder / "mosquitto.log"

    def _write_config(self) -> None:
        lines = [
            f"listener {self.port} 127.0.0.1",
            f"log_dest file {self.log}",
            "log_type all",
            "set_tcp_nodelay true",
            "max_queued_messages 0",
        ]
        if os.geteuid() == 0:
            lines.append("user root")
        if self.persistence:
            lines += [
                "persistence true",
                f"persistence_location {self.folder}/",
                "autosave_interval 1",
            ]
        else:
            lines.append("persistence false")
        if self.tls is not None:
            lines += [
                f"cafile {self.tls.ca}",
                f"certfile {self.tls.cert}",
                f"keyfile {self.tls.key}",
                "require_certificate false",
            ]
        if self.users:
            passwords = self.folder / "passwords"
            passwords.write_text("")
            for user, password in self.users.items():
                subprocess.run(  # noqa: S603 - our own file, the test's users
                    ["mosquitto_passwd", "-b", str(passwords), user, password],  # noqa: S607
                    check=True,
                    capture_output=True,
                )
            passwords.chmod(0o600)
            lines += ["allow_anonymous false", f"password_file {passwords}"]
            if self.acl is not None:
                lines.append(f"acl_file {self.acl}")
        else:
            lines.append("allow_anonymous true")
        if self.max_packet_size is not None:
            lines.append(f"max_packet_size {self.max_packet_size}")
        self.config.write_text("\n".join(lines) + "\n")

    def start(self) -> None:
        self._write_config()
        self.process = subprocess.Popen(  # noqa: S603 - the broker binary, our own config
            [self.binary, "-c", str(self.config)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"mosquitto exited: {self.log.read_text() if self.log.exists() else ''}"
                )
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not start listening")

    def stop(self) -> None:
        if self.process is not None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            self.process = None

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://127.0.0.1:{self.port}"

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
