"""A small, fast MCAP writer: chunked, zstd-compressed, indexed, with CRCs.

The ``mcap`` package's writer builds every record field by field through Python objects, which
costs several microseconds a message; a recorder that logs every topic of a simulation running
hundreds of times faster than real time spends most of its time there. This writer packs each
message record with one ``struct`` call into the open chunk and keeps the indexes as plain lists.
It writes the same file layout the ``mcap`` package does (schemas and channels inside the chunks
that first use them, message indexes after each chunk, a summary with schemas, channels,
statistics, chunk and metadata indexes, and summary offsets), and the test suite reads its files
back with the ``mcap`` package's own readers, CRCs checked.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import IO

import zstandard

from augbot.recording.mcap_format import (
    MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_METADATA_INDEX,
    OP_SCHEMA,
    OP_STATISTICS,
    OP_SUMMARY_OFFSET,
)

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


def _string(text: str) -> bytes:
    data = text.encode()
    return _U32.pack(len(data)) + data


def _map(entries: dict[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in sorted(entries.items()))
    return _U32.pack(len(body)) + body


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


class McapWriter:
    """Writes an MCAP file to ``stream``; :meth:`finish` writes the summary and the footer."""

    def __init__(
        self,
        stream: IO[bytes],
        *,
        profile: str = "",
        library: str = "augbot",
        chunk_size: int = 512 * 1024,
        compression_level: int = 3,
    ) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._compressor = zstandard.ZstdCompressor(level=compression_level)
        self._offset = 0
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._schema_ids: dict[bytes, int] = {}
        self._pending_definitions: list[bytes] = []
        self._chunk = bytearray()
        self._chunk_index: dict[int, list[tuple[int, int]]] = defaultdict(list)
        self._chunk_start = -1
        self._chunk_end = 0
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._channel_counts: dict[int, int] = defaultdict(int)
        self._message_count = 0
        self._first = -1
        self._last = 0
        self._chunk_count = 0
        self._metadata_count = 0
        self._write(MAGIC + _record(OP_HEADER, _string(profile) + _string(library)))

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._offset += len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema id for ``name``; the record goes into the next chunk."""
        schema_id = len(self._schemas) + 1
        record = _record(
            OP_SCHEMA,
            _U16.pack(schema_id) + _string(name) + _string(encoding) + _U32.pack(len(data)) + data,
        )
        self._schemas.append(record)
        self._pending_definitions.append(record)
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """A channel id for ``topic``; the record goes into the next chunk."""
        channel_id = len(self._channels) + 1
        record = _record(
            OP_CHANNEL,
            _U16.pack(channel_id)
            + _U16.pack(schema_id)
            + _string(topic)
            + _string(message_encoding)
            + _map({}),
        )
        self._channels.append(record)
        self._pending_definitions.append(record)
        return channel_id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        """Append one message to the open chunk (closing the chunk when it is full).

        A field out of its range (a time outside 0..2^64-1 ns) raises :class:`struct.error`
        before anything is written: the file stays as it was.
        """
        head = _MESSAGE_HEAD.pack(
            OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time
        )
        chunk = self._chunk
        if self._pending_definitions:
            for definition in self._pending_definitions:
                chunk += definition
            self._pending_definitions.clear()
        self._chunk_index[channel_id].append((log_time, len(chunk)))
        chunk += head
        chunk += data
        if self._chunk_start < 0 or log_time < self._chunk_start:
            self._chunk_start = log_time
        self._chunk_end = max(self._chunk_end, log_time)
        self._channel_counts[channel_id] += 1
        if len(chunk) >= self._chunk_size:
            self.flush_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, written at once between chunks."""
        self.flush_chunk()
        record = _record(OP_METADATA, _string(name) + _map(data))
        offset = self._offset
        self._write(record)
        self._metadata_indexes.append(
            _record(OP_METADATA_INDEX, _U64.pack(offset) + _U64.pack(len(record)) + _string(name))
        )
        self._metadata_count += 1

    def flush_chunk(self) -> None:
        """Compress and write the open chunk and its message indexes (no-op when empty)."""
        if not self._chunk and self._pending_definitions:
            self._chunk += b"".join(self._pending_definitions)
            self._pending_definitions.clear()
        if not self._chunk:
            return
        raw = bytes(self._chunk)
        compressed = self._compressor.compress(raw)
        start = max(self._chunk_start, 0)
        end = self._chunk_end
        body = (
            struct.pack("<QQQI", start, end, len(raw), zlib.crc32(raw))
            + _string("zstd")
            + _U64.pack(len(compressed))
            + compressed
        )
        chunk_offset = self._offset
        chunk_record = _record(OP_CHUNK, body)
        self._write(chunk_record)
        index_offsets: dict[int, int] = {}
        index_start = self._offset
        parts = []
        position = index_start
        for channel_id in sorted(self._chunk_index):
            entries = sorted(self._chunk_index[channel_id])
            flat = [value for entry in entries for value in entry]
            payload = struct.pack(f"<{len(flat)}Q", *flat)
            record = _record(
                OP_MESSAGE_INDEX, _U16.pack(channel_id) + _U32.pack(len(payload)) + payload
            )
            index_offsets[channel_id] = position
            position += len(record)
            parts.append(record)
            self._message_count += len(entries)
        self._write(b"".join(parts))
        offsets = b"".join(_U16.pack(c) + _U64.pack(o) for c, o in sorted(index_offsets.items()))
        self._chunk_indexes.append(
            _record(
                OP_CHUNK_INDEX,
                struct.pack("<QQQQ", start, end, chunk_offset, len(chunk_record))
                + _U32.pack(len(offsets))
                + offsets
                + _U64.pack(position - index_start)
                + _string("zstd")
                + struct.pack("<QQ", len(compressed), len(raw)),
            )
        )
        if self._first < 0 or start < self._first:
            self._first = start
        self._last = max(self._last, end)
        self._chunk_count += 1
        self._chunk = bytearray()
        self._chunk_index = defaultdict(list)
        self._chunk_start = -1
        self._chunk_end = 0

    def flush(self) -> None:
        """Close the open chunk and flush the stream: everything so far survives a crash."""
        self.flush_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Write the last chunk, the data end, the summary and the footer."""
        self.flush_chunk()
        self._write(_record(OP_DATA_END, _U32.pack(0)))
        summary_start = self._offset
        groups: list[tuple[int, list[bytes]]] = [
            (OP_SCHEMA, self._schemas),
            (OP_CHANNEL, self._channels),
            (OP_STATISTICS, [self._statistics()]),
            (OP_CHUNK_INDEX, self._chunk_indexes),
            (OP_METADATA_INDEX, self._metadata_indexes),
        ]
        summary = bytearray()
        offsets = bytearray()
        for opcode, records in groups:
            if not records:
                continue
            group_start = summary_start + len(summary)
            for record in records:
                summary += record
            offsets += _record(
                OP_SUMMARY_OFFSET,
                struct.pack(
                    "<BQQ", opcode, group_start, summary_start + len(summary) - group_start
                ),
            )
        summary_offset_start = summary_start + len(summary)
        summary += offsets
        footer_fields = struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_fields, zlib.crc32(bytes(summary)))
        self._write(bytes(summary) + footer_fields + _U32.pack(crc) + MAGIC)
        self._stream.flush()

    def _statistics(self) -> bytes:
        counts = b"".join(
            _U16.pack(c) + _U64.pack(n) for c, n in sorted(self._channel_counts.items())
        )
        return _record(
            OP_STATISTICS,
            _U64.pack(self._message_count)
            + _U16.pack(len(self._schemas))
            + struct.pack("<IIII", len(self._channels), 0, self._metadata_count, self._chunk_count)
            + struct.pack("<QQ", max(self._first, 0), self._last)
            + _U32.pack(len(counts))
            + counts,
        )
