"""A minimal MQTT broker on loopback that speaks only the protocol levels it is told to.

Mosquitto 2 speaks every MQTT version, so it cannot show how augbot meets an older broker. This
one answers a CONNECT of an unsupported level with the CONNACK a real broker of that kind sends
(``v5_connack``), and serves a v3.1.1 session well enough for a publisher: CONNACK, PUBACK for
QoS 1, SUBACK, PINGRESP. It records every CONNECT's level and every PUBLISH's topic.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
from dataclasses import dataclass, field

#: A v3.1.1 broker's answer to a v5 CONNECT: return code 0x01, "unacceptable protocol version".
REFUSE_V3 = bytes((0x20, 0x02, 0x00, 0x01))


def v5_connack(reason: int) -> bytes:
    """A v5 CONNACK with ``reason`` and no properties."""
    return bytes((0x20, 0x03, 0x00, reason, 0x00))


@dataclass
class OldBroker:
    """``v5_connack``: what a v5 CONNECT is answered with (the connection is then closed)."""

    v5_connack: bytes = REFUSE_V3
    connects: list[int] = field(default_factory=list)
    published: list[str] = field(default_factory=list)
    port: int = 0
    _server: asyncio.Server | None = None

    async def __aenter__(self) -> OldBroker:
        self._server = await asyncio.start_server(self._session, "127.0.0.1", 0)
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._server is not None
        self._server.close()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._server.wait_closed(), 2)

    async def _session(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                kind, flags, body = await _packet(reader)
                if kind == 1:  # CONNECT: protocol name, then its level
                    (name_length,) = struct.unpack_from("!H", body, 0)
                    level = body[2 + name_length]
                    self.connects.append(level)
                    if level != 4:
                        writer.write(self.v5_connack)
                        await writer.drain()
                        return
                    writer.write(bytes((0x20, 0x02, 0x00, 0x00)))
                elif kind == 3:  # PUBLISH
                    (topic_length,) = struct.unpack_from("!H", body, 0)
                    self.published.append(body[2 : 2 + topic_length].decode())
                    if flags & 0x06:  # QoS 1 or 2: a packet id follows the topic
                        packet_id = body[2 + topic_length : 4 + topic_length]
                        writer.write(b"\x40\x02" + packet_id)
                elif kind == 8:  # SUBSCRIBE
                    writer.write(b"\x90\x03" + body[:2] + b"\x01")
                elif kind == 12:  # PINGREQ
                    writer.write(b"\xd0\x00")
                elif kind == 14:  # DISCONNECT
                    return
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            return
        finally:
            writer.close()


async def _packet(reader: asyncio.StreamReader) -> tuple[int, int, bytes]:
    """One packet: its type, the flags of its fixed header, its body."""
    head = (await reader.readexactly(1))[0]
    length = shift = 0
    while True:
        byte = (await reader.readexactly(1))[0]
        length |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            break
    return head >> 4, head & 0x0F, await reader.readexactly(length)
