"""``augbot recover``: a cut recording (SIGKILL, power loss) rewritten whole, with its index.

augbot reads a file with no summary by scanning it, but other tools (the ``mcap`` package's
``make_reader``, Foxglove) need the summary and index that only a finished file has. This reads
every record the cut file still holds — schemas, channels, messages, metadata, in file order,
chunks that do not decompress skipped and counted — and writes them, unchanged, to a new file
that is finished properly. It is written beside as ``.partial`` and renamed when complete.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from augbot.errors import RecordingError
from augbot.recording.files import PROFILE, completed_file, library_name
from augbot.recording.mcap_reader import (
    ChannelRecord,
    CorruptChunk,
    CorruptError,
    MessageRecord,
    MetadataRecord,
    SchemaRecord,
    Skipped,
    TruncatedError,
    read_records,
)
from augbot.recording.mcap_writer import McapWriter


@dataclass(frozen=True, slots=True)
class Recovered:
    """What :func:`recover` found and wrote."""

    messages: int
    channels: int
    metadata: int
    corrupt_chunks: int
    #: Messages on a channel whose definition was lost with a corrupt chunk (and not in the
    #: summary).
    orphans: int
    #: Bytes passed over unread: records over the size ceiling, garbage between records.
    skipped_bytes: int
    #: How the source ended: "" for a finished file, else where it was cut.
    cut: str


def recover(source: Path, target: Path) -> Recovered:
    """Rewrite ``source`` into ``target`` with a summary and index; RecordingError when
    ``source`` is not an MCAP file or ``target`` cannot be written."""
    messages = metadata = corrupt = orphans = skipped = 0
    cut = ""
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    try:
        with (
            completed_file(target) as partial,
            source.open("rb") as stream,
            partial.open("wb") as out,
        ):
            writer = McapWriter(out, profile=PROFILE, library=f"{library_name()} (recovered)")
            try:
                for record in read_records(stream):
                    if isinstance(record, MessageRecord):
                        channel = channels.get(record.channel_id)
                        if channel is None:
                            orphans += 1
                            continue
                        writer.add_message(
                            channel, record.log_time, record.data, record.publish_time,
                            record.sequence,
                        )  # fmt: skip
                        messages += 1
                    elif isinstance(record, SchemaRecord):
                        schemas[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                    elif isinstance(record, ChannelRecord):
                        channels[record.id] = writer.register_channel(
                            record.topic, record.message_encoding, schemas.get(record.schema_id, 0)
                        )
                    elif isinstance(record, MetadataRecord):
                        writer.add_metadata(record.name, record.metadata)
                        metadata += 1
                    elif isinstance(record, CorruptChunk):
                        corrupt += 1
                    elif isinstance(record, Skipped):
                        skipped += record.length
            except TruncatedError as exc:
                cut = str(exc)
            except CorruptError as exc:
                raise RecordingError(f"{source}: cannot recover: {exc}") from exc
            writer.finish()
    except OSError as exc:
        raise RecordingError(f"cannot recover {source} into {target}: {exc}") from exc
    return Recovered(messages, len(channels), metadata, corrupt, orphans, skipped, cut)
