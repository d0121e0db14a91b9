"""A small, fast MCAP stream reader: records in file order, chunks decompressed and CRC-checked.

Records are NamedTuples: replay builds one per message, and a NamedTuple costs well under half
what a frozen dataclass does.

The ``mcap`` package's stream reader builds each field through a Python data stream; replay reads
every message of hours of data, so this reader unpacks records straight from each decompressed
chunk with ``struct``. It reads files cut short (a crash, a pulled plug) up to the last complete
record and reports the cut, instead of failing. The test suite checks it against the ``mcap``
package's own reader.

Whatever a file claims, reading it takes bounded memory and time: a record (or a chunk,
decompressed) larger than ``max_record_bytes`` is skipped unread and reported
(:class:`Skipped`), never allocated; a chunk's records are streamed, not listed; a run of zeros or
garbage between records is skipped at disk speed to the next chunk that parses (:class:`Skipped`
too); and when a damaged chunk took the first copy of a schema or channel with it, the copy in the
file's summary is given before the first message that needs it, so a damaged chunk loses its own
messages only.
"""

from __future__ import annotations

import errno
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
    OP_STATISTICS,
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
    """A chunk that could not be read (bad CRC, bad compression), or whose records stop making
    sense part way (the records before were given); reading goes on after it."""

    offset: int
    reason: str


class Skipped(NamedTuple):
    """Bytes passed over unread: a record over the size ceiling, or garbage between records."""

    offset: int
    length: int
    reason: str


Record = SchemaRecord | ChannelRecord | MessageRecord | MetadataRecord | CorruptChunk | Skipped

#: Records and chunks (decompressed) larger than this are skipped, not read: augbot's own are
#: under 1 MiB (its writer cuts chunks at 512 KiB); other writers' default chunks are 1-4 MiB.
MAX_RECORD_BYTES = 64 * 1024 * 1024
#: The opcodes MCAP defines (0x80 and above are for private records, skipped).
_KNOWN_OPCODES = frozenset(range(0x01, 0x10))
_FOOTER = struct.Struct("<BQQQI")
_CHUNK_HEAD = struct.Struct("<QQQI")
#: Garbage is searched for the next chunk in blocks of this size.
_BLOCK = 1024 * 1024
_CHUNK_OPCODE = bytes([OP_CHUNK])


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


def _decompressed(compression: str, data: bytes, size: int, crc: int) -> bytes:
    """A chunk's records, decompressed and checked; :class:`CorruptError` when they are not."""
    try:
        if compression == "zstd":
            raw: bytes = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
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
    return raw


def _chunk_records(body: bytes, offset: int, max_bytes: int) -> Iterator[Record]:
    """The records of the chunk at ``offset``, one at a time; a :class:`CorruptChunk` for a
    chunk that cannot be read, or after the records before a part that makes no sense."""
    try:
        _, _, size, crc = _CHUNK_HEAD.unpack_from(body, 0)
        compression, start = _string(body, 28)
        (length,) = _U64.unpack_from(body, start)
    except (struct.error, UnicodeDecodeError) as exc:
        yield CorruptChunk(offset, f"the chunk's header does not parse: {exc}")
        return
    if size > max_bytes:
        yield Skipped(offset, len(body) + 9, f"a chunk of {size} bytes decompressed, over the "
                      f"{max_bytes} read (its messages are lost)")  # fmt: skip
        return
    try:
        raw = _decompressed(compression, body[start + 8 : start + 8 + length], size, crc)
    except CorruptError as exc:
        yield CorruptChunk(offset, str(exc))
        return
    view = memoryview(raw)
    position = 0
    end = len(raw)
    unpack = _HEAD.unpack_from
    try:
        while position < end:
            opcode, length = unpack(view, position)
            start = position + 9
            position = start + length
            if position > end:
                yield CorruptChunk(offset, "a record runs past the end of its chunk (the "
                                   "records before it were read)")  # fmt: skip
                return
            record = _parse(opcode, view[start:position])
            if record is not None:
                yield record
    except (struct.error, UnicodeDecodeError) as exc:
        yield CorruptChunk(offset, f"{exc} (the records before it were read)")


class Summary(NamedTuple):
    """What a file's summary says, as far as it could be read."""

    #: The channels it lists, each with its schema (None when the summary has none), by id.
    channels: dict[int, tuple[ChannelRecord, SchemaRecord | None]]
    #: The first and last message time (ns), from its statistics; None without them.
    span_ns: tuple[int, int] | None


NO_SUMMARY = Summary({}, None)
_STATISTICS_SPAN = struct.Struct("<QHIIIIQQ")


def read_summary(stream: IO[bytes]) -> Summary:
    """The summary of the file ``stream`` reads, through its footer, in bounded memory and
    time (a summary larger than :data:`MAX_RECORD_BYTES` is not read); :data:`NO_SUMMARY` for a
    file without one that makes sense. Leaves the stream where it was."""
    here = stream.tell()
    try:
        return _summary(stream, os.fstat(stream.fileno()).st_size)
    except (OSError, struct.error, UnicodeDecodeError):
        return NO_SUMMARY
    finally:
        stream.seek(here)


def _summary(stream: IO[bytes], size: int) -> Summary:
    if size < len(MAGIC) * 2 + _FOOTER.size:
        return NO_SUMMARY
    stream.seek(size - len(MAGIC) - _FOOTER.size)
    tail = stream.read(_FOOTER.size + len(MAGIC))
    if tail[-len(MAGIC) :] != MAGIC:
        return NO_SUMMARY
    opcode, length, start, offsets, _ = _FOOTER.unpack_from(tail, 0)
    end = offsets or size - len(MAGIC) - _FOOTER.size
    if opcode != OP_FOOTER or length != 20 or not len(MAGIC) <= start < end <= size:
        return NO_SUMMARY
    if end - start > MAX_RECORD_BYTES:
        return NO_SUMMARY
    stream.seek(start)
    summary = memoryview(stream.read(end - start))
    schemas: dict[int, SchemaRecord] = {}
    channels: list[ChannelRecord] = []
    span: tuple[int, int] | None = None
    position = 0
    while position + 9 <= len(summary):
        opcode, length = _HEAD.unpack_from(summary, position)
        body = summary[position + 9 : position + 9 + length]
        position += 9 + length
        if len(body) < length:
            break
        if opcode == OP_STATISTICS and length >= _STATISTICS_SPAN.size:
            first, last = _STATISTICS_SPAN.unpack_from(body, 0)[-2:]
            span = (first, last) if first <= last else None
            continue
        record = _parse(opcode, body) if opcode in (OP_SCHEMA, OP_CHANNEL) else None
        if isinstance(record, SchemaRecord):
            schemas[record.id] = record
        elif isinstance(record, ChannelRecord):
            channels.append(record)
    return Summary({c.id: (c, schemas.get(c.schema_id)) for c in channels}, span)


def _plausible_chunk(block: bytes | memoryview, at: int, remaining: int, max_bytes: int) -> bool:
    """Whether a chunk record starts at ``block[at]`` (``remaining`` bytes to the file's end)."""
    try:
        _, length = _HEAD.unpack_from(block, at)
        start, end, size, _ = _CHUNK_HEAD.unpack_from(block, at + 9)
        (name_length,) = _U32.unpack_from(block, at + 9 + 28)
    except struct.error:
        return False
    return (
        32 < length <= remaining - 9
        and start <= end
        and size <= max_bytes
        and name_length <= 8
        and bytes(block[at + 41 : at + 41 + name_length]) in (b"", b"zstd", b"lz4")
    )


def _next_data(stream: IO[bytes], position: int, size: int) -> int:
    """``position``, or past the hole in a sparse file it lies in (where the file system can
    say): a hole reads as zeros, so nothing is lost by not reading it."""
    seek_data = getattr(os, "SEEK_DATA", None)
    if seek_data is None:
        return position
    try:
        return min(os.lseek(stream.fileno(), position, seek_data), size)
    except OSError as exc:  # ENXIO: no data after ``position``, the rest is a hole
        return size if exc.errno == errno.ENXIO else position


def _resync(stream: IO[bytes], size: int, max_bytes: int) -> int:
    """From the stream's position, the offset of the next chunk that parses (``size`` for
    none): zeros are passed over at disk speed, anything else searched for a chunk's header."""
    position = stream.tell()
    while position < size:
        position = _next_data(stream, position, size)
        stream.seek(position)
        block = stream.read(_BLOCK + 64)  # a header across the blocks' edge parses too
        scan = block[:_BLOCK]
        at = len(scan) - len(scan.lstrip(b"\0"))
        while (at := scan.find(_CHUNK_OPCODE, at)) >= 0:
            if _plausible_chunk(block, at, size - position - at, max_bytes):
                return position + at
            at += 1
        position += len(scan)
    return size


def read_records(stream: IO[bytes], max_record_bytes: int = MAX_RECORD_BYTES) -> Iterator[Record]:
    """Schemas, channels, messages and metadata, in file order; stops at the data section's end.

    Raises :class:`TruncatedError` at a cut (after yielding everything before it). A chunk that
    cannot be read is reported as a :class:`CorruptChunk`, a record over ``max_record_bytes`` or
    garbage between records as :class:`Skipped`, and reading goes on. A message whose channel
    was lost with a damaged chunk gets the summary's copy of it (and of its schema) first.
    """
    size = os.fstat(stream.fileno()).st_size
    if stream.read(len(MAGIC)) != MAGIC:
        raise CorruptError("not an MCAP file")
    spare = read_summary(stream).channels
    schemas: set[int] = set()
    channels: set[int] = set()
    while True:
        offset = stream.tell()
        head = stream.read(9)
        if not head:
            raise TruncatedError("the file ends before its data end record")
        if len(head) < 9:
            raise TruncatedError("the file ends inside a record header")
        opcode, length = _HEAD.unpack(head)
        if opcode not in _KNOWN_OPCODES and opcode < 0x80:
            stream.seek(offset)
            resumed = _resync(stream, size, max_record_bytes)
            yield Skipped(offset, resumed - offset, "garbage between records")
            if resumed >= size:
                raise TruncatedError("the file ends in garbage, with no chunk after it")
            stream.seek(resumed)
            continue
        if length > size - stream.tell():
            raise TruncatedError("the file ends inside a record")
        if opcode in (OP_DATA_END, OP_FOOTER):
            return
        if length > max_record_bytes:
            stream.seek(length, os.SEEK_CUR)
            yield Skipped(offset, length + 9, f"a record of {length} bytes, over the "
                          f"{max_record_bytes} read")  # fmt: skip
            continue
        body = stream.read(length)
        if len(body) < length:
            raise TruncatedError("the file ends inside a record")
        records = (
            _chunk_records(body, offset, max_record_bytes)
            if opcode == OP_CHUNK
            else (_parse(opcode, body),)
        )
        for record in records:
            if type(record) is MessageRecord:
                if record.channel_id not in channels and record.channel_id in spare:
                    yield from _spare(spare[record.channel_id], schemas, channels)
            elif type(record) is SchemaRecord:
                schemas.add(record.id)
            elif type(record) is ChannelRecord:
                channels.add(record.id)
            if record is not None:
                yield record


def _spare(
    definition: tuple[ChannelRecord, SchemaRecord | None], schemas: set[int], channels: set[int]
) -> Iterator[Record]:
    channel, schema = definition
    if schema is not None and schema.id not in schemas:
        schemas.add(schema.id)
        yield schema
    channels.add(channel.id)
    yield channel
