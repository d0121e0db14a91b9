"""A small, fast MCAP stream reader: records in file order, chunks decompressed and CRC-checked.

Records are NamedTuples: replay builds one per message, and a NamedTuple costs well under half
what a frozen dataclass does.

The ``mcap`` package's stream reader builds each field through a Python data stream; replay reads
every message of hours of data, so this reader unpacks records straight from each decompressed
chunk with ``struct``. It reads files cut short (a crash, a pulled plug) up to the last complete
record and reports the cut, instead of failing. The test suite checks it against the ``mcap``
package's own reader.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from typing import IO, NamedTuple

import lz4.frame
import zstandard

from augbot.recording.mcap_format import (
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_DATA_END,
    OP_FOOTER,
    OP_MESSAGE,
    OP_METADATA,
    OP_SCHEMA,
)

_HEAD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


class TruncatedError(Exception):
    """The file ends inside a record: everything before it was read."""


class CorruptError(Exception):
    """A record does not hold what its header promises (bad CRC, bad compression, bad length)."""


class SchemaRecord(NamedTuple):
    """An MCAP schema."""

    id: int
    name: str
    encoding: str
    data: bytes


class ChannelRecord(NamedTuple):
    """An MCAP channel."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str


class MessageRecord(NamedTuple):
    """An MCAP message."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


class MetadataRecord(NamedTuple):
    """An MCAP metadata record."""

    name: str
    metadata: dict[str, str]


class CorruptChunk(NamedTuple):
    """A chunk that could not be read (bad CRC, bad compression); reading goes on after it."""

    offset: int
    reason: str


Record = SchemaRecord | ChannelRecord | MessageRecord | MetadataRecord | CorruptChunk


def _string(buffer: bytes | memoryview, offset: int) -> tuple[str, int]:
    (length,) = _U32.unpack_from(buffer, offset)
    start = offset + 4
    return bytes(buffer[start : start + length]).decode(), start + length


def _map(buffer: bytes | memoryview, offset: int) -> tuple[dict[str, str], int]:
    (length,) = _U32.unpack_from(buffer, offset)
    end = offset + 4 + length
    offset += 4
    out = {}
    while offset < end:
        key, offset = _string(buffer, offset)
        value, offset = _string(buffer, offset)
        out[key] = value
    return out, end


def _parse(opcode: int, body: bytes | memoryview) -> Record | None:
    if opcode == OP_MESSAGE:
        channel, sequence, log_time, publish_time = _MESSAGE.unpack_from(body, 0)
        return MessageRecord(channel, sequence, log_time, publish_time, bytes(body[22:]))
    if opcode == OP_SCHEMA:
        (schema_id,) = _U16.unpack_from(body, 0)
        name, offset = _string(body, 2)
        encoding, offset = _string(body, offset)
        (length,) = _U32.unpack_from(body, offset)
        return SchemaRecord(
            schema_id, name, encoding, bytes(body[offset + 4 : offset + 4 + length])
        )
    if opcode == OP_CHANNEL:
        channel_id, schema_id = struct.unpack_from("<HH", body, 0)
        topic, offset = _string(body, 4)
        encoding, _ = _string(body, offset)
        return ChannelRecord(channel_id, schema_id, topic, encoding)
    if opcode == OP_METADATA:
        name, offset = _string(body, 0)
        data, _ = _map(body, offset)
        return MetadataRecord(name, data)
    return None


#: No chunk augbot writes comes near this uncompressed (its writer cuts chunks at 1 MiB); a larger
#: claim is a corrupt header, refused before any memory is taken for it.
MAX_CHUNK_BYTES = 256 * 1024 * 1024


def _chunk_records(body: bytes) -> Iterator[Record]:
    _, _, size, crc = struct.unpack_from("<QQQI", body, 0)
    compression, offset = _string(body, 28)
    (length,) = _U64.unpack_from(body, offset)
    data = body[offset + 8 : offset + 8 + length]
    if size > MAX_CHUNK_BYTES:
        raise CorruptError(
            f"a chunk claims {size} bytes uncompressed, over the {MAX_CHUNK_BYTES} augbot reads"
        )
    try:
        if compression == "zstd":
            raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        elif compression == "lz4":
            raw = lz4.frame.decompress(data)
        elif compression == "":
            raw = bytes(data)
        else:
            raise CorruptError(f"unknown chunk compression {compression!r}")
    except (zstandard.ZstdError, RuntimeError, MemoryError) as exc:
        raise CorruptError(f"chunk does not decompress: {exc!r}") from exc
    if len(raw) != size:
        raise CorruptError(f"chunk holds {len(raw)} bytes, its header says {size}")
    if crc and zlib.crc32(raw) != crc:
        raise CorruptError("chunk CRC mismatch")
    view = memoryview(raw)
    position = 0
    end = len(raw)
    unpack = _HEAD.unpack_from
    while position < end:
        opcode, length = unpack(view, position)
        start = position + 9
        position = start + length
        if position > end:
            raise CorruptError("a record runs past the end of its chunk")
        record = _parse(opcode, view[start:position])
        if record is not None:
            yield record


def read_records(stream: IO[bytes]) -> Iterator[Record]:
    """Schemas, channels, messages and metadata, in file order; stops at the data section's end.

    Raises :class:`TruncatedError` at a cut (after yielding everything before it). A chunk that
    cannot be read is reported as a :class:`CorruptChunk` and reading goes on with the next one.
    """
    size = os.fstat(stream.fileno()).st_size
    if stream.read(len(MAGIC)) != MAGIC:
        raise CorruptError("not an MCAP file")
    while True:
        head = stream.read(9)
        if not head:
            raise TruncatedError("the file ends before its data end record")
        if len(head) < 9:
            raise TruncatedError("the file ends inside a record header")
        opcode, length = _HEAD.unpack(head)
        if length > size - stream.tell():
            raise TruncatedError("the file ends inside a record")
        body = stream.read(length)
        if len(body) < length:
            raise TruncatedError("the file ends inside a record")
        if opcode in (OP_DATA_END, OP_FOOTER):
            return
        if opcode == OP_CHUNK:
            offset = stream.tell() - length - 9
            try:
                records = list(_chunk_records(body))
            except (CorruptError, struct.error) as exc:
                yield CorruptChunk(offset, str(exc))
                continue
            yield from records
        else:
            record = _parse(opcode, body)
            if record is not None:
                yield record
