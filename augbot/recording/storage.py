"""The storage seam: what a recording needs of the MCAP format, and two implementations of it.

:class:`~augbot.recording.files.RecordingWriter` and
:class:`~augbot.recording.files.RecordingReader` talk to a :class:`StorageWriter` and to an
iterator of records (:mod:`augbot.recording.mcap_reader`'s NamedTuples), never to an MCAP
library. Two backends (rosbags' ``storage_mcap`` behind its reader is the model):

* ``augbot`` (the default): augbot's own writer and reader, 2.3–2.8 times faster than the
  ``mcap`` package for recording and replay;
* ``mcap``: the ``mcap`` package's ``Writer`` and ``StreamReader`` (CRCs checked), the reference
  the round-trip tests hold the own code to.

Both read files cut short up to the last complete record (:class:`TruncatedError` after the
records before it). augbot's reader reports an unreadable chunk as a
:class:`~augbot.recording.mcap_reader.CorruptChunk` and reads on; the package's stops there
(:class:`CorruptError`), and the recording says it was cut short.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import IO, Any, Final, Protocol

from augbot.errors import RecordingError
from augbot.recording.mcap_reader import (
    ChannelRecord,
    CorruptChunk,
    CorruptError,
    MessageRecord,
    MetadataRecord,
    Record,
    SchemaRecord,
    TruncatedError,
    read_records,
    read_summary,
)
from augbot.recording.mcap_writer import McapWriter


class StorageWriter(Protocol):
    """What a recording writes through."""

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """A schema id for ``name`` (written before the first message that uses it)."""
        ...

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """A channel id for ``topic``."""
        ...

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        """One message."""
        ...

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A named key-value record."""
        ...

    def flush(self) -> None:
        """Everything so far to the operating system: it survives a crash of the process."""
        ...

    def finish(self) -> None:
        """The index, the summary and the footer."""
        ...


WriterFactory = Callable[[IO[bytes], str, str, int], StorageWriter]
ReaderFactory = Callable[[IO[bytes]], Iterator[Record]]


@dataclass(frozen=True, slots=True)
class Backend:
    """One implementation of the format: how to write a file and how to read its records."""

    name: str
    writer: WriterFactory
    records: ReaderFactory


def _own_writer(stream: IO[bytes], profile: str, library: str, chunk_size: int) -> StorageWriter:
    return McapWriter(stream, profile=profile, library=library, chunk_size=chunk_size)


class _PackageWriter:
    """The ``mcap`` package's ``Writer`` behind :class:`StorageWriter`."""

    def __init__(self, stream: IO[bytes], profile: str, library: str, chunk_size: int) -> None:
        from mcap.writer import CompressionType, Writer  # noqa: PLC0415 - only when chosen

        self._writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile, library)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id: int = self._writer.register_schema(name, encoding, data)
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel_id: int = self._writer.register_channel(topic, message_encoding, schema_id, {})
        return channel_id

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        for value in (log_time, publish_time):
            if not 0 <= value < 2**64:  # checked first, as the own writer does: file untouched
                raise struct.error(f"time {value} is outside 0..2^64-1")
        self._writer.add_message(channel_id, log_time, data, publish_time, sequence)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def flush(self) -> None:
        self._writer.flush()  # type: ignore[no-untyped-call]

    def finish(self) -> None:
        self._writer.finish()  # type: ignore[no-untyped-call]


def _package_records(stream: IO[bytes]) -> Iterator[Record]:
    """The ``mcap`` package's stream reader, its records as augbot's NamedTuples."""
    from mcap import records as mcap_records  # noqa: PLC0415 - only when chosen
    from mcap.exceptions import EndOfFile, McapError  # noqa: PLC0415
    from mcap.stream_reader import StreamReader  # noqa: PLC0415

    convert: Mapping[type[Any], Callable[[Any], Record]] = {
        mcap_records.Schema: lambda r: SchemaRecord(r.id, r.name, r.encoding, r.data),
        mcap_records.Channel: lambda r: ChannelRecord(
            r.id, r.schema_id, r.topic, r.message_encoding
        ),
        mcap_records.Message: lambda r: MessageRecord(
            r.channel_id, r.sequence, r.log_time, r.publish_time, r.data
        ),
        mcap_records.Metadata: lambda r: MetadataRecord(r.name, dict(r.metadata)),
    }
    records = StreamReader(stream, validate_crcs=True).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except EndOfFile as exc:
            raise TruncatedError("the file ends inside a record") from exc
        except (McapError, ValueError) as exc:
            raise CorruptError(str(exc)) from exc
        if isinstance(record, mcap_records.DataEnd):
            return
        make = convert.get(type(record))
        if make is not None:
            yield make(record)


#: Backend name → implementation.
BACKENDS: Final[Mapping[str, Backend]] = {
    "augbot": Backend("augbot", _own_writer, read_records),
    "mcap": Backend("mcap", _PackageWriter, _package_records),
}
DEFAULT_BACKEND: Final = "augbot"


def summary_span_ns(stream: IO[bytes]) -> tuple[int, int] | None:
    """First and last message time from a file's summary; None without a readable one.

    Both backends write the same summary; it is read through the footer in bounded memory and
    time (:func:`~augbot.recording.mcap_reader.read_summary`), whatever the file claims.
    """
    return read_summary(stream).span_ns


def backend(name: str) -> Backend:
    """The backend called ``name``."""
    try:
        return BACKENDS[name]
    except KeyError:
        known = ", ".join(BACKENDS)
        raise RecordingError(f"unknown recording storage {name!r}; known: {known}") from None


__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "Backend",
    "CorruptChunk",
    "CorruptError",
    "Record",
    "StorageWriter",
    "TruncatedError",
    "backend",
    "summary_span_ns",
]
