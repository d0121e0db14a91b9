"""MCAP recordings: JSON messages with JSON Schemas generated from :mod:`augbot.messages`.

:class:`RecordingWriter` writes chunked, zstd-compressed files; each topic is one channel whose
schema is its record type (``augbot.UwbFrame`` ...). :class:`RecordingReader` reads messages back
in file order — the order they were published on the bus, which is the order replay must feed
them to the estimators. It also reads files whose writer died before writing the summary (the
messages up to the last complete chunk), and says that the file was truncated.
"""

from __future__ import annotations

import contextlib
import glob
import logging
import os
import struct
from collections import Counter
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from types import TracebackType
from typing import IO, Any, NamedTuple, Self

from augbot import messages
from augbot.codecs.dwm1001 import plausible_frame
from augbot.errors import RecordingError, UnwritableMessageError
from augbot.recording.mcap_format import MAGIC
from augbot.recording.mcap_reader import (
    ChannelRecord,
    CorruptChunk,
    CorruptError,
    MessageRecord,
    MetadataRecord,
    SchemaRecord,
    Skipped,
    TruncatedError,
)
from augbot.recording.storage import DEFAULT_BACKEND, StorageWriter, backend, summary_span_ns
from augbot.topics import topic_for

log = logging.getLogger(__name__)

PROFILE = ""  # no ROS profile: plain JSON channels
CHUNK_SIZE = 512 * 1024
#: A message stamped outside 0 .. 2^63 ns (an int64 of nanoseconds, year 2262) is refused as it
#: is read (counted ``implausible``): no clock gives it, and a recording cannot hold its estimates.
MAX_STAMP_NS = 2**63
#: Metadata record describing the run: ``mode``, ``config`` (the effective config, JSON) and
#: ``data_config`` (the config that produced the sensor data: a replay keeps its source's).
RUN_METADATA = "augbot.run"


class RecordingWriter:
    """Writes bus messages to an MCAP file; :meth:`close` writes the index and summary."""

    def __init__(
        self,
        path: Path | str,
        *,
        chunk_size: int = CHUNK_SIZE,
        storage: str = DEFAULT_BACKEND,
        stream: IO[bytes] | None = None,
    ) -> None:
        """Create ``path``, or write to ``stream``, already open on it (from :func:`create`)."""
        self.path = Path(path)
        make_writer = backend(storage).writer
        self._stream: IO[bytes] = create(self.path) if stream is None else stream
        try:
            self._writer: StorageWriter = make_writer(
                self._stream, PROFILE, library_name(), chunk_size
            )
        except OSError as exc:
            self._stream.close()
            raise RecordingError(f"{self.path}: cannot write recording: {exc}") from exc
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, list[Any]] = {}
        self._closed = False
        #: Messages written so far.
        self.count = 0

    def _channel_for(self, topic: str, kind: type[Any]) -> list[Any]:
        schema_name = messages.schema_name(kind)
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=messages.json_schema_bytes(kind)
            )
            self._schemas[schema_name] = schema_id
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=schema_id
        )
        # [channel id, last sequence number, the type's encoder]
        # a record already encoded is written as it is (write_record); its kind's others encoded
        channel = [channel_id, 0, record_encoder(getattr(kind, "ENCODES", kind))]
        self._channels[topic] = channel
        return channel

    def write(self, topic: str, message: Any) -> None:
        """Append ``message`` (a record from :mod:`augbot.messages`) on ``topic``."""
        # write_record with the stamp taken from the message, inlined: the recorder's hot path
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channel_for(topic, type(message))
        stamp = message.stamp_ns
        try:
            self._writer.add_message(channel[0], stamp, channel[2](message), stamp, channel[1] + 1)
        except OSError as exc:
            raise RecordingError(f"{self.path}: write failed: {exc}") from exc
        except (struct.error, OverflowError, TypeError) as exc:
            raise unwritable(self.path, topic, stamp) from exc
        channel[1] += 1
        self.count += 1

    def write_encoded(self, topic: str, kind: type[Any], data: bytes, stamp: int) -> None:
        """Append a message of ``kind`` on ``topic`` already encoded (``data``, its JSON), as
        :meth:`write` would have written it."""
        channel = self._channels.get(topic) or self._channel_for(topic, kind)
        self._append(channel, topic, stamp, data)

    def write_record(self, topic: str, message: Any, stamp: int) -> None:
        """Append any record with a JSON Schema (a Foxglove one, say) on ``topic`` at ``stamp``.

        A ``bytes`` subclass with a ``SCHEMA`` (:class:`~augbot.recording.foxglove.EncodedPose`) is
        written as it is: already encoded. A topic may carry both (the scene writes most of its
        range circles out, and as records the few with a number JSON writes with an exponent).
        """
        channel = self._channels.get(topic) or self._channel_for(topic, type(message))
        if isinstance(message, bytes):
            data = bytes(message)
        else:
            try:
                data = channel[2](message)
            except TypeError as exc:
                raise unwritable(self.path, topic, stamp) from exc
        self._append(channel, topic, stamp, data)

    def _append(self, channel: list[Any], topic: str, stamp: int, data: bytes) -> None:
        try:
            self._writer.add_message(channel[0], stamp, data, stamp, channel[1] + 1)
        except OSError as exc:
            raise RecordingError(f"{self.path}: write failed: {exc}") from exc
        except (struct.error, OverflowError, TypeError) as exc:
            raise unwritable(self.path, topic, stamp) from exc
        channel[1] += 1
        self.count += 1

    @property
    def size(self) -> int:
        """Bytes written to the file so far (the open chunk not yet among them)."""
        return self._stream.tell()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A named key-value record in the file (run provenance: mode, config, versions)."""
        try:
            self._writer.add_metadata(name, data)
        except OSError as exc:
            raise RecordingError(f"{self.path}: write failed: {exc}") from exc

    def flush(self) -> None:
        """Close the open chunk and push everything written so far to the operating system."""
        try:
            self._writer.flush()
        except OSError as exc:
            raise RecordingError(f"{self.path}: flush failed: {exc}") from exc

    def abandon(self) -> None:
        """Close the file without writing more (after a failed write). Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._stream.close()
        except OSError as exc:
            log.warning("%s: closing after a failure also failed: %s", self.path, exc)

    def close(self) -> None:
        """Write the summary and index, and close the file. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot finish recording: {exc}") from exc
        finally:
            try:
                self._stream.close()
            except OSError as exc:
                log.warning("%s: closing failed: %s", self.path, exc)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class Recorded(NamedTuple):
    """One message read back from a recording."""

    topic: str
    message: Any
    log_time_ns: int


class RecordingReader:
    """Reads an MCAP recording in file order, decoding augbot's own channels.

    Channels on schemas augbot does not own (Foxglove's, say) are skipped. A message that does not
    validate is skipped too, counted in :attr:`bad_messages` and logged with its topic.
    """

    def __init__(self, path: Path | str, *, storage: str = DEFAULT_BACKEND) -> None:
        self.path = Path(path)
        self._records = backend(storage).records
        try:
            with self.path.open("rb") as stream:
                magic = stream.read(len(MAGIC))
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open recording: {exc}") from exc
        if magic != MAGIC:
            raise RecordingError(f"{self.path}: not an MCAP file")
        #: True once a read found the file cut short (no footer): the writer did not finish.
        self.truncated = False
        #: Messages that did not decode, by topic.
        self.bad_messages: Counter[str] = Counter()
        #: Ranges (and firmware fixes) beyond what a DWM1001 line may hold, dropped as the serial
        #: codec drops them (:func:`~augbot.codecs.dwm1001.plausible_frame`), and messages
        #: stamped beyond :data:`MAX_STAMP_NS`, by topic.
        self.implausible: Counter[str] = Counter()
        #: Chunks skipped because they could not be read (bad CRC or compression).
        self.corrupt_chunks = 0
        #: Stretches passed over unread (a record over the size ceiling, garbage), and their bytes.
        self.skipped = 0
        self.skipped_bytes = 0
        #: Metadata records met by the last read, by name.
        self.metadata: dict[str, dict[str, str]] = {}

    def messages(self, topics: Collection[str] | None = None) -> Iterator[Recorded]:
        """Every decodable message (on ``topics``, if given), in the order it was written."""
        kinds: dict[int, tuple[str, Callable[[bytes], Any]] | None] = {}
        schemas: dict[int, SchemaRecord] = {}
        with self.path.open("rb") as stream:
            records = self._records(stream)
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    return
                except TruncatedError as exc:
                    self._cut_short(exc)
                    return
                except (CorruptError, struct.error, ValueError) as exc:
                    self._cut_short(exc)
                    return
                if type(record) is MessageRecord:
                    known = kinds.get(record.channel_id)
                    if known is None:
                        continue
                    topic, decode = known
                    try:
                        decoded = decode(record.data)
                    except messages.DecodeError as exc:
                        self.bad_messages[topic] += 1
                        if self.bad_messages[topic] <= 3:
                            log.warning(
                                "%s: skipped a bad message on %s: %s", self.path, topic, exc
                            )
                        continue
                    kept = self._plausible(topic, decoded, record.log_time)
                    if kept is not None:
                        yield Recorded(topic, kept, record.log_time)
                elif isinstance(record, SchemaRecord):
                    schemas[record.id] = record
                elif isinstance(record, ChannelRecord):
                    kinds[record.id] = self._channel_kind(record, schemas, topics)
                elif isinstance(record, MetadataRecord):
                    self.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, CorruptChunk):
                    self.corrupt_chunks += 1
                    log.warning(
                        "%s: skipped a corrupt chunk at byte %d (%s); reading on",
                        self.path,
                        record.offset,
                        record.reason,
                    )
                elif isinstance(record, Skipped):
                    self.skipped += 1
                    self.skipped_bytes += record.length
                    if self.skipped <= 3:
                        log.warning(
                            "%s: skipped %d bytes at byte %d (%s); reading on",
                            self.path,
                            record.length,
                            record.offset,
                            record.reason,
                        )

    def _plausible(self, topic: str, message: Any, log_time: int) -> Any | None:
        """``message`` as the recording's edge lets it in, as the serial codec would: None for
        one stamped beyond any clock; a UWB frame without its implausible ranges (or None)."""
        if not 0 <= getattr(message, "stamp_ns", 0) < MAX_STAMP_NS:
            self._implausible(topic, 1, log_time)
            return None
        if type(message) is messages.UwbFrame:
            frame, refused = plausible_frame(message)
            if refused:
                self._implausible(topic, refused, log_time)
            return frame
        return message

    def _implausible(self, topic: str, count: int, stamp_ns: int) -> None:
        self.implausible[topic] += count
        if self.implausible[topic] == count:  # the first time: then counted only
            log.warning(
                "%s: dropped %d implausible range(s), fix(es) or stamp(s) on %s at %d ns "
                "(beyond the DWM1001's limits, or any clock's); counting the rest",
                self.path,
                count,
                topic,
                stamp_ns,
            )

    def _cut_short(self, exc: Exception | None) -> None:
        self.truncated = True
        reason = f" ({type(exc).__name__}: {exc})".replace(": )", ")") if exc is not None else ""
        log.warning(
            "%s: recording is truncated%s; read every message up to the cut", self.path, reason
        )

    @staticmethod
    def _channel_kind(
        channel: ChannelRecord, schemas: dict[int, SchemaRecord], topics: Collection[str] | None
    ) -> tuple[str, Callable[[bytes], Any]] | None:
        """The channel's topic and the decoder of its messages; None for a channel not read
        (not asked for, not JSON, or not of augbot's message set)."""
        if topics is not None and channel.topic not in topics:
            return None
        schema = schemas.get(channel.schema_id)
        if schema is None or channel.message_encoding != "json":
            return None
        kind = messages.type_for_schema(schema.name)
        topic = topic_for(channel.topic)
        if kind is None or topic is None or topic.kind is not kind:
            return None
        return channel.topic, messages.decoder(kind)

    def run_metadata(self) -> dict[str, str]:
        """The ``augbot.run`` metadata record (mode, config, data_config), or {} without one."""
        if not self.metadata:
            # the logger writes it before the first message: stop reading there
            for _ in self.messages():
                break
        return self.metadata.get(RUN_METADATA, {})

    def span_ns(self) -> tuple[int, int] | None:
        """The first and last message's time, from the summary; None without one."""
        try:
            with self.path.open("rb") as stream:
                return summary_span_ns(stream)
        except OSError:
            return None

    def span_s(self) -> float | None:
        """Seconds from the first to the last message, from the summary; None without one."""
        span = self.span_ns()
        return None if span is None else (span[1] - span[0]) / 1e9

    def topic_counts(self) -> Counter[str]:
        """How many decodable messages each topic holds."""
        return Counter(item.topic for item in self.messages())


def record_encoder(kind: type[Any]) -> Callable[[Any], bytes]:
    """How a record of ``kind`` becomes the bytes written: its JSON (:func:`messages.encoder`),
    or itself for a ``bytes`` subclass already encoded
    (:class:`~augbot.recording.foxglove.EncodedPose`)."""
    return bytes if issubclass(kind, bytes) else messages.encoder(kind)


def create(path: Path) -> IO[bytes]:
    """``path`` opened for a new recording; :class:`RecordingError` naming it if it cannot be."""
    try:
        return path.open("wb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot create recording: {exc}") from exc


def unwritable(path: Path, topic: str, stamp: Any) -> UnwritableMessageError:
    return UnwritableMessageError(
        f"{path}: cannot write a message on {topic}: its stamp {stamp!r} ns is outside "
        f"0..{2**64 - 1} ns (a time in the wrong unit?)"
    )


def library_name() -> str:
    """What an augbot recording names as the library that wrote it."""
    from augbot import __version__  # noqa: PLC0415 - avoids a cycle at import time

    return f"augbot {__version__}"


def part_path(first: Path, part: int) -> Path:
    """The name of a rotated recording's ``part`` (1, 2, ...): ``NAME-0001.mcap`` beside
    ``NAME.mcap``, the first."""
    return first.with_name(f"{first.stem}-{part:04d}.mcap")


def rotated_parts(first: Path) -> list[Path]:
    """The rotated parts of ``first`` already on disk, in order."""
    return sorted(first.parent.glob(f"{glob.escape(first.stem)}-[0-9][0-9][0-9][0-9].mcap"))


@contextlib.contextmanager
def recording_to(path: Path | str, **options: Any) -> Iterator[RecordingWriter]:
    """A :class:`RecordingWriter` whose file appears at ``path`` only when it is complete.

    It writes ``path`` + ``.partial`` and renames it once the index and summary are written; if
    anything raises on the way, the partial file is removed, so a failed import never leaves a
    file that looks like a valid recording.
    """
    with completed_file(Path(path)) as partial:
        writer = RecordingWriter(partial, **options)
        try:
            yield writer
            writer.close()
        except BaseException:
            writer.abandon()
            raise


@contextlib.contextmanager
def completed_file(path: Path) -> Iterator[Path]:
    """The path to write instead of ``path`` (``path`` + ``.partial``): renamed to ``path`` when
    the block ends, removed if it raises, so no half-written file ever stands at ``path``."""
    partial = path.with_name(path.name + ".partial")
    try:
        yield partial
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, path)
